"""Load an actor exported by ``rmjax export`` and compute its actions with numpy alone.

This file imports nothing but numpy and the standard library (no jax, flax or rmjax), and
``rmjax export`` copies it next to the export as ``load_actor.py``, so an exported policy runs
wherever numpy does::

    from load_actor import load_actor

    policy = load_actor("actor/")          # the export directory, or its actor.npz
    u = policy.initial_rm_state()          # the RM state an episode starts in (task 0)
    a = policy(obs_env, u)                 # obs_env [..., D], u int [...] -> action

The policy's inputs, its outputs per learner kind and the export's layout: docs/eval.md,
"Exporting the actor" and "Module notes: export_loader".
"""

from __future__ import annotations

import json
import math
import pathlib

import numpy as np

FORMAT = "rmjax-actor"
VERSION = 1
SPEC_KEY = "spec.json"
NPZ_NAME = "actor.npz"


def _sigmoid(x):
    return 0.5 * (1.0 + np.tanh(0.5 * x))


ACTIVATIONS = {
    "relu": lambda x: np.maximum(x, 0.0),
    "tanh": np.tanh,
    "elu": lambda x: np.where(x > 0, x, np.expm1(np.minimum(x, 0.0))),
    # flax's gelu is the tanh approximation by default
    "gelu": lambda x: 0.5 * x * (1.0 + np.tanh(math.sqrt(2.0 / math.pi)
                                              * (x + 0.044715 * x ** 3))),
    "swish": lambda x: x * _sigmoid(x),
}


def _read(path) -> tuple[dict, dict]:
    path = pathlib.Path(path)
    if path.is_dir():
        path = path / NPZ_NAME
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no exported actor (expected a directory holding "
                                f"{NPZ_NAME}, or the {NPZ_NAME} file itself)")
    with np.load(path, allow_pickle=False) as npz:
        arrays = {k: npz[k] for k in npz.files}
    if SPEC_KEY not in arrays:
        raise ValueError(f"{path}: not an rmjax actor export (no {SPEC_KEY})")
    spec = json.loads(arrays.pop(SPEC_KEY).tobytes().decode("utf-8"))
    if spec.get("format") != FORMAT:
        raise ValueError(f"{path}: not an rmjax actor export (format {spec.get('format')!r})")
    if int(spec.get("version", 0)) > VERSION:
        raise ValueError(f"{path}: export version {spec['version']} is newer than this loader "
                         f"({VERSION})")
    return spec, arrays


class Policy:
    """An exported actor: ``policy(obs_env, rm_state)`` -> greedy action (see the module doc)."""

    def __init__(self, spec: dict, arrays: dict):
        self.spec = spec
        self.arrays = {k: np.asarray(v) for k, v in arrays.items()}
        obs = spec["observation"]
        self.env_size = int(obs["env_size"])
        self.num_rm_states = int(obs["rm_states"])
        self.kind = spec["kind"]

    # -- the RM side ------------------------------------------------------------------------
    @property
    def rm_state_names(self) -> list[str]:
        return list(self.spec["rm"]["state_names"])

    def initial_rm_state(self, task: int = 0) -> int:
        """The RM state episodes of task ``task`` of a round robin start in (one task: 0)."""
        return int(self.spec["rm"]["initial_states"][task])

    # -- inputs -----------------------------------------------------------------------------
    def _obs(self, obs_env, rm_state):
        obs_env = np.asarray(obs_env)
        if obs_env.shape[-1:] != (self.env_size,) and not (
                self.spec["observation"]["layout"] == "product-index"
                and np.issubdtype(obs_env.dtype, np.integer)):
            raise ValueError(f"obs_env must end in the observation size {self.env_size}, got "
                             f"shape {obs_env.shape}")
        return obs_env, np.asarray(rm_state, dtype=np.int64)

    def network_input(self, obs_env, rm_state) -> np.ndarray:
        """``obs_env ++ one_hot(rm_state, U)``, normalised as the learner did (float32)."""
        obs_env, u = self._obs(obs_env, rm_state)
        U = self.num_rm_states
        one_hot = (u[..., None] == np.arange(U)).astype(np.float32)  # u = U: all zeros
        lead = np.broadcast_shapes(obs_env.shape[:-1], u.shape)
        x = np.concatenate([np.broadcast_to(obs_env.astype(np.float32), lead + (self.env_size,)),
                            np.broadcast_to(one_hot, lead + (U,))], axis=-1)
        norm = self.spec.get("normaliser")
        if norm:
            x = np.clip((x - self.arrays["obs_mean"]) / self.arrays["obs_std"],
                        -norm["clip"], norm["clip"]).astype(np.float32)
        elif "input_clip" in self.spec:  # DDPG without a normaliser still clips its inputs
            x = np.clip(x, -self.spec["input_clip"], self.spec["input_clip"])
        return x

    def product_index(self, obs_env, rm_state) -> np.ndarray:
        """The tabular learner's state ``cell * U + min(u, U - 1)``."""
        obs_env, u = self._obs(obs_env, rm_state)
        cell = (obs_env.astype(np.int64) if np.issubdtype(obs_env.dtype, np.integer)
                else np.argmax(obs_env, axis=-1))
        return cell * self.num_rm_states + np.minimum(u, self.num_rm_states - 1)

    # -- the network ------------------------------------------------------------------------
    def _torso(self, op: dict, x: np.ndarray) -> np.ndarray:
        """The Nature conv torso: frames ``x[..., :H*W*C]`` (bytes, scaled by 1/255) through
        ReLU VALID convolutions, flattened, with the other byte inputs (scaled) and the rest
        appended, then one ReLU dense layer."""
        a, pre = self.arrays, op["prefix"]
        H, W, C = op["frame_shape"]
        n, B = H * W * C, op["byte_inputs"]
        lead = x.shape[:-1]
        x = x.reshape(-1, x.shape[-1]).astype(np.float32)
        h = x[:, :n].reshape(-1, H, W, C) * np.float32(1.0 / 255.0)
        for i, (_, k, s) in enumerate(op["convs"]):
            win = np.lib.stride_tricks.sliding_window_view(h, (k, k), axis=(1, 2))
            win = win[:, ::s, ::s]  # [N, H', W', C, k, k]
            kernel = a[f"{pre}/conv_{i}/kernel"]  # [k, k, C, F]
            h = np.einsum("nhwcij,ijcf->nhwf", win, kernel, optimize=True)
            h = np.maximum(h + a[f"{pre}/conv_{i}/bias"], 0.0).astype(np.float32)
        h = h.reshape(h.shape[0], -1)
        h = np.concatenate([h, x[:, n:B] * np.float32(1.0 / 255.0), x[:, B:]], axis=-1)
        h = np.maximum(h @ a[f"{pre}/dense/kernel"] + a[f"{pre}/dense/bias"], 0.0)
        return h.astype(np.float32).reshape(lead + (h.shape[-1],))

    def _run(self, ops: list, x: np.ndarray) -> np.ndarray:
        a = self.arrays
        for op in ops:
            if "torso" in op:
                x = self._torso(op, x)
            elif "dense" in op:
                x = x @ a[op["dense"] + "/kernel"] + a[op["dense"] + "/bias"]
            elif "layer_norm" in op:
                name = op["layer_norm"]
                mean = np.mean(x, axis=-1, keepdims=True)
                var = np.maximum(np.mean(x * x, axis=-1, keepdims=True) - mean * mean, 0.0)
                x = (x - mean) / np.sqrt(var + op["epsilon"])
                x = x * a[name + "/scale"] + a[name + "/bias"]
            elif "activation" in op:
                x = ACTIVATIONS[op["activation"]](x)
            else:
                raise ValueError(f"unknown layer {op!r}")
            x = x.astype(np.float32)
        return x

    def _network(self, x: np.ndarray) -> np.ndarray:
        net = self.spec["network"]
        h = self._run(net["trunk"], x)
        out = net["output"]
        if out == "tanh":
            return np.tanh(h).astype(np.float32)
        if out == "tanh-mean":  # SAC: [mean, log_std]
            return np.tanh(h[..., :self.spec["action"]["size"]]).astype(np.float32)
        if out == "clip":  # PPO, continuous: the Gaussian's mean, clipped to the bounds
            return np.clip(h, -1.0, 1.0).astype(np.float32)
        if out == "logits":  # PPO, discrete: the greedy action is their argmax
            return h
        if out == "q":
            return self._run(net["heads"]["action_value"], h)
        if out == "dueling-q":
            adv = self._run(net["heads"]["action_value"], h)
            value = self._run(net["heads"]["state_value"], h)
            return (value + adv - np.mean(adv, axis=-1, keepdims=True)).astype(np.float32)
        raise ValueError(f"unknown network output {out!r}")

    def q_values(self, obs_env, rm_state) -> np.ndarray:
        """``Q(s, .)`` (discrete exports only), float32 ``[..., num_actions]``."""
        if self.kind != "discrete":
            raise ValueError(f"q_values: a {self.kind} policy has no Q-values")
        if self.spec["observation"]["layout"] == "product-index":
            return self.arrays["q"][self.product_index(obs_env, rm_state)]
        return self._network(self.network_input(obs_env, rm_state))

    def __call__(self, obs_env, rm_state, rng: np.random.Generator | None = None):
        if self.kind == "continuous":
            return self._network(self.network_input(obs_env, rm_state))
        q = self.q_values(obs_env, rm_state)
        if rng is None:
            return np.argmax(q, axis=-1)
        best = q >= np.max(q, axis=-1, keepdims=True)
        return np.argmax(np.where(best, rng.random(q.shape), -1.0), axis=-1)

    def __repr__(self) -> str:
        s = self.spec
        return (f"Policy({s['learner']} on {s['env']}, {s['kind']} actions, "
                f"obs {self.env_size} + {self.num_rm_states} RM states)")


def load_actor(path) -> Policy:
    """The exported actor in ``path`` (an export directory, or its ``actor.npz``)."""
    return Policy(*_read(path))
