#!/usr/bin/env bash
# Rebuilds the demo's base policy (assets/pusher-bc/) with pairlab's own pipeline:
#   PPO expert (1M steps) -> 200 deterministic expert episodes -> BC (the paper's Pusher settings),
# evaluates the expert and the BC policy (deterministic, and sampled at T=1.25), then copies the
# BC checkpoint (config.json + model.safetensors) into assets/pusher-bc/.
# usage: bash scripts/make_demo_policy.sh OUT_DIR      (about 3 minutes on 2 cores, nearly all PPO)
#   PAIRLAB=path/to/pairlab   the binary to use (default ./target/release/pairlab)
#   ASSETS=dir                where the checkpoint goes (default assets/pusher-bc; empty: no copy)
set -euo pipefail
cd "$(dirname "$0")/.."
out=${1:?usage: bash scripts/make_demo_policy.sh OUT_DIR}
P=${PAIRLAB:-./target/release/pairlab}
assets=${ASSETS-assets/pusher-bc}
[ -x "$P" ] || cargo build --release --bin pairlab
mkdir -p "$out"

$P train ppo --env Pusher-v5 --steps 1000000 --n-envs 4 --seed 0 --out "$out/ppo" 2>"$out/ppo.log"
$P eval --checkpoint "$out/ppo" --episodes 100 --seed 0 --json >"$out/eval-ppo.json"
$P rollout --env Pusher-v5 --policy "$out/ppo" --deterministic --episodes 200 --seed 10000 \
  --out "$out/demos.jsonl"
$P train bc --data "$out/demos.jsonl" --out "$out/bc" --epochs 20 --batch 64 --lr 3e-3 --seed 0 \
  2>"$out/bc.log"
$P eval --checkpoint "$out/bc" --episodes 100 --seed 0 --json >"$out/eval-bc.json"
$P eval --checkpoint "$out/bc" --episodes 100 --seed 0 --json --sampled --temperature 1.25 \
  >"$out/eval-bc-sampled.json"

for e in ppo bc bc-sampled; do
  printf '%-11s ' "$e"
  cat "$out/eval-$e.json"
  echo
done

if [ -n "$assets" ]; then
  mkdir -p "$assets"
  cp "$out/bc/config.json" "$out/bc/model.safetensors" "$assets/"
  chmod 644 "$assets/config.json" "$assets/model.safetensors"
  du -b "$assets"/*
fi
