#!/usr/bin/env bash
# The paper's pipeline on Pusher-v5, end to end with pairlab's own parts and its defaults:
#   PPO expert -> expert demonstrations -> BC base policy -> pairs from the base policy at
#   temperature 1.25 (`rollout --group 2`'s one-step branch pairs) -> synthetic labels ->
#   DPO (3 variants, `train dpo`'s defaults otherwise) -> every policy against the BC base on
#   the same 500 held-out seeds (paired).
# usage: bash scripts/pusher_pipeline.sh [OUT_DIR]   (about 10 minutes on 2 cores)
# The full Table 1 (the paper's settings too, a weak base, rounds): scripts/pusher_table1.sh.
set -euo pipefail
out=${1:-out/pusher-pipeline}
P=./target/release/pairlab
mkdir -p "$out"
[ -x "$P" ] || cargo build --release
$P train ppo --env Pusher-v5 --steps 1000000 --n-envs 4 --seed 0 --out "$out/ppo" 2>"$out/ppo.log"
$P rollout --env Pusher-v5 --policy "$out/ppo" --deterministic --episodes 200 --seed 10000 --out "$out/demos.jsonl"
$P train bc --data "$out/demos.jsonl" --out "$out/bc" --epochs 20 --batch 64 --lr 3e-3 --seed 0 2>"$out/bc.log"
$P rollout --env Pusher-v5 --policy "$out/bc" --temperature 1.25 --group 2 --episodes 9000 --seed 100000 --out "$out/pairs.jsonl"
$P label synthetic --trajectories "$out/pairs.jsonl" --out "$out/prefs.jsonl"
for v in ref-free ref regularized; do
  $P train dpo --prefs "$out/prefs.jsonl" --base "$out/bc" --out "$out/dpo-$v" --variant "$v" \
    --seed 0 >"$out/dpo-$v.json" 2>"$out/dpo-$v.log"
done
for c in ppo dpo-ref-free dpo-ref dpo-regularized; do
  $P eval --checkpoint "$out/$c" --against "$out/bc" --episodes 500 --seed 2000000
done
