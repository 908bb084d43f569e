"""Keeps the preference pairs in which the base fell: at least one of the two trajectories
terminated (a Humanoid that fell) before the time limit. With `rollout --branch-before-end`,
these are the pairs whose noise window lies just before the deterministic base's fall.

usage: keep_failure_pairs.py PAIRS.parquet PREFS-ALL.jsonl PREFS-OUT.jsonl
Writes PREFS-OUT whole or not at all; prints how many pairs it kept and their return gaps.
"""
import json
import os
import sys

import pyarrow.parquet as pq

if len(sys.argv) != 4:
    sys.exit(__doc__)
pairs, prefs, out = sys.argv[1:]
t = pq.read_table(pairs, columns=["terminated", "rewards"]).to_pylist()
kept, n, gaps = 0, 0, []
tmp = out + ".partial"
with open(prefs) as f, open(tmp, "w") as w:
    for line in f:
        p = json.loads(line)
        n += 1
        i, j = p["chosen"]["index"], p["rejected"]["index"]
        if max(i, j) >= len(t):
            sys.exit(f"{prefs}: pair {p['pair_id']} points at trajectory {max(i, j)}, {pairs} has {len(t)}")
        if t[i]["terminated"] or t[j]["terminated"]:
            w.write(line)
            kept += 1
            gaps.append(abs(sum(t[i]["rewards"]) - sum(t[j]["rewards"])))
if not kept:
    os.remove(tmp)
    sys.exit(f"no pair of {n} in {prefs} has a trajectory that fell")
os.replace(tmp, out)
gaps.sort()
print(f"kept {kept} of {n}; return gap median {gaps[len(gaps) // 2]:.1f}, "
      f"share > 100: {sum(g > 100 for g in gaps) / len(gaps):.2f}, ties {sum(g == 0 for g in gaps)}")
