#!/usr/bin/env bash
# Long-run memory: the host's and the worker's resident memory while the frozen policy runs
# 5000 control steps (20 episodes of 250 steps) on 1024 environments with mujoco physics, sampled
# every second. Writes OUT.csv (seconds, host MiB, worker MiB) and OUT.md (growth after the first
# tenth of the run). Usage: bash scripts/longrun-memory.sh OUT [extra triage rollout flags]
set -euo pipefail
out=${1:?usage: longrun-memory.sh OUT [flags]}
shift
triage=${TRIAGE_BIN:-target/release/triage}
envs=${ENVS:-1024}
batches=${BATCHES:-20}
log=$(mktemp)
"$triage" rollout --backend cpu --envs "$envs" --episodes $((envs * batches)) --steps 250 --conditions nominal --alphas 0 "$@" >"$log" 2>&1 &
host=$!
rss() { awk '/^VmRSS/ {print $2 / 1024}' "/proc/$1/status" 2>/dev/null || echo 0; }
echo "seconds,host_mib,worker_mib" >"$out.csv"
t0=$SECONDS
while kill -0 "$host" 2>/dev/null; do
  worker=$(pgrep -P "$host" | head -1 || true)
  echo "$((SECONDS - t0)),$(rss "$host"),$( [ -n "$worker" ] && rss "$worker" || echo 0)" >>"$out.csv"
  sleep 1
done
wait "$host" || { cat "$log" >&2; exit 1; }
rm -f "$log"
python3 - "$out" "$envs" "$batches" <<'PY'
import csv, datetime, sys
out, envs, batches = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
rows = [r for r in csv.DictReader(open(out + ".csv")) if float(r["host_mib"]) > 0]
total = float(rows[-1]["seconds"])
# the first tenth of the run (500 of 5000 steps) is the warm-up; growth is measured after it
after = [r for r in rows if float(r["seconds"]) >= 0.1 * total]
def growth(key):
    v = [float(r[key]) for r in after]
    return v[0], max(v), 100.0 * (max(v) - v[0]) / max(v[0], 1e-9)
lines = [f"# Long-run memory: {envs} environments, {batches * 250} control steps, mujoco physics, CPU backend\n",
         f"Made by `bash scripts/longrun-memory.sh` on this project's 2-core development machine (no GPU), {datetime.datetime.now(datetime.timezone.utc).date()}; samples every second in `{out.split('/')[-1]}.csv`; {total:.0f} s.\n",
         "| process | RSS after the first 10% (MiB) | largest after it (MiB) | growth |", "|---|---:|---:|---:|"]
for key, name in [("host_mib", "triage (host)"), ("worker_mib", "python worker")]:
    a, m, g = growth(key)
    lines.append(f"| {name} | {a:.1f} | {m:.1f} | {g:+.2f}% |")
open(out + ".md", "w").write("\n".join(lines) + "\n")
print("\n".join(lines))
PY
