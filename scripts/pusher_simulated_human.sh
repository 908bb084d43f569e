#!/usr/bin/env bash
# DPO on simulated human labels for Pusher-v5 (another env with ENV_ID and BASE_POLICY: see
# scripts/humanoid_simulated_human.sh), through the real labeling server:
#   PAIRS pairs from assets/pusher-bc (T = 1.25, seed 20000; PAIR_KIND visible, the default:
#   `rollout --visible` branch pairs shown with `pairs add --branch-clip`, the window and a tail;
#   PAIR_KIND=branch: `rollout --group 2`'s one-step branch pairs, shown whole unless SEGMENT;
#   PAIR_ARGS=--whole-episode with PAIR_KIND=branch for the paper's) -> a fresh project (rendered) ->
#   `pairlab serve` on a free loopback port -> LABELERS simulated labelers
#   (scripts/simulate_labelers.py: invite, /label, /label/queue, /label/answer) -> the export
#   (OUT/human-sim-prefs.jsonl) -> a train_dpo job on the human labels (job API) -> its result.
# usage: bash scripts/pusher_simulated_human.sh OUT [PAIRS]     (PAIRS default 200)
# env: ENV_ID (Pusher-v5), BASE_POLICY (assets/pusher-bc), TEMPERATURE (1.25), PAIR_SEED (20000),
#      PAIRS_FORMAT (jsonl; parquet for Humanoid's long episodes), SEGMENT (steps per clip;
#      empty: whole episodes; a branch pair's clip starts at its branch), SIZE (160),
#      PAIRLAB (binary), LABELERS (3), SIM_FIRST (1: the first is sim-1; a REUSE run after
#      labelers were made needs new names), SIM_SEED (0), TEACHER (person: B-Pref's teacher
#      preset, simulate_labelers.py --teacher), TEACHER_ARGS (more teacher flags, e.g.
#      "--beta 2 --equal 0"), AGREEMENT, LAPSE, LEFT_BIAS (the preset's unless set), SERVE_SEED (0: the server's side draws), DPO_EPOCHS (10),
#      EVAL_EPISODES (200), FINAL_EVAL_EPISODES (1000), JOB_TIMEOUT (s, 7200),
#      ADD_ARGS (more `pairs add` flags, e.g. "--only-terminated --max-pairs 300"),
#      DPO_PARAMS (a JSON object of more train_dpo parameters, e.g. '{"variant": "ref"}';
#      they win over the ones above)
# Docs: docs/results.md, "Simulated human labelers (how the row is made)".
set -euo pipefail
[ $# -ge 1 ] || { echo "usage: $0 OUT [PAIRS]" >&2; exit 2; }
OUT=$1
PAIRS=${2:-200}
P=${PAIRLAB:-./target/release/pairlab}
LABELERS=${LABELERS:-3}
HERE=$(cd "$(dirname "$0")" && pwd)
ROOT=$(cd "$HERE/.." && pwd)
BASE_POLICY=$(cd "$ROOT" && realpath "${BASE_POLICY:-assets/pusher-bc}")
ENV_ID=${ENV_ID:-Pusher-v5}
PAIRS_FILE="$OUT/pairs.${PAIRS_FORMAT:-jsonl}"

[ -x "$P" ] || { echo "error: $P not found (make build first, or set PAIRLAB)" >&2; exit 1; }
# REUSE=1 keeps a project whose pairs were already added (pairs add is one transaction, so a
# project with its batch is whole) and goes on with the server and the labelers.
if [ -e "$OUT/data" ] && [ -z "${REUSE:-}" ]; then
  echo "error: $OUT/data exists; give a fresh OUT (the simulated labelers need a new project), or REUSE=1 to label its pairs" >&2
  exit 1
fi
mkdir -p "$OUT"
t0=$(date +%s)
say() { echo "[$(( $(date +%s) - t0 )) s] $*"; }

if [ -n "${REUSE:-}" ] && [ -e "$OUT/data" ]; then
  say "reusing the project in $OUT/data"
else
if [ -e "$PAIRS_FILE" ]; then
  say "reusing the pairs in $PAIRS_FILE (written whole by an earlier run)"
else
say "rollout: $PAIRS pairs of $ENV_ID from $BASE_POLICY"
kind=()
[ "${PAIR_KIND:-visible}" = visible ] && kind=(--visible)
"$P" rollout --env "$ENV_ID" --policy "$BASE_POLICY" --group 2 --episodes $((2 * PAIRS)) \
  --temperature "${TEMPERATURE:-1.25}" --seed "${PAIR_SEED:-20000}" "${kind[@]}" ${PAIR_ARGS:-} --out "$PAIRS_FILE"
fi

# A small render if this pairlab's `pairs add` can do it (rendering is most of the set-up time).
size=()
if "$P" pairs add --help | grep -q -- '--width'; then
  size=(--width "${SIZE:-160}" --height "${SIZE:-160}")
fi
if [ -n "${SEGMENT:-}" ]; then
  size+=(--segment "$SEGMENT")
elif [ "${PAIR_KIND:-visible}" = visible ]; then
  size+=(--branch-clip)
fi
# shellcheck disable=SC2206
size+=(${ADD_ARGS:-})
say "pairs add ${size[*]:-(default size)} --threads 1"
"$P" pairs add --data "$OUT/data" --trajectories "$PAIRS_FILE" --threads 1 "${size[@]}"
fi

# An admin token for this run only; curl reads it from a private config file, not argv.
umask 077
python3 -c 'import secrets; print(secrets.token_hex(32))' > "$OUT/admin-token"
TOKEN=$(cat "$OUT/admin-token")
printf 'header = "Authorization: Bearer %s"\nnoproxy = "*"\nsilent\nshow-error\n' "$TOKEN" > "$OUT/curl.cfg"
umask 022
api() { curl -K "$OUT/curl.cfg" --fail-with-body "$@"; }

say "serve on 127.0.0.1 (a free port)"
# The files exist before the server starts, so reading them cannot race its start.
: > "$OUT/serve.out"
: > "$OUT/serve.log"
PAIRLAB_ADMIN_TOKEN=$TOKEN "$P" serve --data "$OUT/data" --bind 127.0.0.1:0 \
  --seed "${SERVE_SEED:-0}" > "$OUT/serve.out" 2> "$OUT/serve.log" &
SERVER=$!
stop_server() {
  if kill -0 "$SERVER" 2>/dev/null; then
    kill -TERM "$SERVER"
    wait "$SERVER" || true
  fi
}
trap stop_server EXIT
BASE=
for _ in $(seq 600); do
  BASE=$(sed -n 's/^listening on //p' "$OUT/serve.out" | head -1)
  [ -n "$BASE" ] && break
  kill -0 "$SERVER" 2>/dev/null || { echo "error: the server exited:" >&2; cat "$OUT/serve.log" >&2; exit 1; }
  sleep 0.1
done
[ -n "$BASE" ] || { echo "error: the server did not start listening" >&2; exit 1; }
case "$BASE" in http://127.0.0.1:*) ;; *) echo "error: unexpected address $BASE" >&2; exit 1 ;; esac
say "server at $BASE"

say "simulated labelers: $LABELERS"
teacher=(--teacher "${TEACHER:-person}")
[ -z "${AGREEMENT:-}" ] || teacher+=(--agreement "$AGREEMENT")
[ -z "${LAPSE:-}" ] || teacher+=(--lapse "$LAPSE")
[ -z "${LEFT_BIAS:-}" ] || teacher+=(--left-bias "$LEFT_BIAS")
# shellcheck disable=SC2206
teacher+=(${TEACHER_ARGS:-})
python3 "$HERE/simulate_labelers.py" --base "$BASE" --token-file "$OUT/admin-token" \
  --labelers "$LABELERS" --first "${SIM_FIRST:-1}" --seed "${SIM_SEED:-0}" "${teacher[@]}" \
  --summary "$OUT/sim-summary.json" > /dev/null
python3 - "$OUT/sim-summary.json" <<'EOF'
import json, sys
s = json.load(open(sys.argv[1]))
print(json.dumps({k: s[k] for k in ("labels_answered", "realized_agreement", "left_choice_rate",
                                     "teacher", "expected_agreement", "oracle_check")}))
EOF

api "$BASE/api/v1/export?format=pairlab&source=human" -o "$OUT/human-sim-prefs.jsonl"
api "$BASE/api/v1/stats" -o "$OUT/stats.json"
say "exported $(wc -l < "$OUT/human-sim-prefs.jsonl") human (simulated) preference records to $OUT/human-sim-prefs.jsonl"

# The DPO job's own defaults (the settings of docs/results.md), its final check paired with the
# base on the table's held-out seeds.
params=$(python3 -c '
import json, sys
params = {
    "base": sys.argv[1], "labels": "human", "epochs": int(sys.argv[2]),
    "eval_episodes": int(sys.argv[3]), "final_eval_episodes": int(sys.argv[4]),
    "final_eval_seed": 2000000, "seed": 0}
more = json.loads(sys.argv[5])
if not isinstance(more, dict):
    sys.exit("DPO_PARAMS must be a JSON object, got " + sys.argv[5])
params.update(more)
print(json.dumps({"kind": "train_dpo", "params": params}))
' "$BASE_POLICY" "${DPO_EPOCHS:-10}" "${EVAL_EPISODES:-200}" "${FINAL_EVAL_EPISODES:-1000}" \
  "${DPO_PARAMS:-"{}"}")
JOB=$(api -H 'Content-Type: application/json' -d "$params" "$BASE/api/v1/jobs" |
  python3 -c 'import json, sys; print(json.load(sys.stdin)["id"])')
say "train_dpo job $JOB launched"

deadline=$(( $(date +%s) + ${JOB_TIMEOUT:-7200} ))
last=
while :; do
  api "$BASE/api/v1/jobs/$JOB" -o "$OUT/job.json"
  line=$(python3 -c '
import json, sys
j = json.load(open(sys.argv[1]))["job"]
print(j["state"], j["stage"] or "-", "%.0f%%" % (100 * (j["progress"] or 0)))
' "$OUT/job.json")
  [ "$line" != "$last" ] && say "job $JOB: $line"
  last=$line
  case "$line" in queued*|running*) ;; *) break ;; esac
  if [ "$(date +%s)" -ge "$deadline" ]; then
    echo "error: job $JOB still not done after ${JOB_TIMEOUT:-7200} s; cancelling" >&2
    api -X POST "$BASE/api/v1/jobs/$JOB/cancel" > /dev/null || true
    exit 1
  fi
  sleep 2
done
api "$BASE/api/v1/results" -o "$OUT/results.json"
python3 - "$OUT/job.json" "$OUT/results.json" "$JOB" <<'EOF'
import json, sys
job = json.load(open(sys.argv[1]))["job"]
res = json.load(open(sys.argv[2]))
jid = int(sys.argv[3])
print(json.dumps({"job": jid, "state": job["state"], "error": job["error"],
                  "summary": (job["metrics"] or {}).get("summary")}))
for r in res["evaluations"]:
    if r["job_id"] == jid:
        print(json.dumps({k: r[k] for k in ("name", "episodes", "mean_return", "ci95",
                                             "base_mean_return", "base_ci95", "change",
                                             "paired")}))
print(json.dumps({"human_vs_synthetic": res["human_vs_synthetic"]}))
if job["state"] != "succeeded":
    sys.exit(1)
EOF
stop_server
trap - EXIT
say "done; server stopped"
