"""The bfloat16 matmul option: exact forward semantics, float32 gradients, DDPG unchanged."""

from __future__ import annotations

import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from rmjax.agents import ddpg
from rmjax.experience import network_transition
from rmjax.experience.rows import Batch
from rmjax.agents.networks import MLP, bf16_matmul, materialised_transpose, matmul_in


def _bf16_round(x):
    return x.astype(jnp.bfloat16).astype(jnp.float32)


def test_bf16_matmul_is_the_product_of_rounded_operands_and_keeps_float32_gradients():
    k1, k2, k3 = jax.random.split(jax.random.PRNGKey(0), 3)
    x = jax.random.normal(k1, (3, 5, 16))  # extra leading axes, as vmap/batches give
    w = jax.random.normal(k2, (16, 8))
    g = jax.random.normal(k3, (3, 5, 8))
    out = bf16_matmul(x, w)
    assert out.dtype == jnp.float32
    exact = jnp.einsum("abk,kn->abn", _bf16_round(x), _bf16_round(w),
                       precision=jax.lax.Precision.HIGHEST)
    np.testing.assert_allclose(out, exact, rtol=1e-5, atol=1e-5)

    dx, dw = jax.grad(lambda x, w: jnp.sum(bf16_matmul(x, w) * g), argnums=(0, 1))(x, w)
    assert dx.dtype == dw.dtype == jnp.float32 and dx.shape == x.shape and dw.shape == w.shape
    # The backward products see bfloat16 operands (cotangent included): about 3 significant
    # digits against the float32 gradient of the same rounded product.
    ref_dx, ref_dw = jax.grad(lambda x, w: jnp.sum(
        jnp.einsum("abk,kn->abn", _bf16_round(x), _bf16_round(w),
                   precision=jax.lax.Precision.HIGHEST) * g), argnums=(0, 1))(x, w)
    np.testing.assert_allclose(dx, ref_dx, rtol=0.02, atol=0.05)
    np.testing.assert_allclose(dw, ref_dw, rtol=0.02, atol=0.05)
    # Not rounded to bfloat16 on the way out: a float32 gradient has more distinct values.
    assert not np.array_equal(np.asarray(dw), np.asarray(_bf16_round(dw)))


def _dot_operand_dtypes(hlo: str) -> list[tuple[str, ...]]:
    """The element types of every ``dot``'s operands in an optimised HLO module's text."""
    dtype_of = dict(re.findall(r"^\s*(?:ROOT )?%(\S+) = (\w+)\[", hlo, re.M))
    return [tuple(dtype_of[name] for name in re.findall(r"%([\w.\-]+)", operands))
            for operands in re.findall(r" dot\(([^)]*)\)", hlo)]


def test_materialised_transpose_is_the_transpose():
    a = jax.random.normal(jax.random.PRNGKey(0), (5, 3)).astype(jnp.bfloat16)
    t = jax.jit(materialised_transpose)(a)
    assert t.shape == (3, 5) and t.dtype == jnp.bfloat16
    np.testing.assert_array_equal(np.asarray(t, np.float32), np.asarray(a.T, np.float32))


@pytest.mark.skipif(jax.default_backend() != "cpu", reason="XLA CPU's lowering")
def test_bf16_backward_products_reach_a_bfloat16_dot_on_cpu():
    """Both backward products (``x^T g`` and ``g W^T``) stay bfloat16 dots after XLA's passes:
    with a transpose XLA folds into the dot, XLA CPU upcasts them to float32 dots."""
    x, w = jnp.ones((64, 16)), jnp.ones((16, 32))
    grad = jax.jit(jax.grad(lambda x, w: jnp.sum(bf16_matmul(x, w) ** 2), argnums=(0, 1)))
    dots = _dot_operand_dtypes(grad.lower(x, w).compile().as_text())
    assert len(dots) == 3  # forward, input gradient, weight gradient
    assert all(types == ("bf16", "bf16") for types in dots), dots


def test_mlp_parameters_do_not_depend_on_the_matmul_dtype():
    x = jnp.ones((4, 7))
    p32 = MLP((16, 16), 3).init(jax.random.PRNGKey(1), x)
    p16 = MLP((16, 16), 3, matmul_dtype="bfloat16").init(jax.random.PRNGKey(1), x)
    assert jax.tree.structure(p32) == jax.tree.structure(p16)
    for a, b in zip(jax.tree.leaves(p32), jax.tree.leaves(p16)):
        assert b.dtype == jnp.float32
        np.testing.assert_array_equal(a, b)
    y32 = MLP((16, 16), 3).apply(p32, x)
    y16 = MLP((16, 16), 3, matmul_dtype="bfloat16").apply(p16, x)
    np.testing.assert_allclose(y16, y32, rtol=0.05, atol=1e-3)
    with pytest.raises(ValueError, match="matmul_dtype"):
        matmul_in("float16")


def test_ddpg_updates_in_bfloat16_track_float32():
    """50 updates on one batch: the bfloat16 learner's losses follow the float32 ones."""
    key = jax.random.PRNGKey(0)
    k = jax.random.split(key, 4)
    B, U = 64, 4
    batch = Batch(obs_env=jax.random.normal(k[0], (B, 10)),
                  rm_state=jax.random.randint(k[1], (B,), 0, U),
                  action=jax.random.uniform(k[2], (B, 2), minval=-1, maxval=1),
                  reward=jax.random.normal(k[3], (B,)),
                  next_obs_env=jax.random.normal(k[0], (B, 10)) * 0.5,
                  next_rm_state=jax.random.randint(k[1], (B,), 0, U),
                  terminal=jnp.zeros((B,), bool))

    def losses(dtype):
        def run(key, batch):  # init inside the jit: op by op it compiled ~20 programs
            state = ddpg.init(key, ddpg.DDPGConfig(hidden=(64, 64), matmul_dtype=dtype),
                              10 + U, 2)

            def body(s, _):
                s, m = ddpg.update(s, network_transition(batch, U), key)
                return s, (m["td_loss"], m["actor_loss"])

            return jax.lax.scan(body, state, None, length=50)[1]

        return jax.jit(run)(key, batch)

    td32, actor32 = losses("float32")
    td16, actor16 = losses("bfloat16")
    assert float(td32[-1]) < 0.7 * float(td32[0])  # it does learn
    np.testing.assert_allclose(td16, td32, rtol=0.05, atol=1e-3)
    np.testing.assert_allclose(actor16, actor32, rtol=0.05, atol=1e-3)
