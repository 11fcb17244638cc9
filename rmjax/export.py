"""``rmjax export``: a stored policy's actor on its own, for running without the training stack.

:func:`export_policy` takes a :class:`rmjax.train.greedy.Policy` (one seed of a run,
:func:`~rmjax.train.greedy.load_policy`) and writes what greedy acting needs — the actor's
parameters, the observation normaliser's statistics, the architecture and the observation
layout — as one ``actor.npz`` (the arrays, and the JSON description under ``"spec.json"``),
plus ``actor.json`` (the same description, readable) and ``load_actor.py`` (a copy of
:mod:`rmjax.export_loader`, which needs numpy alone). :func:`check_export` compares the numpy
policy with the JAX learner's greedy actions.

Each learner exports itself (``LearnerSpec.export``, in its own file, from the ops of
:mod:`rmjax.agents.export_ops`): ``ddpg``, ``td3`` the actor ``tanh(MLP(x))``; ``sac`` the
Gaussian actor's MLP, the greedy action ``tanh(mean)``; ``dqn``, ``ddqn`` the Q-network (a
conv torso first on frames), greedy argmax; ``ppo`` the policy tower; ``qlearning`` the
Q-table over product states ``cell * U + u``. A learner without one (``hrm``: options and a
controller acting through a per-episode option) is a one-line
:class:`~rmjax.errors.UserError`.
"""

from __future__ import annotations

import json
import os
import pathlib
import shutil

import numpy as np

from rmjax import export_loader
from rmjax.agents.export_ops import (DDPG_VAR_FLOOR, LAYER_NORM_EPSILON,  # noqa: F401
                                     to_numpy as _np)
from rmjax.errors import UserError

ACTOR_JSON = "actor.json"
LOADER_NAME = "load_actor.py"


def supported() -> tuple[str, ...]:
    """The registered learners with an export (``LearnerSpec.export``)."""
    from rmjax.agents import registry

    return tuple(n for n in registry.names() if registry.get(n).export is not None)


def _learner_state(lstate):
    """The learner's own state out of the driver's (replay buffer, shaping state)."""
    from rmjax.train.drivers import OffPolicyState, ShapedState

    return lstate.learner if isinstance(lstate, (OffPolicyState, ShapedState)) else lstate


def actor_spec(name: str, lstate, info: dict, num_actions: int | None,
               action_size: int) -> tuple[dict, dict]:
    """``(spec, arrays)`` for the learner ``name``'s state ``lstate`` (the driver's state;
    ``info`` the learner's run record), from its spec's ``export``: the ``kind``, ``network``
    (or Q-table), ``action``, ``normaliser`` and ``matmul_dtype`` entries of the export's
    spec, and its arrays."""
    from rmjax.agents import registry

    try:
        learner = registry.get(name)
    except KeyError:
        learner = None
    if learner is None or learner.export is None:
        why = f" ({learner.export_note})" if learner is not None and learner.export_note else ""
        raise UserError(f"rmjax export supports the learners {', '.join(supported())}; not "
                        f"'{name}'{why}")
    return learner.export(_learner_state(lstate), info, num_actions, action_size)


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
    from rmjax.store.checkpoint import atomic_write_bytes
    import io

    buf = io.BytesIO()
    blob = np.frombuffer(json.dumps(spec).encode("utf-8"), dtype=np.uint8)
    np.savez(buf, **arrays, **{export_loader.SPEC_KEY: blob})
    atomic_write_bytes(path, buf.getvalue())


def export_policy(policy, out: str | os.PathLike) -> dict:
    """Write ``policy``'s actor to ``out``: a directory (created; ``actor.npz``,
    ``actor.json``, ``load_actor.py``), or, when ``out`` ends in ``.npz``, that one file.
    Returns the spec."""
    from rmjax.store.checkpoint import atomic_write_text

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
    learner normalised; of stddev ``input_clip`` when it clips raw inputs); RM states ``0 .. U`` (the terminal ``U`` too)."""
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
    elif "input_clip" in spec:  # wide enough that the input clip acts on part of the values
        obs = (spec["input_clip"] * rng.standard_normal((n, D))).astype(np.float32)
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
