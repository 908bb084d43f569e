"""The SAC peer for docs/perf.md: Stable-Baselines3's SAC on Gymnasium's Humanoid-v5 with the
settings `pairlab train sac` uses (SB3's MuJoCo defaults: 256-256 ReLU actor and twin critics,
batch 256, one gradient step per env step, lr 3e-4, tau 0.005, auto entropy from 1.0), on the
CPU, and the env steps per second it trains at once learning has started.

    bash ../shared/anchors/setup.sh torch
    ~/.cache/pairlab-anchors/venv/bin/python scripts/sb3_sac_humanoid.py --threads 1

It prints one JSON line: steps/s over the steps after `--learning-starts` (the first interval,
the warm-up, is left out), per interval and as the median. Compare it with
`pairlab train sac --env Humanoid-v5 --steps 4000 --learning-starts 1000 --buffer-size 10000
--log-every 1000 --checkpoint-every 0 --eval-episodes 0`, run in the same sitting.
"""

import argparse
import json
import statistics
import time

import gymnasium as gym
import torch
from stable_baselines3 import SAC
from stable_baselines3.common.callbacks import BaseCallback


class Clock(BaseCallback):
    def __init__(self, every):
        super().__init__()
        self.every = every
        self.marks = []

    def _on_step(self):
        if self.num_timesteps % self.every == 0:
            self.marks.append((self.num_timesteps, time.perf_counter()))
        return True


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--steps", type=int, default=4000)
    p.add_argument("--learning-starts", type=int, default=1000)
    p.add_argument("--every", type=int, default=1000)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--seed", type=int, default=0)
    a = p.parse_args()
    torch.set_num_threads(a.threads)
    env = gym.make("Humanoid-v5")
    model = SAC(
        "MlpPolicy",
        env,
        learning_starts=a.learning_starts,
        buffer_size=10_000,
        batch_size=256,
        seed=a.seed,
        device="cpu",
        verbose=0,
    )
    clock = Clock(a.every)
    model.learn(total_timesteps=a.steps, callback=clock)
    rates = []
    for (s0, t0), (s1, t1) in zip(clock.marks, clock.marks[1:]):
        if s0 >= a.learning_starts + a.every:
            rates.append((s1 - s0) / (t1 - t0))
    print(
        json.dumps(
            {
                "peer": "sb3-sac",
                "env": "Humanoid-v5",
                "threads": a.threads,
                "torch": torch.__version__,
                "steps_per_second": rates,
                "median": statistics.median(rates) if rates else None,
            }
        )
    )


if __name__ == "__main__":
    main()
