"""``rmjax export``: a stored policy's actor on its own, for running without the training stack.

:func:`export_policy` takes a :class:`rmjax.train.greedy.Policy` (one seed of a run,
:func:`~rmjax.train.greedy.load_policy`) and writes what greedy acting needs — the actor's
parameters, the observation normaliser's statistics, the architecture and the observation
layout — as one ``actor.npz`` (the arrays, and the JSON description under ``"spec.json"``),
plus ``actor.json`` (the same description, readable) and ``load_actor.py`` (a copy of
:mod:`rmjax.export_loader`, which needs numpy alone). :func:`check_export` compares the numpy
policy with the JAX learner's greedy actions.

Supported learners and what is exported:

- ``ddpg``, ``td3``: the actor ``tanh(MLP(x))``;
- ``sac``: the Gaussian actor's MLP; the greedy action ``tanh(mean)``;
- ``dqn``, ``ddqn``: the Q-network (trunk, Q head, the dueling value head), greedy argmax;
  with a conv torso (ViZDoom's frames) its Nature convolutions and dense layer come first;
- ``ppo``: the policy tower (the value tower is not needed to act): continuous, the
  Gaussian's mean clipped to ``[-1, 1]``; discrete, the argmax of the logits; a conv torso
  as DQN's;
- ``qlearning``: the Q-table over product states ``cell * U + u``, greedy argmax.

``hrm`` (options and a controller over RM edges, acting with a per-episode option) is not: a
one-line :class:`~rmjax.errors.UserError`, as for any learner not listed.
"""

from __future__ import annotations

import json
import os
import pathlib
import shutil
from typing import Any

import numpy as np

from rmjax import export_loader
from rmjax.errors import UserError

SUPPORTED = ("ddpg", "td3", "sac", "ppo", "dqn", "ddqn", "qlearning")
ACTOR_JSON = "actor.json"
LOADER_NAME = "load_actor.py"
LAYER_NORM_EPSILON = 1e-6  # flax.linen.LayerNorm's default, which the networks use
DDPG_VAR_FLOOR = 1e-2  # rmjax.agents.ddpg.normalize_obs: std = sqrt(max(var, 1e-2))


def _np(x) -> np.ndarray:
    import jax

    return np.asarray(jax.device_get(x))


def _learner_state(lstate):
    """The learner's own state out of the driver's (replay buffer, shaping state)."""
    from rmjax.train.drivers import OffPolicyState, ShapedState

    return lstate.learner if isinstance(lstate, (OffPolicyState, ShapedState)) else lstate


def _mlp_ops(params: dict, arrays: dict, names: list[tuple[str, str | None]],
             activation: str | None, hidden_activation: str) -> list[dict]:
    """Ops for dense layers ``names`` = [(dense, layer_norm or None), ...]: every layer but
    the last followed by its layer norm and ``hidden_activation``; ``activation`` after the
    last (None: linear). Copies the layers' arrays into ``arrays``."""
    ops = []
    for i, (dense, norm) in enumerate(names):
        arrays[f"{dense}/kernel"] = _np(params[dense]["kernel"]).astype(np.float32)
        arrays[f"{dense}/bias"] = _np(params[dense]["bias"]).astype(np.float32)
        ops.append({"dense": dense})
        last = i == len(names) - 1
        if norm is not None:
            arrays[f"{norm}/scale"] = _np(params[norm]["scale"]).astype(np.float32)
            arrays[f"{norm}/bias"] = _np(params[norm]["bias"]).astype(np.float32)
            ops.append({"layer_norm": norm, "epsilon": LAYER_NORM_EPSILON})
        act = activation if last else hidden_activation
        if act is not None:
            ops.append({"activation": act})
    return ops


def _trunk(params: dict, arrays: dict, hidden: int, layer_norm: bool, activation: str,
           output: str | None) -> list[dict]:
    """``hidden`` layers ``hidden_i`` (+ ``layer_norm_i``) with ``activation``, then
    ``output`` (linear) when given; the names of :class:`rmjax.agents.networks.MLP`."""
    names = [(f"hidden_{i}", f"layer_norm_{i}" if layer_norm else None) for i in range(hidden)]
    if output is None:
        return _mlp_ops(params, arrays, names, activation, activation)
    return _mlp_ops(params, arrays, names + [(output, None)], None, activation)


def _torso_ops(params: dict, arrays: dict, torso_cfg) -> list[dict]:
    """The conv torso (:class:`rmjax.agents.conv.NatureTorso`, parameters ``params["torso"]``)
    as one op, its arrays under ``torso/...``; ``[]`` without a torso."""
    if torso_cfg is None:
        return []
    from rmjax.agents import conv

    cfg = conv.parse_torso(torso_cfg)
    tp = params["torso"]
    for i in range(len(cfg.convs)):
        arrays[f"torso/conv_{i}/kernel"] = _np(tp[f"conv_{i}"]["kernel"]).astype(np.float32)
        arrays[f"torso/conv_{i}/bias"] = _np(tp[f"conv_{i}"]["bias"]).astype(np.float32)
    arrays["torso/dense/kernel"] = _np(tp["dense"]["kernel"]).astype(np.float32)
    arrays["torso/dense/bias"] = _np(tp["dense"]["bias"]).astype(np.float32)
    return [{"torso": "nature", "prefix": "torso", "frame_shape": list(cfg.frame_shape),
             "byte_inputs": int(cfg.byte_inputs), "convs": [list(c) for c in cfg.convs],
             "dense": int(cfg.dense)}]


def _normaliser(state, arrays: dict) -> dict | None:
    cfg = state.config
    if not cfg.normalize_obs:
        return None
    rms = state.obs_rms
    arrays["obs_mean"] = _np(rms.mean).astype(np.float32)
    arrays["obs_std"] = np.sqrt(np.maximum(_np(rms.var), DDPG_VAR_FLOOR)).astype(np.float32)
    return {"clip": float(_np(cfg.obs_clip)), "count": float(_np(rms.count)),
            "std": f"sqrt(max(var, {DDPG_VAR_FLOOR}))"}


def actor_spec(name: str, lstate, info: dict, num_actions: int | None,
               action_size: int) -> tuple[dict, dict]:
    """``(spec, arrays)`` for the learner ``name``'s state ``lstate`` (the driver's state;
    ``info`` the learner's run record): the ``kind``, ``network`` (or Q-table), ``action``,
    ``normaliser`` and ``matmul_dtype`` entries of the export's spec, and its arrays."""
    if name not in SUPPORTED:
        why = (" (its options and controller act through a per-episode option)"
               if name == "hrm" else "")
        raise UserError(f"rmjax export supports the learners {', '.join(SUPPORTED)}; not "
                        f"'{name}'{why}")
    state = _learner_state(lstate)
    arrays: dict[str, np.ndarray] = {}
    spec: dict[str, Any] = {}
    if name in ("ddpg", "td3", "sac"):
        cfg = state.config
        params = state.actor_params["params"]["mlp"]
        ops = _trunk(params, arrays, len(cfg.hidden), bool(cfg.layer_norm), cfg.activation,
                     "output")
        spec["kind"] = "continuous"
        spec["network"] = {"trunk": ops, "output": "tanh-mean" if name == "sac" else "tanh",
                           "hidden": list(cfg.hidden), "activation": cfg.activation,
                           "layer_norm": bool(cfg.layer_norm)}
        spec["action"] = {"size": int(action_size), "low": -1.0, "high": 1.0}
        spec["normaliser"] = _normaliser(state, arrays)
        spec["matmul_dtype"] = cfg.matmul_dtype
    elif name == "ppo":
        cfg = state.config
        net = state.params["net"]["params"]
        ops = _torso_ops(net, arrays, cfg.torso) + _trunk(
            net["actor"], arrays, len(cfg.hidden), bool(cfg.layer_norm), cfg.activation,
            "output")
        spec["network"] = {"trunk": ops, "hidden": list(cfg.hidden),
                           "activation": cfg.activation, "layer_norm": bool(cfg.layer_norm)}
        if state.discrete:
            spec["kind"] = "discrete"
            spec["network"]["output"] = "logits"
            spec["action"] = {"num_actions": int(state.num_actions)}
        else:
            spec["kind"] = "continuous"
            spec["network"]["output"] = "clip"
            spec["action"] = {"size": int(action_size), "low": -1.0, "high": 1.0}
        spec["normaliser"] = _normaliser(state, arrays)
        spec["matmul_dtype"] = cfg.matmul_dtype
    elif name in ("dqn", "ddqn"):
        cfg = info["dqn"]
        params = state.params["params"]
        ops = _torso_ops(params, arrays, cfg.get("torso")) + _trunk(
            params, arrays, len(cfg["hidden"]), bool(cfg["layer_norm"]), cfg["activation"],
            None)
        heads = {}
        for prefix in ("action_value", "state_value") if cfg["dueling"] else ("action_value",):
            names = [(f"{prefix}_hidden_{j}",
                      f"{prefix}_layer_norm_{j}" if cfg["layer_norm"] else None)
                     for j in range(len(cfg["head_hidden"]))] + [(f"{prefix}_out", None)]
            heads[prefix] = _mlp_ops(params, arrays, names, None, "relu")  # Baselines' ReLU head
        spec["kind"] = "discrete"
        spec["network"] = {"trunk": ops, "heads": heads,
                           "output": "dueling-q" if cfg["dueling"] else "q",
                           "hidden": list(cfg["hidden"]), "activation": cfg["activation"],
                           "layer_norm": bool(cfg["layer_norm"]),
                           "head_hidden": list(cfg["head_hidden"]), "dueling": cfg["dueling"]}
        spec["action"] = {"num_actions": int(num_actions)}
        spec["normaliser"] = None
        spec["matmul_dtype"] = cfg["matmul_dtype"]
    else:  # qlearning
        arrays["q"] = _np(state.q).astype(np.float32)
        spec["kind"] = "discrete"
        spec["table"] = {"states": int(arrays["q"].shape[0]),
                         "actions": int(arrays["q"].shape[1])}
        spec["action"] = {"num_actions": int(arrays["q"].shape[1])}
        spec["normaliser"] = None
    return spec, arrays


def policy_spec(policy) -> tuple[dict, dict]:
    """The whole export of a :class:`~rmjax.train.greedy.Policy`: ``(spec, arrays)``."""
    env = policy.env
    adapter = policy.trainer.learner
    num_actions = getattr(env.unwrapped, "num_actions", None)
    spec, arrays = actor_spec(adapter.name, policy.lstate, adapter.info, num_actions,
                              int(env.action_size))
    rm = env.rm
    U = int(env.num_rm_states)
    D = int(env.env_observation_size)
    tabular = "table" in spec
    cfg = policy.config
    head = {
        "format": export_loader.FORMAT, "version": export_loader.VERSION,
        "learner": adapter.name, "env": cfg.env, "env_options": dict(cfg.env_options or {}),
        "algo": cfg.algo, "seed": int(policy.seed_index), "run_dir": str(policy.run_dir),
        "observation": {
            "env_size": D, "rm_states": U,
            "layout": "product-index" if tabular else "obs_env ++ one_hot(rm_state)",
            "input_size": spec["table"]["states"] if tabular else D + U},
        "rm": {"state_names": list(rm.state_names),
               "initial_states": [int(u) for u in _np(rm.initial_states).reshape(-1)],
               "terminal_state": U, "props": list(rm.props)},
    }
    spec = {**head, **spec}
    spec["arrays"] = {k: list(v.shape) for k, v in arrays.items()}
    return spec, arrays


def _write_npz(path: pathlib.Path, spec: dict, arrays: dict) -> None:
    from rmjax.train.checkpoint import atomic_write_bytes
    import io

    buf = io.BytesIO()
    blob = np.frombuffer(json.dumps(spec).encode("utf-8"), dtype=np.uint8)
    np.savez(buf, **arrays, **{export_loader.SPEC_KEY: blob})
    atomic_write_bytes(path, buf.getvalue())


def export_policy(policy, out: str | os.PathLike) -> dict:
    """Write ``policy``'s actor to ``out``: a directory (created; ``actor.npz``,
    ``actor.json``, ``load_actor.py``), or, when ``out`` ends in ``.npz``, that one file.
    Returns the spec."""
    from rmjax.train.checkpoint import atomic_write_text

    out = pathlib.Path(out)
    spec, arrays = policy_spec(policy)
    if out.suffix.lower() == ".npz":
        if out.is_dir():
            raise UserError(f"{out}: is a directory; give a new .npz file or a directory")
        _write_npz(out, spec, arrays)
        return spec
    if out.exists() and not out.is_dir():
        raise UserError(f"{out}: exists and is not a directory (give a directory, or a path "
                        "ending in .npz)")
    out.mkdir(parents=True, exist_ok=True)
    _write_npz(out / export_loader.NPZ_NAME, spec, arrays)
    atomic_write_text(out / ACTOR_JSON, json.dumps(spec, indent=2) + "\n")
    shutil.copyfile(export_loader.__file__, out / LOADER_NAME)
    return spec


def sample_inputs(spec: dict, arrays: dict, n: int, seed: int = 0):
    """``n`` observations and RM states to compare the two policies on: one-hot cells for a
    Q-table, else Gaussian observations (around the normaliser's mean, at its scale, when the
    learner normalised); RM states ``0 .. U`` (the terminal ``U`` too)."""
    rng = np.random.default_rng(seed)
    D, U = spec["observation"]["env_size"], spec["observation"]["rm_states"]
    u = rng.integers(0, U + 1, size=n)
    torso = next((op for op in spec.get("network", {}).get("trunk", []) if "torso" in op), None)
    if "table" in spec:
        obs = np.eye(D, dtype=np.float32)[rng.integers(0, D, size=n)]
    elif torso is not None:  # frames and other byte inputs, then the rest
        obs = rng.standard_normal((n, D)).astype(np.float32)
        B = min(torso["byte_inputs"], D)
        obs[:, :B] = rng.integers(0, 256, size=(n, B))
    elif spec.get("normaliser"):
        obs = (arrays["obs_mean"][:D] + arrays["obs_std"][:D]
               * rng.standard_normal((n, D))).astype(np.float32)
    else:
        obs = rng.standard_normal((n, D)).astype(np.float32)
    return obs, u.astype(np.int32)


def jax_greedy_actions(policy, obs_env: np.ndarray, rm_state: np.ndarray,
                       key: int = 0) -> np.ndarray:
    """The JAX learner's greedy actions for a batch (what ``rmjax eval`` acts with)."""
    import jax
    import jax.numpy as jnp

    act = policy.trainer.learner.act
    fn = jax.jit(lambda ls, o, u, k: act(ls, o, u, None, k, False)[0])
    return _np(fn(policy.lstate, jnp.asarray(obs_env), jnp.asarray(rm_state, jnp.int32),
                  jax.random.PRNGKey(key)))


def check_export(policy, path, n: int = 256, seed: int = 0) -> dict:
    """Compare the exported actor at ``path`` (through :mod:`rmjax.export_loader`) with the
    JAX learner's greedy actions on :func:`sample_inputs`: continuous actions by their largest
    absolute difference; discrete ones by whether the JAX action is one of the numpy policy's
    maximal actions (JAX breaks ties at random) up to ``1e-5`` in Q."""
    loaded = export_loader.load_actor(path)
    obs, u = sample_inputs(loaded.spec, loaded.arrays, n, seed)
    ref = jax_greedy_actions(policy, obs, u, seed)
    if loaded.kind == "continuous":
        got = loaded(obs, u)
        diff = float(np.max(np.abs(got - ref.reshape(got.shape))))
        return {"inputs": n, "max_abs_diff": diff}
    q = loaded.q_values(obs, u)
    ref = ref.reshape(-1).astype(np.int64)
    q_ref = np.take_along_axis(q, ref[:, None], axis=-1)[:, 0]
    agree = q_ref >= np.max(q, axis=-1) - 1e-5 * np.maximum(1.0, np.abs(q_ref))
    return {"inputs": n, "greedy_agreement": float(np.mean(agree)),
            "same_action": float(np.mean(loaded(obs, u) == ref))}
