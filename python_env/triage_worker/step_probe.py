"""Where the worker's MJX step spends its time beyond the card's own work (issue 7).

A benchmark, not used by the engine. The worker steps MJX synchronously: the host's actions go
to the device, the jitted step runs, and the observation comes back before the host can score
it. The pure-JAX reference issues its steps back to back instead, so that the host's dispatch
of one step overlaps the card's work on the previous one. This times, per control step of N
environments, with one compiled step (the worker's own):

- `worker`: the worker's own step (`MjxBackend.step`) with the observation copied to the host
  when read: actions to the device, the step, the observation to the host
- `worker_async_copy`: the same with the copy requested as soon as the step is dispatched
  (`copy_to_host_async`, the worker's default)
- `on_device`: the actions already on the device and the observation left there (waited for)
- `dispatch`: how long the step's call takes to return (the host's dispatch, not the card's work)
- `pipelined`: steps issued back to back on device-resident actions, waited for once at the end
  (close to the card's own time a step, as the reference's loop sees it)

With `--split`, instead (stop 45): the step with its first substep's state part run ahead
(`backends.split_step`, the worker's default) against the whole step, in blocks of `--steps`
cycles taking turns over the rounds (ms a cycle): `whole` and `ahead` (the rest of the step,
its observation read, then the next state part queued), each also with `--host-ms` of sleep
after the observation standing in for the host's work (`*_host`: the state part runs during
it), and `state_part` alone; plus how far the split step's state is from the whole step's
after one and after `--steps` steps from the same start (`max_abs_diff_*`).

With `--calls`, instead (stop 45): how the worker calls its step. `plain` (the model's 124
arrays and the state's 84 passed on every call, the output in new buffers), `donate` (the state
donated: the output reuses its buffers), `constant` (the model's unbatched fields compiled in as
constants: a call passes the 3 batched fields) and `constant_donate`, in blocks of `--steps`
steps as the worker runs them (the device transport's step on actions already on the card, its
flags and heights read back), taking turns over the rounds; and the host's cost of a call alone
(`args_*_us`: a trivial program given the same arguments). Also how far each variant's state is
from `plain`'s after `--steps` steps from the same start (`max_abs_diff_*`).

With `--interleaved`, instead: `worker`, `on_device` and `shared` take turns step by step (so
that the card's drift falls on each alike); `shared` is the device transport's step, the actions
copied on the card from a buffer standing in for the host's Vulkan one and the observation
copied into another (cuda_interop), each copy waited for.

Run on the GPU machine: python -m triage_worker.step_probe --n 4096 --json OUT.json
"""

import argparse
import json
import os
import time

import numpy as np

from . import backends, task


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, default=4096, help="environments (default 4096)")
    ap.add_argument("--steps", type=int, default=50, help="timed control steps per variant (default 50)")
    ap.add_argument("--rounds", type=int, default=2, help="times every variant runs, in turn (default 2)")
    ap.add_argument("--json", help="write the results here (after every round)")
    ap.add_argument("--interleaved", action="store_true", help="worker, on_device and shared steps in turn, step by step")
    ap.add_argument("--split", action="store_true", help="the step with its state part run ahead against the whole step, step by step")
    ap.add_argument("--calls", action="store_true", help="the step called with its state donated and/or the model's unbatched fields as constants, against the plain call")
    ap.add_argument("--host-ms", type=float, default=0.9, help="with --split: the host's work between steps, as a sleep (default 0.9)")
    args = ap.parse_args(argv)
    if args.n < 1 or args.steps < 1 or args.rounds < 1:
        ap.error("--n, --steps and --rounds must be at least 1")

    import jax

    b = backends.MjxBackend()
    jnp = b.jnp
    rng = np.random.default_rng(0)
    t0 = time.perf_counter()
    b.reset(args.n, 0, np.ones(args.n), np.ones(args.n))
    reset_s = time.perf_counter() - t0
    dtype = b.d.qpos.dtype
    host_actions = [rng.uniform(-1, 1, (args.n, task.ACT_DIM)).astype(np.float32) for _ in range(8)]
    dev_actions = [jnp.asarray(a, dtype=dtype) for a in host_actions]
    if args.split or args.calls:
        # their programs compiled in their first (untimed) part
        results = {"n": args.n, "steps": args.steps, "device": str(jax.devices()[0]), "jax": jax.__version__,
                   "xla_flags": os.environ.get("XLA_FLAGS", ""), "reset_s": reset_s, "rounds": []}
        (split_probe if args.split else calls_probe)(b, jax, dev_actions, args, results)
        return
    # two steps of each program before timing (the probe's own step, and the worker's, which
    # `worker` times): the first step's output differs from the reset state in its arrays' weak
    # types, so the second compiles again (as in jax_reference)
    t0 = time.perf_counter()
    for i in range(2):
        b.d, packed = b._step(b.mb, b.d, dev_actions[i], b.target)
    np.asarray(packed)
    for i in range(2):
        b.step(host_actions[i])
    results = {"n": args.n, "steps": args.steps, "device": str(jax.devices()[0]), "jax": jax.__version__,
               "xla_flags": os.environ.get("XLA_FLAGS", ""), "reset_s": reset_s, "compile_s": time.perf_counter() - t0, "rounds": []}

    def worker(i, early_copy):
        # the worker's own step, its early copy set either way
        b.early_copy = early_copy
        return b.step(host_actions[i % 8])

    def on_device(i):
        b.d, packed = b._step(b.mb, b.d, dev_actions[i % 8], b.target)
        return jax.block_until_ready(packed)

    def timed_steps(step):
        times = []
        for i in range(args.steps):
            t = time.perf_counter()
            step(i)
            times.append(time.perf_counter() - t)
        return 1e3 * float(np.median(times)), 1e3 * float(np.mean(times))

    def cpu_ms(fn):
        # the host's CPU time (all of the process's threads) a step beside the wall time: a
        # step whose CPU time is near its wall time is bound by the host (launching kernels,
        # waiting on the card's loop conditions), not by the card
        c0, w0 = time.process_time(), time.perf_counter()
        out = fn()
        return out, 1e3 * (time.process_time() - c0) / args.steps, 1e3 * (time.perf_counter() - w0) / args.steps

    def dispatch():
        calls = []
        for i in range(args.steps):
            t = time.perf_counter()
            b.d, packed = b._step(b.mb, b.d, dev_actions[i % 8], b.target)
            calls.append(time.perf_counter() - t)
            jax.block_until_ready(packed)
        return 1e3 * float(np.median(calls)), 1e3 * float(np.mean(calls))

    def pipelined():
        t = time.perf_counter()
        packed = None
        for i in range(args.steps):
            b.d, packed = b._step(b.mb, b.d, dev_actions[i % 8], b.target)
        jax.block_until_ready((b.d, packed))
        ms = 1e3 * (time.perf_counter() - t) / args.steps
        return ms, ms

    if args.interleaved:
        from . import cuda_interop

        drv = cuda_interop.Driver()
        if np.dtype(dtype).itemsize != 4:
            raise SystemExit(f"MJX runs in {dtype}; the device transport carries float32")
        shared_bufs = cuda_interop.SharedBuffers.allocated(drv, args.n, task.OBS_DIM, task.ACT_DIM)
        # the stand-in for the host's buffer holds real actions (the state stays finite)
        drv.copy(shared_bufs.act_ptr, cuda_interop.device_pointer(dev_actions[0]), args.n * task.ACT_DIM * 4)
        act_in = jax.device_put(np.zeros((args.n, task.ACT_DIM), dtype))

        def shared(i):
            b.d, packed = b._step(b.mb, b.d, shared_bufs.read_actions(act_in), b.target)
            shared_bufs.write_obs_from(packed)

        variants = {"worker": lambda i: worker(i, True), "on_device": on_device, "shared": shared}
        for r in range(args.rounds):
            times = {k: [] for k in variants}
            names = list(variants)
            for i in range(args.steps):
                for k in names[i % 3:] + names[:i % 3]:
                    t = time.perf_counter()
                    variants[k](i)
                    times[k].append(time.perf_counter() - t)
            row = {f"{k}_median_ms": 1e3 * float(np.median(v)) for k, v in times.items()}
            row.update({f"{k}_mean_ms": 1e3 * float(np.mean(v)) for k, v in times.items()})
            record_round(row, args, results)
        return

    for r in range(args.rounds):
        row = {}
        for name, fn in (
            ("worker", lambda: timed_steps(lambda i: worker(i, False))),
            ("worker_async_copy", lambda: timed_steps(lambda i: worker(i, True))),
            ("on_device", lambda: timed_steps(on_device)),
            ("dispatch", dispatch),
            ("pipelined", pipelined),
        ):
            (med, mean), cpu, wall = cpu_ms(fn)
            row[f"{name}_median_ms"] = med
            row[f"{name}_mean_ms"] = mean
            row[f"{name}_cpu_ms"] = cpu
            row[f"{name}_wall_ms"] = wall
        record_round(row, args, results)


def record_round(row, args, results):
    """Appends a round's row to the results, prints it, and rewrites --json after every round
    (so that a probe cut short keeps the rounds it finished)."""
    results["rounds"].append(row)
    print(json.dumps(row), flush=True)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(results, f, indent=1)


def round_order(names, r):
    """The variants' order in round r: as listed in even rounds, reversed in odd ones (so that a
    drifting machine does not favour the variant that always runs first)."""
    names = list(names)
    return names[::-1] if r % 2 else names


def split_probe(b, jax, dev_actions, args, results):
    """The `--split` variants (see the module's doc)."""
    if b._state_part is None:
        raise SystemExit("this MJX has no split step (backends.split_step)")
    host_s = args.host_ms / 1e3
    jnp = b.jnp
    valid = jnp.ones(args.n, bool)

    def run(d, i, ahead):
        d, packed, _, _, info = b.program(ahead, donate=False, constant=False)(d, dev_actions[i % 8], b.target, b.max_h, valid)
        return d, packed, info

    # the same start, stepped both ways: how far apart the states end (this compiles every program)
    t0 = time.perf_counter()
    d0 = b.d
    dw, dp = d0, b._state_part(b.mb, d0)
    diffs = {}
    for i in range(args.steps):
        dw, _, _ = run(dw, i, False)
        dp, _, _ = run(dp, i, True)
        dp = b._state_part(b.mb, dp)
        if i in (0, args.steps - 1):
            for f in ("qpos", "qvel"):
                diffs[f"max_abs_diff_{f}_step{i + 1}"] = float(jnp.max(jnp.abs(getattr(dw, f) - getattr(dp, f))))
    results["split_equivalence"] = diffs
    results["compile_and_equivalence_s"] = time.perf_counter() - t0
    print(json.dumps(diffs), flush=True)
    state = {"d": dw}

    def block(ahead, host):
        # `steps` control steps back to back as the worker runs them, each with its observation
        # read and then `host` seconds of the host's work; ms a cycle
        if ahead:
            state["d"] = b._state_part(b.mb, state["d"])
        t = time.perf_counter()
        for i in range(args.steps):
            state["d"], _, info = run(state["d"], i, ahead)
            np.asarray(info)
            if ahead:
                state["d"] = b._state_part(b.mb, state["d"])  # queued: runs during the host's work
            if host:
                time.sleep(host)
        jax.block_until_ready(state["d"])
        return 1e3 * (time.perf_counter() - t) / args.steps

    def state_part_alone(ahead, host):
        t = time.perf_counter()
        for _ in range(args.steps):
            jax.block_until_ready(b._state_part(b.mb, state["d"]))
        return 1e3 * (time.perf_counter() - t) / args.steps

    variants = {
        "whole": (block, False, 0.0), "ahead": (block, True, 0.0),
        "whole_host": (block, False, host_s), "ahead_host": (block, True, host_s),
        "state_part": (state_part_alone, False, 0.0),
    }
    for r in range(args.rounds):
        times = {k: variants[k][0](variants[k][1], variants[k][2]) for k in round_order(variants, r)}
        row = {"host_ms": args.host_ms}
        row.update({f"{k}_ms": v for k, v in times.items()})
        record_round(row, args, results)


def calls_probe(b, jax, dev_actions, args, results):
    """The `--calls` variants (see the module's doc)."""
    jnp = b.jnp
    valid = jnp.ones(args.n, bool)
    variants = {"plain": (False, False), "donate": (True, False), "constant": (False, True), "constant_donate": (True, True)}
    programs = {k: b.program(False, donate=dn, constant=c) for k, (dn, c) in variants.items()}

    def fresh(d):
        # a copy of a state, for a program that donates (and so consumes) its input
        return jax.tree_util.tree_map(jnp.copy, d)

    # the same start through each variant (this compiles every program)
    t0 = time.perf_counter()
    start = fresh(b.d)
    ends = {}
    for k, prog in programs.items():
        d = fresh(start)
        for i in range(args.steps):
            d, _, _, _, info = prog(d, dev_actions[i % 8], b.target, b.max_h, valid)
        np.asarray(info)
        ends[k] = d
    diffs = {}
    for k in programs:
        for f in ("qpos", "qvel"):
            diffs[f"max_abs_diff_{f}_{k}"] = float(jnp.max(jnp.abs(getattr(ends[k], f) - getattr(ends["plain"], f))))
    results["calls_equivalence"] = diffs
    results["compile_and_equivalence_s"] = time.perf_counter() - t0
    print(json.dumps(diffs), flush=True)

    # the host's cost of a call with these arguments alone
    a = dev_actions[0]
    trivial = {"args_model_and_state_us": (jax.jit(lambda m, d, x: x * 2.0), (b.mb, start, a)),
               "args_fields_and_state_us": (jax.jit(lambda m, d, x: x * 2.0), (b.fields, start, a)),
               "args_actions_only_us": (jax.jit(lambda x: x * 2.0), (a,))}
    calls = {}
    for k, (fn, fargs) in trivial.items():
        jax.block_until_ready(fn(*fargs))
        t = time.perf_counter()
        for _ in range(200):
            out = fn(*fargs)
        jax.block_until_ready(out)
        calls[k] = 1e6 * (time.perf_counter() - t) / 200
    results["call_overhead"] = calls
    print(json.dumps(calls), flush=True)

    state = {"d": fresh(start)}

    def block(prog):
        t = time.perf_counter()
        for i in range(args.steps):
            state["d"], _, _, _, info = prog(state["d"], dev_actions[i % 8], b.target, b.max_h, valid)
            np.asarray(info)
        return 1e3 * (time.perf_counter() - t) / args.steps

    for r in range(args.rounds):
        row = {k: None for k in programs}
        for k in round_order(programs, r):
            row[k] = block(programs[k])
        row = {f"{k}_ms": v for k, v in row.items()}
        record_round(row, args, results)


if __name__ == "__main__":
    main()
