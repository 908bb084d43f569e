#!/usr/bin/env python3
"""Active-learning curves through the real server and job API.

Starts `pairlab serve` on a project's data dir (loopback, a free port, a one-off admin token),
queues one `active_learning` job per --job (JSON params), waits for each, and prints its curve
(the paired difference against the base per label budget, with its 95% CI) as a Markdown table,
one column per strategy. Everything the server wrote stays in the data dir (jobs/<id>/).

usage: python3 scripts/active_learning.py --data DIR --job '{"base": ..., "mode": "iterative"}' \
           [--job ...] [--pairlab ./target/release/pairlab] [--out results.json]
"""
import argparse
import json
import os
import secrets
import subprocess
import sys
import time
import urllib.request

CURVE = "paired difference vs base"


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--data", required=True)
    ap.add_argument("--job", action="append", required=True, help="active_learning params (JSON)")
    ap.add_argument("--pairlab", default="./target/release/pairlab")
    ap.add_argument("--out", help="write every job's final state here (JSON)")
    ap.add_argument("--timeout", type=float, default=7200.0, help="seconds per job")
    a = ap.parse_args()

    token = secrets.token_hex(32)
    env = dict(os.environ, PAIRLAB_ADMIN_TOKEN=token)
    server = subprocess.Popen(
        [a.pairlab, "serve", "--data", a.data, "--bind", "127.0.0.1:0"],
        stdout=subprocess.PIPE, stderr=open(os.path.join(a.data, "active-learning-serve.log"), "a"),
        env=env, text=True)
    try:
        base = None
        for line in server.stdout:
            if line.startswith("listening on "):
                base = line.split()[-1].strip()
                break
        if not base or not base.startswith("http://127.0.0.1:"):
            sys.exit(f"error: the server did not start listening (exit {server.poll()})")

        def api(path, body=None):
            req = urllib.request.Request(
                base + path, method="POST" if body is not None else "GET",
                data=None if body is None else json.dumps(body).encode(),
                headers={"Authorization": f"Bearer {token}", "Content-Type": "application/json"})
            try:
                with urllib.request.urlopen(req) as r:
                    return json.load(r)
            except urllib.error.HTTPError as e:
                sys.exit(f"error: {path}: {e.code} {e.read().decode()}")

        done = []
        for params in a.job:
            p = json.loads(params)
            job = api("/api/v1/jobs", {"kind": "active_learning", "params": p})
            jid, t0, last = job["id"], time.time(), None
            print(f"job {jid}: {json.dumps(p)}", file=sys.stderr, flush=True)
            while True:
                j = api(f"/api/v1/jobs/{jid}")["job"]
                line = f"{j['state']} {j['stage'] or '-'} {100 * (j['progress'] or 0):.0f}%"
                if line != last:
                    print(f"  job {jid}: {line}", file=sys.stderr, flush=True)
                    last = line
                if j["state"] not in ("queued", "running"):
                    break
                if time.time() - t0 > a.timeout:
                    api(f"/api/v1/jobs/{jid}/cancel", {})
                    sys.exit(f"error: job {jid} not done after {a.timeout} s; cancelled")
                time.sleep(2)
            secs = time.time() - t0
            if j["state"] != "succeeded":
                sys.exit(f"error: job {jid} {j['state']}: {j['error']}")
            done.append({"job": jid, "params": p, "seconds": secs, "metrics": j["metrics"]})
            table(jid, p, j["metrics"], secs)
        if a.out:
            with open(a.out, "w") as f:
                json.dump(done, f, indent=1)
    finally:
        server.terminate()
        server.wait()


def table(jid, params, metrics, secs):
    series = metrics["curves"][CURVE]["series"]
    names = list(series)
    xs = sorted({int(q[0]) for s in series.values() for q in s})
    base = metrics["summary"].get("base_eval_return")
    mode = params.get("mode", "sweep") + (", on-policy" if params.get("on_policy") else "")
    print(f"\njob {jid} ({mode}; base {base:.3f} on the final seeds; {secs:.0f} s):\n")
    print("| labels | " + " | ".join(names) + " |")
    print("| --- |" + " --- |" * len(names))
    for x in xs:
        cells = []
        for n in names:
            q = next((q for q in series[n] if int(q[0]) == x), None)
            if q is None:
                cells.append("")
            else:
                c = f"{q[1]:+.2f} ± {q[2]:.2f}"
                cells.append(f"**{c}**" if abs(q[1]) > q[2] else c)
        print(f"| {x} | " + " | ".join(cells) + " |")
    sys.stdout.flush()


if __name__ == "__main__":
    main()
