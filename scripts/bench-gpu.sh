#!/usr/bin/env bash
# The GPU benchmarks behind docs/performance.md, one part per device call (each fits in the
# device's 10-minute limit). On the GPU machine, from the repository root:
#
#   source .device/env.sh && bash scripts/bench-gpu.sh PART OUT
#
#   kernels  the adapters, the GPU parity tests (where their binary was carried:
#            `cargo test --release --no-run --test scoring`, copied to target/release/scoring-test),
#            `bench kernels` at KERNEL_SIZES, then again with every dispatch timed
#   loop     the engine's loop (`bench pipeline`) at SIZES, and bare physics through the worker
#   scaling  the loop on 1, 2, 4 and 8 GPUs, 4096 environments a GPU
#
# Settings (environment): BUNDLE (a calibration bundle; default .device-bundle), SIZES
# (default 1024,4096,16384), KERNEL_SIZES (default 256,1024,4096,16384,65536), STEPS (default
# 100), PHYSICS (default mjx), TRIAGE_BIN (default target/release/triage).
set -uo pipefail
part=${1:?usage: bench-gpu.sh kernels|loop|scaling OUT}
out=${2:?usage: bench-gpu.sh kernels|loop|scaling OUT}
triage=${TRIAGE_BIN:-target/release/triage}
bundle=${BUNDLE:-.device-bundle}
sizes=${SIZES:-1024,4096,16384}
ksizes=${KERNEL_SIZES:-256,1024,4096,16384,65536}
steps=${STEPS:-100}
physics=${PHYSICS:-mjx}
export TRIAGE_PYTHON=${TRIAGE_PYTHON:-python3}
export WGPU_BACKEND=${WGPU_BACKEND:-vulkan}
export JAX_COMPILATION_CACHE_DIR=${JAX_COMPILATION_CACHE_DIR:-/tmp/triage-jax-cache}
mkdir -p "$out"

run() {
  local name=$1
  shift
  local t0=$SECONDS
  echo "== $name: $*"
  "$@" >"$out/$name.log" 2>&1
  echo "   rc $?, $((SECONDS - t0)) s"
  tail -n 4 "$out/$name.log"
}

loop() {
  local name=$1 n=$2
  shift 2
  run "$name" "$triage" bench pipeline --backend gpu "$@" --physics "$physics" --bundle "$bundle" --sizes "$n" --steps "$steps" --json "$out/$name.json"
}

nvidia-smi --query-gpu=index,name,pci.bus_id,memory.total,driver_version --format=csv >"$out/gpus.csv" 2>&1
cat "$out/gpus.csv"
case "$part" in
  kernels)
    run adapters "$triage" adapters
    if [ -x target/release/scoring-test ]; then
      TRIAGE_REQUIRE_GPU=1 run parity target/release/scoring-test --test-threads 1
    fi
    run kernels "$triage" bench kernels --backends gpu --sizes "$ksizes" --json "$out/kernels.json" --markdown "$out/kernels.md"
    run kernels-profile "$triage" bench kernels --backends gpu --profile --sizes "$ksizes" --json "$out/kernels-profile.json" --dispatches-json "$out/dispatches.json"
    ;;
  loop)
    loop pipeline "$sizes"
    run physics "$triage" bench physics --physics "$physics" --sizes "$sizes" --steps "$steps" --json "$out/physics.json"
    ;;
  scaling)
    ngpu=$(nvidia-smi -L 2>/dev/null | wc -l)
    for g in 1 2 4 8; do
      [ "$g" -le "$ngpu" ] || break
      loop "scaling-${g}gpu" $((4096 * g)) --gpus "$(seq -s, 0 $((g - 1)))"
    done
    ;;
  *)
    echo "bench-gpu.sh: unknown part '$part' (one of kernels, loop, scaling)" >&2
    exit 2
    ;;
esac
