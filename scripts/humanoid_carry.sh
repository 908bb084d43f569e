#!/usr/bin/env bash
# Keeps a SAC run's newest resume state in the repository, without its replay buffer, so the
# run outlives the machine (a run's directory and its buffer, up to 2.9 GB, do not): copies
# RUN/resume/state.json and nets.safetensors (~7 MB for Humanoid) into CARRY, whole or not at
# all (a temporary directory, then a rename). scripts/humanoid_expert.sh starts from CARRY when
# its OUT_DIR has no resume state: a warm restart that refills the buffer with the current
# policy first (train sac --refill; docs/api.md, "A carried state").
# usage: bash scripts/humanoid_carry.sh RUN [CARRY]   (CARRY default: assets/humanoid-sac-carry)
# Commit CARRY afterwards. Take it while the run is stopped or between checkpoints: the resume
# state is renamed into place whole, so a copy never mixes two saves, but a save that lands
# during the copy is refused below.
set -euo pipefail
cd "$(dirname "$0")/.."
run=${1:?usage: bash scripts/humanoid_carry.sh RUN [CARRY]}
carry=${2:-assets/humanoid-sac-carry}
src="$run/resume"
[ -f "$src/state.json" ] || src="$run/resume.old"
[ -f "$src/state.json" ] || { echo "$run: no resume state (resume/state.json)" >&2; exit 1; }
tmp="$carry.tmp"
rm -rf "$tmp" && mkdir -p "$tmp"
before=$(stat -c %i "$src")
cp "$src/state.json" "$src/nets.safetensors" "$tmp/"
[ "$(stat -c %i "$src" 2>/dev/null)" = "$before" ] || { rm -rf "$tmp"; echo "$run: a save landed during the copy; run again" >&2; exit 1; }
steps=$(python3 -c 'import json,sys; print(json.load(open(sys.argv[1]))["steps"])' "$tmp/state.json")
cat >"$tmp/README.md" <<EOT
A carried SAC resume state (scripts/humanoid_carry.sh): the run in \`$run\` at step $steps,
without its replay buffer. \`scripts/humanoid_expert.sh OUT_DIR\` goes on from it when OUT_DIR
has no resume state of its own (train sac --resume --refill: docs/api.md, "A carried state").
EOT
rm -rf "$carry.old"
[ -d "$carry" ] && mv "$carry" "$carry.old"
mv "$tmp" "$carry"
rm -rf "$carry.old"
echo "carried step $steps of $run into $carry ($(du -sh "$carry" | cut -f1)); commit it"
