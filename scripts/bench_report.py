#!/usr/bin/env python3
"""Builds the Markdown of the GPU benchmark results from what `scripts/bench-gpu.sh` wrote.

    python3 scripts/bench_report.py DIR [DIR ...] > experiments/results/h100/<run>/report.md

DIRs are the OUT folders of the `engine`, `reference` and `scaling` parts (any subset). Every
figure comes from their JSON files; nothing is typed in. Targets (issue: throughput): at
N = 4096 the engine's loop at least 90% of bare MJX stepping and at least the JAX reference.
"""

import csv
import glob
import json
import os
import re
import statistics
import sys

# Float32 (non-tensor) peaks, TFLOP/s, from NVIDIA's data sheets, by the name nvidia-smi prints.
FP32_PEAK = {"NVIDIA H100 80GB HBM3": 66.9, "NVIDIA H100 PCIe": 51.2, "NVIDIA H200": 66.9}


def load(dirs, pattern, named=False):
    """The rows of every file matching `pattern`; with `named`, (file name without .json, row)."""
    rows = []
    for d in dirs:
        for p in sorted(glob.glob(os.path.join(d, pattern))):
            with open(p) as f:
                v = json.load(f)
            v = v["rows"] if isinstance(v, dict) else v
            if named:
                stem = os.path.basename(p)[: -len(".json")]
                v = [(stem, r) for r in v]
            rows.extend(v)
    return rows


ROUND = re.compile(r"-r(\d+)$")


def stepping(r):
    """An engine loop row's environment steps/s without its resets (the bare MJX and reference
    benchmarks leave theirs out); rows from before that field, the whole wall time."""
    return r.get("stepping_env_steps_per_s", r.get("env_steps_per_s"))


def rounds_table(dirs):
    """Part "ratio": per interleaved round, the engine's tuned loop against bare MJX through the
    worker and against the JAX reference, each pair measured minutes apart on one machine; then
    the medians of the rounds' ratios."""
    by = {}
    for kind, pattern in (("engine", "pipeline-tuned-r*.json"), ("bare", "physics-r*.json"), ("ref", "jax-reference-r*.json")):
        for stem, row in load(dirs, pattern, named=True):
            m = ROUND.search(stem)
            if m:
                by.setdefault((row["n"], int(m.group(1))), {})[kind] = row
    if not by:
        return []
    out = ["## Interleaved rounds (engine, bare MJX, reference; environment steps/s)\n",
           "| N | round | engine, spin wait | physics ms | bare MJX through the worker | JAX reference | bare MJX in its process | engine / bare | engine / reference |",
           "|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    ratios = {}
    for (n, i), v in sorted(by.items()):
        e = stepping(v["engine"]) if "engine" in v else None
        b = v.get("bare", {}).get("env_steps_per_s")
        j = v.get("ref", {}).get("reference_env_steps_per_s")
        rb = None if e is None or not b else e / b
        rj = None if e is None or not j else e / j
        ratios.setdefault(n, []).append((rb, rj))
        out.append(f"| {n} | {i} | {fmt(e)} | {fmt(v.get('engine', {}).get('physics_ms'), 2)} | {fmt(b)} | {fmt(j)} | "
                   f"{fmt(v.get('ref', {}).get('bare_mjx_env_steps_per_s'))} | {fmt(rb, 2)} | {fmt(rj, 2)} |")
    out.append("")
    for n, rs in sorted(ratios.items()):
        med = [statistics.median(x) if x else None for x in ([a for a, _ in rs if a is not None], [b for _, b in rs if b is not None])]
        out.append(f"N = {n}, median over {len(rs)} rounds: engine / bare {fmt(med[0], 2)}, engine / reference {fmt(med[1], 2)}.")
    out.append("")
    return out


def card(dirs):
    for d in dirs:
        p = os.path.join(d, "gpus.csv")
        if os.path.exists(p):
            with open(p) as f:
                r = list(csv.reader(f))
            if len(r) > 1 and len(r[0]) > 1:
                return [x.strip() for x in r[1]], len(r) - 1
    return None, 0


def fmt(v, nd=0):
    return "-" if v is None else f"{v:,.{nd}f}"


def host(r):
    """The GPU step's host stages, where the row has them (rows before stop 12 do not)."""
    keys = ("scoring_upload_ms", "scoring_submit_ms", "scoring_wait_ms", "scoring_read_ms")
    if any(r.get(k) is None for k in keys):
        return "-"
    return " / ".join(f"{r[k]:.2f}" for k in keys)


def main(dirs):
    out = []
    info, ngpu = card(dirs)
    name = info[1] if info else "unknown card"
    out.append(f"# The engine on a GPU: kernels, loop, JAX reference ({name})\n")
    if info:
        out.append(f"Card: {name}, PCI {info[2]}, {info[3]}, driver {info[4]}; {ngpu} GPU(s) on the host. "
                   "Made by `scripts/bench-gpu.sh` and `scripts/bench_report.py` from the JSON beside this file.\n")
    peak = FP32_PEAK.get(name)

    # each run's file names its variant (kernels.json the defaults, kernels-<tiles>.json a
    # forced kernel with --profile, kernels-spin.json spin-waiting, ...)
    kern = load(dirs, "kernels*.json", named=True)
    if kern:
        out.append("## Scoring kernels (us per call; device = GPU timestamps of the compute pass)\n")
        out.append("Variant = the run's file: `kernels` the defaults, `kernels-profile` the same with every dispatch "
                   "timed, `kernels-<tiles>` one kernel forced (with `--profile`), `kernels-spin` spin-waiting.\n")
        variants = sorted({v for v, _ in kern}, key=lambda v: (v != "kernels", v))
        out.append("| variant | N | pass | wall us | device us | device GFLOP/s |" + (" % of FP32 peak |" if peak else ""))
        out.append("|---|---:|---|---:|---:|---:|" + ("---:|" if peak else ""))
        for v in variants:
            for r in (r for w, r in kern if w == v):
                g = r.get("device_gflops")
                line = f"| {v} | {r['n']} | {r['pass']} | {fmt(r['median_us'], 1)} | {fmt(r.get('device_median_us'), 1)} | {fmt(g)} |"
                if peak:
                    line += f" {fmt(None if g is None else 100 * g / (1e3 * peak), 1)} |"
                out.append(line)
        out.append("\nFor the record (the issue's JAX/XLA figures on an H100, float32 HIGHEST): ensemble and "
                   "Mahalanobis 217 us at N = 4096, 2.0 ms at N = 65536.\n")

    for d in dirs:
        for p in sorted(glob.glob(os.path.join(d, "dispatches-*.json"))):
            with open(p) as f:
                rows = [r for r in json.load(f) if r["pass"] == "step in the loop"]
            if not rows:
                continue
            tiles = os.path.basename(p)[len("dispatches-"):-len(".json")]
            sizes = sorted({r["n"] for r in rows})
            out.append(f"### Device us per dispatch of the fused step, `--tiles {tiles}` (GPU timestamps, median)\n")
            out.append("| # | dispatch | " + " | ".join(f"N = {n}" for n in sizes) + " |")
            out.append("|---:|---|" + "---:|" * len(sizes))
            for i in sorted({r["index"] for r in rows}):
                cells = {r["n"]: r for r in rows if r["index"] == i}
                labels = sorted({r["dispatch"] for r in cells.values()})
                out.append(f"| {i} | {' / '.join(labels)} | " + " | ".join(fmt(cells[n]["device_median_us"] if n in cells else None, 1) for n in sizes) + " |")
            out.append("")

    dec = load(dirs, "jax-decide.json")
    if dec:
        out.append("## JAX on the same card (jitted, inputs on the device; ms, median)\n")
        out.append("`scores` is Mahalanobis + the ensemble's epistemic score (the issue's JAX computation); "
                   "`decide` adds the gates and the policy (the engine's fused step).\n")
        out.append("Each call waited for (host dispatch and wait included), and, where measured (stop 22 on), "
                   "calls issued back to back and waited for once (close to the card's own time a call).\n")
        out.append("| N | scores, f32 HIGHEST | back to back | scores, default precision | back to back | decide, f32 HIGHEST (min) | back to back |\n"
                   "|---:|---:|---:|---:|---:|---:|---:|")
        for r in dec:
            out.append(f"| {r['n']} | {fmt(r.get('scores_highest_median_ms'), 3)} | {fmt(r.get('scores_highest_pipelined_ms'), 3)} | "
                       f"{fmt(r.get('scores_default_median_ms'), 3)} | {fmt(r.get('scores_default_pipelined_ms'), 3)} | "
                       f"{r['decide_median_ms']:.3f} ({r['decide_min_ms']:.3f}) | {fmt(r.get('decide_pipelined_ms'), 3)} |")
        out.append("")
        plain = [r for r in load(dirs, "kernels.json") if r.get("device_median_us") is not None]
        if plain:
            out.append("Against the engine (default kernels, device time of both scores in one submission, or of the "
                       "aleatoric plus the ensemble+epistemic pass where a binary did not measure that, and of the fused "
                       "step in the loop), same card:\n")
            out.append("| N | engine scores us | JAX scores f32 HIGHEST us | ratio | back to back us | ratio | engine step us | JAX decide us | ratio |\n"
                       "|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
            for r in dec:
                cell = {x["pass"]: x["device_median_us"] for x in plain if x["n"] == r["n"]}
                # both scores in one submission where the binary measured it (stop 19 on),
                # else the two passes' sum
                e = next((v for k, v in cell.items() if k.startswith("scores")), None)
                if e is None:
                    if "aleatoric" not in cell or "ensemble+epistemic" not in cell:
                        continue
                    e = cell["aleatoric"] + cell["ensemble+epistemic"]
                j = r.get("scores_highest_median_ms")
                st = cell.get("step in the loop")
                jd = r["decide_median_ms"] * 1e3
                jp = r.get("scores_highest_pipelined_ms")
                out.append(f"| {r['n']} | {e:.0f} | {fmt(None if j is None else 1e3 * j)} | {fmt(None if j is None else e / (1e3 * j), 2)} | "
                           f"{fmt(None if jp is None else 1e3 * jp)} | {fmt(None if jp is None else e / (1e3 * jp), 2)} | "
                           f"{fmt(st)} | {jd:.0f} | {fmt(None if st is None else st / jd, 2)} |")
            out.append("\nA ratio below 1 means the engine is faster.\n")

    # the interleaved rounds (part "ratio", files ending in -r<i>) have their own table below
    pipe = [r for stem, r in load(dirs, "pipeline*.json", named=True) if not ROUND.search(stem)]
    phys = {r["n"]: r for r in load(dirs, "physics.json")}
    physp = {r["n"]: r for r in load(dirs, "physics-pipes.json")}
    ref = {r["n"]: r for r in load(dirs, "jax-reference.json")}
    if pipe or ref:
        out.append("## The evaluation loop (Decomposed, compound condition), environment steps/s\n")
        sizes = sorted({r["n"] for r in pipe} | set(ref) | set(phys))
        def variant(r):
            if "groups" in r["backend"]:
                return "groups"
            spin = "spin wait" in r["backend"]
            # rows from before the shared file and the draws ahead have neither field
            old = r.get("transport", "pipe") == "pipe" and not r.get("draw_ahead", False)
            return ("pipes" if old else "tuned") if spin else "plain"

        by = {v: {r["n"]: r for r in pipe if variant(r) == v} for v in ("plain", "tuned", "pipes", "groups")}
        out.append("| N | bare MJX (in process) | MJX through the worker (shared file / pipes) | engine loop | engine, spin wait | engine, spin wait, pipes, draws on use | engine, 2 groups | JAX reference | best engine / bare | best engine / reference |")
        out.append("|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
        for n in sizes:
            bare = ref.get(n, {}).get("bare_mjx_env_steps_per_s")
            jr = ref.get(n, {}).get("reference_env_steps_per_s")
            es = [stepping(by[v][n]) if n in by[v] else None for v in ("plain", "tuned", "pipes", "groups")]
            best = max([x for x in es if x is not None], default=None)
            r1 = None if best is None or not bare else best / bare
            r2 = None if best is None or not jr else best / jr
            cells = " | ".join(fmt(x) for x in es)
            out.append(f"| {n} | {fmt(bare)} | {fmt(phys.get(n, {}).get('env_steps_per_s'))} / {fmt(physp.get(n, {}).get('env_steps_per_s'))} | {cells} | {fmt(jr)} | {fmt(r1, 2)} | {fmt(r2, 2)} |")
        out.append("\nThe engine's figures leave out its resets, as the bare MJX and reference figures do (rows from before "
                   "stop 14 include them). Targets at N = 4096: best engine / bare at least 0.90, best engine / reference at least 1.00.\n")
        out.append("### Where the engine's time goes (ms per control step)\n")
        out.append("| backend | transport | draw ahead | N | physics | transfer | sensor | sensor drawn ahead | scoring+policy | of which GPU | host: upload / submit / wait / read | bookkeeping | reset/other |")
        out.append("|---|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
        for r in pipe:
            out.append(f"| {r['backend']} | {r.get('transport', 'pipe')} | {'yes' if r.get('draw_ahead') else 'no'} | {r['n']} | {r['physics_ms']:.2f} | "
                       f"{r['transfer_ms']:.2f} | {r['sensor_ms']:.2f} | {fmt(r.get('sensor_ahead_ms'), 2)} | {r['scoring_policy_ms']:.2f} | "
                       f"{fmt(r.get('scoring_device_ms'), 2)} | {host(r)} | {r['bookkeeping_ms']:.2f} | {r['reset_other_ms']:.2f} |")
        out.append("")

    out.extend(rounds_table(dirs))

    scal = []
    for p in (q for d in dirs for q in glob.glob(os.path.join(d, "scaling-*gpu.json"))):
        g = int(re.fullmatch(r"scaling-(\d+)gpu\.json", os.path.basename(p)).group(1))
        with open(p) as f:
            for r in json.load(f):
                scal.append((g, r))
    if scal:
        scal.sort(key=lambda x: x[0])
        base = next((r["env_steps_per_s"] for g, r in scal if g == 1), None)
        out.append("## Several GPUs of one host (4096 environments per GPU)\n")
        out.append("| GPUs | N | env-steps/s | of linear scaling |\n|---:|---:|---:|---:|")
        for g, r in scal:
            eff = None if not base else r["env_steps_per_s"] / (g * base)
            out.append(f"| {g} | {r['n']} | {fmt(r['env_steps_per_s'])} | {fmt(None if eff is None else 100 * eff, 1)}% |")
        out.append("\nTarget: at least 90% of linear scaling.\n")
    print("\n".join(out))


if __name__ == "__main__":
    if len(sys.argv) < 2:
        sys.exit(__doc__)
    main(sys.argv[1:])
