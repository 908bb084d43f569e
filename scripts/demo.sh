#!/usr/bin/env bash
# The one-command demo (`make demo` runs it after set-up and the release build): a labeling
# project for Pusher-v5 with pairs from the shipped BC base policy (assets/pusher-bc, made by
# scripts/make_demo_policy.sh), rendered, a labeler invite and an admin token; then the server.
#   DEMO_DIR (default out/demo), BIND (default 127.0.0.1:8080), PAIRS (default 20)
# A second run reuses the project (labels kept); delete DEMO_DIR to start over.
set -euo pipefail
P=${PAIRLAB:-./target/release/pairlab}
D=${DEMO_DIR:-out/demo}
BIND=${BIND:-127.0.0.1:8080}
PAIRS=${PAIRS:-20}
mkdir -p "$D"
t0=$(date +%s)
if [ ! -f "$D/data/pairlab.sqlite" ]; then
  # Pairs a person can judge (docs/results.md, "Pairs a person can judge"): the twins share
  # their start and all but a 10-step window of noise, and each pair is shown as that window
  # and the 20 steps after it, so the clips differ where the noise did. (Whole-episode pairs
  # gave DPO nothing measurable; the one-step branch pairs `rollout --group 2` makes by
  # default differ by one action, which no person sees: they are for synthetic labels.)
  "$P" rollout --env Pusher-v5 --policy assets/pusher-bc --temperature 1.25 --group 2 --visible \
    --episodes $((2 * PAIRS)) --seed 1 --out "$D/pairs.jsonl"
  "$P" pairs add --data "$D/data" --trajectories "$D/pairs.jsonl" --branch-clip
  "$P" labeler add --data "$D/data" demo --base-url "http://$BIND" | tee "$D/invite.txt"
  "$P" token add --data "$D/data" --name demo-admin --role admin > "$D/admin-token"
  chmod 600 "$D/admin-token"
  echo "project ready in $(( $(date +%s) - t0 )) s"
fi
echo
echo "  Label:  $(sed -E 's/^labeler [0-9]+ \(demo\): //' "$D/invite.txt")"
echo "  Admin:  http://$BIND/admin   token: $(cat "$D/admin-token")"
echo "  Base policy for DPO jobs: $(pwd)/assets/pusher-bc"
echo
exec "$P" serve --data "$D/data" --bind "$BIND"
