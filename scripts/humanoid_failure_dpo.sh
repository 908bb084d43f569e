#!/usr/bin/env bash
# DPO on the Humanoid base's failures (docs/results.md, "Pairs at the base's failures"): branch
# pairs whose 20-step noise window lies in the last 60 steps before the deterministic base falls,
# synthetic labels, the pairs where a twin fell kept, DPO (ref variant), and the result against
# the base on the 500 held-out seeds 2,000,000.. (paired). Each stage is skipped when its output
# exists, so a stopped run goes on where it was.
# usage: bash scripts/humanoid_failure_dpo.sh [OUT_DIR]
#   BASE=assets/humanoid-bc  PAIRS=1200  TEMPERATURE=1.0  SEED=3000000 (pair starts)
#   DPO_FLAGS="--variant ref --batch 8 --lr 5e-5 --max-grad-norm 1.0 --epochs 4 --eval-episodes 150 --seed 0"
#   PAIRLAB=path/to/pairlab (default ./target/release/pairlab)
set -euo pipefail
cd "$(dirname "$0")/.."
out=${1:-out/humanoid-failure-dpo}
P=${PAIRLAB:-./target/release/pairlab}
base=${BASE:-assets/humanoid-bc}
py=.deps/venv/bin/python
[ -x "$P" ] || cargo build --release --bin pairlab
mkdir -p "$out"
# shellcheck source=scripts/stages.sh
. scripts/stages.sh
stage pairs "$out/pairs.parquet" \
  $P rollout --env Humanoid-v5 --policy "$base" --temperature "${TEMPERATURE:-1.0}" --group 2 \
  --episodes $((2 * ${PAIRS:-1200})) --seed "${SEED:-3000000}" --branch 20 --branch-before-end 60 \
  --out "$out/pairs.parquet"
stage labels "$out/prefs-all.jsonl" \
  $P label synthetic --trajectories "$out/pairs.parquet" --out "$out/prefs-all.jsonl"
stage keep "$out/prefs.jsonl" \
  write "$out/prefs.jsonl.kept" $py scripts/keep_failure_pairs.py "$out/pairs.parquet" \
  "$out/prefs-all.jsonl" "$out/prefs.jsonl"
# shellcheck disable=SC2086
stage dpo "$out/dpo/config.json" \
  write "$out/dpo.json" $P train dpo --prefs "$out/prefs.jsonl" --base "$base" --out "$out/dpo" \
  ${DPO_FLAGS:---variant ref --batch 8 --lr 5e-5 --max-grad-norm 1.0 --epochs 4 --eval-episodes 150 --seed 0}
stage eval "$out/eval.json" \
  write "$out/eval.json" $P eval --checkpoint "$out/dpo" --against "$base" \
  --episodes 500 --seed 2000000 --json
python3 - "$out/eval.json" <<'PY'
import json, sys
d = json.load(open(sys.argv[1]))
p, b = d["paired"], d["against"]
print(f"base {b['mean_return']:.1f} ± {b['ci95']:.1f}; DPO {d['mean_return']:.1f} ± {d['ci95']:.1f}; "
      f"paired {p['mean_diff']:+.1f} ± {p['ci95']:.1f} ({p['change_pct']:+.1f}%), seeds better {100 * p['win_rate']:.1f}%")
PY
