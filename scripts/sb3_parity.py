#!/usr/bin/env python3
"""Fixtures for tests/integration/sb3_parity.rs: a few gradient steps of Stable-Baselines3's DDPG, TD3 and SAC
and sb3-contrib's TQC, on fixed batches and fixed standard-normal samples, with every parameter,
Adam moment and loss recorded after each step under moderate's state names.

Run once, by hand, in a scratch virtual environment (never in CI; torch is several GB):

    python3 -m venv "$VENV" && "$VENV/bin/pip" install stable-baselines3==2.9.2 \
        sb3-contrib==2.9.2 torch 'gymnasium[mujoco]' safetensors
    "$VENV/bin/python" scripts/sb3_parity.py            # writes tests/fixtures/sb3/
    "$VENV/bin/python" scripts/sb3_parity.py --check    # regenerates in memory, compares bytes

($VENV: any scratch directory outside the repository.)

What is fixed, so that both sides compute the same step:
- the transitions: Hopper-v4 with uniform random actions (episodes cut at 40 steps, so the buffer
  holds terminations and time-outs), into SB3's own replay buffer;
- the batches: SB3's `replay_buffer.sample` is replaced by `_get_samples` at indices from a
  seeded numpy generator, and what SB3 then sees (observations as float32, `dones` after its
  time-out handling) is written out as the batch;
- the noise: the standard normals SB3 would draw (TD3's target smoothing through
  `Tensor.normal_`, SAC's and TQC's reparameterised samples through torch's `_standard_normal`)
  are taken from the same seeded generator and written out, s first then s', as SB3 draws them.

Every tensor is float32 with a leading seed axis of 1; weights are stored input-major
(`[1, in, out]`, torch's transposed). One file per algorithm plus `inputs.safetensors` (batches
and noise, shared). The hidden sizes are small ([16, 16]) to keep the fixtures small; the other
settings are the paper's (batch 256, gamma 0.99, tau 0.005, lr 1e-3 / 3e-4, 25 atoms, 2 dropped
per net).
"""

import argparse
import os
import sys

import gymnasium as gym
import numpy as np
import safetensors.numpy
import sb3_contrib
import stable_baselines3
import torch as th
from sb3_contrib import TQC
from stable_baselines3 import DDPG, SAC, TD3
from stable_baselines3.common.logger import configure

STEPS = 3
BATCH = 256
HIDDEN = [16, 16]
TRANSITIONS = 2000
SEED = 20261218
OUT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "tests", "fixtures", "sb3")


def collect(env_id):
    """A replay buffer's worth of Hopper transitions with uniform random actions."""
    env = gym.make(env_id, max_episode_steps=40)
    env.action_space.seed(SEED)
    obs, _ = env.reset(seed=SEED)
    rows = []
    for _ in range(TRANSITIONS):
        action = env.action_space.sample()
        next_obs, reward, terminated, truncated, _ = env.step(action)
        rows.append((obs, next_obs, action, reward, terminated, truncated))
        obs = env.reset()[0] if (terminated or truncated) else next_obs
    return env, rows


def fill(model, rows):
    for obs, next_obs, action, reward, terminated, truncated in rows:
        # SB3's own convention: `done` is either end; the buffer keeps the time-out apart and
        # samples done * (1 - timeout).
        info = {"TimeLimit.truncated": bool(truncated and not terminated)}
        model.replay_buffer.add(obs[None], next_obs[None], action[None], np.array([reward]), np.array([terminated or truncated]), [info])


def linear_layers(prefix, module):
    """(our layer name, nn.Linear) pairs of an SB3 Sequential MLP: Linear at 0, 2, 4, ..."""
    linears = [m for m in module if isinstance(m, th.nn.Linear)]
    return [(f"{prefix}.l{i}", lin) for i, lin in enumerate(linears)]


def networks(algo, model):
    """Our network name -> [(our layer name relative to it, nn.Linear)], and the optimiser of each."""
    pol = model.policy
    nets = {}
    if algo in ("ddpg", "td3"):
        nets["actor"] = (linear_layers("", pol.actor.mu), pol.actor.optimizer)
        nets["actor_target"] = (linear_layers("", pol.actor_target.mu), None)
        q_nets = pol.critic.q_networks
        q_targets = pol.critic_target.q_networks
    else:
        actor = pol.actor
        layers = [(f".trunk{name}", lin) for name, lin in linear_layers("", actor.latent_pi)]
        layers += [(".mu", actor.mu), (".log_std", actor.log_std)]
        nets["actor"] = (layers, actor.optimizer)
        q_nets, q_targets = pol.critic.q_networks, pol.critic_target.q_networks
    for i, (q, qt) in enumerate(zip(q_nets, q_targets)):
        nets[f"critic.q{i}"] = (linear_layers("", q), pol.critic.optimizer)
        nets[f"critic_target.q{i}"] = (linear_layers("", qt), None)
    return nets


def f32(t):
    return t.detach().cpu().numpy().astype(np.float32)


def snapshot(algo, model, prefix):
    """Every leaf of our state under `prefix`: parameters, Adam moments and counts, log-alpha."""
    out = {}

    def put(name, array):
        # SB3's log-alpha is already [1], our [S]; every other leaf gains the seed axis.
        seeded = array if "log_alpha" in name else array[None]
        out[f"{prefix}{name}"] = np.ascontiguousarray(seeded)

    def adam(name, params, optimizer):
        step = 0.0
        for leaf, p in params:
            st = optimizer.state.get(p, {})
            m = f32(st["exp_avg"]) if st else np.zeros(p.shape, np.float32)
            v = f32(st["exp_avg_sq"]) if st else np.zeros(p.shape, np.float32)
            if leaf.endswith(".w"):
                m, v = m.T, v.T
            put(f"opt.{name}.m.{leaf}", m)
            put(f"opt.{name}.v.{leaf}", v)
            if st:
                step = float(st["step"])
        out[f"{prefix}opt.{name}.t"] = np.array(step, np.float32)

    for name, (layers, optimizer) in networks(algo, model).items():
        params = []
        for layer, lin in layers:
            rel = layer.lstrip(".")
            put(f"{name}.{rel}.w", f32(lin.weight).T)
            put(f"{name}.{rel}.b", f32(lin.bias))
            params += [(f"{rel}.w", lin.weight), (f"{rel}.b", lin.bias)]
        if optimizer is not None:
            adam(name, params, optimizer)
    if algo in ("sac", "tqc"):
        put("log_alpha.value", f32(model.log_ent_coef))
        adam("log_alpha", [("value", model.log_ent_coef)], model.ent_coef_optimizer)
    out[f"{prefix}rng"] = np.zeros((1, 2), np.uint32)
    return out


def make_model(algo, env):
    common = dict(buffer_size=TRANSITIONS, learning_starts=0, batch_size=BATCH, tau=0.005, gamma=0.99,
                  policy_kwargs=dict(net_arch=HIDDEN), seed=SEED, device="cpu")
    if algo == "ddpg":
        return DDPG("MlpPolicy", env, learning_rate=1e-3, **common)
    if algo == "td3":
        return TD3("MlpPolicy", env, learning_rate=1e-3, policy_delay=2, target_policy_noise=0.2, target_noise_clip=0.5, **common)
    if algo == "sac":
        return SAC("MlpPolicy", env, learning_rate=3e-4, ent_coef="auto", **common)
    return TQC("MlpPolicy", env, learning_rate=3e-4, ent_coef="auto", top_quantiles_to_drop_per_net=2,
               policy_kwargs=dict(net_arch=HIDDEN, n_quantiles=25, n_critics=2), **{k: v for k, v in common.items() if k != "policy_kwargs"})


class FixedDraws:
    """SB3's batch sampling and standard-normal draws replaced by the fixture's, in call order."""

    def __init__(self, model, indices, noise):
        self.model, self.indices, self.noise = model, indices, noise
        self.batches, self.queue = [], []

    def sample(self, batch_size, env=None):
        data = self.model.replay_buffer._get_samples(self.indices[len(self.batches)], env)
        self.batches.append(data)
        return data

    def standard_normal(self, shape, dtype, device):
        z = self.queue.pop(0)
        assert tuple(z.shape) == tuple(shape), (z.shape, shape)
        return th.as_tensor(z, dtype=dtype, device=device)

    def normal_(self_fixed):
        def normal_(tensor, mean=0.0, std=1.0, *, generator=None):
            z = th.as_tensor(self_fixed.queue.pop(0), dtype=tensor.dtype)
            with th.no_grad():
                tensor.copy_(z * std + mean)
            return tensor
        return normal_


def run(algo, env, rows, indices, noise):
    th.set_num_threads(1)
    model = make_model(algo, env)
    model.set_logger(configure(folder=None, format_strings=[]))
    fill(model, rows)
    out = snapshot(algo, model, "step0.")
    draws = FixedDraws(model, indices, noise)
    model.replay_buffer.sample = draws.sample
    saved_standard_normal = th.distributions.normal._standard_normal
    saved_normal_ = th.Tensor.normal_
    th.distributions.normal._standard_normal = draws.standard_normal
    th.Tensor.normal_ = draws.normal_()
    try:
        for k in range(STEPS):
            # SAC and TQC draw at s, then at s'; TD3 and DDPG once, at s'.
            draws.queue = [noise["obs"][k], noise["next_obs"][k]] if algo in ("sac", "tqc") else [noise["next_obs"][k]]
            model.train(gradient_steps=1, batch_size=BATCH)
            assert not draws.queue, f"{algo} step {k + 1} drew {len(draws.queue)} fewer samples than expected"
            out.update(snapshot(algo, model, f"step{k + 1}."))
            logged = dict(model.logger.name_to_value)
            model.logger.name_to_value.clear()
            names = {"train/critic_loss": "critic_loss", "train/actor_loss": "actor_loss", "train/ent_coef_loss": "alpha_loss", "train/ent_coef": "alpha"}
            for sb3_name, ours in names.items():
                if sb3_name in logged:
                    out[f"loss{k + 1}.{ours}"] = np.array([logged[sb3_name]], np.float32)
    finally:
        th.distributions.normal._standard_normal = saved_standard_normal
        th.Tensor.normal_ = saved_normal_
    return out, draws.batches


def batch_arrays(batches):
    out = {}
    for k, b in enumerate(batches):
        out[f"batch{k + 1}.obs"] = f32(b.observations.float())[None]
        out[f"batch{k + 1}.action"] = f32(b.actions)[None]
        out[f"batch{k + 1}.reward"] = f32(b.rewards).reshape(1, -1)
        out[f"batch{k + 1}.next_obs"] = f32(b.next_observations.float())[None]
        out[f"batch{k + 1}.terminated"] = f32(b.dones).reshape(1, -1)
    return out


def generate():
    """{file name: bytes} of every fixture."""
    env, rows = collect("Hopper-v4")
    rng = np.random.default_rng(SEED)
    indices = [rng.integers(0, TRANSITIONS, BATCH) for _ in range(STEPS)]
    act = env.action_space.shape[0]
    noise = {"obs": [], "next_obs": []}
    for _ in range(STEPS):
        noise["obs"].append(rng.standard_normal((BATCH, act)).astype(np.float32))
        noise["next_obs"].append(rng.standard_normal((BATCH, act)).astype(np.float32))
    # One metadata entry: safetensors writes a map's entries in no fixed order, and the files
    # must come out byte-identical run after run.
    made_by = (f"scripts/sb3_parity.py: stable-baselines3 {stable_baselines3.__version__}, sb3-contrib {sb3_contrib.__version__}, "
               f"torch {th.__version__}, Hopper-v4, hidden {HIDDEN}, batch {BATCH}, {STEPS} steps")
    files, inputs = {}, None
    for algo in ("ddpg", "td3", "sac", "tqc"):
        tensors, batches = run(algo, env, rows, indices, noise)
        arrays = batch_arrays(batches)
        if inputs is None:
            inputs = arrays
            for k in range(STEPS):
                inputs[f"noise{k + 1}.obs"] = noise["obs"][k][None]
                inputs[f"noise{k + 1}.next_obs"] = noise["next_obs"][k][None]
        else:
            for name, a in arrays.items():
                assert np.array_equal(a, inputs[name]), f"{algo} saw another batch at {name}"
        files[f"{algo}.safetensors"] = safetensors.numpy.save(tensors, metadata={"made_by": f"{made_by}, {algo}"})
    files["inputs.safetensors"] = safetensors.numpy.save(inputs, metadata={"made_by": made_by})
    return files


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--out", default=OUT, help="fixture folder (default: tests/fixtures/sb3)")
    parser.add_argument("--check", action="store_true", help="regenerate in memory and compare with the files in --out")
    args = parser.parse_args()
    files = generate()
    if args.check:
        differ = [n for n, data in files.items() if not os.path.exists(os.path.join(args.out, n)) or open(os.path.join(args.out, n), "rb").read() != data]
        print("byte-identical" if not differ else f"differ: {', '.join(differ)}")
        sys.exit(1 if differ else 0)
    os.makedirs(args.out, exist_ok=True)
    for name, data in files.items():
        tmp = os.path.join(args.out, f".{name}.tmp")
        with open(tmp, "wb") as f:
            f.write(data)
        os.replace(tmp, os.path.join(args.out, name))
        print(f"{name}: {len(data)} bytes")


if __name__ == "__main__":
    main()
