# Sourced by the resumable pipeline scripts (humanoid_pipeline.sh, humanoid_failure_dpo.sh);
# they set `out`, the run's directory, first.
stage() { # NAME OUTPUT COMMAND...: runs COMMAND unless OUTPUT exists; times it into OUT/times.txt
  local name=$1 target=$2
  shift 2
  if [ -e "$target" ]; then echo "$name: $target exists, skipped" >&2; return; fi
  echo "$name ..." >&2
  local t0=$SECONDS
  "$@"
  echo "$name $((SECONDS - t0)) s" >>"$out/times.txt"
}
write() { # FILE COMMAND...: stdout of COMMAND into FILE, whole or not at all
  local f=$1
  shift
  "$@" >"$f.tmp" && mv "$f.tmp" "$f"
}
