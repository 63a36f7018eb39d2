#!/usr/bin/env python3
"""Record Gymnasium trajectories as small JSON parity fixtures for the Rust envs crate.

Run in a venv (git-ignored `.gym-venv/`, or any other) holding gymnasium==1.4.0, mujoco==3.17.0 and numpy, e.g.
    python3 -m venv .gym-venv && .gym-venv/bin/pip install "gymnasium[mujoco]==1.4.0" mujoco==3.17.0 numpy
    .gym-venv/bin/python scripts/gym_fixtures.py          # writes tests/fixtures/gym/*.json
For every task id (and a few constructor-option variants) it records episodes: the reset state
(qpos, qvel) and observation, then per step the float64 action, obs, reward, terminated,
truncated and info. Actions are float64 (not action_space.sample(), which is float32) and reach
20% past the bounds, since Gymnasium does not clip them. Info arrays are flattened as
`name[i]`; MuJoCo warnings raised during a step are added as `mujoco_warning_<kind>` counts,
the convention of the Rust crate. Floats are written with repr(), which round-trips exactly.
"""
import json
import pathlib
import sys

import gymnasium as gym
import mujoco
import numpy as np

OUT = pathlib.Path(__file__).resolve().parent.parent / "tests" / "fixtures" / "gym"
WARNINGS = ["inertia", "contactfull", "cnstrfull", "badqpos", "badqvel", "badqacc", "badctrl"]

# (id, options, total steps). Humanoid's observation is large, so it gets fewer steps.
CASES = [
    ("Hopper-v4", {}, 200),
    ("Hopper-v5", {}, 200),
    ("Walker2d-v4", {}, 200),
    ("Walker2d-v5", {}, 200),
    ("HalfCheetah-v4", {}, 200),
    ("HalfCheetah-v5", {}, 200),
    ("Ant-v4", {}, 200),
    ("Ant-v5", {}, 100),
    ("Humanoid-v4", {}, 50),
    ("Humanoid-v5", {}, 50),
    ("Pendulum-v1", {}, 210),  # past the 200-step TimeLimit
    # Constructor options that change observations or rewards, and the TimeLimit option.
    ("Hopper-v4", {"terminate_when_unhealthy": False, "exclude_current_positions_from_observation": False}, 100),
    ("Hopper-v5", {"healthy_reward": 2.0, "ctrl_cost_weight": 0.01, "frame_skip": 2, "healthy_angle_range": (-0.3, 0.3)}, 100),
    ("Walker2d-v5", {"healthy_z_range": (0.9, 2.0), "forward_reward_weight": 2.0, "reset_noise_scale": 0.05}, 100),
    ("HalfCheetah-v4", {"max_episode_steps": 60, "ctrl_cost_weight": 0.2, "exclude_current_positions_from_observation": False}, 100),
    ("Ant-v4", {"use_contact_forces": True, "exclude_current_positions_from_observation": False}, 100),
    ("Ant-v5", {"include_cfrc_ext_in_observation": False, "healthy_z_range": (0.3, 1.0), "contact_cost_weight": 1e-3}, 100),
    ("Humanoid-v5", {"include_cinert_in_observation": False, "include_cvel_in_observation": False,
                     "contact_cost_weight": 1e-5, "exclude_current_positions_from_observation": False}, 40),
    ("Pendulum-v1", {"g": 9.81}, 100),
]


def flat_info(info):
    out = {}
    for key, value in info.items():
        arr = np.asarray(value, dtype=np.float64)
        if arr.ndim == 0:
            out[key] = float(arr)
        else:
            for i, x in enumerate(arr.ravel()):
                out[f"{key}[{i}]"] = float(x)
    return out


def state(env):
    u = env.unwrapped
    if hasattr(u, "data"):
        return u.data.qpos.tolist(), u.data.qvel.tolist()
    th, thdot = u.state  # Pendulum
    return [float(th)], [float(thdot)]


def warning_counts(env):
    data = getattr(env.unwrapped, "data", None)
    return [] if data is None else [int(data.warning[i].number) for i in range(len(WARNINGS))]


def record(env_id, options, total, seed):
    kwargs = {k: v for k, v in options.items()}
    env = gym.make(env_id, **kwargs)
    low = env.action_space.low.astype(np.float64)
    high = env.action_space.high.astype(np.float64)
    rng = np.random.default_rng(seed)
    episodes, steps_done, ep = [], 0, 0
    while steps_done < total:
        obs, _ = env.reset(seed=seed + ep)
        qpos, qvel = state(env)
        episode = {"qpos": qpos, "qvel": qvel, "obs": np.asarray(obs, np.float64).tolist(), "steps": []}
        seen = warning_counts(env)
        while steps_done < total:
            action = rng.uniform(1.2 * low, 1.2 * high)
            obs, reward, terminated, truncated, info = env.step(action)
            info = flat_info(info)
            counts = warning_counts(env)
            for name, new, old in zip(WARNINGS, counts, seen):
                if new != old:
                    info[f"mujoco_warning_{name}"] = float(new - old)
            seen = counts
            episode["steps"].append({
                "action": action.tolist(),
                "obs": np.asarray(obs, np.float64).tolist(),
                "reward": float(reward),
                "terminated": bool(terminated),
                "truncated": bool(truncated),
                "info": info,
            })
            steps_done += 1
            if terminated or truncated:
                break
        episodes.append(episode)
        ep += 1
    env.close()
    return episodes


def main():
    # MuJoCo's default log handler writes MUJOCO_LOG.TXT into the working directory
    # (half_cheetah.xml's deprecation warning); keep it out of the repository.
    import os, tempfile
    os.chdir(tempfile.gettempdir())
    OUT.mkdir(parents=True, exist_ok=True)
    names = {}
    for env_id, options, total in CASES:
        n = names.get(env_id, 0)
        names[env_id] = n + 1
        name = env_id if n == 0 else f"{env_id}__opt{n}"
        episodes = record(env_id, options, total, seed=1000 + 17 * n)
        doc = {
            "id": env_id,
            "options": {k: list(v) if isinstance(v, tuple) else v for k, v in options.items()},
            "gymnasium": gym.__version__,
            "mujoco": mujoco.__version__,
            "numpy": np.__version__,
            "episodes": episodes,
        }
        path = OUT / f"{name}.json"
        path.write_text(json.dumps(doc, separators=(",", ":"), allow_nan=False) + "\n")
        steps = sum(len(e["steps"]) for e in episodes)
        print(f"{path.name}: {len(episodes)} episodes, {steps} steps, {path.stat().st_size // 1024} KiB", file=sys.stderr)


if __name__ == "__main__":
    main()
