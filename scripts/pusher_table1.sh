#!/usr/bin/env bash
# Table 1 for Pusher-v5 (docs/results.md), at the paper's settings and at pairlab's defaults,
# on the shipped base (assets/pusher-bc: BC from 200 expert demos) and on a weak base (BC from
# 10 of those demos, with room to improve). Every row is evaluated deterministically on the
# same 1,000 held-out seeds (2,000,000..; selection uses 1,000,000.., pairs start at 100,000..)
# and compared with its base seed by seed.
#
# usage: bash scripts/pusher_table1.sh OUT        (about 45 minutes on 2 cores)
#   PAIRLAB=path/to/pairlab   the binary (default ./target/release/pairlab)
#   PAIRS=4500                synthetic pairs per DPO run (the paper's)
#   HUMAN_PAIRS=1000          simulated-human pairs (the paper's human count)
#   ROUNDS=3                  on-policy rounds
#   SKIP_HUMAN=1              leave the simulated-human rows out
# Writes OUT/rows.jsonl (one evaluation per row) and OUT/table.md; wall times in OUT/times.txt.
set -euo pipefail
cd "$(dirname "$0")/.."
out=${1:?usage: bash scripts/pusher_table1.sh OUT}
P=${PAIRLAB:-./target/release/pairlab}
pairs=${PAIRS:-4500}
human_pairs=${HUMAN_PAIRS:-1000}
rounds=${ROUNDS:-3}
final=1000
mkdir -p "$out"
export PAIRLAB=$P
base=assets/pusher-bc
: >"$out/rows.jsonl"
: >"$out/times.txt"

timed() { # timed LABEL command...: runs it, appends "LABEL: N s" to times.txt
  local label=$1 t0
  shift
  t0=$(date +%s)
  "$@"
  # To times.txt and stderr only: a caller's stdout may be a JSON file.
  echo "$label: $(( $(date +%s) - t0 )) s" | tee -a "$out/times.txt" >&2
}

row() { # row BASE_NAME ROW_NAME CHECKPOINT BASE_CHECKPOINT [NOTE]
  "$P" eval --checkpoint "$3" --against "$4" --episodes $final --seed 2000000 --json |
    python3 -c '
import json, sys
v = json.load(sys.stdin)
print(json.dumps({"base": sys.argv[1], "row": sys.argv[2], "note": sys.argv[3],
                  "mean_return": v["mean_return"], "ci95": v["ci95"],
                  "base_mean_return": v["against"]["mean_return"], "paired": v["paired"]}))
' "$1" "$2" "${5:-}" >>"$out/rows.jsonl"
}

dpo_row() { # dpo_row BASE_NAME ROW_NAME BASE_CKPT PREFS DIR [train dpo flags...]
  local bname=$1 rname=$2 b=$3 prefs=$4 d=$5
  shift 5
  timed "$rname ($bname): train dpo" "$P" train dpo --prefs "$prefs" --base "$b" --out "$d" "$@" \
    >"$d.json" 2>"$d.log"
  row "$bname" "$rname" "$d" "$b" "kept epoch $(python3 -c 'import json,sys; print(json.load(open(sys.argv[1]))["best_epoch"])' "$d.json")"
}

# The expert and the shipped base's pipeline (PPO 1M steps -> 200 demos -> BC; the BC it makes
# is byte-identical to assets/pusher-bc, docs/results.md).
if [ ! -f "$out/demo/ppo/model.safetensors" ]; then
  timed "PPO expert + demos + BC (make_demo_policy.sh)" env ASSETS= bash scripts/make_demo_policy.sh "$out/demo" >"$out/demo.log"
fi
head -10 "$out/demo/demos.jsonl" >"$out/demos10.jsonl"
timed "weak base: BC on 10 demos" "$P" train bc --data "$out/demos10.jsonl" --out "$out/bc10" --epochs 20 --batch 64 \
  --lr 3e-3 --seed 0 >/dev/null 2>&1

for b in shipped weak; do
  if [ $b = shipped ]; then ck=$base; else ck=$out/bc10; fi
  d=$out/$b
  mkdir -p "$d"
  row $b "BC base" "$ck" "$ck"
  row $b "PPO expert (1M steps)" "$out/demo/ppo" "$ck"
  # The paper's settings: whole-episode pairs at T = 1.25, higher return wins, ref-free DPO,
  # beta 0.3, lr 5e-6, batch 1, summed log-likelihoods, 10 epochs (pairlab keeps epoch 0 if no
  # epoch beats it on the selection seeds).
  timed "$b: paper pairs" "$P" rollout --env Pusher-v5 --policy "$ck" --group 2 --whole-episode \
    --episodes $((2 * pairs)) --temperature 1.25 --seed 100000 --out "$d/whole.jsonl" >/dev/null
  "$P" label synthetic --trajectories "$d/whole.jsonl" --out "$d/whole-prefs.jsonl" >/dev/null
  dpo_row $b "synthetic DPO, the paper's settings" "$ck" "$d/whole-prefs.jsonl" "$d/dpo-paper" --paper
  # pairlab's defaults: `rollout --group 2` (one-step branch pairs), `label synthetic`,
  # `train dpo`, nothing else given.
  timed "$b: default pairs" "$P" rollout --env Pusher-v5 --policy "$ck" --group 2 \
    --episodes $((2 * pairs)) --temperature 1.25 --seed 100000 --out "$d/branch.jsonl" >/dev/null
  "$P" label synthetic --trajectories "$d/branch.jsonl" --out "$d/branch-prefs.jsonl" >/dev/null
  dpo_row $b "synthetic DPO, pairlab's defaults" "$ck" "$d/branch-prefs.jsonl" "$d/dpo-default"
  # The defaults' DPO on the paper's pairs: what the pair kind contributes.
  dpo_row $b "synthetic DPO, defaults on the paper's pairs" "$ck" "$d/whole-prefs.jsonl" "$d/dpo-default-whole"
  # On-policy rounds with the defaults (label budget: rounds x pairs).
  timed "$b: $rounds on-policy rounds" bash scripts/dpo_rounds.sh "$ck" "$d/rounds" "$rounds" "$pairs" 5 \
    >"$d/rounds.txt"
  row $b "synthetic DPO, $rounds on-policy rounds ($((rounds * pairs)) labels)" "$d/rounds/r$rounds/dpo" "$ck"
done

if [ -z "${SKIP_HUMAN:-}" ]; then
  # Simulated labelers through the real server (scripts/simulate_labelers.py), the DPO job's
  # defaults; then the paper's whole-episode pairs and the paper's DPO settings.
  timed "simulated human, defaults" bash scripts/pusher_simulated_human.sh "$out/human" "$human_pairs" \
    >"$out/human.log"
  ck=$(ls -d "$out"/human/data/jobs/*/checkpoint | head -1)
  row shipped "simulated-human DPO, pairlab's defaults ($human_pairs pairs, SIMULATED labelers)" "$ck" "$base"
fi

python3 - "$out/rows.jsonl" >"$out/table.md" <<'PY'
import json, sys
rows = [json.loads(l) for l in open(sys.argv[1])]
for b in ("shipped", "weak"):
    print(f"\n| {b} base | mean return ± 95% CI | paired vs its base (same 1,000 seeds) | change | wins | |")
    print("| --- | --- | --- | --- | --- | --- |")
    for r in rows:
        if r["base"] != b:
            continue
        p = r["paired"]
        verdict = ("better" if p["mean_diff"] > 0 else "worse") if abs(p["mean_diff"]) > p["ci95"] else "within noise"
        print(f"| {r['row']} | {r['mean_return']:.2f} ± {r['ci95']:.2f} | {p['mean_diff']:+.3f} ± {p['ci95']:.3f} ({verdict}) "
              f"| {p['change_pct']:+.2f}% | {100 * p['win_rate']:.1f}% | {r['note']} |")
PY
cat "$out/table.md"
