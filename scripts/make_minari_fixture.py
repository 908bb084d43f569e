"""Records the small, real Minari datasets that tests/it/minari.rs imports.

Minari's hub is unreachable from here, so the test data is made with Minari itself (0.5.4, the
HDF5 backend) on Gymnasium 1.4.0 + MuJoCo 3.17.0 Pusher-v5, exactly as a user would make one.

Made with (the venv is not part of the repository; `minari[create]` pulls jax, which
DataCollector needs):

    python3 -m venv ~/.cache/pairlab-minari/venv
    ~/.cache/pairlab-minari/venv/bin/pip install "minari[create]==0.5.4" \
        "gymnasium[mujoco]==1.4.0" "mujoco==3.17.0" "h5py==3.16.0"
    ~/.cache/pairlab-minari/venv/bin/python scripts/make_minari_fixture.py tests/fixtures/minari

It writes, under the output folder:

  pusher-test-v0/data/{main_data.hdf5,metadata.json}
      3 episodes, record_infos=False (Minari's default): seeds 0, 1, 2; uniform-random float32
      actions from numpy's default_rng(100 + seed). Episode 0 runs into the 100-step TimeLimit;
      episode 1 is cut after 40 steps by the next reset and episode 2 after 25 steps by
      create_dataset (Minari marks both truncated on their last step).
  pusher-states-v0/data/{main_data.hdf5,metadata.json}
      2 episodes of 30 steps (seeds 7, 8), record_infos=True with a StepDataCallback that records
      MuJoCo's full qpos/qvel and the reward terms (the same keys at reset and at every step, as
      Minari requires; the reset row of a reward term is NaN).
  humanoid-test-v0/data/{main_data.hdf5,metadata.json}
      2 Humanoid-v5 episodes (seeds 0, 1), record_infos=False, uniform-random actions from
      default_rng(100 + seed) until the humanoid falls (terminated on the last step).
  expected.json.gz
      (gzip, no timestamp) what this script itself passed to and got from the env (before Minari stored anything), per
      dataset and episode: seed, observations, actions, rewards, terminations, truncations. Floats
      are written by Python's repr (shortest round trip), so reading them back is exact.

The recording is deterministic: the same packages give the same arrays (HDF5 files may differ in
bytes that carry no data).
"""

import gzip
import json
import os
import shutil
import sys
import tempfile

import gymnasium as gym
import minari
import numpy as np
from minari import DataCollector, StepDataCallback


class StatesCallback(StepDataCallback):
    """Adds qpos, qvel and the reward terms to every step's infos (NaN terms at reset)."""

    TERMS = ("reward_dist", "reward_ctrl", "reward_near")

    def __call__(self, env, obs, info, action=None, rew=None, terminated=None, truncated=None):
        data = env.unwrapped.data
        infos = {
            "qpos": np.array(data.qpos, dtype=np.float64),
            "qvel": np.array(data.qvel, dtype=np.float64),
        }
        for k in self.TERMS:
            infos[k] = np.float64(info.get(k, np.nan))
        return super().__call__(env, obs, infos, action, rew, terminated, truncated)


def record(out, dataset_id, folder, episodes, env_id="Pusher-v5", **collector_kwargs):
    """episodes: [(seed, steps or None for "until the episode ends")]."""
    env = DataCollector(gym.make(env_id), data_format="hdf5", **collector_kwargs)
    expected = []
    for seed, steps in episodes:
        rng = np.random.default_rng(100 + seed)
        obs, _ = env.reset(seed=seed)
        ep = {"seed": seed, "observations": [obs.tolist()], "actions": [], "rewards": [],
              "terminations": [], "truncations": []}
        low, high = env.action_space.low, env.action_space.high
        while True:
            action = rng.uniform(low, high).astype(np.float32)
            obs, reward, terminated, truncated, _ = env.step(action)
            ep["observations"].append(obs.tolist())
            ep["actions"].append(action.tolist())
            ep["rewards"].append(float(reward))
            ep["terminations"].append(bool(terminated))
            ep["truncations"].append(bool(truncated))
            if terminated or truncated or (steps is not None and len(ep["actions"]) == steps):
                break
        # Minari force-truncates an episode that is still open at the next reset/create_dataset.
        ep["truncations"][-1] = ep["truncations"][-1] or not ep["terminations"][-1]
        expected.append(ep)
    env.create_dataset(
        dataset_id=dataset_id,
        algorithm_name="uniform random, numpy default_rng(100 + seed)",
        author="pairlab tests",
        description="pairlab's Minari import fixture (scripts/make_minari_fixture.py)",
    )
    env.close()
    src = os.path.join(os.environ["MINARI_DATASETS_PATH"], dataset_id)
    dst = os.path.join(out, folder)
    shutil.rmtree(dst, ignore_errors=True)
    shutil.copytree(src, dst)
    return expected


def main():
    out = sys.argv[1] if len(sys.argv) > 1 else "tests/fixtures/minari"
    assert minari.__version__ == "0.5.4", minari.__version__
    os.makedirs(out, exist_ok=True)
    with tempfile.TemporaryDirectory() as tmp:
        os.environ["MINARI_DATASETS_PATH"] = tmp
        expected = {
            "pusher-test-v0": record(out, "pusher/test-v0", "pusher-test-v0",
                                     [(0, None), (1, 40), (2, 25)]),
            "pusher-states-v0": record(out, "pusher/states-v0", "pusher-states-v0",
                                       [(7, 30), (8, 30)], record_infos=True,
                                       step_data_callback=StatesCallback),
            "humanoid-test-v0": record(out, "humanoid/test-v0", "humanoid-test-v0",
                                       [(0, None), (1, None)], env_id="Humanoid-v5"),
        }
    text = json.dumps(expected, separators=(",", ":")) + "\n"
    with open(os.path.join(out, "expected.json.gz"), "wb") as f:
        f.write(gzip.compress(text.encode(), mtime=0))
    for name in expected:
        size = sum(os.path.getsize(os.path.join(r, n))
                   for r, _, ns in os.walk(os.path.join(out, name)) for n in ns)
        print(f"{name}: {len(expected[name])} episodes, {size} bytes")


if __name__ == "__main__":
    main()
