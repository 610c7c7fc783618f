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
            results["rounds"].append(row)
            print(json.dumps(row), flush=True)
            if args.json:
                with open(args.json, "w") as f:
                    json.dump(results, f, indent=1)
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
        results["rounds"].append(row)
        print(json.dumps(row), flush=True)
        if args.json:
            with open(args.json, "w") as f:
                json.dump(results, f, indent=1)


if __name__ == "__main__":
    main()
