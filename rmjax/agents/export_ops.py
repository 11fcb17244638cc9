"""The pieces of a learner's ``rmjax export`` (``LearnerSpec.export``): numpy copies of its
layers as the ops :mod:`rmjax.export_loader` runs (dense, layer norm, activation, the conv
torso, the observation normaliser), and the exports shared by several learners
(:func:`continuous_actor`: DDPG, TD3, SAC). A learner's ``export(state, info, num_actions,
action_size)`` returns ``(spec, arrays)``: the ``kind``, ``network`` (or ``table``),
``action``, ``normaliser`` and ``matmul_dtype`` entries of the export's spec, and the arrays
they name. :mod:`rmjax.export` adds the run's observation layout and writes the files.
"""

from __future__ import annotations

import numpy as np

LAYER_NORM_EPSILON = 1e-6  # flax.linen.LayerNorm's default, which the networks use
DDPG_VAR_FLOOR = 1e-2  # rmjax.agents.ddpg.normalize_obs: std = sqrt(max(var, 1e-2))


def to_numpy(x) -> np.ndarray:
    import jax

    return np.asarray(jax.device_get(x))


def mlp_ops(params: dict, arrays: dict, names: list[tuple[str, str | None]],
            activation: str | None, hidden_activation: str) -> list[dict]:
    """Ops for dense layers ``names`` = [(dense, layer_norm or None), ...]: every layer but
    the last followed by its layer norm and ``hidden_activation``; ``activation`` after the
    last (None: linear). Copies the layers' arrays into ``arrays``."""
    ops = []
    for i, (dense, norm) in enumerate(names):
        arrays[f"{dense}/kernel"] = to_numpy(params[dense]["kernel"]).astype(np.float32)
        arrays[f"{dense}/bias"] = to_numpy(params[dense]["bias"]).astype(np.float32)
        ops.append({"dense": dense})
        last = i == len(names) - 1
        if norm is not None:
            arrays[f"{norm}/scale"] = to_numpy(params[norm]["scale"]).astype(np.float32)
            arrays[f"{norm}/bias"] = to_numpy(params[norm]["bias"]).astype(np.float32)
            ops.append({"layer_norm": norm, "epsilon": LAYER_NORM_EPSILON})
        act = activation if last else hidden_activation
        if act is not None:
            ops.append({"activation": act})
    return ops


def trunk(params: dict, arrays: dict, hidden: int, layer_norm: bool, activation: str,
          output: str | None) -> list[dict]:
    """``hidden`` layers ``hidden_i`` (+ ``layer_norm_i``) with ``activation``, then
    ``output`` (linear) when given; the names of :class:`rmjax.agents.networks.MLP`."""
    names = [(f"hidden_{i}", f"layer_norm_{i}" if layer_norm else None) for i in range(hidden)]
    if output is None:
        return mlp_ops(params, arrays, names, activation, activation)
    return mlp_ops(params, arrays, names + [(output, None)], None, activation)


def torso_ops(params: dict, arrays: dict, torso_cfg) -> list[dict]:
    """The conv torso (:class:`rmjax.agents.conv.NatureTorso`, parameters ``params["torso"]``)
    as one op, its arrays under ``torso/...``; ``[]`` without a torso."""
    if torso_cfg is None:
        return []
    from rmjax.agents import conv

    cfg = conv.parse_torso(torso_cfg)
    tp = params["torso"]
    for i in range(len(cfg.convs)):
        arrays[f"torso/conv_{i}/kernel"] = to_numpy(tp[f"conv_{i}"]["kernel"]).astype(np.float32)
        arrays[f"torso/conv_{i}/bias"] = to_numpy(tp[f"conv_{i}"]["bias"]).astype(np.float32)
    arrays["torso/dense/kernel"] = to_numpy(tp["dense"]["kernel"]).astype(np.float32)
    arrays["torso/dense/bias"] = to_numpy(tp["dense"]["bias"]).astype(np.float32)
    return [{"torso": "nature", "prefix": "torso", "frame_shape": list(cfg.frame_shape),
             "byte_inputs": int(cfg.byte_inputs), "convs": [list(c) for c in cfg.convs],
             "dense": int(cfg.dense)}]


def normaliser(state, arrays: dict) -> dict | None:
    """The observation normaliser of a state with ``config.normalize_obs`` and ``obs_rms``."""
    cfg = state.config
    if not cfg.normalize_obs:
        return None
    rms = state.obs_rms
    arrays["obs_mean"] = to_numpy(rms.mean).astype(np.float32)
    arrays["obs_std"] = np.sqrt(np.maximum(to_numpy(rms.var), DDPG_VAR_FLOOR)).astype(np.float32)
    return {"clip": float(to_numpy(cfg.obs_clip)), "count": float(to_numpy(rms.count)),
            "std": f"sqrt(max(var, {DDPG_VAR_FLOOR}))"}


def continuous_actor(state, output: str, action_size: int) -> tuple[dict, dict]:
    """A deterministic actor ``MLP`` (``state.actor_params``) with ``output`` (``tanh``, or
    SAC's ``tanh-mean``): DDPG, TD3 and SAC."""
    arrays: dict[str, np.ndarray] = {}
    cfg = state.config
    params = state.actor_params["params"]["mlp"]
    ops = trunk(params, arrays, len(cfg.hidden), bool(cfg.layer_norm), cfg.activation, "output")
    spec = {"kind": "continuous",
            "network": {"trunk": ops, "output": output, "hidden": list(cfg.hidden),
                        "activation": cfg.activation, "layer_norm": bool(cfg.layer_norm)},
            "action": {"size": int(action_size), "low": -1.0, "high": 1.0},
            "normaliser": normaliser(state, arrays), "matmul_dtype": cfg.matmul_dtype}
    return spec, arrays
