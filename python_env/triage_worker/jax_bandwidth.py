"""The card's memory bandwidth as XLA reaches it: the comparator of `triage bench memory`.

A benchmark only (not used by the engine). `triage bench memory` times plain write, read and
copy kernels through wgpu; this times the same three streams as XLA compiles them on the same
card, so that a low figure through wgpu can be told apart from a card (or machine) that gives
little bandwidth to anyone:

- `write`: a buffer of the size filled with a value passed in (so that XLA cannot fold it)
- `read`: the sum of a buffer of the size (one float comes back)
- `copy`: the buffer plus a value passed in, into a new buffer (read once, written once)

GB/s counts the bytes read plus written (10^9 bytes). Each call's result is checked against
its closed form once; times are the median of `--reps` waited calls, and calls issued back to
back and waited for once (the card's own time a call, as `bench memory`'s device figure).

Run on the GPU machine: python -m triage_worker.jax_bandwidth --sizes-mib 64,320,1024 --json OUT.json
"""

import argparse
import json
import sys

import numpy as np

from .jax_reference import call_times, pipelined_ms

PROBES = ("write", "read", "copy")


def parse_sizes(text):
    """Sizes in MiB from a comma-separated list; each a positive whole number."""
    try:
        sizes = [int(s) for s in text.split(",") if s.strip()]
    except ValueError:
        raise ValueError(f"--sizes-mib must be whole numbers of MiB separated by commas, got {text!r}") from None
    if not sizes or any(s <= 0 for s in sizes):
        raise ValueError(f"--sizes-mib must be positive whole numbers of MiB, got {text!r}")
    return sizes


def bytes_moved(probe, size):
    """Bytes read plus written by one call over a buffer of `size` bytes."""
    return 2 * size if probe == "copy" else size


def run(sizes_mib, reps, probes=PROBES):
    """One row per size and probe: median waited ms, back-to-back ms, and their GB/s."""
    import jax
    import jax.numpy as jnp

    fill = jax.jit(lambda v, n: jnp.full((n,), v, jnp.float32), static_argnums=1)
    total = jax.jit(lambda x: jnp.sum(x, dtype=jnp.float32))
    shift = jax.jit(lambda x, v: x + v)
    v = jnp.float32(1.5)
    rows = []
    for mib in sizes_mib:
        n = mib * (1 << 20) // 4
        x = jnp.arange(n, dtype=jnp.int32).astype(jnp.float32) % 7.0  # small whole values: exact sums
        jax.block_until_ready(x)
        # the sum of i % 7 over i < n, in closed form: n // 7 whole cycles of 0 + ... + 6, then
        # 0 + ... + (n % 7 - 1)
        r = n % 7
        expected_sum = float(21 * (n // 7) + r * (r - 1) // 2)
        for probe in probes:
            if probe == "write":
                call = lambda: fill(v, n)  # noqa: E731
                out = np.asarray(call()[:: max(1, n // 4096)])
                ok = bool(np.all(out == 1.5))
            elif probe == "read":
                call = lambda: total(x)  # noqa: E731
                got = float(call())
                # float32 sums of whole values stay within float32's rounding of the total
                ok = abs(got - expected_sum) <= 1e-5 * expected_sum
            else:
                call = lambda: shift(x, v)  # noqa: E731
                idx = np.arange(0, n, max(1, n // 4096))
                out = np.asarray(call()[idx])
                ok = bool(np.all(out == (idx % 7) + 1.5))
            if not ok:
                raise RuntimeError(f"jax_bandwidth: {probe} at {mib} MiB gave a wrong result: XLA or the card is broken")
            jax.block_until_ready(call())
            med = float(np.median(call_times(jax, call, reps)))
            b2b = pipelined_ms(jax, call, reps) / 1e3
            moved = bytes_moved(probe, n * 4)
            row = {"probe": probe, "mib": mib, "reps": reps, "device": str(jax.devices()[0]),
                   "waited_median_ms": 1e3 * med, "back_to_back_ms": 1e3 * b2b,
                   "waited_gb_s": moved / med / 1e9, "back_to_back_gb_s": moved / b2b / 1e9}
            print(json.dumps(row), file=sys.stderr, flush=True)
            rows.append(row)
        del x
    return rows


def markdown(rows):
    """The rows as a Markdown table."""
    lines = ["| probe | MiB | waited ms | GB/s | back to back ms | GB/s |", "|---|---:|---:|---:|---:|---:|"]
    for r in rows:
        lines.append(f"| {r['probe']} | {r['mib']} | {r['waited_median_ms']:.3f} | {r['waited_gb_s']:.0f} | "
                     f"{r['back_to_back_ms']:.3f} | {r['back_to_back_gb_s']:.0f} |")
    return "\n".join(lines)


def main(argv=None):
    ap = argparse.ArgumentParser(prog="python -m triage_worker.jax_bandwidth", description=__doc__.split("\n\n")[0])
    ap.add_argument("--sizes-mib", default="64,320,1024", help="buffer sizes in MiB (default: %(default)s)")
    ap.add_argument("--reps", type=int, default=20, help="calls timed per size and probe (default: %(default)s)")
    ap.add_argument("--json", help="write the rows here as JSON")
    args = ap.parse_args(argv)
    try:
        sizes = parse_sizes(args.sizes_mib)
    except ValueError as e:
        ap.error(str(e))
    if args.reps < 1:
        ap.error(f"--reps must be at least 1, got {args.reps}")
    rows = run(sizes, args.reps)
    print(markdown(rows))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(rows, f, indent=1)


if __name__ == "__main__":
    main()
