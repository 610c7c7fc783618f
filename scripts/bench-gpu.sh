#!/usr/bin/env bash
# The GPU runs behind experiments/results/bench-h100.md, one part per device call (each fits in
# the device's 10-minute limit). On the GPU machine, from the repository root:
#
#   source .device/env.sh && bash scripts/bench-gpu.sh engine    "$OUT"
#       adapters, the GPU parity tests, `bench kernels` in its variants (defaults; each of
#       KERNEL_TILES with every dispatch timed; fused, spin-waiting, the split ensemble head), JAX's
#       scoring step on the same card, bare MJX through the worker (shared file, and pipes), the engine's loop
#       (default; with --spin-wait; with --spin-wait, the arrays through the pipes and the sensor
#       draws on use, as stop 11 ran it; with 2 groups where GROUPS2=1)
#   (or the same in two calls: part "kernels", the adapters and `bench kernels`; part "loop", the rest)
#   source .device/env.sh && bash scripts/bench-gpu.sh reference "$OUT"
#       the pure-JAX reference's scoring step alone, then its whole loop and bare MJX stepping in
#       one process, at the same sizes
#   source .device/env.sh && bash scripts/bench-gpu.sh ratio     "$OUT"
#       ROUNDS (default 3) interleaved rounds at RATIO_N (default 4096) environments: the engine's
#       tuned loop, bare MJX through the worker, the JAX reference (RATIO_REF=0 skips it); the
#       report gives each round's ratios and their median
#   source .device/env.sh && bash scripts/bench-gpu.sh versus    "$OUT"
#       ROUNDS (default 3) alternating rounds of the engine's scoring passes (the default
#       shapes' random weights, and the bundle's models with --bundle) and JAX's same scores
#       on this card at VERSUS_SIZES (default 4096,65536): issue 2's comparison (and the
#       engine with VERSUS_ALT's flags in each round, where given)
#   source .device/env.sh && bash scripts/bench-gpu.sh probe     "$OUT"
#       whether two groups' MJX steps overlap on the GPU in one process (overlap_probe.py; three
#       MJX compilations, about a minute without a warm JAX_COMPILATION_CACHE_DIR); with
#       PROBE_PAIR=1 then two processes of RATIO_N/2 each stepping at the same time, and one alone
#   source .device/env.sh && bash scripts/bench-gpu.sh variants  "$OUT"
#       the kernels' build variants per dispatch and in whole passes, then the GPU parity tests
#       (VARIANT_SET=1: the vec4 kernel's --vec4-k-step, --wide-unroll, --vec4-no-prefetch,
#       --no-workgroup-zeroing, the Mahalanobis switch; default 2: --vec4-double-buffer, the
#       tiled head's switch, --small4-unroll; 3: a short version of 2, with the parity tests of
#       the variants only; 4: stop 19's call, the defaults at every size, the tiled head on
#       hardware against them, JAX's scoring, then the double buffer and --small4-unroll; 5: the
#       128 x 256 vec4 kernel (--vec4-wide-cols, --tiles vec4w) against the defaults; 6: the
#       two-set vec4 default from 65536 rows against --vec4-single-buffer, and --head-unroll;
#       7: the short form of 6 (the defaults and --head-unroll only); 8: the last hidden layer
#       fused with the head (--head-fused-rows-from 0) against the defaults; 9: the broadcast
#       head (--head-bcast-rows-from 0) against the defaults;
#       VARIANT_SIZES, PLAIN_SIZES, HEAD_SIZES, SMALL4_SIZES, MAHAL_SIZES, ALL_SIZES, DB_SIZES,
#       JAX_SIZES: their sizes)
#       (sets 2-4 ran the 128-row tiled head too; those runs went with the kernel, stop 23)
#   source .device/env.sh && bash scripts/bench-gpu.sh memory    "$OUT"
#       `bench memory` (plain write, read and copy kernels, the dense store pattern and the
#       queue's copy over MEM_SIZES MiB, default 64,320,1024), the same streams in JAX/XLA
#       (triage_worker.jax_bandwidth; JAX_BW=0 skips it), then the scoring passes at 65536
#       rows with every dispatch timed, so that the dispatches' rates compare with the card's
#   source .device/env.sh && bash scripts/bench-gpu.sh ab        "$OUT"
#       ROUNDS (default 3) alternating rounds of `bench kernels` at AB_SIZES (default 4096,65536)
#       for each of AB_VARIANTS: ';'-separated "name binary [flags...]" (default: the defaults,
#       and --vec4-tall), so that builds and options compare on one card in one call (carry a
#       second binary, e.g. target/release/triage-base, to compare builds)
#   source .device/env.sh && bash scripts/bench-gpu.sh tensor    "$OUT"
#       the tensor-core kernels (--tensor-split-rows-from): the adapters (whether the card offers
#       them), their GPU parity test with TRIAGE_REQUIRE_TENSOR_CORES=1 (where the test binary was
#       carried), an untimed warm-up run (WARMUP_S a cell, default 2), every dispatch timed at
#       AB_SIZES with them (TENSOR_FROM, default 1024) and without,
#       then ROUNDS (default 2) alternating rounds of whole passes, both ways and with the head
#       over every output (--head-all-outputs) (TENSOR_PROFILE=0 skips the per-dispatch runs)
#   source .device/env.sh && bash scripts/bench-gpu.sh act       "$OUT"
#       the dense kernels built per activation (the default) against --runtime-activation: the
#       GPU parity tests (where the test binary was carried; ACT_PARITY=0 skips them), an
#       untimed warm-up run, every dispatch timed both ways at 65536 rows, then ROUNDS (default
#       3) alternating rounds of whole passes at AB_SIZES (default 4096,16384,65536), then the
#       tensor-core kernels' parity test (TENSOR_PARITY=0 skips it) and, with FULL_TABLE=1, the
#       defaults at every size (kernels.json / kernels.md: issue 2's table)
#   source .device/env.sh && bash scripts/bench-gpu.sh repeat    "$OUT"
#       REPEATS (default 6) runs of `bench kernels` at REPEAT_SIZES (default 65536) with the
#       default shapes' random weights, each followed by one with the bundle's models, while
#       nvidia-smi logs the card's clocks, power, temperature and throttle reasons every 250 ms
#       (clocks.csv), so that a slow run can be set against what the card was doing
#   source .device/env.sh && bash scripts/bench-gpu.sh step      "$OUT"
#       where the worker's MJX step spends its time beyond the card's own work, at RATIO_N
#       (default 4096): the worker's synchronous step, with the observation's copy requested
#       early, without the transfers, the dispatch alone, and steps issued back to back
#       (triage_worker.step_probe; one MJX compilation)
#   source .device/env.sh && bash scripts/bench-gpu.sh graphs    "$OUT"
#       XLA's command buffers (CUDA graphs) for MJX's step: the step probe (one round,
#       PROBE_STEPS steps a variant) in a process of its own for each of GRAPH_VARIANTS
#       (';'-separated NAME=XLA_FLAGS; default: XLA's defaults, command buffers off, while loops
#       in them as CUDA graph conditional nodes, the same with known-trip loops unrolled) at each
#       of GRAPH_SIZES (default 4096 2048); each records its wall and CPU time a step
#   source .device/env.sh && bash scripts/bench-gpu.sh cpu       "$OUT"
#       whether the host's threads slow the worker's MJX step (which launches its kernels from
#       one host thread) at RATIO_N (default 4096), on the device transport: the CPU topology,
#       then ROUNDS (default 1) rounds of the loop as it is, with --draw-ahead false, with the
#       worker on two cores (with their hyperthread siblings) and the host on the rest (taskset),
#       and the JAX reference (RATIO_REF=0 skips it); CPU_XLA_FLAGS, where given, go to all
#   source .device/env.sh && bash scripts/bench-gpu.sh encode    "$OUT"
#       the GPU step's work encoded ahead while the physics runs (the default) against
#       --encode-late: ROUNDS (default 2) alternating rounds at RATIO_N (default 4096) of the loop
#       on the device transport both ways, the JAX reference after round 1 (RATIO_REF=0 skips it)
#   source .device/env.sh && bash scripts/bench-gpu.sh ahead     "$OUT"
#       the MJX worker's first substep's state part run ahead, while the host scores
#       (TRIAGE_MJX_STATE_AHEAD=1; measured slower in stop 45, so not the default), against the
#       whole step (TRIAGE_MJX_STATE_AHEAD=0): first the step probe's
#       --split variants at RATIO_N (default 4096; AHEAD_PROBE=0 skips it: PROBE_STEPS steps a
#       block, PROBE_ROUNDS rounds, default 4), then ROUNDS (default 2) alternating rounds of the
#       loop on the device transport both ways, the JAX reference after round 1 and after the
#       last (RATIO_REF=0 skips it); AHEAD_FIRST=0 runs the whole step first in each round
#   source .device/env.sh && bash scripts/bench-gpu.sh calls     "$OUT"
#       how the MJX worker calls its step: first the step probe's --calls variants at RATIO_N
#       (default 4096; CALLS_PROBE=0 skips it; PROBE_STEPS steps a block, PROBE_ROUNDS rounds,
#       default 4), then ROUNDS (default 1) rounds of the loop on the device transport with the
#       model's unbatched fields as constants and the state donated (CALLS_ON, default
#       "TRIAGE_MJX_MODEL_CONSTANT=1 TRIAGE_MJX_DONATE=1") and without (CALLS_OFF, default both
#       0), then the JAX reference as it is and with --model-constant (REF_PLAIN=0 and
#       REF_CONSTANT=0 skip them; RATIO_REF=0 both)
#   source .device/env.sh && bash scripts/bench-gpu.sh device    "$OUT"
#       issue 7's device transport (the observation and actions in Vulkan buffers the MJX
#       worker maps through CUDA): first its checks on this card (DEVICE_TESTS=0 skips them:
#       the MJX step on the shared buffers against the host step, and the shared step's GPU
#       parity test where the test binary was carried), then ROUNDS (default 2) rounds at
#       RATIO_N (default 4096) of the engine's loop on the device transport, the JAX reference
#       (round 1 only, or every round with REF_EVERY=1; RATIO_REF=0 skips it), the engine on the
#       shm transport and bare MJX through the worker
#   source .device/env.sh && bash scripts/bench-gpu.sh early     "$OUT"
#       the MJX worker's early copy of each observation to the host (the default) against
#       TRIAGE_MJX_EARLY_COPY=0: ROUNDS (default 2) alternating rounds at RATIO_N (default 4096)
#       of the engine's tuned loop and bare MJX through the worker, each both ways, then the JAX
#       reference once (RATIO_REF=0 skips it)
#   source .device/env.sh && bash scripts/bench-gpu.sh mps       "$OUT"
#       issue 7's groups with CUDA's Multi-Process Service: at RATIO_N (default 4096) the plain loop
#       without MPS; then, with an MPS daemon for this command only, MPS_GROUPS (default 2)
#       groups, the plain loop, bare MJX and the JAX reference (RATIO_REF=0 skips it)
#   source .device/env.sh && bash scripts/bench-gpu.sh first     "$OUT"
#       a session's first call where device time may run short: the tensor part with one round
#       and no per-dispatch profiles, then the mps part, packed into OUT/tensor.tgz and OUT/mps.tgz
#   source .device/env.sh && bash scripts/bench-gpu.sh scaling   "$OUT"
#       the engine's loop on 1, 2, 4 and 8 GPUs (as many as the host has) at 4096 environments per GPU
#
# The device returns at most 8 files a call, so every part ends by packing OUT into OUT/all.tgz
# (the last part of a command packs everything); unpack it here before bench_report.py.
#
# Then, on this machine, with the folders that came back:
#   python3 scripts/bench_report.py OUT_engine OUT_reference [OUT_scaling] > experiments/results/h100/<run>/report.md
# (bench-h100.md and kernels-h100.md summarise those tables)
#
# Environment: TRIAGE_BIN (default target/release/triage), BUNDLE (default .device-bundle: a copy
# of experiments/bundles/default without data.safetensors, small enough to carry), SIZES
# (default 256,1024,4096,16384), STEPS (default 100), KERNEL_TILES (the kernels timed per dispatch,
# default: small small4 vec4 narrow splitk fused), JAX_DECIDE=0 (no JAX scoring step in the kernels
# part; JAX_SIZES its sizes, default 256,4096,65536), LOOP_FLAGS (more flags for every loop run), TRIAGE_PYTHON (default python3), WIDE=1 (also
# the scalar-read 128 x 128 kernel), CHECKED=1 (also wgpu's checks on), PHYSICS_BENCH=0 (no separate bare-MJX run in the loop part),
# LOOP_SIZES and SIZES2 (the plain loop's sizes, and the tuned ones'; empty skips), GROUPS2=1 (also 2 groups),
# FUSED_LOOP=1 (also the tuned loop with --tiles fused), PIPES_LOOP=0 (not stop 11's loop),
# PHYSICS_PIPES=0 (bare MJX through the shared file only), MEM_FLAGS (the memory part's adapter flags),
# REF_SIZES (the full reference loop's sizes; default SIZES), PACK_TO (where pack writes, default OUT/all.tgz), PROBE_STEPS (the probe's timed steps, default 30); for a dry
# run on a machine without a GPU: PHYSICS=mujoco GPU_FLAGS=--allow-software SIZES=64 STEPS=3.
# Every step writes <name>.log, and JSON where it makes rows, under OUT; a failing step is
# reported and the next one still runs.
set -uo pipefail
parts="engine|kernels|loop|reference|ratio|versus|probe|variants|memory|ab|tensor|act|repeat|step|graphs|cpu|encode|ahead|calls|early|device|mps|first|scaling"
part=${1:?usage: bench-gpu.sh $parts OUT}
out=${2:?usage: bench-gpu.sh $parts OUT}
triage=${TRIAGE_BIN:-target/release/triage}
bundle=${BUNDLE:-.device-bundle}
sizes=${SIZES:-256,1024,4096,16384}
steps=${STEPS:-100}
physics=${PHYSICS:-mjx}
read -r -a gflags <<<"${GPU_FLAGS:-}"
read -r -a lflags <<<"${LOOP_FLAGS:-}"
export TRIAGE_PYTHON=${TRIAGE_PYTHON:-python3}
export WGPU_BACKEND=${WGPU_BACKEND:-vulkan}
# XLA's compilations kept on disk: runs at a batch size already compiled in this call skip MJX's
# compile (about 20 s on an H100)
export JAX_COMPILATION_CACHE_DIR=${JAX_COMPILATION_CACHE_DIR:-/tmp/triage-jax-cache}
mkdir -p "$out"

run() {
  local name=$1
  shift
  local t0=$SECONDS
  echo "== $name: $*"
  "$@" >"$out/$name.log" 2>&1
  local rc=$?
  echo "   rc $rc, $((SECONDS - t0)) s"
  tail -n 4 "$out/$name.log"
}

# the tensor-core kernels' GPU parity test, required to find them (where the test binary was carried)
tensor_parity() {
  if [ -x target/release/scoring-test ]; then
    TRIAGE_REQUIRE_GPU=1 TRIAGE_REQUIRE_TENSOR_CORES=1 run tensor-parity target/release/scoring-test tensor_split --nocapture
  fi
}

# an untimed `bench kernels` run NAME at SIZES (WARMUP_S a cell, default 2): a fresh machine's
# first run came out slow despite its settling steps (stop 40, H100: the defaults' scores pass at
# 370.6 us at 4096 rows, 201.6 two minutes later with --head-all-outputs)
warmup() {
  run "$1" "$triage" bench kernels --backends gpu "${gflags[@]}" --sizes "$2" --budget-s "${WARMUP_S:-2}"
}

# the engine's loop: run NAME at SIZES with this run's own flags, into OUT/NAME.json (behind
# the command in loop_prefix, where set, e.g. taskset)
loop_prefix=()
engine_loop() {
  local name=$1 sizes=$2
  shift 2
  run "$name" "${loop_prefix[@]}" "$triage" bench pipeline --backend gpu "${gflags[@]}" "${lflags[@]}" "$@" --physics "$physics" --bundle "$bundle" --sizes "$sizes" --steps "$steps" --json "$out/$name.json"
}

# bare MJX through the worker: NAME at SIZES (more `bench physics` flags after), into OUT/NAME.json
bare_physics() {
  local name=$1 sizes=$2
  shift 2
  run "$name" "$triage" bench physics --physics "$physics" "$@" --sizes "$sizes" --steps "$steps" --json "$out/$name.json"
}

# the pure-JAX reference: NAME at SIZES (more flags after, e.g. --decide-only), into OUT/NAME.json
jax_reference() {
  local name=$1 sizes=$2
  shift 2
  PYTHONPATH=python_env${PYTHONPATH:+:$PYTHONPATH} run "$name" "$TRIAGE_PYTHON" -m triage_worker.jax_reference bench "$@" --bundle "$bundle" --policy "$pol" --sizes "$sizes" --steps "$steps" --json "$out/$name.json"
}

# triage_worker.step_probe (the worker's MJX step taken apart) at N, more probe flags after, into
# OUT/NAME.json
step_probe() {
  local name=$1 n=$2
  shift 2
  PYTHONPATH=python_env${PYTHONPATH:+:$PYTHONPATH} run "$name" "$TRIAGE_PYTHON" -m triage_worker.step_probe --n "$n" "$@" --json "$out/$name.json"
}

# a part's step-probe variants (MODE: --split, --calls) at N, PROBE_ROUNDS rounds of PROBE_STEPS
# steps, into OUT/NAME.json and packed; nothing where ENABLED is not 1
part_probe() {
  local enabled=$1 name=$2 n=$3 mode=$4
  [ "$enabled" = 1 ] || return 0
  step_probe "$name" "$n" "$mode" --rounds "${PROBE_ROUNDS:-4}" --steps "${PROBE_STEPS:-30}"
  pack
}

# ROUNDS rounds at N of the engine's loop on the device transport (--spin-wait) under two worker
# environments, each given as "LABEL:VAR=VALUE ...", into OUT/PREFIX-LABEL-rI.json and packed after
# each; after each round, REFS I ROUNDS (a function: the reference runs that round wants)
env_rounds() {
  local prefix=$1 n=$2 rounds=$3 first=$4 second=$5 refs=$6 i v
  local -a venv
  for i in $(seq 1 "$rounds"); do
    for v in "$first" "$second"; do
      read -r -a venv <<<"${v#*:}"
      (export "${venv[@]}" && engine_loop "$prefix-${v%%:*}-r$i" "$n" --spin-wait --transport device)
      pack
    done
    "$refs" "$i" "$rounds"
  done
}

# OUT packed into OUT/all.tgz, or PACK_TO where given (the device returns at most 8 files; a part
# that may run out of time packs after each round, so that a killed run still returns what it finished)
pack() {
  local tmp
  tmp=$(mktemp)
  tar czf "$tmp" -C "$out" --exclude all.tgz . && mv "$tmp" "${PACK_TO:-$out/all.tgz}"
}

nvidia-smi --query-gpu=index,name,pci.bus_id,memory.total,driver_version --format=csv >"$out/gpus.csv" 2>&1
cat "$out/gpus.csv"
pol=experiments/policy/lift_policy.safetensors
case "$part" in
  engine | kernels)
    run adapters "$triage" adapters
    # the GPU-vs-CPU parity tests on this card, where their binary was carried along (built
    # with `cargo test --release --no-run --test scoring`, copied to target/release/scoring-test)
    if [ -x target/release/scoring-test ]; then
      TRIAGE_REQUIRE_GPU=1 run parity target/release/scoring-test --test-threads 1
    fi
    # the kernel variants one after another on the same card
    ks=${KERNEL_SIZES:-256,1024,4096,16384,65536}
    # default: auto tiles, unchecked shaders; then each kernel alone with every dispatch timed
    # (--profile), and wgpu's checks on
    kb=${KERNEL_BUDGET:-0.3}
    run kernels "$triage" bench kernels --backends gpu "${gflags[@]}" --sizes "$ks" --budget-s "$kb" --json "$out/kernels.json" --markdown "$out/kernels.md"
    run kernels-profile "$triage" bench kernels --backends gpu "${gflags[@]}" --profile --sizes "$ks" --budget-s "$kb" --json "$out/kernels-profile.json" --dispatches-json "$out/dispatches-auto.json" --markdown "$out/kernels-profile.md"
    for t in ${KERNEL_TILES:-small small4 vec4 narrow splitk fused}; do
      run "kernels-$t" "$triage" bench kernels --backends gpu "${gflags[@]}" --tiles "$t" --profile --sizes "$ks" --budget-s "$kb" --json "$out/kernels-$t.json" --dispatches-json "$out/dispatches-$t.json" --markdown "$out/kernels-$t.md"
    done
    if [ "${CHECKED:-0}" = 1 ]; then
      run kernels-checked "$triage" bench kernels --backends gpu "${gflags[@]}" --checked-shaders --sizes "$ks" --budget-s "$kb" --json "$out/kernels-checked.json"
    fi
    if [ "${WIDE:-0}" = 1 ]; then
      run kernels-wide "$triage" bench kernels --backends gpu "${gflags[@]}" --tiles wide --sizes "$ks" --budget-s "$kb" --json "$out/kernels-wide.json"
    fi
    # the fused MLPs without the per-dispatch timestamps (their device time is then comparable
    # with the default run's)
    run kernels-fused-plain "$triage" bench kernels --backends gpu "${gflags[@]}" --tiles fused --sizes "$ks" --budget-s "$kb" --json "$out/kernels-fused-plain.json" --markdown "$out/kernels-fused-plain.md"
    run kernels-spin "$triage" bench kernels --backends gpu "${gflags[@]}" --spin-wait --sizes "$ks" --budget-s "$kb" --json "$out/kernels-spin.json"
    # the ensemble's last layer per member and the epistemic kernel after it (the path before
    # the one-dispatch head), plain and with every dispatch timed
    run kernels-split-head "$triage" bench kernels --backends gpu "${gflags[@]}" --split-head --sizes "$ks" --budget-s "$kb" --json "$out/kernels-split-head.json" --markdown "$out/kernels-split-head.md"
    run kernels-split-head-profile "$triage" bench kernels --backends gpu "${gflags[@]}" --split-head --profile --sizes "$ks" --budget-s "$kb" --json "$out/kernels-split-head-profile.json" --dispatches-json "$out/dispatches-split-head.json"
    pack
    # the same scoring in JAX/XLA on this card (JAX_DECIDE=0 skips it)
    if [ "${JAX_DECIDE:-1}" = 1 ]; then
      jax_reference jax-decide "${JAX_SIZES:-256,4096,65536}" --decide-only
    fi
    ;;
esac
case "$part" in
  engine | loop)
    # LOOP_SIZES= (empty) skips the plain loop, SIZES2= (empty) the tuned and grouped ones
    loop_sizes=${LOOP_SIZES-$sizes}
    sizes2=${SIZES2-4096,16384}
    [ -n "$loop_sizes" ] && engine_loop pipeline "$loop_sizes"
    [ -n "$sizes2" ] && engine_loop pipeline-tuned "$sizes2" --spin-wait
    # stop 11's tuned loop in the same run: arrays through the pipes, sensor draws on use
    [ -n "$sizes2" ] && [ "${PIPES_LOOP:-1}" = 1 ] && engine_loop pipeline-pipes "$sizes2" --spin-wait --transport pipe --draw-ahead false
    # the tuned loop with the fused MLP kernel
    if [ "${FUSED_LOOP:-0}" = 1 ] && [ -n "$sizes2" ]; then
      engine_loop pipeline-fused "$sizes2" --spin-wait --tiles fused
    fi
    if [ "${GROUPS2:-0}" = 1 ] && [ -n "$sizes2" ]; then
      engine_loop pipeline-2groups "$sizes2" --groups 2
    fi
    # bare MJX through the worker (the reference part also times bare MJX, in its own process)
    if [ "${PHYSICS_BENCH:-1}" = 1 ]; then
      bare_physics physics "$sizes"
      [ "${PHYSICS_PIPES:-1}" = 1 ] && bare_physics physics-pipes "$sizes" --transport pipe
    fi
    ;;
  kernels) ;;
  reference)
    jax_reference jax-decide "$sizes,65536" --decide-only
    jax_reference jax-reference "${REF_SIZES:-$sizes}"
    ;;
  ratio)
    # interleaved rounds at one size, so that the machine's drift in MJX's speed (15-20% between
    # runs) falls on every variant alike: each round runs the engine's tuned loop, bare MJX
    # through the worker and (RATIO_REF=0 skips it) the JAX reference, one after another
    n=${RATIO_N:-4096}
    for i in $(seq 1 "${ROUNDS:-3}"); do
      engine_loop "pipeline-tuned-r$i" "$n" --spin-wait
      bare_physics "physics-r$i" "$n"
      if [ "${RATIO_REF:-1}" = 1 ]; then
        jax_reference "jax-reference-r$i" "$n"
      fi
      pack
    done
    ;;
  memory)
    # bench memory takes only the adapter's flags (MEM_FLAGS, e.g. --adapter NAME), not the
    # kernel options that GPU_FLAGS may hold
    read -r -a mflags <<<"${MEM_FLAGS:-}"
    run memory "$triage" bench memory "${mflags[@]}" --sizes-mib "${MEM_SIZES:-64,320,1024}" --json "$out/memory.json" --markdown "$out/memory.md"
    # the same streams as XLA compiles them on this card (JAX_BW=0 skips it)
    if [ "${JAX_BW:-1}" = 1 ]; then
      PYTHONPATH=python_env${PYTHONPATH:+:$PYTHONPATH} run jax-bandwidth "$TRIAGE_PYTHON" -m triage_worker.jax_bandwidth --sizes-mib "${MEM_SIZES:-64,320,1024}" --json "$out/jax-bandwidth.json"
    fi
    run memory-dispatches "$triage" bench kernels --backends gpu "${gflags[@]}" --sizes 65536 --profile --budget-s 0.3 --json "$out/memory-kernels.json" --dispatches-json "$out/memory-dispatches.json"
    pack
    ;;
  ab)
    IFS=';' read -r -a variants <<<"${AB_VARIANTS:-default $triage;tall $triage --vec4-tall}"
    for i in $(seq 1 "${ROUNDS:-3}"); do
      for v in "${variants[@]}"; do
        read -r -a w <<<"$v"
        run "ab-${w[0]}-r$i" "${w[1]}" bench kernels --backends gpu "${gflags[@]}" "${w[@]:2}" --sizes "${AB_SIZES:-4096,65536}" --budget-s "${KERNEL_BUDGET:-0.3}" --json "$out/ab-${w[0]}-r$i.json"
      done
      pack
    done
    ;;
  mps)
    # issue 7's round trip hidden by groups whose MJX steps overlap on the GPU. Without help the
    # groups' worker processes have a CUDA context each, and the GPU runs their steps in turn
    # (stop 11); CUDA's Multi-Process Service (MPS, a user-space daemon that leaves the card's
    # settings alone and ends with this command) runs them in one shared context, so that one
    # group's kernels can run beside another's. At RATIO_N (default 4096): the plain loop
    # without MPS, then with MPS the plain loop, MPS_GROUPS (default 2) groups, bare MJX
    # through the worker and the JAX reference (RATIO_REF=0 skips it)
    n=${RATIO_N:-4096}
    g=${MPS_GROUPS:-2}
    ctl=$(command -v nvidia-cuda-mps-control || true)
    if [ -z "$ctl" ]; then
      echo "no nvidia-cuda-mps-control on this machine: nothing to measure" | tee "$out/mps-missing.txt"
      pack
      exit 0
    fi
    engine_loop "plain-g1" "$n" --spin-wait
    pack
    export CUDA_MPS_PIPE_DIRECTORY=/tmp/triage-mps-pipe CUDA_MPS_LOG_DIRECTORY=/tmp/triage-mps-log
    mkdir -p "$CUDA_MPS_PIPE_DIRECTORY" "$CUDA_MPS_LOG_DIRECTORY"
    # the daemon stopped, its logs kept with the results
    mps_quit() {
      echo quit | "$ctl"
      cp "$CUDA_MPS_LOG_DIRECTORY"/*.log "$out/" 2>/dev/null
      pack
    }
    "$ctl" -d
    echo "   mps control daemon: rc $?"
    # a client must reach the MPS server (its binary beside the control daemon's) within a
    # minute, else the daemon goes and this part ends
    if ! timeout 60 "$TRIAGE_PYTHON" -c "import jax; print(jax.devices())" >"$out/mps-client.log" 2>&1; then
      echo "no MPS client came up (mps-client.log); ending the mps part" | tee -a "$out/mps-client.log"
      mps_quit
      exit 0
    fi
    engine_loop "mps-g$g" "$n" --spin-wait --groups "$g"
    echo get_server_list | "$ctl" >"$out/mps-servers.txt" 2>&1
    pack
    engine_loop "mps-g1" "$n" --spin-wait
    bare_physics "mps-physics" "$n"
    pack
    if [ "${RATIO_REF:-1}" = 1 ]; then
      jax_reference "mps-jax-reference" "$n"
    fi
    mps_quit
    ;;
  tensor)
    tfrom=${TENSOR_FROM:-1024}
    tsz=${AB_SIZES:-4096,65536}
    run adapters "$triage" adapters
    tensor_parity
    pack
    warmup tensor-warmup "$tsz"
    if [ "${TENSOR_PROFILE:-1}" = 1 ]; then
      run tensor-profile "$triage" bench kernels --backends gpu "${gflags[@]}" --tensor-split-rows-from "$tfrom" --profile --sizes "$tsz" --budget-s 0.3 --json "$out/tensor-profile.json" --dispatches-json "$out/tensor-dispatches.json"
      run default-profile "$triage" bench kernels --backends gpu "${gflags[@]}" --profile --sizes "$tsz" --budget-s 0.3 --json "$out/default-profile.json" --dispatches-json "$out/default-dispatches.json"
      pack
    fi
    for i in $(seq 1 "${ROUNDS:-2}"); do
      run "tensor-default-r$i" "$triage" bench kernels --backends gpu "${gflags[@]}" --sizes "$tsz" --budget-s 0.3 --json "$out/tensor-default-r$i.json"
      run "tensor-split-r$i" "$triage" bench kernels --backends gpu "${gflags[@]}" --tensor-split-rows-from "$tfrom" --sizes "$tsz" --budget-s 0.3 --json "$out/tensor-split-r$i.json"
      # and the head over every output on every call (before stop 29's head of G's outputs)
      run "tensor-all-outputs-r$i" "$triage" bench kernels --backends gpu "${gflags[@]}" --head-all-outputs --sizes "$tsz" --budget-s 0.3 --json "$out/tensor-all-outputs-r$i.json"
      pack
    done
    ;;
  act)
    asz=${AB_SIZES:-4096,16384,65536}
    run adapters "$triage" adapters
    if [ -x target/release/scoring-test ] && [ "${ACT_PARITY:-1}" = 1 ]; then
      TRIAGE_REQUIRE_GPU=1 run parity target/release/scoring-test --test-threads 2
    fi
    pack
    warmup act-warmup "$asz"
    run act-profile "$triage" bench kernels --backends gpu "${gflags[@]}" --profile --sizes 65536 --budget-s 0.3 --json "$out/act-profile.json" --dispatches-json "$out/act-dispatches.json"
    run runtime-profile "$triage" bench kernels --backends gpu "${gflags[@]}" --runtime-activation --profile --sizes 65536 --budget-s 0.3 --json "$out/runtime-profile.json" --dispatches-json "$out/runtime-dispatches.json"
    pack
    for i in $(seq 1 "${ROUNDS:-3}"); do
      run "act-default-r$i" "$triage" bench kernels --backends gpu "${gflags[@]}" --sizes "$asz" --budget-s 0.3 --json "$out/act-default-r$i.json"
      run "act-runtime-r$i" "$triage" bench kernels --backends gpu "${gflags[@]}" --runtime-activation --sizes "$asz" --budget-s 0.3 --json "$out/act-runtime-r$i.json"
      pack
    done
    if [ "${TENSOR_PARITY:-1}" = 1 ]; then
      tensor_parity
      pack
    fi
    if [ "${FULL_TABLE:-0}" = 1 ]; then
      run kernels "$triage" bench kernels --backends gpu "${gflags[@]}" --sizes 256,1024,4096,16384,65536 --budget-s "${KERNEL_BUDGET:-0.3}" --json "$out/kernels.json" --markdown "$out/kernels.md"
      pack
    fi
    ;;
  repeat)
    rsz=${REPEAT_SIZES:-65536}
    nvidia-smi --query-gpu=timestamp,clocks.sm,clocks.mem,power.draw,temperature.gpu,utilization.gpu,clocks_throttle_reasons.active --format=csv -lms 250 >"$out/clocks.csv" 2>&1 &
    smi=$!
    for i in $(seq 1 "${REPEATS:-6}"); do
      date +"%T.%N random-r$i" >>"$out/marks.txt"
      run "repeat-random-r$i" "$triage" bench kernels --backends gpu "${gflags[@]}" --sizes "$rsz" --budget-s "${KERNEL_BUDGET:-0.3}" --json "$out/repeat-random-r$i.json"
      date +"%T.%N bundle-r$i" >>"$out/marks.txt"
      run "repeat-bundle-r$i" "$triage" bench kernels --backends gpu "${gflags[@]}" --bundle "$bundle" --policy "$pol" --sizes "$rsz" --budget-s "${KERNEL_BUDGET:-0.3}" --json "$out/repeat-bundle-r$i.json"
    done
    date +"%T.%N end" >>"$out/marks.txt"
    kill "$smi" 2>/dev/null
    pack
    ;;
  device)
    n=${RATIO_N:-4096}
    if [ "${DEVICE_TESTS:-1}" = 1 ]; then
      TRIAGE_MJX_TESTS=1 PYTHONPATH=python_env${PYTHONPATH:+:$PYTHONPATH} run mjx-device-test "$TRIAGE_PYTHON" -m pytest -q -p no:cacheprovider python_env/tests/test_mjx.py -k device_transport
      if [ -x target/release/scoring-test ]; then
        TRIAGE_REQUIRE_GPU=1 run scoring-shared target/release/scoring-test shared --nocapture
      fi
      pack
    fi
    # the reference between the engine's two transports, so that the card's drift falls alike
    for i in $(seq 1 "${ROUNDS:-2}"); do
      engine_loop "pipeline-device-r$i" "$n" --spin-wait --transport device
      pack
      if [ "${RATIO_REF:-1}" = 1 ] && { [ "$i" = 1 ] || [ "${REF_EVERY:-0}" = 1 ]; }; then
        jax_reference "jax-reference-r$i" "$n"
        pack
      fi
      engine_loop "pipeline-shm-r$i" "$n" --spin-wait
      pack
      bare_physics "physics-r$i" "$n"
      pack
    done
    ;;
  cpu)
    n=${RATIO_N:-4096}
    { lscpu; grep . /sys/devices/system/cpu/cpu*/topology/thread_siblings_list; } >"$out/cpu-topology.txt" 2>&1
    # the worker on the last two cores with their hyperthread siblings, the host on the rest
    read -r worker_cpus host_cpus < <("$TRIAGE_PYTHON" - <<'PY'
import os
cpus = sorted(os.sched_getaffinity(0))
def siblings(c):
    try:
        spec = open(f"/sys/devices/system/cpu/cpu{c}/topology/thread_siblings_list").read().strip()
    except OSError:
        return {c}
    out = set()
    for part in spec.split(","):
        a, _, b = part.partition("-")
        out.update(range(int(a), int(b or a) + 1))
    return out
w = siblings(cpus[-1])
w |= siblings(max(c for c in cpus if c not in w))
print(",".join(map(str, sorted(w))), ",".join(str(c) for c in cpus if c not in w))
PY
)
    pinned_py=$(mktemp)
    printf '#!/bin/sh\nexec taskset -c %s %s "$@"\n' "$worker_cpus" "$(command -v "$TRIAGE_PYTHON")" >"$pinned_py"
    chmod +x "$pinned_py"
    echo "worker's CPUs $worker_cpus, host's CPUs $host_cpus" | tee "$out/cpu-pinning.txt"
    export XLA_FLAGS=${CPU_XLA_FLAGS:-${XLA_FLAGS:-}}
    for i in $(seq 1 "${ROUNDS:-1}"); do
      engine_loop "cpu-plain-r$i" "$n" --spin-wait --transport device
      pack
      engine_loop "cpu-nodraw-r$i" "$n" --spin-wait --transport device --draw-ahead false
      pack
      if [ -n "$host_cpus" ]; then
        loop_prefix=(taskset -c "$host_cpus")
        TRIAGE_PYTHON=$pinned_py engine_loop "cpu-pinned-r$i" "$n" --spin-wait --transport device
        loop_prefix=()
      else
        echo "== cpu-pinned-r$i: skipped: two cores with their siblings leave no CPU for the host here" | tee "$out/cpu-pinned-r$i.log"
      fi
      pack
      if [ "${RATIO_REF:-1}" = 1 ]; then
        jax_reference "cpu-reference-r$i" "$n"
        pack
      fi
    done
    ;;
  encode)
    n=${RATIO_N:-4096}
    for i in $(seq 1 "${ROUNDS:-2}"); do
      engine_loop "encode-ahead-r$i" "$n" --spin-wait --transport device
      pack
      engine_loop "encode-late-r$i" "$n" --spin-wait --transport device --encode-late
      pack
      if [ "$i" = 1 ] && [ "${RATIO_REF:-1}" = 1 ]; then
        jax_reference "encode-reference" "$n"
        pack
      fi
    done
    ;;
  ahead)
    n=${RATIO_N:-4096}
    part_probe "${AHEAD_PROBE:-1}" ahead-probe "$n" --split
    on="ahead:TRIAGE_MJX_STATE_AHEAD=1" off="whole:TRIAGE_MJX_STATE_AHEAD=0"
    ahead_refs() {
      if [ "${RATIO_REF:-1}" = 1 ] && { [ "$1" = 1 ] || [ "$1" = "$2" ]; }; then
        jax_reference "ahead-reference-r$1" "$n" && pack
      fi
    }
    if [ "${AHEAD_FIRST:-1}" = 1 ]; then
      env_rounds ahead "$n" "${ROUNDS:-2}" "$on" "$off" ahead_refs
    else
      env_rounds ahead "$n" "${ROUNDS:-2}" "$off" "$on" ahead_refs
    fi
    ;;
  calls)
    n=${RATIO_N:-4096}
    part_probe "${CALLS_PROBE:-1}" calls-probe "$n" --calls
    calls_refs() {
      if [ "${RATIO_REF:-1}" = 1 ]; then
        [ "${REF_PLAIN:-1}" = 1 ] && jax_reference "calls-reference-r$1" "$n" && pack
        [ "${REF_CONSTANT:-1}" = 1 ] && jax_reference "calls-reference-constant-r$1" "$n" --model-constant && pack
      fi
      return 0
    }
    env_rounds calls "$n" "${ROUNDS:-1}" "on:${CALLS_ON:-TRIAGE_MJX_MODEL_CONSTANT=1 TRIAGE_MJX_DONATE=1}" \
      "off:${CALLS_OFF:-TRIAGE_MJX_MODEL_CONSTANT=0 TRIAGE_MJX_DONATE=0}" calls_refs
    ;;
  graphs)
    IFS=';' read -r -a gvariants <<<"${GRAPH_VARIANTS:-default=;while=--xla_gpu_enable_command_buffer=+WHILE;off=--xla_gpu_enable_command_buffer=;while_unroll=--xla_gpu_enable_command_buffer=+WHILE --xla_gpu_command_buffer_unroll_loops=true}"
    for sz in ${GRAPH_SIZES:-4096 2048}; do
      for v in "${gvariants[@]}"; do
        gname=${v%%=*}
        XLA_FLAGS="${v#*=}" step_probe "graphs-$gname-$sz" "$sz" --rounds 1 --steps "${PROBE_STEPS:-30}"
        pack
      done
    done
    ;;
  step)
    # shellcheck disable=SC2086 # STEP_FLAGS is a list of flags
    step_probe step-probe "${RATIO_N:-4096}" ${STEP_FLAGS:-}
    pack
    ;;
  early)
    n=${RATIO_N:-4096}
    for i in $(seq 1 "${ROUNDS:-2}"); do
      TRIAGE_MJX_EARLY_COPY=1 engine_loop "pipeline-early-r$i" "$n" --spin-wait
      TRIAGE_MJX_EARLY_COPY=0 engine_loop "pipeline-plain-r$i" "$n" --spin-wait
      TRIAGE_MJX_EARLY_COPY=1 bare_physics "physics-early-r$i" "$n"
      TRIAGE_MJX_EARLY_COPY=0 bare_physics "physics-plain-r$i" "$n"
      pack
    done
    if [ "${RATIO_REF:-1}" = 1 ]; then
      jax_reference "jax-reference" "$n"
      pack
    fi
    ;;
  first)
    # the first call of a session whose device time may be short, most telling first: the tensor
    # part without its per-dispatch profiles and with one round (issue 2), then the mps part
    # (issue 7). Each part works in its own folder under /tmp and packs into OUT/tensor.tgz and
    # OUT/mps.tgz as it goes, so that what comes back stays within the device's 8 files even
    # when the call is cut off
    scratch=$(mktemp -d /tmp/triage-first.XXXXXX)
    TENSOR_PROFILE=0 ROUNDS=${ROUNDS:-1} PACK_TO="$out/tensor.tgz" bash "$0" tensor "$scratch/t"
    PACK_TO="$out/mps.tgz" bash "$0" mps "$scratch/m"
    exit 0
    ;;
  versus)
    # issue 2's comparison on one card: ROUNDS (default 3) alternating rounds of the engine's
    # whole scoring passes (`bench kernels`: the default shapes' random weights, then the
    # bundle's models with --bundle) and the same scores in JAX/XLA on the bundle's models
    # (float32 HIGHEST and default precision; waited calls, and calls issued back to back) at
    # VERSUS_SIZES (default 4096,65536)
    vsz=${VERSUS_SIZES:-4096,65536}
    read -r -a valt <<<"${VERSUS_ALT:-}"
    for i in $(seq 1 "${ROUNDS:-3}"); do
      run "kernels-vs-r$i" "$triage" bench kernels --backends gpu "${gflags[@]}" --settle-s 2 --sizes "$vsz" --budget-s "${KERNEL_BUDGET:-0.3}" --json "$out/kernels-vs-r$i.json"
      # and the bundle's own models, the ones JAX scores below (its G and active dims)
      run "kernels-vs-bundle-r$i" "$triage" bench kernels --backends gpu "${gflags[@]}" --bundle "$bundle" --policy "$pol" --sizes "$vsz" --budget-s "${KERNEL_BUDGET:-0.3}" --json "$out/kernels-vs-bundle-r$i.json"
      # and the engine with VERSUS_ALT's flags, where given
      if [ "${#valt[@]}" -gt 0 ]; then
        run "kernels-vs-alt-r$i" "$triage" bench kernels --backends gpu "${gflags[@]}" "${valt[@]}" --sizes "$vsz" --budget-s "${KERNEL_BUDGET:-0.3}" --json "$out/kernels-vs-alt-r$i.json"
      fi
      jax_reference "jax-decide-r$i" "$vsz" --decide-only
      pack
    done
    ;;
  probe)
    # whether two groups' MJX steps overlap on the GPU inside one process (issue 7's round
    # trip): python_env/triage_worker/overlap_probe.py at RATIO_N environments
    pn=${RATIO_N:-4096}
    ps=${PROBE_STEPS:-30}
    PYTHONPATH=python_env${PYTHONPATH:+:$PYTHONPATH} run probe "$TRIAGE_PYTHON" -m triage_worker.overlap_probe --n "$pn" --steps "$ps" --json "$out/probe.json"
    # where PROBE_PAIR=1: then two processes of N/2 each, timing the same seconds (their
    # programs were compiled above: the cache makes their start quick), each with 40% of the
    # card's memory, and one such process alone after them (stop 11 found two workers' steps
    # taking turns)
    if [ "${PROBE_PAIR:-0}" = 1 ]; then
      pack
      start=$(($(date +%s) + ${PROBE_PAIR_WAIT:-45}))
      for i in 1 2; do
        PYTHONPATH=python_env${PYTHONPATH:+:$PYTHONPATH} XLA_PYTHON_CLIENT_MEM_FRACTION=0.4 run "probe-pair$i" "$TRIAGE_PYTHON" -m triage_worker.overlap_probe --n $((pn / 2)) --steps $((ps * 2)) --variants full --start-at "$start" --json "$out/probe-pair$i.json" &
      done
      wait
      PYTHONPATH=python_env${PYTHONPATH:+:$PYTHONPATH} XLA_PYTHON_CLIENT_MEM_FRACTION=0.4 run probe-alone "$TRIAGE_PYTHON" -m triage_worker.overlap_probe --n $((pn / 2)) --steps $((ps * 2)) --variants full --json "$out/probe-alone.json"
    fi
    ;;
  variants)
    # the dense and head kernels' variants, each dispatch timed (--profile), then whole passes
    # without timestamps, then the GPU parity tests: VARIANT_SET 1 (stop 18's first call: the
    # 128 x 128 vec4 kernel's k-step, unrolling and prefetch; workgroup zeroing; the Mahalanobis
    # switch), else 2 (its second: the k-step 8 kernel unrolled, double-buffered, the tiled head
    # either side of its switch, the 64 x 64 vec4-read kernels unrolled; 3 its short version;
    # 4 stop 19's call, 5 and 6 stop 21's, below)
    kb=${KERNEL_BUDGET:-0.3}
    prof() {
      local name=$1 sz=$2
      shift 2
      run "kernels-$name" "$triage" bench kernels --backends gpu "${gflags[@]}" --profile "$@" --sizes "$sz" --budget-s "$kb" --json "$out/kernels-$name.json" --dispatches-json "$out/dispatches-$name.json"
    }
    plain() {
      local name=$1
      shift
      run "kernels-$name" "$triage" bench kernels --backends gpu "${gflags[@]}" "$@" --sizes "${PLAIN_SIZES:-4096,65536}" --budget-s "$kb" --json "$out/kernels-$name.json"
    }
    best=(--tiles vec4 --vec4-k-step 8 --wide-unroll true)
    if [ "${VARIANT_SET:-2}" = 1 ]; then
      vs=${VARIANT_SIZES:-4096,65536}
      prof default-profile "$vs"
      for v in "16" "16 --wide-unroll" "8" "8 --wide-unroll" "16 --vec4-no-prefetch" "8 --wide-unroll --vec4-no-prefetch"; do
        read -r -a vf <<<"$v"
        # (the defaults were k-step 16, looped, when this set ran)
        un=false np=()
        [[ "$v" == *--wide-unroll* ]] && un=true
        [[ "$v" == *--vec4-no-prefetch* ]] && np=(--vec4-no-prefetch)
        prof "vec4-k$(echo "$v" | tr -d ' ' | sed 's/--wide-unroll/-unroll/; s/--vec4-no-prefetch/-noprefetch/')" "$vs" --tiles vec4 --vec4-k-step "${vf[0]}" --wide-unroll "$un" "${np[@]}"
      done
      pack
      for r in 1 2; do
        plain "plain-r$r"
        plain "nozero-r$r" --no-workgroup-zeroing
      done
      PLAIN_SIZES=${MAHAL_SIZES:-8192,16384,32768} plain mahal-lanes --mahal-rows-from 1000000000
      PLAIN_SIZES=${MAHAL_SIZES:-8192,16384,32768} plain mahal-per-env --mahal-rows-from 0
    elif [ "${VARIANT_SET:-2}" = 4 ]; then
      # stop 19: the defaults' whole passes at every size (both scores in one submission
      # among them), per dispatch, and the 128-row tiled head on hardware (off there by
      # default) against them; the parity tests of those paths; JAX's scoring on the same card;
      # then the double-buffered kernel, the unrolled 64 x 64 vec4-read kernel and a second
      # round. Packed after each block, for a run cut short.
      PLAIN_SIZES=${ALL_SIZES:-256,1024,4096,16384,65536} plain "plain-r1" --settle-s 3
      hs=${HEAD_SIZES:-4096,16384,65536}
      prof default "$hs"
      pack
      if [ -x target/release/scoring-test ]; then
        TRIAGE_REQUIRE_GPU=1 run parity target/release/scoring-test --test-threads 1 gpu_cpu_parity_default_shapes gpu_cpu_parity_ensemble_head gpu_cpu_parity_wide_variants
        pack
      fi
      if [ "${JAX_DECIDE:-1}" = 1 ]; then
        jax_reference jax-decide "${JAX_SIZES:-4096,65536}" --decide-only
      fi
      pack
      PLAIN_SIZES=$hs plain "plain-r2"
      pack
      PLAIN_SIZES=${DB_SIZES:-16384,65536} plain "db-r1" --vec4-double-buffer
      PLAIN_SIZES=${SMALL4_SIZES:-4096,16384} plain "small4-unroll-r1" --small4-unroll
    elif [ "${VARIANT_SET:-2}" = 5 ]; then
      # stop 21: the 128 x 256 vec4 kernel (--vec4-wide-cols: where the h100 rules take the
      # 128 x 128 one) against the defaults, per dispatch, then whole passes in alternating
      # rounds, then the parity tests of the paths measured
      PLAIN_SIZES=${ALL_SIZES:-4096,16384,32768,65536} plain "plain-r1" --settle-s 3
      ws=${WIDE_SIZES:-16384,32768,65536}
      prof default "$ws"
      prof w256 "$ws" --vec4-wide-cols
      prof w256-all "${W256ALL_SIZES:-4096,65536}" --tiles vec4w
      pack
      for r in 1 2 3; do
        PLAIN_SIZES=$ws plain "w256-r$r" --vec4-wide-cols
        PLAIN_SIZES=$ws plain "plain2-r$r"
        PLAIN_SIZES=${DB_SIZES:-65536} plain "db-r$r" --vec4-double-buffer
        pack
      done
      if [ -x target/release/scoring-test ]; then
        TRIAGE_REQUIRE_GPU=1 run parity target/release/scoring-test --test-threads 1 gpu_cpu_parity_default_shapes gpu_cpu_parity_wide_variants
      fi
    elif [ "${VARIANT_SET:-2}" = 6 ]; then
      # stop 21's second call: the new defaults (the two-set vec4 kernel from 65536 rows)
      # against the single-set one and the unrolled head, per dispatch and in alternating whole
      # passes, then the parity tests of those paths
      ss=${SIX_SIZES:-4096,16384,65536}
      PLAIN_SIZES=$ss plain "plain-r1" --settle-s 3
      prof default "$ss"
      prof head-unroll "$ss" --head-unroll
      pack
      for r in 1 2; do
        PLAIN_SIZES=$ss plain "single-r$r" --vec4-single-buffer
        PLAIN_SIZES=$ss plain "head-unroll-r$r" --head-unroll
        PLAIN_SIZES=$ss plain "plain-r$((r + 1))"
        pack
      done
      if [ -x target/release/scoring-test ]; then
        TRIAGE_REQUIRE_GPU=1 run parity target/release/scoring-test --test-threads 1 gpu_cpu_parity_default_shapes gpu_cpu_parity_ensemble_head gpu_cpu_parity_wide_variants
      fi
    elif [ "${VARIANT_SET:-2}" = 7 ]; then
      # the short form of set 6: the defaults and --head-unroll alternating, then the parity
      # tests of the head
      for r in 1 2; do
        PLAIN_SIZES=${SIX_SIZES:-4096,65536} plain "plain-r$r" --settle-s 2
        PLAIN_SIZES=${SIX_SIZES:-4096,65536} plain "head-unroll-r$r" --head-unroll
        pack
      done
      if [ -x target/release/scoring-test ]; then
        TRIAGE_REQUIRE_GPU=1 run parity target/release/scoring-test --test-threads 1 gpu_cpu_parity_ensemble_head gpu_cpu_parity_wide_variants
      fi
    elif [ "${VARIANT_SET:-2}" = 8 ] || [ "${VARIANT_SET:-2}" = 9 ]; then
      # one head variant against the defaults: the parity tests first, then per dispatch, then
      # whole passes in alternating rounds. Set 8 (stop 22): the last hidden layer fused with
      # the head (--head-fused-rows-from 0), then one round of --head-unroll; set 9 (stop 23):
      # the broadcast head (--head-bcast-rows-from 0)
      if [ "${VARIANT_SET:-2}" = 8 ]; then
        hv=head-fused hflags=(--head-fused-rows-from 0) htest=gpu_cpu_parity_fused_head hs=${EIGHT_SIZES:-4096,16384,65536}
      else
        hv=head-bcast hflags=(--head-bcast-rows-from 0) htest=gpu_cpu_parity_bcast_head hs=${NINE_SIZES:-4096,16384,65536}
      fi
      if [ -x target/release/scoring-test ]; then
        TRIAGE_REQUIRE_GPU=1 run parity target/release/scoring-test --test-threads 1 "$htest" gpu_cpu_parity_ensemble_head gpu_cpu_parity_default_shapes
      fi
      PLAIN_SIZES=$hs plain "plain-r1" --settle-s 2
      prof default "$hs"
      prof "$hv" "$hs" "${hflags[@]}"
      pack
      for r in 1 2 3; do
        PLAIN_SIZES=$hs plain "$hv-r$r" "${hflags[@]}"
        PLAIN_SIZES=$hs plain "plain-r$((r + 1))"
        pack
      done
      if [ "${VARIANT_SET:-2}" = 8 ]; then
        PLAIN_SIZES=$hs plain "head-unroll-r1" --head-unroll
      fi
    elif [ "${VARIANT_SET:-2}" = 3 ]; then
      # the short version of set 2 (written for stop 18's last call, never run): the new
      # defaults' whole passes first, then the variants that decide them
      plain "plain-r1"
      prof default "${VARIANT_SIZES:-4096,16384,32768,65536}"
      plain "best-db-r1" --vec4-double-buffer
      PLAIN_SIZES=4096 plain "small4-unroll-r1" --small4-unroll
      PLAIN_SIZES=4096 plain "plain-4096-r2"
      PLAIN_SIZES=4096 plain "small4-unroll-r2" --small4-unroll
      plain "plain-r2"
      pack
      if [ -x target/release/scoring-test ]; then
        TRIAGE_REQUIRE_GPU=1 run parity target/release/scoring-test --test-threads 1 gpu_cpu_parity_wide_variants gpu_cpu_parity_ensemble_head gpu_cpu_parity_default_shapes
      fi
    else
      vs=${VARIANT_SIZES:-4096,16384,32768,65536}
      prof best "$vs" "${best[@]}"
      prof best-db "$vs" "${best[@]}" --vec4-double-buffer
      prof small4-unroll "${SMALL4_SIZES:-4096,16384}" --small4-unroll
      prof default "${SMALL4_SIZES:-4096,16384}"
      pack
      for r in 1 2; do
        plain "plain-r$r"
        plain "best-r$r" "${best[@]}"
        plain "best-db-r$r" "${best[@]}" --vec4-double-buffer
        plain "small4-unroll-r$r" --small4-unroll
      done
    fi
    pack
    if [ "${VARIANT_SET:-2}" -lt 3 ] && [ -x target/release/scoring-test ]; then
      TRIAGE_REQUIRE_GPU=1 run parity target/release/scoring-test --test-threads 1
    fi
    ;;
  scaling)
    ngpu=$(nvidia-smi -L 2>/dev/null | wc -l)
    for g in 1 2 4 8; do
      [ "$g" -le "$ngpu" ] || break
      list=$(seq -s, 0 $((g - 1)))
      engine_loop "scaling-${g}gpu" $((4096 * g)) --gpus "$list"
    done
    ;;
  *)
    echo "bench-gpu.sh: unknown part '$part' (one of $parts)" >&2
    exit 2
    ;;
esac
pack
