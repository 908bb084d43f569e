#!/usr/bin/env bash
# The pair-kind measurement of docs/results.md ("Pairs a person can judge"): Pusher-v5 pairs
# from assets/pusher-bc at T 1.25, scored offline by the teachers.
set -euo pipefail
OUT=$1; N=${2:-300}; P=${PAIRLAB:-./target/debug/pairlab}
mkdir -p "$OUT"
roll() { [ -e "$OUT/$1.jsonl" ] || "$P" rollout --env Pusher-v5 --policy assets/pusher-bc --group 2 \
  --episodes $((2 * N)) --temperature 1.25 --seed 20000 --threads 1 "${@:2}" --out "$OUT/$1.jsonl" 2>&1 | tail -n 2; }
roll one
for w in 5 10 20; do roll "w$w" --branch $w; done
roll visible --visible
S=scripts/simulate_labelers.py
for t in person equal; do
  for spec in "one:" "one:21" "w5:25" "w10:30" "w20:40" "visible:30"; do
    f=${spec%%:*}; c=${spec#*:}
    python3 $S --measure "$OUT/$f.jsonl" ${c:+--clip $c} --teacher $t > "$OUT/m-$t-$f-${c:-whole}.json"
    python3 -c "import json,sys; m=json.load(open(sys.argv[1])); t=m['teacher']; print(sys.argv[2], sys.argv[3], sys.argv[4], 'med|dvis|=%.4f med|dtrue|=%.4f margin=%.3f seen=%.3f order=%.3f E=%.4f beta=%s' % (m['median_abs_visible_diff'], m['median_abs_true_diff'], m['mean_abs_visible_clip_score'], m['share_seen_as_different'], m['visible_order_agrees_with_true'] or 0, m['expected_agreement'] or 0, t['beta']))" "$OUT/m-$t-$f-${c:-whole}.json" $t $f ${c:-whole}
  done
done
