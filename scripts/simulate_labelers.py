#!/usr/bin/env python3
"""Simulated human labelers for a running `pairlab serve` (Python 3 standard library only).

Each simulated labeler goes through the real labeling endpoints exactly as the browser page
does: it is created through the admin API (`POST /api/v1/labelers`, named sim-1, sim-2, ...),
opens its invite link (`GET /join/<invite>`: 303 and the session cookie), reads the CSRF token
from `GET /label`, leases assignments with `POST /label/queue`, fetches both sides' videos from
the URLs in each assignment, answers with `POST /label/answer` (choice `left` or `right`, key
`1` or `2`, a decision time) and goes on with the assignments the answer's reply holds.

Which trajectory is on which side is drawn by the server per assignment; the simulator learns
it only from the bytes a browser gets: the SHA-256 of each side's MP4 is matched against the
trajectories' `video` object ids (the SHA-256 of their MP4, without the padding box the server
appends per assignment) that `GET /api/v1/trajectories`
lists, and the matched trajectory's `episode_return` is the oracle's view of the clip (in a
segment pair, the sum of the shown steps' rewards, from `GET /api/v1/trajectories/{id}?arrays=true`).

Noise model (docs/results.md, "Simulated human labelers"): with probability `lapse` a labeler
ignores the clips and presses left with probability `left_bias`, else right; otherwise it
prefers the higher-return clip with probability sigmoid(|d| / tau), d being the two returns'
difference (equal returns: a coin flip). tau is calibrated before labeling, by bisection, so
that the expected agreement with the synthetic label (higher return wins) over the pairs to be
labeled is `--agreement`:
    E[agree](tau) = (1 - lapse) * mean_i sigmoid(|d_i| / tau) + lapse * 0.5
(a lapse agrees half the time whatever left_bias is, as the server draws sides 50/50).

Labelers take turns, one answer each, in a fixed order, and every random draw comes from a
generator seeded by (--seed, labeler name), a fixed number of draws per answer; with the
server's side draws fixed too (`pairlab serve --seed S`) a run repeats exactly.

At the end it prints one JSON summary: labels answered per labeler, realized agreement with the
synthetic labels, left-choice rate, tau, and the server's own view of the same labels
(`/api/v1/stats`) plus a check that every stored label's chosen trajectory is the one the
oracle saw on the pressed side.
"""

import argparse
import hashlib
import ipaddress
import json
import math
import random
import re
import sys
import time
import urllib.error
import urllib.parse
import urllib.request


class SimError(Exception):
    pass


class _NoRedirect(urllib.request.HTTPRedirectHandler):
    """A browser follows /join's 303 itself; here the 303 (and its Set-Cookie) is the answer."""

    def redirect_request(self, req, fp, code, msg, headers, newurl):
        return None


# No proxies: the traffic stays on the loopback interface whatever http_proxy says.
_OPENER = urllib.request.build_opener(urllib.request.ProxyHandler({}), _NoRedirect())


class Http:
    def __init__(self, base, timeout=60.0):
        self.base = base.rstrip("/")
        self.timeout = timeout
        self.requests = 0

    def request(self, method, path, headers=None, body=None):
        """Returns (status, headers, bytes); HTTP errors are answers too, not exceptions."""
        data = None
        hdrs = dict(headers or {})
        if body is not None:
            data = json.dumps(body).encode()
            hdrs["Content-Type"] = "application/json"
        elif method == "POST":
            data = b""
        req = urllib.request.Request(self.base + path, data=data, headers=hdrs, method=method)
        self.requests += 1
        try:
            with _OPENER.open(req, timeout=self.timeout) as r:
                return r.status, r.headers, r.read()
        except urllib.error.HTTPError as e:
            return e.code, e.headers, e.read()

    def json(self, method, path, headers=None, body=None, expect=(200,)):
        status, _, raw = self.request(method, path, headers, body)
        try:
            value = json.loads(raw) if raw else None
        except ValueError:
            value = raw.decode(errors="replace")
        if status not in expect:
            raise SimError(f"{method} {path}: HTTP {status}: {value}")
        return value


def check_loopback(base):
    host = urllib.parse.urlsplit(base).hostname or ""
    if host == "localhost":
        return
    try:
        if ipaddress.ip_address(host).is_loopback:
            return
    except ValueError:
        pass
    raise SimError(f"--base must be a loopback address (127.0.0.1), got {base!r}")


class Api:
    """The admin/reader REST API, with a bearer token."""

    def __init__(self, http, token):
        self.http = http
        self.auth = {"Authorization": f"Bearer {token}"}

    def get(self, path):
        return self.http.json("GET", path, self.auth)

    def post(self, path, body, expect=(200, 201)):
        return self.http.json("POST", path, self.auth, body, expect)

    def listing(self, path):
        items, after = [], 0
        while True:
            page = self.get(f"{path}?after={after}&limit=1000")
            items.extend(page["items"])
            if page["next_after"] is None:
                return items
            after = page["next_after"]


def sigmoid(x):
    return 1.0 / (1.0 + math.exp(-x)) if x > -700 else 0.0


def expected_agreement(tau, gaps, lapse):
    """gaps: [(|d|, weight)] with |d| > 0."""
    w = sum(g[1] for g in gaps)
    p = sum(wt * sigmoid(d / tau) for d, wt in gaps) / w
    return (1.0 - lapse) * p + lapse * 0.5


def calibrate_tau(gaps, lapse, target):
    """Bisection (on log tau) for E[agree](tau) = target; E[agree] falls as tau grows."""
    if not gaps:
        raise SimError("no pair with unequal returns to calibrate on")
    best = 1.0 - lapse / 2.0  # tau -> 0: every considered answer picks the higher return
    if not 0.5 < target < best:
        raise SimError(
            f"--agreement {target} is out of reach with lapse {lapse}: it must lie strictly "
            f"between 0.5 and {best:.4f} (= 1 - lapse/2)"
        )
    ds = [d for d, _ in gaps]
    lo, hi = math.log(min(ds) * 1e-6), math.log(max(ds) * 1e6)
    if expected_agreement(math.exp(lo), gaps, lapse) < target:
        # Reachable only with a tau below min|d| * 1e-6: the smallest gaps decide; use lo.
        return math.exp(lo)
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if expected_agreement(math.exp(mid), gaps, lapse) > target:
            lo = mid
        else:
            hi = mid
    return math.exp(0.5 * (lo + hi))


def labeler_rng(seed, name):
    h = hashlib.sha256(f"pairlab-sim:{seed}:{name}".encode()).digest()
    return random.Random(int.from_bytes(h[:8], "big"))


class Labeler:
    def __init__(self, http, name, invite_path, rng):
        self.http = http
        self.name = name
        self.rng = rng
        self.cookie = None
        self.csrf = None
        self.held = []
        self.log = []  # one entry per acknowledged answer, in order
        self.lease_expired = 0
        self._join(invite_path)

    def _join(self, invite_path):
        status, headers, raw = self.http.request("GET", invite_path)
        if status != 303:
            raise SimError(f"{self.name}: GET {invite_path}: expected 303, got {status}: {raw[:200]!r}")
        cookies = [c for c in headers.get_all("Set-Cookie") or [] if c.startswith("pairlab_session=")]
        if not cookies:
            raise SimError(f"{self.name}: the invite's answer set no pairlab_session cookie")
        self.cookie = cookies[0].split(";", 1)[0]
        status, _, raw = self.http.request("GET", "/label", {"Cookie": self.cookie})
        if status != 200:
            raise SimError(f"{self.name}: GET /label: HTTP {status}")
        m = re.search(r'<meta\s+name="csrf-token"\s+content="([^"]+)"', raw.decode())
        if not m:
            raise SimError(f"{self.name}: no <meta name=\"csrf-token\"> on /label")
        self.csrf = m.group(1)

    def _post(self, path, body, expect=(200,)):
        headers = {"Cookie": self.cookie, "X-CSRF-Token": self.csrf}
        status, _, raw = self.http.request("POST", path, headers, body)
        value = json.loads(raw) if raw else None
        if status not in expect:
            raise SimError(f"{self.name}: POST {path}: HTTP {status}: {value}")
        return status, value

    def queue(self):
        _, v = self._post("/label/queue", {})
        self.held = v["assignments"]
        return self.held

    def media(self, url, kind):
        status, headers, raw = self.http.request("GET", url, {"Cookie": self.cookie})
        if status != 200:
            raise SimError(f"{self.name}: GET {url}: HTTP {status}")
        ctype = headers.get("Content-Type", "")
        if not ctype.startswith(kind):
            raise SimError(f"{self.name}: GET {url}: Content-Type {ctype!r}, expected {kind}")
        return raw

    def answer(self, assignment, choice, decision_ms):
        """Posts the answer; returns False when the lease had expired (nothing recorded)."""
        key = {"left": "1", "right": "2"}[choice]
        body = {"assignment": assignment, "choice": choice, "key": key, "decision_ms": decision_ms}
        status, v = self._post("/label/answer", body, expect=(200, 410))
        if status == 410:
            self.lease_expired += 1
            self.queue()
            return False
        if v["assignment"] != assignment or v["choice"] != choice or v["replayed"]:
            raise SimError(f"{self.name}: unexpected answer reply {v}")
        self.held = v["assignments"]
        return True


def unpadded(mp4):
    """The stored MP4 inside the bytes the server sent: the server appends a `free` box of a
    per-assignment length (src/web/media.rs), which players skip; the object id is the SHA-256
    of the file without it. Walks the top-level boxes and drops a trailing `free` one."""
    at, last = 0, None
    while at + 8 <= len(mp4):
        size = int.from_bytes(mp4[at:at + 4], "big")
        if size == 1 and at + 16 <= len(mp4):
            size = int.from_bytes(mp4[at + 8:at + 16], "big")
        elif size == 0:
            size = len(mp4) - at
        if size < 8 or at + size > len(mp4):
            return mp4
        last = at
        at += size
    if last is not None and at == len(mp4) and mp4[last + 4:last + 8] == b"free":
        return mp4[:last]
    return mp4


def oracle_side(by_video, digest, name, url):
    hits = by_video.get(digest)
    if not hits:
        raise SimError(
            f"{name}: the video at {url} (sha256 {digest}) matches no trajectory's video in "
            "/api/v1/trajectories"
        )
    # One video of several trajectories: the same film (repeats, or a pair's two clips that
    # render the same pixels). The labeler sees only the film, so any of them stands for it;
    # where both sides show it the answer is a tie (`identical` in the log).
    return hits[0]


def decide(rng, ret_left, ret_right, tau, lapse, left_bias):
    """One answer: (choice, decision_ms, lapsed). Always 4 draws, whatever the branch."""
    u_lapse, u_bias, u_pref = rng.random(), rng.random(), rng.random()
    z = rng.gauss(0.0, 1.0)
    d = ret_left - ret_right
    if u_lapse < lapse:
        choice = "left" if u_bias < left_bias else "right"
        median_ms = 900.0
        lapsed = True
    else:
        if d == 0:
            p_better, better = 0.5, "left"
        else:
            p_better = sigmoid(abs(d) / tau)
            better = "left" if d > 0 else "right"
        worse = "right" if better == "left" else "left"
        choice = better if u_pref < p_better else worse
        # Harder pairs (p near 0.5) take longer: 2.5 s for an obvious pair, 5 s for a coin flip.
        median_ms = 2500.0 + 2500.0 * (1.0 - abs(2.0 * p_better - 1.0))
        lapsed = False
    decision_ms = int(min(60000, max(250, median_ms * math.exp(0.35 * z))))
    return choice, decision_ms, lapsed


def rate(num, den):
    return None if den == 0 else num / den


def tally(entries):
    unequal = [e for e in entries if e["ret_left"] != e["ret_right"]]
    agree = sum(
        1
        for e in unequal
        if (e["choice"] == "left") == (e["ret_left"] > e["ret_right"])
    )
    left = sum(1 for e in entries if e["choice"] == "left")
    return {
        "answered": len(entries),
        "left": left,
        "right": len(entries) - left,
        "left_rate": rate(left, len(entries)),
        "lapses": sum(1 for e in entries if e["lapsed"]),
        "unequal_return_labels": len(unequal),
        "agree_with_synthetic": agree,
        "agreement": rate(agree, len(unequal)),
        "median_decision_ms": (
            sorted(e["decision_ms"] for e in entries)[len(entries) // 2] if entries else None
        ),
    }


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--base", required=True, help="the server, e.g. http://127.0.0.1:8080 (loopback only)")
    tok = ap.add_mutually_exclusive_group(required=True)
    tok.add_argument("--token", help="an admin token (creates the labelers)")
    tok.add_argument("--token-file", help="a file holding the admin token")
    ap.add_argument("--labelers", type=int, default=3, help="how many simulated labelers (default 3)")
    ap.add_argument("--first", type=int, default=1, help="first labeler number: sim-FIRST, ... (default 1)")
    ap.add_argument("--seed", type=int, default=0, help="seed of the labelers' draws (default 0)")
    ap.add_argument("--agreement", type=float, default=0.95,
                    help="expected agreement with synthetic labels that tau is calibrated to (default 0.95)")
    ap.add_argument("--lapse", type=float, default=0.05,
                    help="probability of ignoring the clips and pressing by position (default 0.05)")
    ap.add_argument("--left-bias", type=float, default=0.6,
                    help="in a lapse, probability of pressing left (default 0.6)")
    ap.add_argument("--max-labels", type=int, default=None, help="stop each labeler after this many answers")
    ap.add_argument("--summary", help="also write the JSON summary to this file")
    a = ap.parse_args()

    check_loopback(a.base)
    if a.labelers < 1 or a.first < 1:
        raise SimError("--labelers and --first must be at least 1")
    if not 0.0 <= a.lapse < 1.0 or not 0.0 <= a.left_bias <= 1.0:
        raise SimError("--lapse must be in [0, 1) and --left-bias in [0, 1]")
    token = a.token
    if a.token_file:
        with open(a.token_file) as f:
            token = f.read().strip()
    t0 = time.time()
    http = Http(a.base)
    api = Api(http, token)

    # The oracle's tables: video object id (SHA-256 of the MP4) -> trajectory and return.
    trajectories = api.listing("/api/v1/trajectories")
    by_video = {}
    for t in trajectories:
        if t.get("video"):
            by_video.setdefault(t["video"], []).append((t["id"], t["episode_return"]))
    pairs = api.listing("/api/v1/pairs")
    # A segment pair's clips show only its window: the oracle sees the sum of those steps'
    # rewards (what the pair's synthetic label compares; `return_a`/`return_b` stay the
    # episodes' returns), read from each trajectory's record.
    clip_return = {}
    for p in pairs:
        if p.get("segment_start") is None or not (p["wanted"] > 0 and p["ready"]):
            continue
        start, end = p["segment_start"], p["segment_end"]
        for tid in (p["traj_a"], p["traj_b"]):
            if tid not in clip_return:
                rewards = api.get(f"/api/v1/trajectories/{tid}?arrays=true")["trajectory"]["rewards"]
                n = len(rewards)
                clip_return[tid] = sum(rewards[min(start, n):min(end, n)])
    for entries in by_video.values():
        entries[:] = [(tid, clip_return.get(tid, ret)) for tid, ret in entries]
    shown = [p for p in pairs if p["wanted"] > 0 and p["ready"]]
    for p in shown:
        if p["traj_a"] in clip_return:
            p["return_a"], p["return_b"] = clip_return[p["traj_a"]], clip_return[p["traj_b"]]
    if not shown:
        raise SimError("no ready pair wants human labels (render them first)")
    not_ready = sum(1 for p in pairs if p["wanted"] > 0 and not p["ready"])
    gaps = [
        (abs(p["return_a"] - p["return_b"]), p["wanted"])
        for p in shown
        if p["return_a"] != p["return_b"]
    ]
    tau = calibrate_tau(gaps, a.lapse, a.agreement)
    expected = expected_agreement(tau, gaps, a.lapse)
    print(
        f"calibrated tau = {tau:.6g} on {len(gaps)} pairs with unequal returns "
        f"(of {len(shown)} ready; |d| median {sorted(g[0] for g in gaps)[len(gaps) // 2]:.4g}); "
        f"expected agreement {expected:.4f}",
        file=sys.stderr,
    )
    if not_ready:
        print(f"warning: {not_ready} pairs want labels but have no videos yet", file=sys.stderr)

    labelers = []
    for i in range(a.first, a.first + a.labelers):
        name = f"sim-{i}"
        made = api.post("/api/v1/labelers", {"name": name}, expect=(201,))
        lab = Labeler(http, name, made["invite_path"], labeler_rng(a.seed, name))
        lab.labeler_id = made["labeler"]["id"]
        lab.queue()
        labelers.append(lab)

    # Turns: each labeler answers the pair on its screen (the oldest it holds), in a fixed order.
    def active(lab):
        return lab.held and (a.max_labels is None or len(lab.log) < a.max_labels)

    while True:
        if not any(active(l) for l in labelers):
            # Nothing held: ask once more (a lease that ran out puts its pair back).
            for lab in labelers:
                if a.max_labels is None or len(lab.log) < a.max_labels:
                    lab.queue()
            if not any(active(l) for l in labelers):
                break
        for lab in labelers:
            if not active(lab):
                continue
            asg = lab.held[0]
            sides = {}
            for side in ("left", "right"):
                url = asg[side]["video"]
                body = lab.media(url, "video/mp4")
                digest = hashlib.sha256(body).hexdigest()
                if digest not in by_video:
                    digest = hashlib.sha256(unpadded(body)).hexdigest()
                sides[side] = oracle_side(by_video, digest, lab.name, url)
            (tl, rl), (tr, rr) = sides["left"], sides["right"]
            # Two byte-identical videos (two clips that render the same): the labeler sees one
            # film twice, a tie whichever trajectory is which, and the oracle cannot tell the
            # sides apart either.
            identical = tl == tr
            choice, ms, lapsed = decide(lab.rng, rl, rr, tau, a.lapse, a.left_bias)
            if lab.answer(asg["id"], choice, ms):
                lab.log.append({
                    "assignment": asg["id"], "traj_left": tl, "traj_right": tr,
                    "ret_left": rl, "ret_right": rr, "choice": choice,
                    "decision_ms": ms, "lapsed": lapsed, "identical": identical,
                })

    # The server's view of the same labels: per labeler, in label-id order = answer order.
    oracle_ok, oracle_n = 0, 0
    mismatches = []
    for lab in labelers:
        stored, after = [], 0
        while True:
            page = api.get("/api/v1/labels?limit=1000&after=%d&labeler=%s"
                           % (after, urllib.parse.quote(lab.name)))
            stored += page["items"]
            if page.get("next_after") is None:
                break
            after = page["next_after"]
        if len(stored) != len(lab.log):
            mismatches.append(f"{lab.name}: {len(stored)} stored labels, {len(lab.log)} answered")
        for s, e in zip(stored, lab.log):
            oracle_n += 1
            want = e["traj_left"] if e["choice"] == "left" else e["traj_right"]
            same_traj = s["chosen_traj"] == want or e["identical"]
            if s["choice"] == e["choice"] and same_traj and s["decision_ms"] == e["decision_ms"]:
                oracle_ok += 1
            elif len(mismatches) < 5:
                mismatches.append(f"{lab.name}: stored {s}, simulated {e}")
    stats = api.get("/api/v1/stats")
    server_quality = {
        q["labeler"]: {
            "labels": q["labels"],
            "left_rate": q["left_rate"],
            "synthetic_agreement": q["synthetic_agreement"],
            "gold_accuracy": q["gold_accuracy"],
            "self_consistency": q["self_consistency"],
        }
        for q in stats["quality"]["labelers"]
        if q["labeler"] in {l.name for l in labelers}
    }

    everything = [e for lab in labelers for e in lab.log]
    total = tally(everything)
    summary = {
        "base": a.base,
        "seed": a.seed,
        "labelers": {lab.name: tally(lab.log) for lab in labelers},
        "labels_answered": {lab.name: len(lab.log) for lab in labelers},
        "total": total,
        "realized_agreement": total["agreement"],
        "left_choice_rate": total["left_rate"],
        "tau": tau,
        "target_agreement": a.agreement,
        "expected_agreement": expected,
        "lapse": a.lapse,
        "left_bias": a.left_bias,
        "calibration_pairs": len(gaps),
        "ready_pairs": len(shown),
        "lease_expired": sum(l.lease_expired for l in labelers),
        "oracle_check": {"labels": oracle_n, "stored_as_simulated": oracle_ok, "problems": mismatches,
                         "identical_videos": sum(e["identical"] for l in labelers for e in l.log)},
        "server_stats": {
            "overall_synthetic_agreement": stats["quality"]["overall"]["synthetic_agreement"],
            "overall_left_rate": stats["quality"]["overall"]["left_rate"],
            "labelers": server_quality,
        },
        "http_requests": http.requests,
        "seconds": round(time.time() - t0, 2),
    }
    out = json.dumps(summary, indent=2)
    if a.summary:
        with open(a.summary, "w") as f:
            f.write(out + "\n")
    print(out)
    if mismatches:
        print("error: the stored labels differ from the simulated answers (see oracle_check)", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    try:
        sys.exit(main())
    except SimError as e:
        print(f"error: {e}", file=sys.stderr)
        sys.exit(1)
