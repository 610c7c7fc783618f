#!/usr/bin/env bash
# Long-run memory: the host's and the worker's resident memory, and the GPU's used memory where
# there is an NVIDIA card, while the frozen policy runs BATCHES x 250 control steps (20 by
# default: 5000 steps) on ENVS environments (1024), sampled every second. Writes OUT.csv
# (seconds, host MiB, worker MiB, GPU MiB, stepping: 1 once the rollout printed its first
# progress line) and OUT.md (growth after the 500th control step: the stepping's start, after
# the compile, taken from that line, and the steps from the run's mean rate after it).
# Usage: [ENVS=N] [BATCHES=B] [BACKEND=cpu|gpu] [PHYSICS=mujoco|mjx-warp|...] \
#   bash scripts/longrun-memory.sh OUT [extra triage rollout flags]
set -euo pipefail
out=${1:?usage: longrun-memory.sh OUT [flags]}
shift
triage=${TRIAGE_BIN:-target/release/triage}
envs=${ENVS:-1024}
batches=${BATCHES:-20}
backend=${BACKEND:-cpu}
physics=${PHYSICS:-mujoco}
# JAX takes most of the card up front unless told not to: its pool would hide any growth
export XLA_PYTHON_CLIENT_PREALLOCATE=false
gpu=$(command -v nvidia-smi >/dev/null && nvidia-smi --query-gpu=name,driver_version --format=csv,noheader | head -1 || true)
log=$(mktemp)
"$triage" rollout --backend "$backend" --physics "$physics" --envs "$envs" --episodes $((envs * batches)) --steps 250 --conditions nominal --alphas 0 "$@" >"$log" 2>&1 &
host=$!
rss() { awk '/^VmRSS/ {print $2 / 1024}' "/proc/$1/status" 2>/dev/null || echo 0; }
gpu_mib() { [ -n "$gpu" ] && nvidia-smi --query-gpu=memory.used --format=csv,noheader,nounits | head -1 || echo 0; }
echo "seconds,host_mib,worker_mib,gpu_mib,stepping" >"$out.csv"
t0=$SECONDS
while kill -0 "$host" 2>/dev/null; do
  worker=$(pgrep -P "$host" | head -1 || true)
  stepping=$(grep -qE '/[0-9]+ episodes' "$log" && echo 1 || echo 0)
  echo "$((SECONDS - t0)),$(rss "$host"),$( [ -n "$worker" ] && rss "$worker" || echo 0),$(gpu_mib),$stepping" >>"$out.csv"
  sleep 1
done
wait "$host" || { cat "$log" >&2; exit 1; }
rm -f "$log"
machine=${gpu:-"this project's 2-core development machine (no GPU)"}
python3 - "$out" "$envs" "$batches" "$physics" "$backend" "$machine" <<'PY'
import csv, datetime, sys
out, envs, batches, physics, backend, machine = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), sys.argv[4], sys.argv[5], sys.argv[6]
rows = [r for r in csv.DictReader(open(out + ".csv")) if float(r["host_mib"]) > 0]
total = float(rows[-1]["seconds"])
# the warm-up: the start (compiles, the first reset) and the first 500 control steps, at the
# mean rate from the first progress line to the end
start = next((float(r["seconds"]) for r in rows if r["stepping"] == "1"), 0.0)
warm = start + (total - start) * 500 / (batches * 250)
after = [r for r in rows if float(r["seconds"]) >= warm]
def growth(key):
    v = [float(r[key]) for r in after]
    return v[0], max(v), 100.0 * (max(v) - v[0]) / max(v[0], 1e-9)
lines = [f"# Long-run memory: {envs} environments, {batches * 250} control steps, {physics} physics, {backend} backend\n",
         f"Made by `bash scripts/longrun-memory.sh` on {machine}, {datetime.datetime.now(datetime.timezone.utc).date()}; samples every second in `{out.split('/')[-1]}.csv`; {total:.0f} s, stepping from {start:.0f} s, the 500th step at {warm:.0f} s.\n",
         "| process | at the 500th step (MiB) | largest after it (MiB) | growth |", "|---|---:|---:|---:|"]
names = [("host_mib", "triage (host), resident"), ("worker_mib", "python worker, resident")]
if any(float(r["gpu_mib"]) > 0 for r in after):
    names.append(("gpu_mib", "GPU memory used (the card's)"))
for key, name in names:
    a, m, g = growth(key)
    lines.append(f"| {name} | {a:.1f} | {m:.1f} | {g:+.2f}% |")
open(out + ".md", "w").write("\n".join(lines) + "\n")
print("\n".join(lines))
PY
