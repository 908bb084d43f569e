#!/usr/bin/env bash
# Makes (or goes on making) pairlab's own Humanoid-v5 expert with SAC (SB3's MuJoCo defaults),
# in as many sittings as it takes: the run writes a resume state every CHECKPOINT_EVERY steps,
# and this script passes --resume whenever OUT_DIR already has one, so a stopped or killed run
# continues bit-identically to one that never stopped. Logs are appended to OUT_DIR.log.
# usage: bash scripts/humanoid_expert.sh OUT_DIR          (runs in the foreground)
#   STEPS=3000000            total env steps
#   CHECKPOINT_EVERY=25000   resume-state cadence (each save writes the filled replay buffer,
#                            up to 2.9 GB for Humanoid at 1M transitions)
#   SEED=0
#   NICE=15                  niceness (the machine is shared)
#   PAIRLAB=path/to/pairlab  the binary (default ./target/release/pairlab)
#   CARRY=assets/humanoid-sac-carry   where an OUT_DIR without a resume state starts from, if it
#                            exists: the run carried over from an earlier machine
#                            (scripts/humanoid_carry.sh), its buffer as the actions that
#                            rebuild it (an older carry without them refills the buffer first)
#   REFILL=50000             steps the carried policy acts to refill a carry without its buffer
# In the background: nohup setsid bash scripts/humanoid_expert.sh /work/humanoid-sac >/dev/null 2>&1 &
# Afterwards: pairlab eval --checkpoint OUT_DIR --episodes 100 --json
set -euo pipefail
cd "$(dirname "$0")/.."
out=${1:?usage: bash scripts/humanoid_expert.sh OUT_DIR}
P=${PAIRLAB:-./target/release/pairlab}
[ -x "$P" ] || cargo build --release --bin pairlab
resume=()
carry=${CARRY:-assets/humanoid-sac-carry}
if [ -f "$out/resume/state.json" ] || [ -f "$out/resume.old/state.json" ]; then
  resume=(--resume)
  echo "resuming $out" >&2
elif [ -f "$carry/state.json" ]; then
  rm -rf "$out/resume.tmp" && mkdir -p "$out/resume.tmp"
  for f in state.json nets.safetensors replay.json replay.bin head.bin; do
    [ ! -f "$carry/$f" ] || cp "$carry/$f" "$out/resume.tmp/"
  done
  mv "$out/resume.tmp" "$out/resume"
  if [ -f "$carry/replay.json" ]; then
    resume=(--resume)
    echo "going on from the carried state in $carry (its buffer rebuilt from its actions)" >&2
  else
    resume=(--resume --refill "${REFILL:-50000}")
    echo "going on from the carried state in $carry (without its buffer: refilled first)" >&2
  fi
fi
# With the kernel's autogroups (sched_autogroup_enabled), niceness only ranks processes within
# one session: a run in a session of its own (setsid) would still take half the machine from a
# build. So a run that leads its own session sets its session's autogroup niceness too.
if [ -w /proc/self/autogroup ] && [ "$(ps -o sid= -p $$ | tr -d ' ')" = "$$" ]; then
  echo "${NICE:-15}" >/proc/self/autogroup 2>/dev/null || true
fi
exec nice -n "${NICE:-15}" "$P" train sac --env Humanoid-v5 --out "$out" \
  --steps "${STEPS:-3000000}" --checkpoint-every "${CHECKPOINT_EVERY:-25000}" \
  --seed "${SEED:-0}" --eval-episodes 100 "${resume[@]}" >>"$out.log" 2>&1
