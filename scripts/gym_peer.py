"""Gymnasium 1.4.0 + MuJoCo 3.17.0 as pairlab's reference peer.

Run with the venv that scripts/setup.sh makes:  .deps/venv/bin/python scripts/gym_peer.py ...

  record --out tests/fixtures/gym   Records reference trajectories with Gymnasium itself, in
                                    pairlab's trajectory format (docs/formats.md) plus per-step
                                    extras, and NumPy RNG draws. `make fixtures` runs this.
  frames [--out DIR]                Gymnasium's rgb_array frames of known states (render parity).
  render-bench [--frames N]         Gymnasium's render fps (JSON), for src/bin/bench_render.rs.
  bench [--seconds S]               Gymnasium's env.step/s (JSON), for src/bin/bench_sim.rs.
  replay FILE.jsonl [--json OUT]    Replays pairlab trajectories through Gymnasium (reset with the
                                    recorded seed, the recorded float32 actions) and prints the
                                    largest difference of every field, as JSON.
"""
import argparse
import gzip
import json
import math
import os
import sys

os.environ.setdefault("MUJOCO_GL", "osmesa")

import gymnasium as gym
import mujoco
import numpy as np
from gymnasium.envs.mujoco.humanoid_v4 import HumanoidEnv as HumanoidV4

assert gym.__version__ == "1.4.0", gym.__version__
assert mujoco.__version__ == "3.17.0", mujoco.__version__

TERMS = {
    "Pusher-v5": ["reward_dist", "reward_ctrl", "reward_near"],
    "Humanoid-v5": ["reward_survive", "reward_forward", "reward_ctrl", "reward_contact"],
    "CartPole-v1": [],
}


def flist(a):
    return [float(x) for x in np.asarray(a, dtype=np.float64).ravel()]


def state(env):
    u = env.unwrapped
    if hasattr(u, "data"):
        return flist(u.data.qpos), flist(u.data.qvel)
    x, x_dot, th, th_dot = u.state
    return [float(x), float(th)], [float(x_dot), float(th_dot)]


def run(env_id, seed, actions, obs376=False, stop_at_end=True, policy="fixture"):
    """Steps Gymnasium's env with the given actions; returns a pairlab trajectory (+extras)."""
    env = gym.make(env_id)
    obs, _ = env.reset(seed=seed)
    q0, v0 = state(env)
    traj = {
        "env_id": env_id, "seed": seed, "policy": policy,
        "qpos0": q0, "qvel0": v0,
        "observations": [flist(obs)], "actions": [], "rewards": [],
        "reward_terms": {k: [] for k in TERMS[env_id]},
        "terminated": False, "truncated": False,
        "qpos": [q0], "qvel": [v0],
        "step_terminated": [], "step_truncated": [],
    }
    if obs376:
        traj["obs_layout"] = "v4-376"
        traj["observations_376"] = [flist(HumanoidV4._get_obs(env.unwrapped))]
    steps = range(len(actions)) if not callable(actions) else range(10**9)
    for i in steps:
        a = actions(obs) if callable(actions) else actions[i]
        if env_id == "CartPole-v1":
            a = int(a)
            traj["actions"].append(a)
        else:
            a = np.asarray(a, dtype=np.float32)
            traj["actions"].append([float(x) for x in a])
        obs, r, term, trunc, info = env.step(a)
        q, v = state(env)
        traj["observations"].append(flist(obs))
        traj["rewards"].append(float(r))
        for k in TERMS[env_id]:
            traj["reward_terms"][k].append(float(info[k]))
        traj["qpos"].append(q)
        traj["qvel"].append(v)
        traj["step_terminated"].append(bool(term))
        traj["step_truncated"].append(bool(trunc))
        if obs376:
            traj["observations_376"].append(flist(HumanoidV4._get_obs(env.unwrapped)))
        traj["terminated"], traj["truncated"] = bool(term), bool(trunc)
        if stop_at_end and (term or trunc):
            break
    env.close()
    return traj


def uniform_actions(env_id, n, seed, scale=1.0):
    env = gym.make(env_id)
    rng = np.random.default_rng(seed)
    if env_id == "CartPole-v1":
        return [int(x) for x in rng.integers(0, 2, size=n)]
    lo, hi = env.action_space.low, env.action_space.high
    return [(rng.uniform(lo, hi) * scale).astype(np.float32) for _ in range(n)]


def record(out):
    os.makedirs(out, exist_ok=True)
    fixtures = {
        # Full 100-step episodes; the last one pushes far past the control range
        # (MuJoCo clamps, the control cost does not).
        "pusher.json.gz": [run("Pusher-v5", s, uniform_actions("Pusher-v5", 100, 100 + s, sc))
                           for s, sc in [(0, 1.0), (1, 1.0), (2**32 + 7, 1.0), (3, 3.0)]],
        # Random actions until the humanoid falls (terminated), and one episode that goes on
        # stepping past termination until it lies on the floor (many contacts, cfrc_ext large),
        # with the v4 376-entry observation recorded alongside.
        "humanoid.json.gz": [run("Humanoid-v5", s, uniform_actions("Humanoid-v5", 1000, 200 + s))
                             for s in [0, 1]]
        + [run("Humanoid-v5", 5, uniform_actions("Humanoid-v5", 150, 205, 1.5), obs376=True,
               stop_at_end=False)],
        # Random actions (falls within a few dozen steps), and a balancing controller that runs
        # into the 500-step time limit.
        "cartpole.json.gz": [run("CartPole-v1", s, uniform_actions("CartPole-v1", 500, 300 + s))
                             for s in [0, 1]]
        + [run("CartPole-v1", 2, lambda o: int(o[2] + 0.5 * o[3] + 0.01 * o[0] + 0.1 * o[1] > 0))],
    }
    for name, trajs in fixtures.items():
        with gzip.open(os.path.join(out, name), "wt") as f:
            for t in trajs:
                f.write(json.dumps(t) + "\n")
        print(name, [len(t["rewards"]) for t in trajs])
    # NumPy's generator as Gymnasium seeds it: raw 64-bit words and uniform draws.
    draws = []
    for s in [0, 1, 42, 12345, 2**31 - 1, 2**32 - 1, 2**32, 2**32 + 7, 2**63 + 3, 2**64 - 1]:
        bg = np.random.PCG64(np.random.SeedSequence(s))
        raw = [str(int(x)) for x in bg.random_raw(6)]
        rng, _ = gym.utils.seeding.np_random(s)
        uni = flist(rng.uniform(-0.3, 0.2, size=6))
        draws.append({"seed": str(s), "raw_u64": raw, "uniform_m03_02": uni})
    with open(os.path.join(out, "numpy_rng.json"), "w") as f:
        json.dump(draws, f, indent=1)
    print("numpy_rng.json", len(draws))


def frames(out):
    """Gymnasium's own rgb_array frames (MUJOCO_GL=osmesa, default 480x480 camera) with the states
    they show, for the pixel-parity test of pairlab's `gymnasium` camera and preset."""
    import imageio

    os.makedirs(out, exist_ok=True)
    plan = {"Pusher-v5": (0, [0, 15, 60]), "Humanoid-v5": (0, [0, 8, 20])}
    index = []
    for env_id, (seed, keep) in plan.items():
        env = gym.make(env_id, render_mode="rgb_array")
        env.reset(seed=seed)
        acts = uniform_actions(env_id, max(keep), 400 + seed)
        states = []
        for t in range(max(keep) + 1):
            if t > 0:
                env.step(acts[t - 1])
            # Render every step, as a video would: the camera is placed at the first render.
            frame = env.render()
            if t in keep:
                q, v = state(env)
                name = f"{env_id.split('-')[0].lower()}_{t:03d}.png"
                imageio.imwrite(os.path.join(out, name), frame)
                states.append({"step": t, "qpos": q, "qvel": v, "png": name})
        env.close()
        index.append({"env_id": env_id, "seed": seed, "frames": states})
        print(env_id, [f["png"] for f in states])
    with open(os.path.join(out, "frames.json"), "w") as f:
        json.dump(index, f)


def render_bench(n_frames):
    """Gymnasium's rgb_array render alone, frames/s (as ../shared/anchors/gym_bench.py measures)."""
    import time
    out = {}
    for env_id in ["Pusher-v5", "Humanoid-v5"]:
        env = gym.make(env_id, render_mode="rgb_array")
        env.reset(seed=0)
        env.render()  # context creation outside the timing
        acts = uniform_actions(env_id, n_frames, 0, 0.3)
        spent = 0.0
        for a in acts:
            _, _, term, trunc, _ = env.step(a)
            if term or trunc:
                env.reset()
            t0 = time.perf_counter()
            env.render()
            spent += time.perf_counter() - t0
        env.close()
        out[env_id] = n_frames / spent
    print(json.dumps(out))


def maxdiff(a, b):
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    if a.shape != b.shape:
        return math.inf
    return float(np.max(np.abs(a - b))) if a.size else 0.0


def trajectories(path):
    """The trajectories of a pairlab file: Parquet (read with pyarrow, as a user would) or JSON lines."""
    with open(path, "rb") as f:
        parquet = f.read(4) == b"PAR1"
    if parquet:
        import pyarrow.parquet as pq
        for t in pq.read_table(path).to_pylist():
            t["reward_terms"] = t.get("reward_terms") or {}
            yield t
    else:
        with open(path) as f:
            for line in f:
                yield json.loads(line)


def replay(path, json_out):
    report = []
    if True:
        for t in trajectories(path):
            ref = run(t["env_id"], t["seed"], t["actions"], stop_at_end=True)
            d = {
                "env_id": t["env_id"], "seed": t["seed"], "steps": len(t["rewards"]),
                "gym_steps": len(ref["rewards"]),
                "qpos0": maxdiff(t["qpos0"], ref["qpos0"]),
                "qvel0": maxdiff(t["qvel0"], ref["qvel0"]),
                "observations": maxdiff(t["observations"], ref["observations"]),
                "rewards": maxdiff(t["rewards"], ref["rewards"]),
                "qpos": maxdiff(t["qpos"], ref["qpos"]),
                "qvel": maxdiff(t["qvel"], ref["qvel"]),
                "terminated_same": t["terminated"] == ref["terminated"],
                "truncated_same": t["truncated"] == ref["truncated"],
            }
            for k in TERMS[t["env_id"]]:
                d["term:" + k] = maxdiff(t["reward_terms"][k], ref["reward_terms"][k])
            report.append(d)
    text = json.dumps(report, indent=1)
    if json_out:
        with open(json_out, "w") as f:
            f.write(text)
    print(text)


def bench(seconds):
    """env.step/s with uniform random float32 actions, resetting on episode end; JSON on stdout."""
    import time
    out = {}
    for env_id in ["Pusher-v5", "Humanoid-v5", "CartPole-v1"]:
        rates = []
        for r in range(3):
            env = gym.make(env_id)
            acts = uniform_actions(env_id, 4096, r)
            env.reset(seed=r)
            episode, steps, t0 = r, 0, time.perf_counter()
            while True:
                for i in range(256):
                    _, _, term, trunc, _ = env.step(acts[(steps + i) % len(acts)])
                    if term or trunc:
                        episode += 1
                        env.reset(seed=episode)
                steps += 256
                if time.perf_counter() - t0 >= seconds:
                    break
            rates.append(steps / (time.perf_counter() - t0))
            env.close()
        out[env_id] = sorted(rates)[1]
    print(json.dumps(out))


def main():
    ap = argparse.ArgumentParser()
    sub = ap.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("record")
    r.add_argument("--out", default="tests/fixtures/gym")
    p = sub.add_parser("replay")
    p.add_argument("file")
    p.add_argument("--json", default=None)
    fr = sub.add_parser("frames")
    fr.add_argument("--out", default="tests/fixtures/gym/frames")
    rb = sub.add_parser("render-bench")
    rb.add_argument("--frames", type=int, default=60)
    b = sub.add_parser("bench")
    b.add_argument("--seconds", type=float, default=2.0)
    args = ap.parse_args()
    if args.cmd == "record":
        record(args.out)
    elif args.cmd == "frames":
        frames(args.out)
    elif args.cmd == "render-bench":
        render_bench(args.frames)
    elif args.cmd == "bench":
        bench(args.seconds)
    else:
        replay(args.file, args.json)


if __name__ == "__main__":
    main()
