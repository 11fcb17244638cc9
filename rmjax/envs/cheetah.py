"""Half-cheetah RM tasks (SPEC 2.2) on brax's MJX ``halfcheetah``, and the NaN guard.

Base environment: ``brax.envs.get_environment("halfcheetah", backend="mjx",
exclude_current_positions_from_observation=False)`` (brax's defaults: ctrl cost weight 0.1,
frame skip 5, reset noise 0.1), so the 18-dim observation starts with the root x position,
wrapped in :class:`NanGuard`.

Labels from the root x (``qpos[0]``) after the step: a x>10, b x<-10, c x>2, d x<-2, e x>4,
f x>6, g x>8 (several can hold at once). Reward features: ``control = -0.1 * sum(a^2)`` (the
action clipped to [-1, 1], i.e. the one the actuators apply) and ``forward`` = root x
velocity over the step (0 on a NaN step). RMs: ``rmjax.rm.builtin("cheetah_t1")`` (task
``cheetah-rm1``) and ``builtin("cheetah_t2")`` (``cheetah-rm2``); 1000-step episodes.
Event ``bonus`` counts the steps whose RM edge pays a positive constant (the +1000 edges).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from brax.envs.base import State, Wrapper

CTRL_COST_WEIGHT = 0.1
EPISODE_LENGTH = 1000
PROP_NAMES = ("a", "b", "c", "d", "e", "f", "g")
# proposition -> (sign, threshold): holds iff sign * x > threshold
THRESHOLDS = {"a": (1, 10.0), "b": (-1, 10.0), "c": (1, 2.0), "d": (-1, 2.0),
              "e": (1, 4.0), "f": (1, 6.0), "g": (1, 8.0)}


class NanGuard(Wrapper):
    """Ends the episode (``done = 1``) when the physics state or observation holds a NaN/inf.

    On such a step the observation is replaced by zeros, the reward by 0, and the metric
    ``nan_resets`` is 1 (0 otherwise), so a training loop can count them; the product
    wrapper's auto-reset then starts a fresh episode (``env_terminated`` is True).
    """

    @property
    def observation_size(self) -> int:
        # brax's PipelineEnv runs an eager (slow, ~1 min for MJX) reset for this; trace instead.
        obs = jax.eval_shape(self.env.reset, jax.random.PRNGKey(0)).obs
        return int(obs.shape[-1])

    def reset(self, rng: jax.Array) -> State:
        s = self.env.reset(rng)
        metrics = dict(s.metrics)
        metrics["nan_resets"] = jnp.float32(0)
        return s.replace(metrics=metrics)

    @staticmethod
    def is_bad(state: State) -> jax.Array:
        ps = state.pipeline_state
        parts = [state.obs]
        if hasattr(ps, "qpos"):
            parts += [ps.qpos, ps.qvel]
        else:  # another pipeline: every floating leaf
            parts += [x for x in jax.tree.leaves(ps) if jnp.issubdtype(x.dtype, jnp.floating)]
        return jnp.any(jnp.stack([jnp.any(~jnp.isfinite(p)) for p in parts]))

    def step(self, state: State, action: jax.Array) -> State:
        nxt = self.env.step(state, action)
        bad = self.is_bad(nxt)
        metrics = dict(nxt.metrics)
        metrics["nan_resets"] = bad.astype(jnp.float32)
        return nxt.replace(
            obs=jnp.where(bad, jnp.zeros_like(nxt.obs), nxt.obs),
            reward=jnp.where(bad, jnp.zeros_like(nxt.reward), nxt.reward),
            done=jnp.where(bad, jnp.ones_like(nxt.done), nxt.done),
            metrics=metrics,
        )


def make_base_env(**kwargs):
    """brax's halfcheetah on MJX with the root x in the observation."""
    import brax.envs

    kw = dict(backend="mjx", exclude_current_positions_from_observation=False)
    kw.update(kwargs)
    return brax.envs.get_environment("halfcheetah", **kw)


def root_x(state: State) -> jax.Array:
    return state.pipeline_state.qpos[0]


def label_fn(state: State, action: jax.Array, next_state: State) -> jax.Array:
    """bool[7] in the order of :data:`PROP_NAMES` (a NaN x makes every proposition false)."""
    x = root_x(next_state)
    return jnp.stack([s * x > t for s, t in (THRESHOLDS[p] for p in PROP_NAMES)])


def _feature_fn(dt: float):
    def feature_fn(state: State, action: jax.Array, next_state: State):
        a = jnp.clip(action, -1.0, 1.0)
        control = -CTRL_COST_WEIGHT * jnp.sum(jnp.square(a))
        forward = (root_x(next_state) - root_x(state)) / dt
        forward = jnp.where(jnp.isfinite(forward), forward, 0.0)
        return {"control": control.astype(jnp.float32), "forward": forward.astype(jnp.float32)}

    return feature_fn


def _event_fn(rm):
    def event_fn(rm_state, next_rm_state, label):
        return {"bonus": (rm.reward_const[rm_state, label] > 0).astype(jnp.float32)}

    return event_fn


def make_task(which: int = 1, rm=None, *, episode_length: int = EPISODE_LENGTH, **env_kwargs):
    """Task ``cheetah-rm1`` (``which=1``, RM cheetah_t1) or ``cheetah-rm2`` (cheetah_t2)."""
    from rmjax.envs.base import Task

    if which not in (1, 2):
        raise ValueError(f"which must be 1 or 2, got {which!r}")
    if rm is None:
        import rmjax.rm as rmlib

        rm = rmlib.compile_rm(rmlib.builtin(f"cheetah_t{which}"))
    env = make_base_env(**env_kwargs)
    desc = {1: "run to x>2 then back to x<-2, +1000 each time, forever",
            2: "pass x>2, 4, 6, 8, then +1000 at x>10 and stop"}[which]
    return Task(
        name=f"cheetah-rm{which}",
        env=NanGuard(env),
        prop_names=PROP_NAMES,
        label_fn=label_fn,
        feature_fn=_feature_fn(float(env.dt)),
        rm=rm,
        episode_length=int(episode_length),
        event_fn=_event_fn(rm),
        description=f"HalfCheetah (MJX): {desc}",
    )
