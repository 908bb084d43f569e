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
appends per assignment) that `GET /api/v1/trajectories` lists. What the labeler judges is the
clip it is shown and only what a viewer can see of it: the "visible return" of the shown steps
(`visible_steps`: Pusher's distances without the control cost, Humanoid's progress and fall,
CartPole's time up), computed from the trajectory's arrays (`GET /api/v1/trajectories/{id}?
arrays=true`) over the pair's window.

The labelers are B-Pref's teachers (Lee et al. 2021; `Teacher`, presets `--teacher oracle,
stoch, mistake, skip, equal, myopic`, and pairlab's `person` (the default) and `legacy` (the
model before them: the true clip return, beta calibrated, lapses)): stochastic Bradley-Terry
with rationality beta (or beta calibrated so that the expected agreement with the synthetic
labels is `--agreement`), mistakes, "equal" below a threshold (answered `equal`, the page's 3
key), "skip" where both clips are poor (answered `cant_tell`, the page's 0 key: stored, left out
of training sets), myopic weighting gamma, and a position-biased lapse. `--self-test` runs the
teacher's unit tests; `--measure FILE.jsonl [--clip STEPS]` scores a rollout file's pairs
offline (the visible and true differences, the share a teacher sees as different).

Labelers take turns, one answer each, in a fixed order, and every random draw comes from a
generator seeded by (--seed, labeler name), a fixed number of draws per answer; with the
server's side draws fixed too (`pairlab serve --seed S`) a run repeats exactly.

`--follow-loop ID` keeps the labelers at it while the server's loop ID (`POST /api/v1/loops`)
runs: they answer whatever the queue holds, pick up the pairs each round adds (a video digest
not in the tables, or new ready pairs, reads the trajectories and pairs again and refits the
teacher's thresholds and calibration on all ready pairs), sleep `--poll` seconds (0.5) while
the queue is empty, and stop once the loop is finished, stopped or paused. With `--pace P`
they work side by side at P x a person's speed: each answer is posted P x its decision time
after the pair came on that labeler's screen (the default 0 posts at once, in turns). With
`--only-while-labeling` they take new pairs only while the loop's latest round is in its
labeling stage and still short of its labels_per_round (the loop itself does not cap a
round's labels: labelers faster than its jobs label all they are given). The summary's
`follow` says how long the queue was empty for all of them (`idle_seconds`, and the periods as
unix times), how long each had nothing to label, the loop's states as seen, and each refit of
the teacher.

At the end it prints one JSON summary: labels answered per labeler, realized agreement with the
synthetic labels, left-choice rate, the teacher's parameters, and the server's own view of the same labels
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


# ---------------------------------------------------------------------------------------------
# What a viewer sees of a clip (docs/results.md, "Simulated human labelers": the visible return)
# ---------------------------------------------------------------------------------------------

# Humanoid-v5's reward constants (src/sim/humanoid.rs): the alive bonus and the forward weight,
# and its step, 5 substeps of 0.003 s.
HUMANOID_HEALTHY = 5.0
HUMANOID_FORWARD = 1.25
HUMANOID_DT = 0.015


def _norm(v):
    return math.sqrt(sum(x * x for x in v))


def visible_steps(traj, window):
    """Per shown step, what a person watching the clip can see of how well it goes, from the
    trajectory record's arrays (docs/formats.md) over the shown steps only. `window` is the
    pair's `[start, end)`; the clip shows the states start..=min(end, T), and step t's value is
    read from the state after it (row t + 1), the frame it produces.

    - Pusher-v5: -(|object - goal| + 0.5 |fingertip - object|), both distances seen on the table
      (observations 14:17 fingertip, 17:20 object, 20:23 goal): the reward's distance terms
      without its control cost, which no video shows.
    - Humanoid-v5: 5 for each step it stays up (a fall ends the clip: the fallen twin's clip is
      shorter, and its last step, the fall, gets 0) plus 1.25 x its forward progress per second,
      from the torso's x (qpos[0]); no control or contact cost.
    - CartPole-v1: 1 per step the pole stays up (the clip ends where it falls).
    - any other env: the rewards of the shown steps (not a viewer's measure: said in the
      summary as `view: reward`).
    """
    env = traj.get("env_id")
    n = len(traj["actions"])
    start, end = min(window[0], n), min(window[1], n)
    if env == "Pusher-v5":
        obs = traj["observations"]
        out = []
        for t in range(start, end):
            o = obs[t + 1]
            tip, obj, goal = o[14:17], o[17:20], o[20:23]
            dist = _norm([a - b for a, b in zip(obj, goal)])
            near = _norm([a - b for a, b in zip(tip, obj)])
            out.append(-(dist + 0.5 * near))
        return out
    if env == "Humanoid-v5":
        qpos = traj["qpos"]
        out = []
        for t in range(start, end):
            fell = traj.get("terminated") and t == n - 1
            progress = (qpos[t + 1][0] - qpos[t][0]) / HUMANOID_DT
            out.append((0.0 if fell else HUMANOID_HEALTHY) + HUMANOID_FORWARD * progress)
        return out
    if env == "CartPole-v1":
        return [1.0] * (end - start)
    rewards = traj.get("rewards") or []
    return list(rewards[start:end])


def true_clip_return(traj, window):
    """The rewards of the shown steps: what the pair's synthetic label compares."""
    rewards = traj.get("rewards") or []
    n = len(rewards)
    return sum(rewards[min(window[0], n):min(window[1], n)])


def weighted_return(steps, window, gamma):
    """B-Pref's myopic teacher: step t of the window weighs gamma^(end - 1 - t), so the last
    shown steps count most (a clip that ended early has no value for its missing steps)."""
    if gamma == 1.0:
        return sum(steps)
    start, end = window
    return sum(r * gamma ** (end - 1 - (start + k)) for k, r in enumerate(steps))


# ---------------------------------------------------------------------------------------------
# The teachers (B-Pref, Lee et al. 2021), plus a position-biased lapse
# ---------------------------------------------------------------------------------------------

INF = float("inf")

# B-Pref's six teachers at the paper's settings (no position bias), and two of pairlab's own:
# `person`, the default (what docs/results.md's simulated-human rows use), and `legacy`, the
# model before the teachers (the true clip return, tau calibrated, 5% lapses).
PRESETS = {
    "oracle": {},
    "stoch": {"beta": 1.0},
    "mistake": {"mistake": 0.1},
    "skip": {"skip": 0.1},
    "equal": {"equal": 0.1},
    "myopic": {"gamma": 0.9},
    "person": {"beta": "calibrate", "equal": 0.05, "lapse": 0.05, "left_bias": 0.6},
    "legacy": {"beta": "calibrate", "view": "reward", "lapse": 0.05, "left_bias": 0.6},
}
TEACHER_DEFAULTS = {
    "view": "visible", "beta": INF, "mistake": 0.0, "gamma": 1.0, "equal": 0.0, "skip": 0.0,
    "lapse": 0.0, "left_bias": 0.5, "agreement": 0.95,
}


class Teacher:
    """A stochastic Bradley-Terry labeler on clip scores (the visible return, or with
    view=reward the true one), in B-Pref's order:

    1. skip: where both clips score below the `skip`-quantile of the shown clips' scores (the
       labeler cannot tell either from failing), it answers `cant_tell` (the page's 0/x key:
       stored, left out of training sets);
    2. equal: where |d| < `equal` x margin, margin = the mean |score| of the shown clips
       (B-Pref's: the mean segment return), it answers `equal` (the page's 3/= key);
    3. otherwise it prefers left with probability sigmoid(beta * d), d = score_left -
       score_right (beta = inf: the higher score; a tie: a coin flip), and
    4. with probability `mistake` answers the opposite.

    Before all of it, with probability `lapse` it ignores the clips and presses left with
    probability `left_bias`, else right (a position bias). The scores are gamma-weighted
    (`myopic`). beta = "calibrate": chosen so that the expected agreement with the synthetic
    labels over the labelled pairs is `agreement`.
    """

    def __init__(self, **kw):
        p = dict(TEACHER_DEFAULTS)
        p.update(kw)
        self.view = p["view"]
        self.beta = p["beta"]
        self.mistake = float(p["mistake"])
        self.gamma = float(p["gamma"])
        self.equal = float(p["equal"])
        self.skip = float(p["skip"])
        self.lapse = float(p["lapse"])
        self.left_bias = float(p["left_bias"])
        self.agreement = float(p["agreement"])
        self.thres_equal = 0.0
        self.thres_skip = -INF
        self.margin = None
        self.calibration = None
        if self.view not in ("visible", "reward"):
            raise SimError(f"view must be visible or reward, got {self.view!r}")
        for name in ("mistake", "equal", "skip", "lapse"):
            v = getattr(self, name)
            if not 0.0 <= v < 1.0:
                raise SimError(f"{name} must be in [0, 1), got {v}")
        if not 0.0 < self.gamma <= 1.0:
            raise SimError(f"gamma must be in (0, 1], got {self.gamma}")
        if not 0.0 <= self.left_bias <= 1.0:
            raise SimError(f"left_bias must be in [0, 1], got {self.left_bias}")
        if self.beta != "calibrate":
            self.beta = float(self.beta)
            if not self.beta > 0:
                raise SimError(f"beta must be positive (inf: deterministic), got {self.beta}")

    @staticmethod
    def from_preset(name, **overrides):
        if name not in PRESETS:
            raise SimError(f"unknown teacher {name!r}: one of {', '.join(PRESETS)}")
        p = dict(PRESETS[name])
        p.update({k: v for k, v in overrides.items() if v is not None})
        t = Teacher(**p)
        t.preset = name
        return t

    def score(self, traj, window):
        steps = visible_steps(traj, window) if self.view == "visible" else \
            (traj.get("rewards") or [])[min(window[0], len(traj["actions"])):
                                        min(window[1], len(traj["actions"]))]
        return weighted_return(steps, window, self.gamma)

    def fit(self, pairs):
        """Sets the thresholds (and beta when calibrating) from the labelled pairs: [(score_a,
        score_b, true_a, true_b, weight)], weight = labels wanted."""
        scores = sorted(s for p in pairs for s in p[:2])
        if not scores:
            raise SimError("no pair to fit the teacher's thresholds on")
        self.margin = sum(abs(s) for s in scores) / len(scores)
        self.thres_equal = self.equal * self.margin
        self.thres_skip = quantile(scores, self.skip) if self.skip > 0 else -INF
        if self.beta == "calibrate":
            self.beta, self.calibration = calibrate_beta(self, pairs, self.agreement)

    def verdict(self, sl, sr):
        """The clip-based part: 'skip', 'equal', or the probability of pressing left."""
        if max(sl, sr) < self.thres_skip:
            return "skip"
        d = sl - sr
        if self.thres_equal > 0 and abs(d) < self.thres_equal:
            return "equal"
        if d == 0:
            return 0.5
        if self.beta == INF:
            p = 1.0 if d > 0 else 0.0
        else:
            p = sigmoid(self.beta * d)
        return (1.0 - self.mistake) * p + self.mistake * (1.0 - p)

    def decide(self, rng, sl, sr):
        """One answer: (choice, decision_ms, how). Always 5 draws, whatever the branch."""
        u_lapse, u_bias, u_pref = rng.random(), rng.random(), rng.random()
        rng.random()  # kept for a fixed count: the mistake is folded into p
        z = rng.gauss(0.0, 1.0)
        if u_lapse < self.lapse:
            choice, median_ms, how = ("left" if u_bias < self.left_bias else "right"), 900.0, "lapse"
        else:
            v = self.verdict(sl, sr)
            if v == "skip":
                choice, median_ms, how = "cant_tell", 4000.0, "skip"
            elif v == "equal":
                choice, median_ms, how = "equal", 4000.0, "equal"
            else:
                choice = "left" if u_pref < v else "right"
                # Harder pairs take longer: 2.5 s for an obvious one, 5 s for a coin flip.
                median_ms = 2500.0 + 2500.0 * (1.0 - abs(2.0 * v - 1.0))
                how = "judged"
        decision_ms = int(min(60000, max(250, median_ms * math.exp(0.35 * z))))
        return choice, decision_ms, how

    def expected(self, pairs, beta):
        """Expected agreement with the synthetic labels among decisive answers (left/right) on
        pairs with unequal true returns, at this beta: a ratio of expectations, weighted by
        labels wanted. The server puts the synthetic choice left half the time, so a lapse
        agrees half the time whatever left_bias is."""
        saved, self.beta = self.beta, beta
        try:
            agree = decisive = 0.0
            for sa, sb, ta, tb, w in pairs:
                if ta == tb:
                    continue
                v = self.verdict(sa, sb) if ta > tb else self.verdict(sb, sa)
                judged = 0.0 if isinstance(v, str) else 1.0
                agree += w * (self.lapse * 0.5 + (1.0 - self.lapse) * judged * (v if judged else 0))
                decisive += w * (self.lapse + (1.0 - self.lapse) * judged)
            return agree / decisive if decisive else None
        finally:
            self.beta = saved

    def params(self):
        return {
            "preset": getattr(self, "preset", None), "view": self.view,
            "beta": None if self.beta == INF else self.beta, "beta_infinite": self.beta == INF,
            "mistake": self.mistake, "gamma": self.gamma, "equal": self.equal, "skip": self.skip,
            "lapse": self.lapse, "left_bias": self.left_bias, "margin": self.margin,
            "thres_equal": self.thres_equal,
            "thres_skip": None if self.thres_skip == -INF else self.thres_skip,
            "calibration": self.calibration,
        }


def quantile(sorted_values, q):
    """The q-quantile of sorted values (linear interpolation, numpy's default)."""
    if not sorted_values:
        return None
    pos = q * (len(sorted_values) - 1)
    lo = int(math.floor(pos))
    hi = min(lo + 1, len(sorted_values) - 1)
    return sorted_values[lo] + (sorted_values[hi] - sorted_values[lo]) * (pos - lo)


def calibrate_beta(teacher, pairs, target):
    """Bisection on log beta for E[agree](beta) = target (E rises with beta). Where even
    beta = inf falls short (clips whose visible order differs from the true one, mistakes,
    lapses), the teacher stays deterministic (beta = inf) and says so."""
    top = teacher.expected(pairs, INF)
    if top is None:
        raise SimError("no pair with unequal true returns to calibrate beta on")
    if top <= target:
        return INF, {"target": target, "reached": False, "expected": top,
                     "note": "the most this teacher agrees (beta = inf) is below the target"}
    gaps = [abs(p[0] - p[1]) for p in pairs if p[0] != p[1]]
    if not gaps:
        return INF, {"target": target, "reached": False, "expected": top, "note": "no unequal scores"}
    lo, hi = math.log(1e-6 / max(gaps)), math.log(1e6 / min(gaps))
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        e = teacher.expected(pairs, math.exp(mid))
        if e is not None and e < target:
            lo = mid
        else:
            hi = mid
    beta = math.exp(0.5 * (lo + hi))
    return beta, {"target": target, "reached": True, "expected": teacher.expected(pairs, beta),
                  "max_expected": top}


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
        # The page's keys (static/label.js): 1 left, 2 right, 3 about equal, 0 can't tell.
        key = {"left": "1", "right": "2", "equal": "3", "cant_tell": "0"}[choice]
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


def rate(num, den):
    return None if den == 0 else num / den


def tally(entries):
    """Agreement counts decisive answers (left/right) on clips with unequal true returns, as the
    server's `synthetic_agreement` does."""
    decisive = [e for e in entries if e["choice"] in ("left", "right")]
    unequal = [e for e in decisive if e["true_left"] != e["true_right"]]
    agree = sum(1 for e in unequal if (e["choice"] == "left") == (e["true_left"] > e["true_right"]))
    left = sum(1 for e in entries if e["choice"] == "left")
    vis_unequal = [e for e in unequal if e["vis_left"] != e["true_right"] and e["vis_left"] != e["vis_right"]]
    return {
        "answered": len(entries),
        "left": left,
        "right": sum(1 for e in entries if e["choice"] == "right"),
        "equal": sum(1 for e in entries if e["choice"] == "equal"),
        "cant_tell": sum(1 for e in entries if e["choice"] == "cant_tell"),
        "left_rate": rate(left, len(decisive)),
        "lapses": sum(1 for e in entries if e["how"] == "lapse"),
        "unequal_return_labels": len(unequal),
        "agree_with_synthetic": agree,
        "agreement": rate(agree, len(unequal)),
        # Where the visible and the true clip returns order the pair alike: how often what a
        # viewer can see points to the synthetic label at all.
        "visible_order_agrees": rate(
            sum(1 for e in vis_unequal
                if (e["vis_left"] > e["vis_right"]) == (e["true_left"] > e["true_right"])),
            len(vis_unequal)),
        "median_decision_ms": (
            sorted(e["decision_ms"] for e in entries)[len(entries) // 2] if entries else None
        ),
    }


def clip_windows(pairs):
    """trajectory id -> the window its pair shows ([start, end); whole episodes: None)."""
    out = {}
    for p in pairs:
        w = None if p.get("segment_start") is None else (p["segment_start"], p["segment_end"])
        for tid in (p["traj_a"], p["traj_b"]):
            out[tid] = w
    return out


def whole(traj):
    return (0, len(traj["actions"]))


def add_teacher_args(ap):
    g = ap.add_argument_group(
        "teacher", "B-Pref's teacher family (docs/results.md); a preset, and any flag given "
        "overrides the preset's value")
    g.add_argument("--teacher", default="person", choices=list(PRESETS),
                   help="preset (default person: visible return, beta calibrated to --agreement, "
                        "equal 0.05, lapse 0.05, left bias 0.6)")
    g.add_argument("--view", choices=["visible", "reward"], default=None,
                   help="what the teacher judges: visible (what the video shows, per env) or reward "
                        "(the clip's true rewards, which no viewer sees)")
    g.add_argument("--beta", default=None,
                   help="Bradley-Terry rationality (inf: deterministic; calibrate: to --agreement)")
    g.add_argument("--mistake", type=float, default=None, help="probability of flipping a judged answer")
    g.add_argument("--gamma", type=float, default=None, help="myopic weight of older steps (1: none)")
    g.add_argument("--equal", type=float, default=None,
                   help="answer 'equal' where |d| < EQUAL x the mean |clip score| (0: never)")
    g.add_argument("--skip", type=float, default=None,
                   help="answer 'cant_tell' where both clips score below this quantile of the "
                        "shown clips' scores (0: never)")
    g.add_argument("--agreement", type=float, default=None,
                   help="the agreement with synthetic labels beta=calibrate aims at (default 0.95)")
    g.add_argument("--lapse", type=float, default=None,
                   help="probability of ignoring the clips and pressing by position")
    g.add_argument("--left-bias", type=float, default=None,
                   help="in a lapse, probability of pressing left")


def teacher_from_args(a):
    beta = a.beta
    if beta is not None and beta != "calibrate":
        try:
            beta = float(beta)
        except ValueError:
            raise SimError(f"--beta must be a number, inf or calibrate, got {beta!r}")
    return Teacher.from_preset(
        a.teacher, view=a.view, beta=beta, mistake=a.mistake, gamma=a.gamma, equal=a.equal,
        skip=a.skip, agreement=a.agreement, lapse=a.lapse, left_bias=a.left_bias)


def read_jsonl(path):
    with open(path) as f:
        return [json.loads(line) for line in f if line.strip()]


def branch_clip(ta, tb, steps):
    """`pairs add --segment STEPS`'s window for a branch pair (src/data/segment.rs): from the
    branch, moved back only as far as the longer twin needs; None: whole episodes."""
    la, lb = len(ta["actions"]), len(tb["actions"])
    if steps is None:
        return None
    na, nb = ta.get("noise_window"), tb.get("noise_window")
    if not (na and nb and na[0] == nb[0]):
        raise SimError("--clip needs branch pairs (a shared noise_window start)")
    start = min(na[0], max(la, lb) - steps if max(la, lb) > steps else 0, min(la, lb) - 1)
    return (start, min(start + steps, max(la, lb)))


def measure(a):
    """Offline: the visible and true differences of a rollout file's pairs shown as clips of
    --clip steps from the branch (or whole episodes), under the teacher's thresholds."""
    trajs = read_jsonl(a.measure)
    teacher = teacher_from_args(a)
    rows = []
    for ta, tb in zip(trajs[0::2], trajs[1::2]):
        w = branch_clip(ta, tb, a.clip)
        wa = w or whole(ta)
        wb = w or whole(tb)
        rows.append((teacher.score(ta, wa), teacher.score(tb, wb),
                     true_clip_return(ta, wa), true_clip_return(tb, wb), 1))
    teacher.fit(rows)
    vis = sorted(abs(r[0] - r[1]) for r in rows)
    tru = sorted(abs(r[2] - r[3]) for r in rows)
    unequal = [r for r in rows if r[2] != r[3] and r[0] != r[1]]
    out = {
        "file": a.measure, "pairs": len(rows), "clip": a.clip,
        "median_abs_visible_diff": quantile(vis, 0.5),
        "median_abs_true_diff": quantile(tru, 0.5),
        "mean_abs_visible_clip_score": teacher.margin,
        "visible_diff_over_margin_median": quantile(vis, 0.5) / teacher.margin if teacher.margin else None,
        "share_seen_as_different": sum(1 for d in vis if d >= teacher.thres_equal) / len(vis),
        "visible_order_agrees_with_true": rate(
            sum(1 for r in unequal if (r[0] > r[1]) == (r[2] > r[3])), len(unequal)),
        "expected_agreement": teacher.expected(rows, teacher.beta),
        "teacher": teacher.params(),
    }
    print(json.dumps(out, indent=2))
    return 0


class Tables:
    """The oracle's tables, read from the admin API: video object id (SHA-256 of the MP4) ->
    trajectory, and per shown trajectory the teacher's score and the true clip return over its
    pair's shown steps; the teacher fitted (thresholds, calibrated beta) on the ready pairs.
    `refresh` reads them again (only the arrays of trajectories not seen before), and refits
    the teacher when the ready pairs changed."""

    def __init__(self, api, teacher):
        self.api = api
        self.teacher = teacher
        self.beta_spec = teacher.beta  # "calibrate" is redone on every refit
        self.by_video = {}
        self.score, self.true = {}, {}
        self.shown = []
        self.fit_rows = []
        self.expected = None
        self.history = []  # one entry per refit
        self.t0 = time.time()

    @staticmethod
    def _shown(pairs):
        return [p for p in pairs if p["wanted"] > 0 and p["ready"]]

    def refresh(self, pairs=None):
        trajectories = self.api.listing("/api/v1/trajectories")
        by_video = {}
        for t in trajectories:
            if t.get("video"):
                by_video.setdefault(t["video"], []).append(t["id"])
        self.by_video = by_video
        if pairs is None:
            pairs = self.api.listing("/api/v1/pairs")
        shown = self._shown(pairs)
        not_ready = sum(1 for p in pairs if p["wanted"] > 0 and not p["ready"])
        # What each clip shows, from its trajectory's arrays over the pair's shown steps: the
        # teacher's score and the true clip return (what the synthetic label compares).
        for tid, w in clip_windows(shown).items():
            if tid in self.score:
                continue
            traj = self.api.get(f"/api/v1/trajectories/{tid}?arrays=true")["trajectory"]
            w = w or whole(traj)
            self.score[tid], self.true[tid] = self.teacher.score(traj, w), true_clip_return(traj, w)
        if len(shown) != len(self.shown) and shown:
            self.shown = shown
            sc, tr = self.score, self.true
            self.fit_rows = [(sc[p["traj_a"]], sc[p["traj_b"]], tr[p["traj_a"]], tr[p["traj_b"]],
                              p["wanted"]) for p in shown]
            t = self.teacher
            t.beta, t.calibration = self.beta_spec, None
            t.fit(self.fit_rows)
            self.expected = t.expected(self.fit_rows, t.beta)
            self.history.append({
                "at_s": round(time.time() - self.t0, 2), "ready_pairs": len(shown),
                "beta": None if t.beta == INF else t.beta, "margin": t.margin,
                "thres_equal": t.thres_equal, "expected_agreement": self.expected,
                "calibration_reached": (t.calibration or {}).get("reached"),
            })
            print(f"teacher {json.dumps(t.params())}; expected agreement {self.expected} "
                  f"on {len(shown)} ready pairs", file=sys.stderr)
            if not_ready:
                print(f"warning: {not_ready} pairs want labels but have no videos yet", file=sys.stderr)

    def refresh_if_new(self):
        """Reads the pairs; refreshes everything when the ready pairs are not the ones known."""
        pairs = self.api.listing("/api/v1/pairs")
        if len(self._shown(pairs)) != len(self.shown):
            self.refresh(pairs)
            return True
        return False

    def side(self, lab, url):
        """The trajectory a side's video shows; an unknown digest (or a trajectory without its
        scores yet) refreshes the tables once."""
        body = lab.media(url, "video/mp4")
        digests = [hashlib.sha256(body).hexdigest()]
        digests.append(hashlib.sha256(unpadded(body)).hexdigest())
        for attempt in (0, 1):
            for d in digests:
                for tid in self.by_video.get(d) or []:
                    if tid in self.score:
                        return tid
            if attempt == 0:
                self.refresh()
        d = digests[0] if digests[0] in self.by_video else digests[1]
        tid = oracle_side(self.by_video, d, lab.name, url)
        raise SimError(f"{lab.name}: trajectory {tid} (the video at {url}) is in no ready pair")


def decide_one(lab, tables):
    """What the labeler will answer to the pair on its screen (the oldest it holds): the
    trajectories behind both sides, the teacher's answer and its decision time."""
    asg = lab.held[0]
    tl = tables.side(lab, asg["left"]["video"])
    tr = tables.side(lab, asg["right"]["video"])
    score, true = tables.score, tables.true
    # Two byte-identical videos (two clips that render the same): the labeler sees one
    # film twice, a tie whichever trajectory is which, and the oracle cannot tell the
    # sides apart either.
    identical = tl == tr
    sl, sr = (score[tl], score[tr]) if not identical else (0.0, 0.0)
    choice, ms, how = tables.teacher.decide(lab.rng, sl, sr)
    return {
        "assignment": asg["id"], "traj_left": tl, "traj_right": tr,
        "vis_left": sl, "vis_right": sr, "true_left": true[tl],
        "true_right": true[tr] if not identical else true[tl],
        "choice": choice, "decision_ms": ms, "how": how, "identical": identical,
    }


def post_one(lab, entry):
    if lab.answer(entry["assignment"], entry["choice"], entry["decision_ms"]):
        entry["at"] = round(time.time(), 3)
        lab.log.append(entry)


def answer_one(lab, tables):
    """The labeler answers the pair on its screen at once."""
    post_one(lab, decide_one(lab, tables))


def follow_loop(a, api, labelers, tables, active, ask_again):
    """--follow-loop: label whatever the queue holds until the loop is no longer running
    (finished, stopped or paused); a labeler with nothing on screen asks the queue again every
    --poll seconds, and new ready pairs are looked for while the queue is empty.

    The labelers work side by side in simulated time: each answer is posted --pace x its
    decision time after the pair came on the labeler's screen (--pace 0: at once, in turns),
    the labeler due first going first. Returns the loop's end state and the idle time: wall
    seconds during which no labeler held anything (summed, and as [start, end] unix-time
    periods), and per labeler the seconds it had nothing to label."""
    path = f"/api/v1/loops/{a.follow_loop}"
    t0 = time.time()
    state, gate, checked_at = None, True, 0.0
    gated = 0.0  # of the idle seconds, those the loop was not asking for labels
    idle, periods = 0.0, []
    idle_since = None
    for lab in labelers:
        lab.pending = None
        lab.asked_at = t0
        lab.idle = 0.0
        lab.idle_since = t0

    def check():
        """Reads the loop: its state, and with --only-while-labeling whether its latest round
        is waiting for labels it does not have yet (the gate)."""
        nonlocal state, checked_at, gate
        v = api.get(path)
        s = v["state"]
        checked_at = time.time()
        if a.only_while_labeling:
            last = (v.get("rounds") or [None])[-1] or {}
            want = v["config"]["labels_per_round"]
            gate = last.get("stage") == "labeling" and (last.get("new_labels") or 0) < want
        if s != state:
            states.append({"at": round(checked_at, 2), "state": s})
        state = s
        return s == "running"

    states = []
    check()

    def end_idle(now):
        nonlocal idle, idle_since
        if idle_since is not None:
            idle += now - idle_since
            periods.append([round(idle_since, 2), round(now, 2)])
            idle_since = None

    def lab_idle(lab, now):
        # A labeler is idle while no pair is on its screen (a lease it holds while the loop is
        # not asking for labels is not work).
        if lab.pending is not None and lab.idle_since is not None:
            lab.idle += now - lab.idle_since
            lab.idle_since = None
        elif lab.pending is None and lab.idle_since is None:
            lab.idle_since = now

    pairs_checked = 0.0
    while state == "running":
        now = time.time()
        if now - checked_at >= a.check_secs and not check():
            break
        for lab in labelers:
            wants = gate and (a.max_labels is None or len(lab.log) < a.max_labels)
            if wants and not lab.held and now - lab.asked_at >= a.poll:
                lab.queue()
                lab.asked_at = time.time()
            lab_idle(lab, time.time())
            if gate and lab.pending is None and active(lab):
                entry = decide_one(lab, tables)
                entry["due"] = time.time() + a.pace * entry["decision_ms"] / 1000.0
                lab.pending = entry
            lab_idle(lab, time.time())
        busy = [lab for lab in labelers if lab.pending is not None]
        if busy:
            end_idle(time.time())
            lab = min(busy, key=lambda l: l.pending["due"])
            wait = lab.pending["due"] - time.time()
            if wait > 0:
                time.sleep(min(wait, a.poll))
                continue
            entry, lab.pending = lab.pending, None
            del entry["due"]
            post_one(lab, entry)
            lab_idle(lab, time.time())
            continue
        # Nobody holds a pair (or the loop is not asking for labels): the loop is generating,
        # scoring or training (or done).
        if idle_since is None:
            idle_since = time.time()
        if not check():
            break
        closed = not gate
        s0 = time.time()
        time.sleep(a.poll)
        if closed:
            gated += time.time() - s0
        if time.time() - pairs_checked >= max(a.poll, 2.0):
            tables.refresh_if_new()
            pairs_checked = time.time()
    now = time.time()
    end_idle(now)
    for lab in labelers:
        if lab.idle_since is not None:
            lab.idle += now - lab.idle_since
            lab.idle_since = None
    return {
        "loop": a.follow_loop, "final_state": state, "states": states, "pace": a.pace,
        "idle_seconds": round(idle, 2), "idle_periods": periods,
        "only_while_labeling": a.only_while_labeling,
        "idle_seconds_loop_not_asking": round(gated, 2),
        "idle_seconds_per_labeler": {lab.name: round(lab.idle, 2) for lab in labelers},
        "seconds": round(now - t0, 2), "teacher_refits": tables.history,
        "unanswered_at_end": sum(1 for lab in labelers if lab.pending is not None),
    }


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--base", help="the server, e.g. http://127.0.0.1:8080 (loopback only)")
    tok = ap.add_mutually_exclusive_group()
    tok.add_argument("--token", help="an admin token (creates the labelers)")
    tok.add_argument("--token-file", help="a file holding the admin token")
    ap.add_argument("--labelers", type=int, default=3, help="how many simulated labelers (default 3)")
    ap.add_argument("--first", type=int, default=1, help="first labeler number: sim-FIRST, ... (default 1)")
    ap.add_argument("--seed", type=int, default=0, help="seed of the labelers' draws (default 0)")
    ap.add_argument("--max-labels", type=int, default=None, help="stop each labeler after this many answers")
    ap.add_argument("--summary", help="also write the JSON summary to this file")
    ap.add_argument("--follow-loop", type=int, metavar="ID", default=None,
                    help="keep labeling until loop ID is no longer running (finished, stopped or "
                         "paused): new pairs are picked up as they appear, and an empty queue is "
                         "waited out (idle time in the summary)")
    ap.add_argument("--poll", type=float, default=0.5,
                    help="with --follow-loop: seconds to sleep when the queue is empty (default 0.5)")
    ap.add_argument("--pace", type=float, default=0.0,
                    help="with --follow-loop: each answer is posted PACE x its decision time after "
                         "the pair came on screen, the labelers side by side (1: a person's "
                         "speed; default 0: at once)")
    ap.add_argument("--only-while-labeling", action="store_true",
                    help="with --follow-loop: take new pairs only while the loop's latest round "
                         "is labeling and has fewer new labels than labels_per_round (a pair "
                         "already on screen is still answered), so the loop's label budget holds")
    ap.add_argument("--check-secs", type=float, default=5.0,
                    help="with --follow-loop: how often the loop's state is read while labeling "
                         "(default 5 s)")
    ap.add_argument("--self-test", action="store_true", help="run the teacher's unit tests and exit")
    ap.add_argument("--measure", metavar="JSONL",
                    help="no server: the visible and true differences of a rollout file's pairs")
    ap.add_argument("--clip", type=int, default=None,
                    help="with --measure: clips of this many steps from the branch (default: whole episodes)")
    add_teacher_args(ap)
    a = ap.parse_args()
    if a.self_test:
        return self_test()
    if a.measure:
        return measure(a)
    if not a.base or not (a.token or a.token_file):
        raise SimError("--base and --token or --token-file are needed (or --self-test, --measure)")

    check_loopback(a.base)
    if a.labelers < 1 or a.first < 1:
        raise SimError("--labelers and --first must be at least 1")
    teacher = teacher_from_args(a)
    token = a.token
    if a.token_file:
        with open(a.token_file) as f:
            token = f.read().strip()
    t0 = time.time()
    http = Http(a.base)
    api = Api(http, token)

    tables = Tables(api, teacher)
    tables.refresh()
    if not a.follow_loop and not tables.shown:
        raise SimError("no ready pair wants human labels (render them first)")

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

    def ask_again():
        # Nothing held: ask once more (a lease that ran out puts its pair back).
        for lab in labelers:
            if a.max_labels is None or len(lab.log) < a.max_labels:
                lab.queue()

    follow = None
    if a.follow_loop is None:
        while True:
            if not any(active(l) for l in labelers):
                ask_again()
                if not any(active(l) for l in labelers):
                    break
            for lab in labelers:
                if active(lab):
                    answer_one(lab, tables)
    else:
        follow = follow_loop(a, api, labelers, tables, active, ask_again)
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
            if e["choice"] in ("left", "right"):
                want = e["traj_left"] if e["choice"] == "left" else e["traj_right"]
                same_traj = s["chosen_traj"] == want or e["identical"]
            else:
                same_traj = s["chosen_traj"] is None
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
        "teacher": teacher.params(),
        "labelers": {lab.name: tally(lab.log) for lab in labelers},
        "labels_answered": {lab.name: len(lab.log) for lab in labelers},
        "total": total,
        "realized_agreement": total["agreement"],
        "left_choice_rate": total["left_rate"],
        "expected_agreement": tables.expected,
        "calibration_pairs": sum(1 for r in tables.fit_rows if r[2] != r[3]),
        "ready_pairs": len(tables.shown),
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
    if follow is not None:
        summary["follow"] = follow
        summary["idle_seconds"] = follow["idle_seconds"]
    out = json.dumps(summary, indent=2)
    if a.summary:
        with open(a.summary, "w") as f:
            f.write(out + "\n")
    print(out)
    if mismatches:
        print("error: the stored labels differ from the simulated answers (see oracle_check)", file=sys.stderr)
        return 1
    return 0



def self_test():
    """The teacher's math, checked without a server (tests/it/simulated_labelers.rs runs it)."""
    import unittest

    def pusher(tip, obj, goal, ctrl=0.0, n=3):
        # Observation rows 0..n; only 14:23 matter to the visible return.
        row = [0.0] * 14 + list(tip) + list(obj) + list(goal)
        return {"env_id": "Pusher-v5", "actions": [[ctrl] * 7] * n,
                "observations": [row] * (n + 1), "rewards": [-1.0 - ctrl] * n}

    class T(unittest.TestCase):
        def test_stoch_is_bradley_terry_and_mistake_flips(self):
            t = Teacher.from_preset("stoch")
            self.assertAlmostEqual(t.verdict(1.0, 0.0), sigmoid(1.0))
            self.assertAlmostEqual(t.verdict(0.0, 2.0), sigmoid(-2.0))
            m = Teacher.from_preset("mistake")
            self.assertAlmostEqual(m.verdict(1.0, 0.0), 0.9)
            self.assertAlmostEqual(m.verdict(0.0, 1.0), 0.1)
            self.assertEqual(Teacher.from_preset("oracle").verdict(0.3, 0.3), 0.5)

        def test_equal_below_a_share_of_the_margin_and_skip_below_a_quantile(self):
            e = Teacher.from_preset("equal")
            e.fit([(-10.0, -10.5, 0, 1, 1), (-9.0, -11.0, 0, 1, 1)])
            self.assertAlmostEqual(e.margin, 10.125)
            self.assertEqual(e.verdict(-10.0, -10.5), "equal")  # |d| 0.5 < 1.0125
            self.assertEqual(e.verdict(-9.0, -11.0), 1.0)
            s = Teacher.from_preset("skip")
            s.fit([(float(i), float(i + 1), 0, 1, 1) for i in range(0, 20, 2)])
            # Scores 0..19: the 0.1-quantile is 1.9; both below it: can't tell.
            self.assertAlmostEqual(s.thres_skip, 1.9)
            self.assertEqual(s.verdict(0.0, 1.0), "skip")
            self.assertEqual(s.verdict(0.0, 2.0), 0.0)

        def test_myopic_weighs_the_last_steps_most(self):
            self.assertAlmostEqual(weighted_return([1.0, 1.0, 1.0], (5, 8), 0.5), 1.75)
            # A clip that ended a step early (a fall) lacks the last step's weight 1.
            self.assertAlmostEqual(weighted_return([1.0, 1.0], (5, 8), 0.5), 0.75)
            self.assertEqual(weighted_return([1.0, 2.0], (0, 2), 1.0), 3.0)
            t = Teacher.from_preset("myopic", view="reward")
            late = {"env_id": "X", "actions": [0] * 4, "rewards": [0, 0, 0, 1.0]}
            early = {"env_id": "X", "actions": [0] * 4, "rewards": [1.0, 0, 0, 0]}
            self.assertGreater(t.score(late, (0, 4)), t.score(early, (0, 4)))

        def test_calibration_reaches_its_target_or_says_it_cannot(self):
            # Visible scores that order some pairs against their true returns (i % 5 == 0).
            rows = [(float(i % 7) * 0.1, 0.0, -1.0 if i % 5 == 0 else 1.0, 0.0, 1 + i % 2)
                    for i in range(1, 60)]
            t = Teacher(beta="calibrate", agreement=0.6)
            t.fit(rows)
            self.assertTrue(t.calibration["reached"])
            self.assertAlmostEqual(t.expected(rows, t.beta), 0.6, places=6)
            es = [t.expected(rows, b) for b in (0.1, 1.0, 10.0, 100.0, INF)]
            self.assertEqual(es, sorted(es))
            self.assertAlmostEqual(t.expected(rows, 1e-9), 0.5, places=6)
            bad = [(1.0, 0.0, 0.0, 1.0, 1)] * 3 + [(1.0, 0.0, 1.0, 0.0, 1)]
            u = Teacher(beta="calibrate", agreement=0.95)
            u.fit(bad)
            self.assertEqual(u.beta, INF)
            self.assertFalse(u.calibration["reached"])
            self.assertAlmostEqual(u.calibration["expected"], 0.25)
            # Lapses agree half the time, and equal answers are not decisive.
            lap = Teacher(lapse=0.2)
            self.assertAlmostEqual(lap.expected([(1.0, 0.0, 1.0, 0.0, 1)], INF), 0.9)
            eq = Teacher(equal=0.5, lapse=0.2)
            eq.fit([(1.0, 1.1, 1.0, 0.0, 1)])
            self.assertAlmostEqual(eq.expected([(1.0, 1.1, 1.0, 0.0, 1)], INF), 0.5)

        def test_each_answer_takes_five_draws_and_follows_its_probabilities(self):
            t = Teacher.from_preset("stoch", lapse=0.2, left_bias=0.9)
            rng = random.Random(1)
            n, left, lapses = 20000, 0, 0
            for i in range(n):
                probe = random.Random()
                probe.setstate(rng.getstate())
                c, ms, how = t.decide(rng, *((1.0, 0.0) if i % 2 else (5.0, 5.0)))
                for _ in range(4):
                    probe.random()
                probe.gauss(0.0, 1.0)
                self.assertEqual(probe.getstate(), rng.getstate())
                left += c == "left" and i % 2 == 1
                lapses += how == "lapse"
                self.assertTrue(250 <= ms <= 60000)
            want = 0.2 * 0.9 + 0.8 * sigmoid(1.0)
            self.assertLess(abs(left / (n / 2) - want), 0.02)
            self.assertLess(abs(lapses / n - 0.2), 0.015)

        def test_equal_and_skip_answer_through_the_pages_keys(self):
            e = Teacher(equal=0.5)
            e.fit([(-1.0, -1.1, 0, 1, 1)])
            self.assertEqual(e.decide(random.Random(0), -1.0, -1.1)[0], "equal")
            s = Teacher(skip=0.5)
            s.fit([(0.0, 1.0, 0, 1, 1), (2.0, 3.0, 0, 1, 1)])
            self.assertEqual(s.decide(random.Random(0), 0.0, 1.0)[0], "cant_tell")

        def test_pusher_sees_distances_not_the_control_cost(self):
            t = Teacher(view="visible")
            calm = pusher((0, 0, 0), (1, 0, 0), (1, 2, 0), ctrl=0.0)
            wild = pusher((0, 0, 0), (1, 0, 0), (1, 2, 0), ctrl=5.0)
            self.assertEqual(t.score(calm, (0, 3)), t.score(wild, (0, 3)))
            self.assertAlmostEqual(t.score(calm, (0, 3)), -3 * (2.0 + 0.5 * 1.0))
            r = Teacher(view="reward")
            self.assertGreater(r.score(calm, (0, 3)), r.score(wild, (0, 3)))
            closer = pusher((0, 0, 0), (1, 0, 0), (1, 1, 0))
            self.assertGreater(t.score(closer, (1, 3)), t.score(calm, (1, 3)))
            self.assertEqual(len(visible_steps(calm, (1, 3))), 2)

        def test_humanoid_sees_progress_and_the_fall(self):
            def h(xs, fell):
                return {"env_id": "Humanoid-v5", "actions": [[0.0]] * (len(xs) - 1),
                        "qpos": [[x] for x in xs], "terminated": fell}
            up = h([0.0, 0.015, 0.03, 0.045], False)
            self.assertAlmostEqual(sum(visible_steps(up, (0, 3))), 3 * (5 + 1.25))
            down = h([0.0, 0.015, 0.03], True)
            # The shorter clip (it fell): one step fewer, and the fall itself gets no alive bonus.
            self.assertAlmostEqual(sum(visible_steps(down, (0, 3))), 5 + 2 * 1.25)
            self.assertEqual(visible_steps({"env_id": "CartPole-v1", "actions": [0] * 9},
                                           (4, 20)), [1.0] * 5)

        def test_the_branch_clip_is_segment_rs_window(self):
            def tr(n, b):
                return {"actions": [0] * n, "noise_window": [b, b + 1]}
            self.assertEqual(branch_clip(tr(100, 30), tr(80, 30), 25), (30, 55))
            self.assertEqual(branch_clip(tr(100, 70), tr(80, 70), 25), (70, 95))
            self.assertEqual(branch_clip(tr(100, 90), tr(80, 90), 25), (75, 100))
            self.assertEqual(branch_clip(tr(100, 60), tr(40, 60), 25), (39, 64))

        def test_bad_parameters_are_named(self):
            for kw in ({"mistake": 1.0}, {"gamma": 0.0}, {"beta": -1.0}, {"view": "eyes"}):
                with self.assertRaises(SimError):
                    Teacher(**kw)
            with self.assertRaises(SimError):
                Teacher.from_preset("nobody")

    suite = unittest.defaultTestLoader.loadTestsFromTestCase(T)
    result = unittest.TextTestRunner(stream=sys.stderr, verbosity=2).run(suite)
    print(json.dumps({"self_test": {"run": result.testsRun, "failures": len(result.failures),
                                    "errors": len(result.errors)}}))
    return 0 if result.wasSuccessful() else 1

if __name__ == "__main__":
    try:
        sys.exit(main())
    except SimError as e:
        print(f"error: {e}", file=sys.stderr)
        sys.exit(1)
