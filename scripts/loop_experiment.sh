#!/usr/bin/env bash
# The loop (POST /api/v1/loops) measured end to end with SIMULATED labelers through the real
# server: a fresh data dir, `pairlab serve` on a free loopback port, a loop on Pusher-v5 from
# assets/pusher-bc, scripts/simulate_labelers.py --follow-loop labeling through the labeling
# page's own calls until the loop ends, then the final current policy paired against the base
# on held-out seeds no round used (5,000,000.. by default: not the DPO epochs' 1,000,000.., the
# promotion's 2,000,000.. nor the pairs' 3,000,000..).
#
# usage: bash scripts/loop_experiment.sh [NAME]      (NAME default pusher-$STRATEGY; OUT=$EXP/NAME)
# env:   EXP (/work/exp), STRATEGY (uncertainty | gap | random), ROUNDS (5), PER_ROUND (200),
#        PAIRS_PER_ROUND (empty: the loop's default, 1.2 x PER_ROUND), EVAL_EPISODES (200: the
#        promotion's paired evaluation), EVAL_SEED (2000000), MIN_GAIN (0), TEMPERATURE (1.25),
#        DPO (JSON of train_dpo's DPO fields; default: the job defaults that worked on Pusher,
#        docs/results.md: regularized, lambda 10, lr 1e-5, batch 64, beta 1, 10 epochs, 200
#        selection episodes, seed 0), LABELERS (5), PACE (1: each answer takes the labeler
#        its simulated decision time, simulate_labelers.py --pace), GATE (1: the labelers take
#        new pairs only while the loop's round is labeling and short of its labels, so the
#        label budget holds: simulate_labelers.py --only-while-labeling; 0: whatever the queue
#        gives, as long as the loop runs), CHECK_SECS (1), SIM_SEED (0), TEACHER (person),
#        TEACHER_ARGS ("--agreement 0.95 --lapse 0.05 --left-bias 0.6"), SERVE_SEED (0),
#        FINAL_EPISODES (500), FINAL_SEED (5000000), LOOP_TICK_MS (the server's default if empty),
#        SKIP_BUILD (1: do not run cargo build), KEEP_DATA (1: keep OUT/data; default: deleted
#        at the end, the summaries kept).
# Restartable: a NAME whose loop was started (OUT/loop-id) is resumed: the server is started
# again on the same data (the loop goes on where it was), the labelers come back under new
# names (sim-K.. after the ones before), and a finished loop goes straight to the final
# evaluation. The binary is copied once per run (OUT/binary records which) and every command
# runs from that copy, never from target/debug (which others rebuild).
set -euo pipefail
shopt -s nullglob
trap 'echo "error: $0 stopped at line $LINENO" >&2' ERR
HERE=$(cd "$(dirname "$0")" && pwd)
ROOT=${PAIRLAB_ROOT:-$(cd "$HERE/.." && pwd)}  # the checkout (set it when running a copy of this script)
EXP=${EXP:-/work/exp}
STRATEGY=${STRATEGY:-uncertainty}
NAME=${1:-pusher-$STRATEGY}
OUT=$EXP/$NAME
ROUNDS=${ROUNDS:-5}
PER_ROUND=${PER_ROUND:-200}
LABELERS=${LABELERS:-5}
PACE=${PACE:-1}
FINAL_EPISODES=${FINAL_EPISODES:-500}
FINAL_SEED=${FINAL_SEED:-5000000}
DPO=${DPO:-'{"variant": "regularized", "lambda": 10.0, "lr": 1e-5, "batch": 64, "beta": 1.0, "epochs": 10, "eval_episodes": 200, "seed": 0}'}
TEACHER=${TEACHER:-person}
TEACHER_ARGS=${TEACHER_ARGS:---agreement 0.95 --lapse 0.05 --left-bias 0.6}
export LD_LIBRARY_PATH=$ROOT/.deps/mujoco/lib${LD_LIBRARY_PATH:+:$LD_LIBRARY_PATH}
mkdir -p "$OUT" "$EXP/bin"
t0=$(date +%s)
say() { echo "[$(date -u +%H:%M:%S) +$(( $(date +%s) - t0 ))s] $*" | tee -a "$OUT/log.txt"; }

# The binary: built with the dev profile (optimized, see Cargo.toml), copied to a private path.
if [ -s "$OUT/binary" ] && [ -x "$(cat "$OUT/binary")" ]; then
  P=$(cat "$OUT/binary")
  say "reusing this run's binary $P"
else
  if [ -z "${SKIP_BUILD:-}" ]; then
    say "cargo build --bin pairlab (waits for a build in progress)"
    (cd "$ROOT" && cargo build --bin pairlab 2>&1 | tail -2)
  fi
  sum=$(sha256sum "$ROOT/target/debug/pairlab" | cut -c1-12)
  P=$EXP/bin/pairlab-$sum
  [ -x "$P" ] || { cp "$ROOT/target/debug/pairlab" "$P.tmp" && mv "$P.tmp" "$P"; }
  echo "$P" > "$OUT/binary"
  (cd "$ROOT" && git rev-parse HEAD) > "$OUT/commit" 2>/dev/null || true
  say "binary $P (commit $(cat "$OUT/commit" 2>/dev/null), sha256 $sum…)"
fi
BASE_POLICY=$(realpath "$ROOT/assets/pusher-bc")

umask 077
[ -s "$OUT/admin-token" ] || python3 -c 'import secrets; print(secrets.token_hex(32))' > "$OUT/admin-token"
printf 'header = "Authorization: Bearer %s"\nnoproxy = "*"\nsilent\nshow-error\n' \
  "$(cat "$OUT/admin-token")" > "$OUT/curl.cfg"
umask 022

SERVER=
stop_server() {
  if [ -n "$SERVER" ] && kill -0 "$SERVER" 2>/dev/null; then
    kill -TERM "$SERVER" 2>/dev/null || true
    for _ in $(seq 1 60); do kill -0 "$SERVER" 2>/dev/null || break; sleep 0.5; done
    kill -0 "$SERVER" 2>/dev/null && kill -KILL "$SERVER" 2>/dev/null || true
    wait "$SERVER" 2>/dev/null || true
  fi
  SERVER=
}
trap stop_server EXIT
trap 'exit 130' INT TERM

api() { curl -K "$OUT/curl.cfg" -f "$@"; }

state=none
if [ -s "$OUT/loop.json" ]; then
  state=$(python3 -c 'import json,sys; print(json.load(open(sys.argv[1]))["state"])' "$OUT/loop.json")
fi
if [ "$state" != finished ]; then
  mkdir -p "$OUT/data"
  logs=("$OUT"/server*.log)
  LOG=$OUT/server${#logs[@]}.log
  say "pairlab serve --data $OUT/data --bind 127.0.0.1:0 --seed ${SERVE_SEED:-0} (log $LOG)"
  ( if [ -n "${LOOP_TICK_MS:-}" ]; then export PAIRLAB_LOOP_TICK_MS=$LOOP_TICK_MS; fi
    PAIRLAB_ADMIN_TOKEN=$(cat "$OUT/admin-token") exec "$P" serve --data "$OUT/data" \
      --bind 127.0.0.1:0 --seed "${SERVE_SEED:-0}" ) > "$LOG" 2>&1 &
  SERVER=$!
  URL=
  for _ in $(seq 1 120); do
    URL=$(grep -o 'listening on http://[0-9.:]*' "$LOG" | head -1 | sed 's/listening on //') || true
    [ -n "$URL" ] && break
    kill -0 "$SERVER" 2>/dev/null || { cat "$LOG" >&2; echo "error: the server exited" >&2; exit 1; }
    sleep 0.5
  done
  [ -n "$URL" ] || { echo "error: no 'listening on' line in $LOG" >&2; exit 1; }
  say "server at $URL (pid $SERVER)"

  if [ -s "$OUT/loop-id" ]; then
    ID=$(cat "$OUT/loop-id")
    say "resuming loop $ID"
  else
    body=$(python3 - "$BASE_POLICY" <<EOF
import json, os, sys
e = os.environ.get
body = {"project": "default", "policy": sys.argv[1], "labels_per_round": int("$PER_ROUND"),
        "rounds": int("$ROUNDS"), "strategy": "$STRATEGY",
        "pairs_per_round": int(e("PAIRS_PER_ROUND")) if e("PAIRS_PER_ROUND") else None,
        "temperature": float(e("TEMPERATURE", "1.25")),
        "eval_episodes": int(e("EVAL_EPISODES", "200")), "eval_seed": int(e("EVAL_SEED", "2000000")),
        "min_gain": float(e("MIN_GAIN", "0")), "dpo": json.loads('''$DPO''')}
print(json.dumps(body))
EOF
)
    echo "$body" > "$OUT/loop-request.json"
    say "POST /api/v1/loops $body"
    api -X POST -H 'Content-Type: application/json' --data "$body" "$URL/api/v1/loops" > "$OUT/loop-start.json"
    ID=$(python3 -c 'import json,sys; print(json.load(open(sys.argv[1]))["id"])' "$OUT/loop-start.json")
    echo "$ID" > "$OUT/loop-id"
    say "loop $ID started"
  fi

  # The labelers: new names on a resumed run (sim-1.. are taken by the first attempt).
  errs=("$OUT"/sim*.err)
  try=${#errs[@]}
  first=$(( try * LABELERS + 1 ))
  suffix=
  [ "$try" = 0 ] || suffix=$try
  gate=(--only-while-labeling)
  [ "${GATE:-1}" = 1 ] || gate=()
  # shellcheck disable=SC2086
  say "simulate_labelers.py ${gate[*]} --follow-loop $ID --pace $PACE --labelers $LABELERS --first $first --teacher $TEACHER $TEACHER_ARGS"
  python3 "$HERE/simulate_labelers.py" --base "$URL" --token-file "$OUT/admin-token" \
    --labelers "$LABELERS" --first "$first" --seed "${SIM_SEED:-0}" --follow-loop "$ID" --pace "$PACE" \
    "${gate[@]}" --check-secs "${CHECK_SECS:-1}" \
    --teacher "$TEACHER" $TEACHER_ARGS --summary "$OUT/sim-summary$suffix.json" \
    > "$OUT/sim$suffix.out" 2> "$OUT/sim$suffix.err" || {
      tail -5 "$OUT/sim$suffix.err" >&2; echo "error: the simulated labelers failed" >&2; exit 1; }
  api "$URL/api/v1/loops/$ID" > "$OUT/loop.json"
  api "$URL/api/v1/stats" > "$OUT/stats.json" || true
  api "$URL/api/v1/jobs?limit=1000" > "$OUT/jobs.json" 2>/dev/null || true
  state=$(python3 -c 'import json,sys; print(json.load(open(sys.argv[1]))["state"])' "$OUT/loop.json")
  say "loop $ID is $state"
  stop_server
  [ "$state" = finished ] || { echo "error: the loop ended $state (see $OUT/loop.json)" >&2; exit 1; }
fi

CURRENT=$(python3 -c 'import json,sys; print(json.load(open(sys.argv[1]))["current"])' "$OUT/loop.json")
if [ ! -s "$OUT/final-eval.json" ]; then
  say "final: eval --checkpoint $CURRENT --against $BASE_POLICY --episodes $FINAL_EPISODES --seed $FINAL_SEED"
  "$P" eval --checkpoint "$CURRENT" --against "$BASE_POLICY" --episodes "$FINAL_EPISODES" \
    --seed "$FINAL_SEED" --json > "$OUT/final-eval.json.tmp"
  mv "$OUT/final-eval.json.tmp" "$OUT/final-eval.json"
fi

# Each round's DPO result, promoted or not, paired against the base on the same held-out seeds
# (its checkpoint, small, kept in OUT/rounds/R).
python3 -c 'import json,sys
for r in json.load(open(sys.argv[1]))["rounds"]:
    if r.get("checkpoint"): print(r["round"], r["checkpoint"])' "$OUT/loop.json" |
while read -r R CK; do
  [ -s "$OUT/round-$R-eval.json" ] && continue
  if [ -f "$CK/model.safetensors" ]; then
    mkdir -p "$OUT/rounds/$R" && cp -r "$CK"/. "$OUT/rounds/$R/"
  fi
  [ -f "$OUT/rounds/$R/model.safetensors" ] || continue
  "$P" eval --checkpoint "$OUT/rounds/$R" --against "$BASE_POLICY" --episodes "$FINAL_EPISODES" \
    --seed "$FINAL_SEED" --json > "$OUT/round-$R-eval.json.tmp"
  mv "$OUT/round-$R-eval.json.tmp" "$OUT/round-$R-eval.json"
done

python3 - "$OUT" <<'EOF' | tee "$OUT/report.txt"
import glob, json, os, sys
out = sys.argv[1]
loop = json.load(open(os.path.join(out, "loop.json")))
sims = [json.load(open(f)) for f in sorted(glob.glob(os.path.join(out, "sim-summary*.json")))]
fin = json.load(open(os.path.join(out, "final-eval.json")))
idle = [p for s in sims for p in s.get("follow", {}).get("idle_periods", [])]
def idle_in(a, b):
    return sum(max(0.0, min(b, q) - max(a, p)) for p, q in idle)
print(f"loop {loop['id']}: {loop['state']}; config {json.dumps(loop['config'])}")
print("| round | labels used | new labels | wall s | labeler idle s | paired vs parent (episodes) | outcome |")
print("| --- | --- | --- | --- | --- | --- | --- |")
prev = 0
for r in loop["rounds"]:
    # The rounds' times are unix milliseconds; the idle periods unix seconds.
    wall = round((r["ended_at"] - r["created_at"]) / 1000) if r.get("ended_at") else None
    p = r.get("paired") or {}
    pv = (f"{p['mean_diff']:+.3f} ± {p['ci95']:.3f} ({p['change_pct']:+.2f}%, wins {p['win_rate']:.1%}, n {p['episodes']})"
          if p else "—")
    used = r.get("labels_used")
    new = (used - prev) if used is not None else None
    prev = used if used is not None else prev
    idl = idle_in(r["created_at"] / 1000, r["ended_at"] / 1000) if r.get("ended_at") else None
    print(f"| {r['round']} | {used} | {new} | {wall} | {idl if idl is None else round(idl)} | {pv} | {r.get('outcome')} |")
for s in sims:
    t = s["total"]
    print(f"labelers: {s['labels_answered']}; realized agreement {s['realized_agreement']} "
          f"({t['agree_with_synthetic']}/{t['unequal_return_labels']}), expected {s['expected_agreement']}, "
          f"left rate {s['left_choice_rate']}, equal {t['equal']}, cant_tell {t['cant_tell']}, lapses {t['lapses']}, "
          f"oracle_check {s['oracle_check']['stored_as_simulated']}/{s['oracle_check']['labels']}, "
          f"idle (no labeler had a pair) {s.get('idle_seconds')} s of {s.get('follow', {}).get('seconds')} s "
          f"({s.get('follow', {}).get('idle_seconds_loop_not_asking')} s of it the loop not asking for labels); "
          f"per labeler {s.get('follow', {}).get('idle_seconds_per_labeler')}")
    tp = s["teacher"]
    print(f"teacher: preset {tp['preset']}, view {tp['view']}, beta {'inf' if tp['beta_infinite'] else tp['beta']}, "
          f"equal {tp['equal']} x margin {tp['margin']:.3f} = {tp['thres_equal']:.3f}, lapse {tp['lapse']}, "
          f"left bias {tp['left_bias']}, calibration {json.dumps(tp['calibration'])}")
for r in loop["rounds"]:
    f = os.path.join(out, f"round-{r['round']}-eval.json")
    if os.path.exists(f):
        e = json.load(open(f)); q = e["paired"]
        print(f"round {r['round']}'s DPO result ({r.get('outcome')}) vs base on {q['episodes']} held-out episodes "
              f"from seed {e['seed']}: {q['mean_diff']:+.3f} ± {q['ci95']:.3f} ({q['change_pct']:+.2f}%), wins {q['win_rate']:.1%}")
p = fin["paired"]
print(f"final: {loop['current']} vs base on {p['episodes']} episodes from seed {fin['seed']}: "
      f"return {fin['mean_return']:.3f} vs {fin['against']['mean_return']:.3f}: "
      f"{p['mean_diff']:+.3f} ± {p['ci95']:.3f} ({p['change_pct']:+.2f}%), wins {p['win_rate']:.1%}")
goal = p["change_pct"] >= 2.9 and p["mean_diff"] - p["ci95"] > 0
print(f"goal (>= +2.9%, paired CI above 0): {'met' if goal else 'not met'}")
EOF
if [ -z "${KEEP_DATA:-}" ] && [ -d "$OUT/data" ]; then
  # Keep the final checkpoint (small) with the summaries; the rest of the data dir goes.
  if [ -e "$CURRENT" ] && [ "$CURRENT" != "$BASE_POLICY" ]; then
    mkdir -p "$OUT/final-policy" && cp -r "$CURRENT"/. "$OUT/final-policy/"
  fi
  rm -rf "$OUT/data"
fi
say "done"
