"""What the MJX environments share: a brax ``Env`` that drives ``mujoco.mjx`` directly.

A subclass sets ``self.mj_model`` (the MuJoCo C model), ``self.sys`` (its MJX copy) and
``self._frame_skip`` (physics steps per env step) and writes ``reset``/``step``; this base
gives the sizes and a way to build an ``mjx.Data`` at a given state.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from brax.envs.base import Env
from mujoco import mjx


class MjxEnv(Env):
    mj_model: object
    sys: object
    _frame_skip: int
    # How `rmjax eval --video` looks at it: "top" (the swimmer's plane) or "side" (a runner).
    camera_view: str = "top"

    @property
    def action_size(self) -> int:
        return int(self.mj_model.nu)

    @property
    def backend(self) -> str:
        return "mjx"

    @property
    def dt(self) -> float:
        """Seconds per env step (``timestep * frame skip``)."""
        return float(self.mj_model.opt.timestep) * self._frame_skip

    def init_data(self, qpos: jax.Array, qvel: jax.Array, forward: bool = True) -> mjx.Data:
        """An ``mjx.Data`` at ``(qpos, qvel)``, with its derived quantities if ``forward``."""
        d = mjx.make_data(self.sys)
        d = d.replace(qpos=jnp.asarray(qpos, d.qpos.dtype), qvel=jnp.asarray(qvel, d.qvel.dtype))
        return mjx.forward(self.sys, d) if forward else d
