#!/usr/bin/env bash
# On-policy DPO rounds with synthetic labels: each round rolls out fresh pairs from the current
# policy (`rollout --group 2`'s defaults: one-step branch pairs at T=1.25), labels them by
# return, fine-tunes the current policy on them with `train dpo`'s defaults (the KL anchor
# then holds each round near the policy it starts from), and checks the result against the
# original base on held-out seeds (paired, the same seeds for both).
#
# usage: bash scripts/dpo_rounds.sh BASE OUT [ROUNDS=4] [PAIRS=4500] [EPOCHS=5]
#   PAIRLAB=path/to/pairlab   the binary (default ./target/release/pairlab)
#   FINAL=1000                final paired evaluation episodes (seeds 2,000,000..)
# Output: OUT/rN/{pairs.jsonl,prefs.jsonl,dpo/,eval.json}, and one line per round on stdout:
#   round, label budget so far, the round's kept epoch, the paired difference against BASE.
set -euo pipefail
cd "$(dirname "$0")/.."
base=${1:?usage: dpo_rounds.sh BASE OUT [ROUNDS] [PAIRS] [EPOCHS]}
out=${2:?usage: dpo_rounds.sh BASE OUT [ROUNDS] [PAIRS] [EPOCHS]}
rounds=${3:-4}
pairs=${4:-4500}
epochs=${5:-5}
P=${PAIRLAB:-./target/release/pairlab}
final=${FINAL:-1000}
mkdir -p "$out"
cur=$base
for r in $(seq 1 "$rounds"); do
  d=$out/r$r
  mkdir -p "$d"
  t0=$(date +%s)
  # Fresh start states every round (seeds 300,000 + ...), apart from selection and final seeds.
  "$P" rollout --env Pusher-v5 --policy "$cur" --group 2 --episodes $((2 * pairs)) \
    --temperature 1.25 --seed $((300000 + (r - 1) * pairs)) --out "$d/pairs.jsonl" >"$d/rollout.log"
  "$P" label synthetic --trajectories "$d/pairs.jsonl" --out "$d/prefs.jsonl" >/dev/null
  # Selection seeds move every round too, so no round chooses on seeds an earlier one chose on.
  "$P" train dpo --prefs "$d/prefs.jsonl" --base "$cur" --out "$d/dpo" --epochs "$epochs" \
    --eval-seed $((1000000 + (r - 1) * 1000)) >"$d/dpo.json" 2>"$d/dpo.log"
  "$P" eval --checkpoint "$d/dpo" --against "$base" --episodes "$final" --seed 2000000 --json \
    >"$d/eval.json"
  python3 - "$r" "$((r * pairs))" "$d" "$(( $(date +%s) - t0 ))" <<'PY'
import json, sys
r, budget, d, secs = sys.argv[1], sys.argv[2], sys.argv[3], sys.argv[4]
s = json.load(open(f"{d}/dpo.json"))
e = json.load(open(f"{d}/eval.json"))
p = e["paired"]
print(f"round {r}: {budget} labels, kept epoch {s['best_epoch']}, return {e['mean_return']:.3f} "
      f"vs base {e['against']['mean_return']:.3f}: {p['mean_diff']:+.3f} ± {p['ci95']:.3f} "
      f"({p['change_pct']:+.2f}%), wins {100 * p['win_rate']:.1f}% ({secs} s)", flush=True)
PY
  cur=$d/dpo
done
