"""Env steps/s of SBX's SAC training loop (JAX) on a Gymnasium MuJoCo task, timed as
`moderate bench train` times ours: after a warm-up past the first update (its JIT compiles),
one env step and one gradient step per loop step, the paper's SAC hyperparameters. Prints one
JSON line. Needs a Python with sbx-rl and gymnasium[mujoco]: `PY scripts/bench_sbx.py`."""

import argparse
import json
import os
import time

os.environ.setdefault("JAX_PLATFORMS", "cpu")

import gymnasium as gym  # noqa: E402
import jax  # noqa: E402
import sbx  # noqa: E402
from sbx import SAC  # noqa: E402


def main():
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--env", default="Hopper-v4")
    p.add_argument("--updates", type=int, default=2000, help="timed loop steps")
    p.add_argument("--warmup", type=int, default=200, help="loop steps after the first update, not timed")
    p.add_argument("--seed", type=int, default=0)
    a = p.parse_args()
    batch = 256
    # As `moderate bench train`: updates start once the buffer holds one batch; a 50k buffer.
    model = SAC(
        "MlpPolicy",
        gym.make(a.env),
        learning_rate=3e-4,
        buffer_size=50_000,
        learning_starts=batch,
        batch_size=batch,
        tau=0.005,
        gamma=0.99,
        train_freq=1,
        gradient_steps=1,
        ent_coef="auto_1.0",
        policy_kwargs=dict(net_arch=[256, 256]),
        seed=a.seed,
        verbose=0,
    )
    t0 = time.perf_counter()
    model.learn(total_timesteps=batch + 1 + a.warmup)
    first = time.perf_counter() - t0
    t = time.perf_counter()
    model.learn(total_timesteps=a.updates, reset_num_timesteps=False)
    wall = time.perf_counter() - t
    print(json.dumps({
        "bench": "sbx_train",
        "algo": "sac",
        "env": a.env,
        "updates": a.updates,
        "env_steps_per_s": round(a.updates / wall, 1),
        "seconds_to_warm": round(first, 3),
        "sbx": sbx.__version__,
        "jax": jax.__version__,
        "jax_devices": [str(d) for d in jax.devices()],
    }))


if __name__ == "__main__":
    main()
