"""The Gymnasium worker of one moderate run: hosts every env the run makes, on requests over
its stdin, replies on its stdout (protocol in envs/src/gym/mod.rs). Stdout carries only
frames; anything the envs print goes to stderr."""
import importlib
import json
import os
import struct
import sys
import traceback

PROTOCOL = 1
MAKE, RESET, STEP, HELLO, SET_STATE, RENDER = 1, 2, 3, 4, 5, 6

# The frames travel on private copies of the pipes: file descriptor 1 then points at stderr
# and 0 at /dev/null, so that nothing an env or a C library under it prints (or reads) lands
# between the frames.
frames_in = os.fdopen(os.dup(0), "rb", buffering=0)
frames_out = os.fdopen(os.dup(1), "wb")
os.dup2(2, 1)
null = os.open(os.devnull, os.O_RDONLY)
os.dup2(null, 0)
os.close(null)
sys.stdout = sys.stderr


def read_exact(n):
    data = b""
    while len(data) < n:
        part = frames_in.read(n - len(data))
        if not part:
            return None
        data += part
    return data


def reply(status, payload):
    frames_out.write(struct.pack("<IB", len(payload) + 1, status))
    frames_out.write(payload)
    frames_out.flush()


def space_facts(space, np):
    facts = {"kind": type(space).__name__, "text": str(space)}
    if hasattr(space, "dtype") and space.dtype is not None:
        facts["dtype"] = str(space.dtype)
    if getattr(space, "shape", None) is not None:
        facts["shape"] = list(space.shape)
    if facts["kind"] == "Box":
        # JSON has no infinities: non-finite bounds travel as the strings "inf" and "-inf".
        def bounds(values):
            return [float(x) if np.isfinite(x) else str(float(x)) for x in np.asarray(values, dtype=np.float64).ravel()]

        facts["low"] = bounds(space.low)
        facts["high"] = bounds(space.high)
    return facts


def unregistered(cls, gym, kwargs):
    """`package.module:EnvClass` made as gym.make makes a registered env: its TimeLimit from
    `max_episode_steps`, then the order checks."""
    limit = kwargs.pop("max_episode_steps", None)
    env = cls(**kwargs)
    if limit is not None:
        env = gym.wrappers.TimeLimit(env, max_episode_steps=int(limit))
    return gym.wrappers.OrderEnforcing(env)


def make(request, gym, np):
    env_id = request["id"]
    options = request["options"]
    # `module:Name`: importing the module registers its ids (`my_pkg.envs:Reach-v0`) or holds
    # a class nobody registered (`my_pkg.envs:Reach`).
    module, _, name = env_id.rpartition(":")
    if module:
        importlib.import_module(module)
    if module and name not in gym.registry:
        cls = getattr(sys.modules[module], name)

        def construct(**kwargs):
            return unregistered(cls, gym, kwargs)
    else:

        def construct(**kwargs):
            return gym.make(env_id, **kwargs)

    if "render" in request:
        # For a video: RGB frames of the requested size where the env takes `width` and
        # `height` (Gymnasium's MuJoCo envs), else of its own size.
        width, height = request["render"]
        try:
            env = construct(render_mode="rgb_array", width=width, height=height, **options)
        except TypeError:
            env = construct(render_mode="rgb_array", **options)
    else:
        env = construct(**options)
    spec = env.spec
    limit = None
    if spec is not None and spec.max_episode_steps is not None:
        limit = int(spec.max_episode_steps)
    wrapper = env
    while wrapper is not None:
        if type(wrapper).__name__ == "TimeLimit":
            limit = int(wrapper._max_episode_steps)
            break
        wrapper = getattr(wrapper, "env", None)
    dt = getattr(env.unwrapped, "dt", None)
    frame_skip = getattr(env.unwrapped, "frame_skip", 1)
    facts = {
        "frame_skip": int(frame_skip) if isinstance(frame_skip, int) else 1,
        "observation": space_facts(env.observation_space, np),
        "action": space_facts(env.action_space, np),
        "max_episode_steps": limit,
        "dt": float(dt) if isinstance(dt, (int, float)) else None,
        "gymnasium": gym.__version__,
    }
    return env, facts


def main():
    envs = []
    gym = np = None
    while True:
        head = read_exact(4)
        if head is None:
            return
        (length,) = struct.unpack("<I", head)
        body = read_exact(length)
        if body is None:
            return
        op = body[0]
        try:
            if op == HELLO:
                import numpy as np
                import gymnasium as gym

                reply(0, struct.pack("<I", PROTOCOL) + json.dumps({"gymnasium": gym.__version__, "numpy": np.__version__, "python": sys.version.split()[0]}).encode())
            elif op == MAKE:
                env, facts = make(json.loads(body[1:].decode()), gym, np)
                envs.append((env, env.action_space.dtype, env.action_space.shape))
                facts["index"] = len(envs) - 1
                reply(0, json.dumps(facts).encode())
            elif op == RESET:
                index, seeded, seed = struct.unpack_from("<IBQ", body, 1)
                env = envs[index][0]
                obs, _ = env.reset(seed=seed) if seeded else env.reset()
                reply(0, np.asarray(obs, dtype=np.float64).tobytes())
            elif op == STEP:
                (index,) = struct.unpack_from("<I", body, 1)
                env, dtype, shape = envs[index]
                action = np.frombuffer(body, dtype="<f8", offset=5).astype(dtype).reshape(shape)
                obs, reward, terminated, truncated, _ = env.step(action)
                out = np.asarray(obs, dtype=np.float64).tobytes()
                reply(0, out + struct.pack("<dBB", float(reward), bool(terminated), bool(truncated)))
            elif op == SET_STATE:
                # MuJoCo envs' set_state(qpos, qvel), or a classic-control env's `state`.
                index, nq = struct.unpack_from("<II", body, 1)
                values = np.frombuffer(body, dtype="<f8", offset=9)
                qpos, qvel = values[:nq].copy(), values[nq:].copy()
                unwrapped = envs[index][0].unwrapped
                if hasattr(unwrapped, "set_state"):
                    unwrapped.set_state(qpos, qvel)
                elif hasattr(unwrapped, "state"):
                    unwrapped.state = np.concatenate([qpos, qvel])
                else:
                    raise TypeError(f"{type(unwrapped).__name__} has neither set_state nor state")
                obs = unwrapped._get_obs()
                reply(0, np.asarray(obs, dtype=np.float64).tobytes())
            elif op == RENDER:
                (index,) = struct.unpack_from("<I", body, 1)
                frame = np.ascontiguousarray(envs[index][0].render(), dtype=np.uint8)
                if frame.ndim != 3 or frame.shape[2] != 3:
                    raise ValueError(f"render() gave an array of shape {frame.shape}, not (height, width, 3)")
                reply(0, struct.pack("<II", frame.shape[1], frame.shape[0]) + frame.tobytes())
            else:
                reply(1, f"unknown request {op}".encode())
        except Exception as e:  # the run reports it, naming the env and the step
            last = traceback.format_exception_only(type(e), e)[-1].strip()
            sys.stderr.write(traceback.format_exc())
            sys.stderr.flush()
            reply(1, last.encode())


if __name__ == "__main__":
    main()
