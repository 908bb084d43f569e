#!/usr/bin/env bash
# Picks the Humanoid expert out of a SAC run: evaluates every snapshot the run kept
# (RUN/snapshots/STEPS, one per checkpoint) that has no evaluation yet, deterministically over
# EPISODES episodes from seed SELECT_SEED (the selection seeds), writes each result beside the
# snapshot as eval-EPISODES-from-SEED.json, prints the table, and when the best snapshot beats what ASSET holds
# (by the same evaluation: ASSET/eval.json) copies it there with its evaluation. A second evaluation on REPORT_SEED
# (held out from the selection) is what docs/results.md reports: ASSET/eval-report.json.
# usage: bash scripts/humanoid_best.sh RUN [ASSET]      (ASSET default: assets/humanoid-expert)
#   EPISODES=100  SELECT_SEED=0  REPORT_SEED=2000000  MIN_STEPS=100000  THREADS=2
#   PAIRLAB=path/to/pairlab (default ./target/release/pairlab)
# Commit ASSET afterwards (a few hundred KB): a run's directory does not survive a new machine.
set -euo pipefail
cd "$(dirname "$0")/.."
run=${1:?usage: bash scripts/humanoid_best.sh RUN [ASSET]}
asset=${2:-assets/humanoid-expert}
P=${PAIRLAB:-./target/release/pairlab}
n=${EPISODES:-100}
sel=${SELECT_SEED:-0}
rep=${REPORT_SEED:-2000000}
min=${MIN_STEPS:-100000}
threads=${THREADS:-2}
[ -d "$run/snapshots" ] || { echo "$run/snapshots: no snapshots (is $run a train sac --out?)" >&2; exit 1; }
evaluate() { # DIR SEED OUT
  "$P" eval --checkpoint "$1" --episodes "$n" --seed "$2" --threads "$threads" --json >"$3.tmp"
  mv "$3.tmp" "$3"
}
row() {
  python3 - "$1" <<'EOF'
import json, sys
e = json.load(open(sys.argv[1]))
print("%9.1f ± %6.1f  length %6.1f  at the limit %5.1f%%"
      % (e["mean_return"], e["ci95"], e["mean_length"], 100 * e["time_limit_share"]))
EOF
}
mean() { python3 -c 'import json,sys; print(json.load(open(sys.argv[1]))["mean_return"])' "$1"; }
best="" best_mean=""
for d in "$run"/snapshots/[0-9]*; do
  steps=$((10#$(basename "$d")))
  [ "$steps" -ge "$min" ] || continue
  f="$d/eval-${n}-from-${sel}.json" # cached per episode count and seed
  [ -f "$f" ] || evaluate "$d" "$sel" "$f"
  m=$(mean "$f")
  printf '%9d  %s\n' "$steps" "$(row "$f")"
  if [ -z "$best" ] || python3 -c 'import sys; sys.exit(0 if float(sys.argv[1]) > float(sys.argv[2]) else 1)' "$m" "$best_mean"; then
    best=$d best_mean=$m
  fi
done
[ -n "$best" ] || { echo "no snapshot of at least $min steps yet" >&2; exit 0; }
echo "best: $best ($best_mean over $n episodes from seed $sel)"
if [ -f "$asset/eval.json" ]; then
  held=$(mean "$asset/eval.json")
  if ! python3 -c 'import sys; sys.exit(0 if float(sys.argv[1]) > float(sys.argv[2]) else 1)' "$best_mean" "$held"; then
    echo "$asset holds $held: kept"
    exit 0
  fi
fi
tmp="$asset.tmp"
rm -rf "$tmp" && mkdir -p "$tmp"
cp "$best/config.json" "$best/model.safetensors" "$tmp/"
cp "$best/eval-${n}-from-${sel}.json" "$tmp/eval.json"
evaluate "$tmp" "$rep" "$tmp/eval-report.json"
python3 - "$best" "$tmp/source.json" <<'EOF'
import json, sys, os
json.dump({"snapshot": os.path.abspath(sys.argv[1]), "steps": int(os.path.basename(sys.argv[1]))},
          open(sys.argv[2], "w"))
EOF
rm -rf "$asset.old"
[ -d "$asset" ] && mv "$asset" "$asset.old"
mv "$tmp" "$asset" && rm -rf "$asset.old"
echo "$asset <- $best (report: $(mean "$asset/eval-report.json") over $n episodes from seed $rep)"
