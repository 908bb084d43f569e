#!/usr/bin/env bash
# Keeps a SAC run's newest resume state in the repository, so the run outlives the machine (a
# run's directory, with its replay buffer of up to 2.9 GB, does not): `pairlab train sac-carry`
# writes CARRY, whole or not at all, as state.json and nets.safetensors (~7 MB for Humanoid) with
# the replay buffer as the actions that rebuild it from each episode's reset seed (replay.bin,
# 68 bytes per Humanoid transition: ~34 MB at 500k, 68 MB at most), checked here by replaying
# every episode bit for bit. scripts/humanoid_expert.sh starts from CARRY when its OUT_DIR has
# no resume state: `train sac --resume` rebuilds the buffer and, where the new machine replays
# the episodes bit for bit, goes on exactly as the run would have (docs/api.md, "A carried
# state").
# usage: bash scripts/humanoid_carry.sh RUN [CARRY]   (CARRY default: assets/humanoid-sac-carry)
#   PAIRLAB=path/to/pairlab (default ./target/release/pairlab)
# Commit CARRY afterwards. Take it while the run is stopped (kill -STOP): a save that lands
# during the carry is refused below.
set -euo pipefail
cd "$(dirname "$0")/.."
run=${1:?usage: bash scripts/humanoid_carry.sh RUN [CARRY]}
carry=${2:-assets/humanoid-sac-carry}
P=${PAIRLAB:-./target/release/pairlab}
src="$run/resume"
[ -f "$src/state.json" ] || src="$run/resume.old"
[ -f "$src/state.json" ] || { echo "$run: no resume state (resume/state.json)" >&2; exit 1; }
before=$(stat -c %i "$src")
summary=$("$P" train sac-carry --run "$run" --out "$carry")
[ "$(stat -c %i "$src" 2>/dev/null)" = "$before" ] || {
  echo "$run: a save landed during the carry; stop the run (kill -STOP) and run again" >&2
  exit 1
}
steps=$(python3 -c 'import json,sys; print(json.loads(sys.argv[1])["steps"])' "$summary")
cat >"$carry/README.md" <<EOT
A carried SAC resume state (scripts/humanoid_carry.sh): the run in \`$run\` at step $steps,
its replay buffer as the actions that rebuild it ($summary).
\`scripts/humanoid_expert.sh OUT_DIR\` goes on from it when OUT_DIR has no resume state of its
own (docs/api.md, "A carried state").
EOT
echo "carried step $steps of $run into $carry ($(du -sh "$carry" | cut -f1)); commit it"
