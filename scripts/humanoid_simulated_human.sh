#!/usr/bin/env bash
# The simulated-human row for Humanoid-v5 (scripts/pusher_simulated_human.sh with Humanoid's
# settings): branch pairs from the GRU base at the paper's temperature 0.33, shown as clips of
# SEGMENT steps that start at each pair's branch (a whole Humanoid episode is 1,000 frames to
# render and 15 s to watch; a clip of 60 steps is 0.9 s of the motion the one changed action
# started), rendered at 160x160, labeled by simulated labelers through the real server, then a
# train_dpo job on those labels, paired against the base on the held-out seeds 2,000,000...
# usage: bash scripts/humanoid_simulated_human.sh OUT [PAIRS]     (PAIRS default 200)
# env: BASE_POLICY (assets/humanoid-bc), SEGMENT (60), DPO_EPOCHS (4), EVAL_EPISODES (200),
#      FINAL_EVAL_EPISODES (500), and the rest of pusher_simulated_human.sh's.
set -euo pipefail
here=$(cd "$(dirname "$0")" && pwd)
ENV_ID=Humanoid-v5 BASE_POLICY=${BASE_POLICY:-assets/humanoid-bc} TEMPERATURE=${TEMPERATURE:-0.33} \
  PAIRS_FORMAT=parquet SEGMENT=${SEGMENT:-60} DPO_EPOCHS=${DPO_EPOCHS:-4} \
  EVAL_EPISODES=${EVAL_EPISODES:-200} FINAL_EVAL_EPISODES=${FINAL_EVAL_EPISODES:-500} \
  exec bash "$here/pusher_simulated_human.sh" "$@"
