"""Where the worker's memory goes over a long run: a physics backend reset and stepped on random
actions for BATCHES x STEPS control steps, with after each batch the process's resident memory,
the Python heap that tracemalloc sees (with --trace, from the end of the second batch), and the
CUDA graphs that Warp's JAX calls hold in their caches (MJX's Warp implementation on a GPU).
With --trace, the allocations still alive at the end that grew most, with where they were made.

PYTHONPATH=python_env python3 scripts/worker-memory.py mjx-warp 16384 40 250 [--trace]
"""

import argparse
import time
import tracemalloc

import numpy as np

from triage_worker import backends, task


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("backend", choices=sorted(backends.BACKENDS))
    ap.add_argument("n", type=int)
    ap.add_argument("batches", type=int)
    ap.add_argument("steps", type=int)
    ap.add_argument("--trace", action="store_true", help="trace Python's allocations (slow: every step's)")
    args = ap.parse_args()
    phys = backends.make(args.backend)
    rng, n, start, t0 = np.random.default_rng(0), args.n, None, time.time()
    print("batch,seconds,resident_mib,traced_mib,warp_graphs", flush=True)
    for b in range(args.batches):
        phys.reset(n, b, np.ones(n), np.ones(n), np.arange(n, dtype=np.uint64) + b * n)
        for _ in range(args.steps):
            phys.step(rng.uniform(-0.3, 0.3, (n, task.ACT_DIM)).astype(np.float32))
        if args.trace and b == 1:
            tracemalloc.start(10)
            start = tracemalloc.take_snapshot()
        resident = backends._proc_kb("/proc/self/status", "VmRSS:") / 2**20
        traced = tracemalloc.get_traced_memory()[0] / 2**20 if start is not None else 0.0
        print(f"{b},{time.time() - t0:.1f},{resident:.1f},{traced:.3f},{backends.warp_graph_count()}", flush=True)
    if start is not None:
        for stat in tracemalloc.take_snapshot().compare_to(start, "traceback")[:6]:
            print(stat, *stat.traceback.format()[-4:], sep="\n    ")


if __name__ == "__main__":
    main()
