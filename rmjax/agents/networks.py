"""Small flax.linen networks shared by the learners (MLP trunk, DDPG actor and critic).

Initialisation follows OpenAI Baselines (``baselines.a2c.utils.fc`` / ``ddpg/models.py``):
hidden layers use an orthogonal kernel with gain ``sqrt(2)`` and zero biases, the output
layer of the actor and the critic a uniform kernel in ``[-3e-3, 3e-3]``. The order inside a
hidden layer is ``dense -> layer norm (optional) -> activation``, as Baselines' ``mlp``.

Parameter names matter to the learners: hidden layers are ``hidden_{i}``, layer norms
``layer_norm_{i}``, the last layer ``output``. DDPG's critic L2 penalty applies to the
``hidden_*`` kernels only and parameter noise skips ``layer_norm_*`` (both as Baselines).
"""

from __future__ import annotations

import math
from typing import Callable

import flax.linen as nn
import jax
import jax.numpy as jnp

ACTIVATIONS: dict[str, Callable[[jax.Array], jax.Array]] = {
    "relu": nn.relu,
    "tanh": jnp.tanh,
    "elu": nn.elu,
    "gelu": nn.gelu,
    "swish": nn.swish,
}


def symmetric_uniform(scale: float):
    """Kernel initialiser: uniform in ``[-scale, scale]``."""

    def init(key, shape, dtype=jnp.float32):
        return jax.random.uniform(key, shape, dtype, -scale, scale)

    return init


class MLP(nn.Module):
    """``hidden`` dense layers (+ optional layer norm) and a linear output of ``out`` units."""

    hidden: tuple[int, ...]
    out: int
    activation: str = "relu"
    layer_norm: bool = False
    out_init_scale: float = 3e-3

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        act = ACTIVATIONS[self.activation]
        for i, width in enumerate(self.hidden):
            x = nn.Dense(width, kernel_init=nn.initializers.orthogonal(math.sqrt(2.0)),
                         bias_init=nn.initializers.zeros, name=f"hidden_{i}")(x)
            if self.layer_norm:
                x = nn.LayerNorm(name=f"layer_norm_{i}")(x)
            x = act(x)
        return nn.Dense(self.out, kernel_init=symmetric_uniform(self.out_init_scale),
                        bias_init=nn.initializers.zeros, name="output")(x)


class Actor(nn.Module):
    """Deterministic policy ``mu(s) = tanh(MLP(s))`` in ``[-1, 1]^A``."""

    hidden: tuple[int, ...]
    action_size: int
    activation: str = "relu"
    layer_norm: bool = False

    @nn.compact
    def __call__(self, obs: jax.Array) -> jax.Array:
        x = MLP(self.hidden, self.action_size, self.activation, self.layer_norm, name="mlp")(obs)
        return jnp.tanh(x)


class Critic(nn.Module):
    """``Q(s, a) = MLP(concat(s, a))``, a scalar per row.

    The action joins the observation at the input, as the current Baselines ``Critic``
    (the 2017 Baselines inserted it after the first hidden layer; the RM code uses the
    current one).
    """

    hidden: tuple[int, ...]
    activation: str = "relu"
    layer_norm: bool = False

    @nn.compact
    def __call__(self, obs: jax.Array, action: jax.Array) -> jax.Array:
        x = jnp.concatenate([obs, action], axis=-1)
        return MLP(self.hidden, 1, self.activation, self.layer_norm, name="mlp")(x)[..., 0]


def path_names(path) -> tuple[str, ...]:
    """Key names of a ``jax.tree_util`` key path (dict keys only)."""
    return tuple(str(getattr(k, "key", getattr(k, "name", k))) for k in path)
