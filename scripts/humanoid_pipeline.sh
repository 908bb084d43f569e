#!/usr/bin/env bash
# The paper's Humanoid-v5 column with pairlab's own parts: expert demonstrations -> a Gaussian
# GRU BC base (burn-in windows, so a window starts from a hidden state like a rollout's) ->
# preference pairs from the base at temperature 0.33 -> synthetic labels -> DPO (3 variants) ->
# the base and every DPO policy against the base on the same held-out seeds (paired).
# usage: bash scripts/humanoid_pipeline.sh [OUT_DIR]
#   EXPERT=assets/humanoid-expert   the expert (scripts/humanoid_expert.sh, humanoid_best.sh)
#   DEMOS=1200       expert episodes (the paper: 1,197 from Minari)
#   DEMO_FLAGS=--deterministic      how the expert acts in its demonstrations
#   BC_EPOCHS=5      (the paper: 5, lr 1e-3, batch 64, windows of 32)
#   PAIRS=4500       preference pairs (the paper: 4,500)
#   PAIR_FLAGS=      extra rollout flags for the pairs (e.g. --whole-episode, the paper's;
#                    --branch 20 --branch-before-end 60: windows just before the base falls);
#                    the default one-step branch pairs branch inside the deterministic episode
#                    (a start past a fall is drawn again), so none is a tie of two copies
#   TEMPERATURE=0.33 the pairs' action-noise scale (the paper's for Humanoid)
#   DPO_FLAGS=       extra train dpo flags; EVAL_EPISODES=500 (seeds 2000000..: a Humanoid
#                    return spreads so that 100 paired episodes give a CI of about ±320)
#   VARIANTS="ref-free ref regularized"
#   PAIRLAB=path/to/pairlab (default ./target/release/pairlab)
# Trajectories are Parquet (about 2.3 KB per Humanoid step; JSON lines would take 7 KB).
# Each stage is skipped when its output exists, so a stopped run goes on where it was.
set -euo pipefail
cd "$(dirname "$0")/.."
out=${1:-out/humanoid-pipeline}
P=${PAIRLAB:-./target/release/pairlab}
expert=${EXPERT:-assets/humanoid-expert}
demos=${DEMOS:-1200}
pairs=${PAIRS:-4500}
episodes=${EVAL_EPISODES:-500}
[ -x "$P" ] || cargo build --release --bin pairlab
[ -f "$expert/config.json" ] || { echo "$expert: no expert checkpoint (see scripts/humanoid_expert.sh)" >&2; exit 1; }
mkdir -p "$out"
# shellcheck source=scripts/stages.sh
. scripts/stages.sh
stage demos "$out/demos.parquet" \
  $P rollout --env Humanoid-v5 --policy "$expert" ${DEMO_FLAGS---deterministic} \
  --episodes "$demos" --seed 10000 --out "$out/demos.parquet"
stage bc "$out/bc/config.json" \
  $P train bc --data "$out/demos.parquet" --out "$out/bc" --arch gru --epochs "${BC_EPOCHS:-5}" \
  --lr 1e-3 --batch 64 --window 32 --burn-in 32 --seed 0
stage pairs "$out/pairs.parquet" \
  $P rollout --env Humanoid-v5 --policy "$out/bc" --temperature "${TEMPERATURE:-0.33}" --group 2 \
  --episodes $((2 * pairs)) --seed 100000 ${PAIR_FLAGS:-} --out "$out/pairs.parquet"
stage labels "$out/prefs.jsonl" \
  $P label synthetic --trajectories "$out/pairs.parquet" --out "$out/prefs.jsonl"
for v in ${VARIANTS:-ref-free ref regularized}; do
  # shellcheck disable=SC2086
  stage "dpo-$v" "$out/dpo-$v/config.json" \
    write "$out/dpo-$v.json" $P train dpo --prefs "$out/prefs.jsonl" --base "$out/bc" \
    --out "$out/dpo-$v" --variant "$v" --seed 0 ${DPO_FLAGS:-}
done
stage eval-expert "$out/eval-expert.json" \
  write "$out/eval-expert.json" $P eval --checkpoint "$expert" --against "$out/bc" \
  --episodes "$episodes" --seed 2000000 --json
for v in ${VARIANTS:-ref-free ref regularized}; do
  stage "eval-dpo-$v" "$out/eval-dpo-$v.json" \
    write "$out/eval-dpo-$v.json" $P eval --checkpoint "$out/dpo-$v" --against "$out/bc" \
    --episodes "$episodes" --seed 2000000 --json
done
python3 - "$out" <<'EOF'
import json, os, sys
out = sys.argv[1]
def load(f):
    with open(os.path.join(out, f)) as h:
        return json.load(h)
e = load("eval-expert.json")
b = e["against"]
print(f"{'policy':<22} {'mean return':>12} {'95% CI':>8} {'paired diff vs BC':>20} {'change':>8}")
print(f"{'expert':<22} {e['mean_return']:12.1f} {e['ci95']:8.1f} {e['paired']['mean_diff']:+12.1f} ± {e['paired']['ci95']:5.1f} {e['paired']['change_pct']:+7.1f}%")
print(f"{'BC base (GRU)':<22} {b['mean_return']:12.1f} {b['ci95']:8.1f}")
for f in sorted(os.listdir(out)):
    if f.startswith("eval-dpo-") and f.endswith(".json"):
        d = load(f)
        p = d["paired"]
        print(f"{f[5:-5]:<22} {d['mean_return']:12.1f} {d['ci95']:8.1f} {p['mean_diff']:+12.1f} ± {p['ci95']:5.1f} {p['change_pct']:+7.1f}%")
EOF
