#!/usr/bin/env bash
# The paper's pipeline on Pusher-v5, end to end with pairlab's own parts:
#   PPO expert -> expert demonstrations -> BC base policy -> pairs from the base policy at
#   temperature 1.25 -> synthetic labels -> DPO (3 variants) -> evaluation of everything.
# usage: bash scripts/pusher_pipeline.sh [OUT_DIR]   (about 10 minutes on 2 cores)
set -euo pipefail
out=${1:-out/pusher-pipeline}
P=./target/release/pairlab
mkdir -p "$out"
[ -x "$P" ] || cargo build --release
$P train ppo --env Pusher-v5 --steps 1000000 --n-envs 4 --seed 0 --out "$out/ppo" 2>"$out/ppo.log"
$P rollout --env Pusher-v5 --policy "$out/ppo" --deterministic --episodes 200 --seed 10000 --out "$out/demos.jsonl"
$P train bc --data "$out/demos.jsonl" --out "$out/bc" --epochs 20 --batch 64 --lr 3e-3 --seed 0 2>"$out/bc.log"
$P rollout --env Pusher-v5 --policy "$out/bc" --temperature 1.25 --group 2 --episodes 2000 --seed 20000 --out "$out/pairs.jsonl"
$P label synthetic --trajectories "$out/pairs.jsonl" --out "$out/prefs.jsonl"
for v in ref-free ref regularized; do
  $P train dpo --prefs "$out/prefs.jsonl" --base "$out/bc" --out "$out/dpo-$v" --variant "$v" \
    --beta 0.3 --lr 5e-6 --epochs 10 --batch 1 --eval-episodes 20 --seed 0 2>"$out/dpo-$v.log"
done
for c in ppo bc dpo-ref-free dpo-ref dpo-regularized; do
  $P eval --checkpoint "$out/$c" --episodes 100 --seed 0 --json > "$out/eval-$c.json"
  cat "$out/eval-$c.json"
done
