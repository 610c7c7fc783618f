"""Whether two groups of environments' MJX steps overlap on one GPU inside one process.

A benchmark for issue 7's round trip (not used by the engine): the engine's loop could only hide
its host work behind the physics if the GPU stepped one group while the host scored another,
and MJX's step is bound by latency, not by the number of environments. This times, per control
step of all N environments:

- `full`: one step of N environments, the observation brought to the host
- `halves_serial`: two groups of N/2, one after the other, each brought to the host
- `halves_async`: both groups' steps dispatched before either is brought back
- `halves_threads`: each group stepped in a loop by its own Python thread
- `full_host` and `halves_pipelined`: as the engine would run them, with `--host-ms` of host
  work (a sleep, standing for sensor, scoring and the round trip) between a group's observation
  and its next step; the pipelined version dispatches one group's step before the host works on
  the other's observation

`--variants` picks some of them (`--variants full` compiles only the reset and the step at N:
two such processes started together tell whether two processes' steps overlap on the card).

It compiles up to three MJX programs (about a minute on an H100 without a warm compilation cache;
set JAX_COMPILATION_CACHE_DIR to keep them) and writes the JSON after every variant.

Run on the GPU machine: python -m triage_worker.overlap_probe --n 4096 --json OUT.json
"""

import argparse
import json
import sys
import threading
import time

import numpy as np

from . import backends, task

# every variant, in the order they run when all are asked for
VARIANTS = ("halves_serial", "halves_async", "halves_threads", "halves_pipelined", "full", "full_host", "halves_serial_again", "full_again")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, default=4096, help="environments in all (default 4096)")
    ap.add_argument("--steps", type=int, default=30, help="timed control steps per variant (default 30)")
    ap.add_argument("--host-ms", type=float, default=1.6, help="host work per step of all N, in ms (default 1.6: the engine's at 4096 on the H100)")
    ap.add_argument("--variants", default=",".join(VARIANTS), help=f"which variants, comma-separated, in this order (default {','.join(VARIANTS)})")
    ap.add_argument("--start-at", type=float, help="after compiling, wait until this Unix time before timing (two processes started together then time the same seconds)")
    ap.add_argument("--json", help="write the results here")
    args = ap.parse_args(argv)
    if args.n < 2 or args.n % 2 or args.steps < 1 or args.host_ms < 0:
        ap.error("--n must be even and at least 2, --steps at least 1, --host-ms at least 0")
    chosen = [v for v in args.variants.split(",") if v]
    unknown = [v for v in chosen if v not in VARIANTS]
    if unknown or not chosen:
        ap.error(f"--variants must be some of {','.join(VARIANTS)} (got {args.variants!r})")

    import jax

    b = backends.MjxBackend()
    jnp = b.jnp
    rng = np.random.default_rng(0)
    results = {"n": args.n, "steps": args.steps, "variants": chosen, "host_ms": args.host_ms, "device": str(jax.devices()[0]), "compile_s": {}}

    def save():
        # after every variant, so that a run killed part way still leaves what it measured
        if args.json:
            with open(args.json, "w") as f:
                json.dump(results, f, indent=1)

    def group(n, seed):
        b.reset(n, seed, np.ones(n), np.ones(n))
        return {"mb": b.mb, "d": b.d, "target": b.target, "n": n}

    def actions(g):
        return rng.uniform(-1, 1, (g["n"], task.ACT_DIM)).astype(np.float32)

    def dispatch(g):
        dtype = g["d"].qpos.dtype
        g["d"], packed = b._step(g["mb"], g["d"], jnp.asarray(actions(g), dtype=dtype), g["target"])
        return packed

    def fetch(packed):
        out = np.asarray(packed)
        if not np.all(np.isfinite(out)):
            raise RuntimeError("MJX returned non-finite observations")
        return out

    def warm(name, gs):
        t = time.perf_counter()
        for g in gs:
            for _ in range(2):
                fetch(dispatch(g))
        results["compile_s"][name] = time.perf_counter() - t
        print(f"{name}: compiled and warmed up in {results['compile_s'][name]:.1f} s on {jax.devices()[0]}", file=sys.stderr, flush=True)
        save()

    # up to three compilations: the reset and the step at N/2, the step at N (the N-row
    # state is the two halves' side by side, so that no reset compiles at N)
    t = time.perf_counter()
    halves = [group(args.n // 2, 2), group(args.n // 2, 3)]
    results["compile_s"]["reset"] = time.perf_counter() - t
    if any(v.startswith("halves") for v in chosen):
        warm("halves", halves)
    host = args.host_ms / 1000.0

    def timed(name, body):
        wall = time.time()
        t = time.perf_counter()
        extra = body()
        ms = (time.perf_counter() - t) * 1000.0 / args.steps
        # the Unix times it ran between, to check that two processes' timings overlapped
        results[name] = {"ms_per_step": ms, "env_steps_per_s": args.n / ms * 1000.0, "unix_start": wall, "unix_end": time.time(), **(extra or {})}
        print(f"{name:>18}: {ms:8.2f} ms a step of {args.n}  {args.n / ms * 1000.0:10.0f} env-steps/s", file=sys.stderr, flush=True)
        save()

    def run_full():
        for _ in range(args.steps):
            fetch(dispatch(full))

    def run_serial():
        for _ in range(args.steps):
            for g in halves:
                fetch(dispatch(g))

    def run_async():
        call = 0.0
        for _ in range(args.steps):
            t = time.perf_counter()
            p = [dispatch(g) for g in halves]
            call += time.perf_counter() - t
            for q in p:
                fetch(q)
        return {"dispatch_ms_per_step": call * 1000.0 / args.steps}

    def run_threads():
        def loop(g):
            for _ in range(args.steps):
                fetch(dispatch(g))

        ts = [threading.Thread(target=loop, args=(g,)) for g in halves]
        for t in ts:
            t.start()
        for t in ts:
            t.join()

    def run_full_host():
        for _ in range(args.steps):
            fetch(dispatch(full))
            time.sleep(host)

    def run_pipelined():
        pending = [dispatch(g) for g in halves]
        for _ in range(args.steps):
            for i, g in enumerate(halves):
                fetch(pending[i])
                time.sleep(host / 2)
                pending[i] = dispatch(g)
        for q in pending:
            fetch(q)

    full = None
    if any(v.startswith("full") for v in chosen):
        both = lambda *xs: jnp.concatenate(xs, axis=0)
        batched = {k: both(*(getattr(g["mb"], k) for g in halves)) for k in ("body_mass", "body_inertia", "geom_friction")}
        full = {
            "mb": b.mx.tree_replace(batched),
            "d": jax.tree_util.tree_map(both, halves[0]["d"], halves[1]["d"]),
            "target": both(halves[0]["target"], halves[1]["target"]),
            "n": args.n,
        }
        warm("full", [full])
    if args.start_at is not None:
        # every program this run times has compiled: time the same seconds as the other process
        late = time.time() - args.start_at
        results["start_late_s"] = max(late, 0.0)
        if late < 0:
            time.sleep(-late)
    bodies = {
        "halves_serial": run_serial,
        "halves_async": run_async,
        "halves_threads": run_threads,
        "halves_pipelined": run_pipelined,
        "full": run_full,
        "full_host": run_full_host,
        "halves_serial_again": run_serial,
        "full_again": run_full,
    }
    for v in chosen:
        timed(v, bodies[v])


if __name__ == "__main__":
    main()
