#!/usr/bin/env bash
# The simulated-human row for Humanoid-v5 (scripts/pusher_simulated_human.sh with Humanoid's
# settings): `rollout --visible` branch pairs from the GRU base at the paper's temperature 0.33
# (a 20-step window among the last 60 before the base falls), shown as clips of the window and
# 80 steps after it (`pairs add --branch-clip`: 1.5 s in which one twin falls or both stay up;
# a whole Humanoid episode is 1,000 frames to render and 15 s to watch; SEGMENT=60
# PAIR_KIND=branch: the earlier one-step pairs in 60-step clips), rendered at 160x160, labeled
# by simulated labelers (TEACHER, person by default) through the real server, then a
# train_dpo job on those labels, paired against the base on the held-out seeds 2,000,000...
# usage: bash scripts/humanoid_simulated_human.sh OUT [PAIRS]     (PAIRS default 200)
# env: BASE_POLICY (assets/humanoid-bc), SEGMENT (unset: the branch clip), DPO_EPOCHS (4), EVAL_EPISODES (200),
#      FINAL_EVAL_EPISODES (500), and the rest of pusher_simulated_human.sh's.
set -euo pipefail
here=$(cd "$(dirname "$0")" && pwd)
ENV_ID=Humanoid-v5 BASE_POLICY=${BASE_POLICY:-assets/humanoid-bc} TEMPERATURE=${TEMPERATURE:-0.33} \
  PAIRS_FORMAT=parquet SEGMENT=${SEGMENT:-} DPO_EPOCHS=${DPO_EPOCHS:-4} \
  EVAL_EPISODES=${EVAL_EPISODES:-200} FINAL_EVAL_EPISODES=${FINAL_EVAL_EPISODES:-500} \
  exec bash "$here/pusher_simulated_human.sh" "$@"
