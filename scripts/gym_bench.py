#!/usr/bin/env python3
"""Gymnasium's env steps/s with random actions, for `moderate env bench --gym-python PY`.

Usage: PY scripts/gym_bench.py [--steps N] ID...   (PY: a Python with gymnasium==1.4.0 and
mujoco==3.17.0, e.g. the fixture venv of scripts/gym_fixtures.py). Prints one JSON line per id:
{"id": ..., "steps_per_s": ...}. Actions are drawn up front (float64, uniform in the action
bounds) so that only env.step and the resets at episode ends are timed — as in the Rust bench.
"""
import argparse
import json
import time
import warnings

import gymnasium as gym
import numpy as np

warnings.filterwarnings("ignore")


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--steps", type=int, default=20000)
    parser.add_argument("ids", nargs="+")
    args = parser.parse_args()
    for env_id in args.ids:
        env = gym.make(env_id)
        low = env.action_space.low.astype(np.float64)
        high = env.action_space.high.astype(np.float64)
        actions = np.random.default_rng(0).uniform(low, high, size=(args.steps, low.size))
        env.reset(seed=0)
        start = time.perf_counter()
        for action in actions:
            _, _, terminated, truncated, _ = env.step(action)
            if terminated or truncated:
                env.reset()
        elapsed = time.perf_counter() - start
        print(json.dumps({"id": env_id, "steps_per_s": args.steps / elapsed}), flush=True)
        env.close()


if __name__ == "__main__":
    main()
