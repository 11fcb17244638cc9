"""Small flax.linen networks shared by the learners (MLP trunk, DDPG actor and critic).

Initialisation follows OpenAI Baselines (``baselines.a2c.utils.fc`` / ``ddpg/models.py``):
hidden layers use an orthogonal kernel with gain ``sqrt(2)`` and zero biases, the output
layer of the actor and the critic a uniform kernel in ``[-3e-3, 3e-3]``. The order inside a
hidden layer is ``dense -> layer norm (optional) -> activation``, as Baselines' ``mlp``.

Parameter names matter to the learners: hidden layers are ``hidden_{i}``, layer norms
``layer_norm_{i}``, the last layer ``output``. DDPG's critic L2 penalty applies to the
``hidden_*`` kernels only and parameter noise skips ``layer_norm_*`` (both as Baselines).

Reduced precision (``matmul_dtype="bfloat16"``): every dense layer multiplies bfloat16 copies
of its input and kernel and accumulates in float32 (``preferred_element_type``); parameters,
biases, activations, gradients and the optimiser state stay float32. XLA maps such matmuls to
AMX on CPUs that have it and to tensor cores on GPUs. The backward pass differentiates the
same bfloat16 products, so gradient matmuls are bfloat16 too (their transposed operands are
materialised, so XLA CPU does not upcast them: :func:`materialised_transpose`).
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


MATMUL_DTYPES = ("float32", "bfloat16")


@jax.custom_vjp
def bf16_matmul(x: jax.Array, w: jax.Array) -> jax.Array:
    """``x @ w`` (``x [..., K]``, ``w [K, N]``) on bfloat16 operands, float32 accumulation.

    A custom VJP keeps the backward products in the same fast form (bfloat16 operands, float32
    result): plain autodiff would multiply the float32 cotangent by a bfloat16 operand (XLA
    then runs a float32 matmul) and round the weight gradient to bfloat16.
    """
    return _bf16_dot(x.astype(jnp.bfloat16), w.astype(jnp.bfloat16))


def _bf16_dot(a, b):
    return jnp.matmul(a, b, preferred_element_type=jnp.float32)


def _bf16_matmul_fwd(x, w):
    xb, wb = x.astype(jnp.bfloat16), w.astype(jnp.bfloat16)
    return _bf16_dot(xb, wb), (xb, wb)


def _bf16_matmul_bwd(res, g):
    xb, wb = res
    gb = g.astype(jnp.bfloat16)
    dx = _bf16_dot(gb, materialised_transpose(wb))
    dw = _bf16_dot(materialised_transpose(xb.reshape(-1, xb.shape[-1])),
                   gb.reshape(-1, gb.shape[-1]))
    return dx, dw


def materialised_transpose(a: jax.Array) -> jax.Array:
    """``a.T`` for a 2-D ``a``, as an array XLA computes rather than folds into a dot (on
    CPU; elsewhere the plain transpose).

    XLA folds a transpose feeding a dot into the dot's dimension numbers. The backward
    products then contract a transposed operand: the weight gradient ``x^T g`` the leading
    (batch) axis of both operands, the input gradient ``g W^T`` the last axis of both. XLA
    CPU's fast bfloat16 kernels (YNNPACK) take neither form in bfloat16, so both fall back to
    float32 dots (the operands upcast; about half the bfloat16 rate on this CPU).

    Padding the transpose by one row and slicing the row off again gives the dot a plain
    row-major ``[K, B]`` operand: the algebraic simplifier neither folds the transpose through
    the pad nor removes the pair (jaxlib 0.10.2, checked in the optimised HLO by
    ``tests/test_networks.py``; ``benchmarks/probe_xla_cpu.py`` measures both forms). The
    copy is ``K * B`` elements against the dot's ``K * B * N`` multiply-adds. Transpose the
    bfloat16 operand, not a float32 array converted afterwards: XLA then moves the convert and
    leaves a bfloat16 dot that XLA CPU cannot run ("Unsupported element type for DotThunk").
    """
    # Only on CPU: GPU and TPU compilers take transposed dot operands as they are.
    return jax.lax.platform_dependent(
        a, cpu=lambda a: jnp.pad(a.T, ((0, 1), (0, 0)))[:-1], default=lambda a: a.T)


bf16_matmul.defvjp(_bf16_matmul_fwd, _bf16_matmul_bwd)


def matmul_in(dtype_name: str):
    """The ``dot_general`` ``nn.Dense`` should use for ``matmul_dtype`` ``dtype_name``."""
    if dtype_name not in MATMUL_DTYPES:
        raise ValueError(f"matmul_dtype must be one of {MATMUL_DTYPES}, got {dtype_name!r}")
    if dtype_name == "float32":
        return jax.lax.dot_general

    def dot_general(lhs, rhs, dimension_numbers, precision=None, preferred_element_type=None):
        # nn.Dense contracts the last input axis with the kernel's first, no batch axes.
        (lc, rc), (lb, rb) = dimension_numbers
        if tuple(lc) != (lhs.ndim - 1,) or tuple(rc) != (0,) or lb or rb or rhs.ndim != 2:
            raise ValueError(f"bfloat16 matmul: unsupported dimension numbers "
                             f"{dimension_numbers}")
        return bf16_matmul(lhs, rhs)

    return dot_general


def orthogonal(scale: float = 1.0):
    """Kernel initialiser: ``scale`` times a Haar-random orthogonal matrix, as
    ``flax.linen.initializers.orthogonal`` (the same distribution, and the same matrix up to
    float rounding for the same key), computed without LAPACK.

    flax takes the QR factorisation of a Gaussian matrix and fixes the signs so that ``R`` has
    a positive diagonal; that ``Q`` is the Gram-Schmidt orthonormalisation of the Gaussian
    matrix's columns, which this computes directly (classical Gram-Schmidt, applied twice per
    column for orthogonality to float precision). Why: under ``vmap`` over seeds jaxlib 0.10.2
    runs the batched QR as a LAPACK custom call that splits its batch over XLA's intra-op
    thread pool and blocks a pool thread waiting for the pieces; two such calls at once (the
    actor's and the critic's layers, initialised concurrently) take every thread of a 2-core
    machine's pool and deadlock (the "DDPG init hangs for 4+ seeds" of the first landing).
    """

    def init(key, shape, dtype=jnp.float32):
        if len(shape) != 2:
            raise ValueError(f"orthogonal init expects a 2-D kernel, got shape {shape}")
        rows, cols = shape
        tall = (rows, cols) if rows >= cols else (cols, rows)
        a = jax.random.normal(key, tall, jnp.float32)

        def column(j, q):
            v = a[:, j]
            for _ in range(2):  # "twice is enough" (Giraud et al. 2005)
                v = v - q @ (q.T @ v)  # columns >= j of q are still zero
            return q.at[:, j].set(v / jnp.linalg.norm(v))

        q = jax.lax.fori_loop(0, tall[1], column, jnp.zeros(tall, jnp.float32))
        q = q if rows >= cols else q.T
        return (scale * q).astype(dtype)

    return init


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
    matmul_dtype: str = "float32"
    # None: the output kernel is uniform in +-out_init_scale (the Baselines DDPG init); a
    # number: orthogonal with that gain (CleanRL's PPO ``layer_init(..., std=gain)``).
    out_orthogonal_gain: float | None = None

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        act = ACTIVATIONS[self.activation]
        dot = matmul_in(self.matmul_dtype)
        for i, width in enumerate(self.hidden):
            x = nn.Dense(width, kernel_init=orthogonal(math.sqrt(2.0)),
                         bias_init=nn.initializers.zeros, dot_general=dot,
                         name=f"hidden_{i}")(x)
            if self.layer_norm:
                x = nn.LayerNorm(name=f"layer_norm_{i}")(x)
            x = act(x)
        out_init = (symmetric_uniform(self.out_init_scale) if self.out_orthogonal_gain is None
                    else orthogonal(self.out_orthogonal_gain))
        return nn.Dense(self.out, kernel_init=out_init, bias_init=nn.initializers.zeros,
                        dot_general=dot, name="output")(x)


class Actor(nn.Module):
    """Deterministic policy ``mu(s) = tanh(MLP(s))`` in ``[-1, 1]^A``."""

    hidden: tuple[int, ...]
    action_size: int
    activation: str = "relu"
    layer_norm: bool = False
    matmul_dtype: str = "float32"

    @nn.compact
    def __call__(self, obs: jax.Array) -> jax.Array:
        x = MLP(self.hidden, self.action_size, self.activation, self.layer_norm,
                matmul_dtype=self.matmul_dtype, name="mlp")(obs)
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
    matmul_dtype: str = "float32"

    @nn.compact
    def __call__(self, obs: jax.Array, action: jax.Array) -> jax.Array:
        x = jnp.concatenate([obs, action], axis=-1)
        return MLP(self.hidden, 1, self.activation, self.layer_norm,
                   matmul_dtype=self.matmul_dtype, name="mlp")(x)[..., 0]


def path_names(path) -> tuple[str, ...]:
    """Key names of a ``jax.tree_util`` key path (dict keys only)."""
    return tuple(str(getattr(k, "key", getattr(k, "name", k))) for k in path)
