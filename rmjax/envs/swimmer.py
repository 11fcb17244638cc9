"""The 2D Swimmer circling task (SPEC 2.1): the standard MuJoCo Swimmer on MJX + an RM.

:class:`SwimmerEnv` is a plain brax ``Env`` driving ``mujoco.mjx`` on ``assets/swimmer.xml``
(Gymnasium's Swimmer, frame skip 4) with Gymnasium's observation, start noise and reward.
Its step is :func:`rk4_step` (the RK4 step with one rolled copy of the dynamics: a third of
``mjx.step``'s compile time) with fewer solver iterations than MuJoCo's defaults
(:data:`SOLVER_ITERATIONS`, :data:`SOLVER_LS_ITERATIONS`; their agreement with MuJoCo C:
:data:`MEASURED_AGREEMENT`). The task ``swimmer-circle`` labels the head's quadrant and the
kill zone and counts laps and kills. The observation layout, the reset without
``mjx.forward`` and the solver measurements: docs/worlds.md, "Module notes: swimmer".
"""

from __future__ import annotations

import functools
import pathlib

import jax
import jax.numpy as jnp
import mujoco
from brax.envs.base import State
from mujoco import mjx

from rmjax.envs.mjx_env import MjxEnv

ASSET = pathlib.Path(__file__).resolve().parent / "assets" / "swimmer.xml"
FRAME_SKIP = 4
START_XY = (-0.5, 0.5)
RESET_NOISE_SCALE = 0.1
CTRL_COST_WEIGHT = 1e-4
KILL_RADIUS = 0.25  # the kill zone is a disc of diameter 0.5 at the origin
# The quadrants the RM circles through, A -> B -> C -> D -> A: the signs of (x, y) in each
QUADRANTS = {"A": (-1, 1), "B": (-1, -1), "C": (1, -1), "D": (1, 1)}
EPISODE_LENGTH = 1000
SOLVER_ITERATIONS = 2
SOLVER_LS_ITERATIONS = 6
PROP_NAMES = ("kill_zone", "quad_a", "quad_b", "quad_c", "quad_d")

MEASURED_AGREEMENT = {
    # Max |difference| of qpos / qvel vs MuJoCo C (float64, default solver settings 100 / 50)
    # over 200 env steps (800 physics steps) of random bang-bang actions from the same start
    # state, the joint limits active on 40-110 of the physics steps (mujoco 3.17.0, CPU).
    "float64, 2 / 6 iterations": (1.9e-14, 1.5e-13),
    "float64, default 100 / 50 iterations": (1.9e-14, 1.5e-13),  # bit-identical to 2 / 6
    "float32, 2 / 6 iterations": (6e-6, 3e-5),
}


def load_mj_model(iterations: int | None = SOLVER_ITERATIONS,
                  ls_iterations: int | None = SOLVER_LS_ITERATIONS) -> mujoco.MjModel:
    """The Swimmer as a MuJoCo C model (``None`` keeps MuJoCo's default for that setting)."""
    m = mujoco.MjModel.from_xml_path(str(ASSET))
    if iterations is not None:
        m.opt.iterations = int(iterations)
    if ls_iterations is not None:
        m.opt.ls_iterations = int(ls_iterations)
    return m


def _put_model(m: mujoco.MjModel):
    try:
        return mjx.put_model(m, impl="jax")
    except TypeError:  # older MJX without the impl argument
        return mjx.put_model(m)


try:  # MJX internals for the rolled RK4 step (mujoco-mjx 3.17); mjx.step is the fallback.
    from mujoco.mjx._src import forward as _mjx_forward
    from mujoco.mjx._src import scan as _mjx_scan

    _RK4_A, _RK4_B = _mjx_forward._RK4_A, _mjx_forward._RK4_B
    _mjx_advance, _mjx_integrate_pos = _mjx_forward._advance, _mjx_forward._integrate_pos
    _HAVE_RK4_INTERNALS = True
except (ImportError, AttributeError):  # pragma: no cover - other MJX versions
    _HAVE_RK4_INTERNALS = False


def rk4_step(m: mjx.Model, d: mjx.Data) -> mjx.Data:
    """``mjx.step`` for an RK4 model, with the four ``forward`` passes in one rolled scan.

    MJX's ``step`` runs ``forward`` and then ``rungekutta4``, whose three stage ``forward``
    calls are an unrolled scan: four copies of the forward dynamics in the XLA program, which
    makes the swimmer's step take ~35 s to compile on CPU. This function computes the same
    thing with one copy: stage 0 is the first ``forward`` (tableau entry ``a = 0``, so the
    stage state is exactly ``d``), stages 1-3 are MJX's. Same arithmetic in the same order;
    the tests check it against MuJoCo C.
    """
    dt = m.opt.timestep
    a = jnp.concatenate([jnp.zeros(1), jnp.diag(jnp.asarray(_RK4_A))]).astype(d.qpos.dtype)
    b = jnp.asarray(_RK4_B, d.qpos.dtype)
    c = jnp.concatenate([jnp.zeros(1), jnp.tril(jnp.asarray(_RK4_A)).sum(axis=0)])
    t = (d.time + c.astype(d.qpos.dtype) * dt)
    d0 = d
    integrate_fn = lambda *args: _mjx_integrate_pos(*args, dt=dt)  # noqa: E731

    def stage(carry, x):
        qvel, qacc, act_dot, kqvel, dk = carry
        ai, bi, ti = x
        dqvel, dqacc, dact_dot = ai * kqvel, ai * dk.qacc, ai * dk.act_dot
        kqpos = _mjx_scan.flat(m, integrate_fn, "jqv", "q", m.jnt_type, d0.qpos, dqvel)
        kact = d0.act + dact_dot * dt
        kqvel = d0.qvel + dqacc * dt
        dk = dk.replace(qpos=kqpos, qvel=kqvel, act=kact, time=ti)
        dk = mjx.forward(m, dk)
        return (qvel + bi * kqvel, qacc + bi * dk.qacc, act_dot + bi * dk.act_dot, kqvel,
                dk), None

    zero = (jnp.zeros_like(d.qvel), jnp.zeros_like(d.qacc), jnp.zeros_like(d.act_dot))
    (qvel, qacc, act_dot, _, d1), _ = jax.lax.scan(stage, (*zero, d.qvel, d), (a, b, t))
    d = d1.replace(qpos=d0.qpos, qvel=d0.qvel, act=d0.act, time=d0.time)
    return _mjx_advance(m, d, act_dot, qacc, qvel)


class SwimmerEnv(MjxEnv):
    """The standard Swimmer on MJX, started at ``START_XY``; see the module docstring."""

    def __init__(self, *, frame_skip: int = FRAME_SKIP, start_xy=START_XY,
                 reset_noise_scale: float = RESET_NOISE_SCALE,
                 ctrl_cost_weight: float = CTRL_COST_WEIGHT,
                 iterations: int | None = SOLVER_ITERATIONS,
                 ls_iterations: int | None = SOLVER_LS_ITERATIONS,
                 rolled_rk4: bool = True, reset_forward: bool = False):
        self.mj_model = load_mj_model(iterations, ls_iterations)
        self.sys = _put_model(self.mj_model)
        self._frame_skip = int(frame_skip)
        self._start_xy = tuple(float(v) for v in start_xy)
        self._noise = float(reset_noise_scale)
        self._ctrl_cost_weight = float(ctrl_cost_weight)
        self._reset_forward = bool(reset_forward)
        self._rolled_rk4 = bool(rolled_rk4) and _HAVE_RK4_INTERNALS and (
            self.mj_model.opt.integrator == mujoco.mjtIntegrator.mjINT_RK4)

    # -- sizes -------------------------------------------------------------------------------
    @property
    def observation_size(self) -> int:
        return 10

    # -- physics -----------------------------------------------------------------------------
    def physics_step(self, data: mjx.Data, action: jax.Array) -> mjx.Data:
        """``frame_skip`` MJX steps with the (clipped) action held."""
        ctrl = jnp.clip(jnp.asarray(action, data.ctrl.dtype), -1.0, 1.0)
        data = data.replace(ctrl=ctrl)
        step = functools.partial(rk4_step, self.sys) if self._rolled_rk4 else functools.partial(
            mjx.step, self.sys)

        def body(d, _):
            return step(d), None

        return jax.lax.scan(body, data, (), self._frame_skip)[0]

    def get_obs(self, d: mjx.Data) -> jax.Array:
        q, v = d.qpos, d.qvel
        return jnp.concatenate([q[2:5], v[0:5], q[0:2]]).astype(jnp.float32)

    # -- brax Env ----------------------------------------------------------------------------
    def reset(self, rng: jax.Array) -> State:
        k1, k2 = jax.random.split(rng)
        nq, nv = self.mj_model.nq, self.mj_model.nv
        s = self._noise
        qpos = jnp.asarray(self.mj_model.qpos0) + jax.random.uniform(k1, (nq,), minval=-s, maxval=s)
        qpos = qpos.at[0:2].add(jnp.asarray(self._start_xy))
        qvel = jax.random.uniform(k2, (nv,), minval=-s, maxval=s)
        d = self.init_data(qpos, qvel, forward=self._reset_forward)
        zero = jnp.float32(0)
        metrics = {"x_position": d.qpos[0].astype(jnp.float32),
                   "y_position": d.qpos[1].astype(jnp.float32),
                   "x_velocity": zero, "reward_ctrl": zero}
        return State(pipeline_state=d, obs=self.get_obs(d), reward=zero, done=zero,
                     metrics=metrics, info={})

    def step(self, state: State, action: jax.Array) -> State:
        d0 = state.pipeline_state
        d = self.physics_step(d0, action)
        a = jnp.clip(action, -1.0, 1.0)
        x_vel = ((d.qpos[0] - d0.qpos[0]) / self.dt).astype(jnp.float32)
        ctrl = (-self._ctrl_cost_weight * jnp.sum(jnp.square(a))).astype(jnp.float32)
        metrics = dict(state.metrics)
        metrics.update(x_position=d.qpos[0].astype(jnp.float32),
                       y_position=d.qpos[1].astype(jnp.float32),
                       x_velocity=x_vel, reward_ctrl=ctrl)
        return state.replace(pipeline_state=d, obs=self.get_obs(d), reward=x_vel + ctrl,
                             metrics=metrics)


# -- the task ---------------------------------------------------------------------------------
def head_xy(state: State) -> jax.Array:
    return state.pipeline_state.qpos[0:2]


def label_fn(state: State, action: jax.Array, next_state: State) -> jax.Array:
    """bool[5] in the order of :data:`PROP_NAMES`, from the head position after the step."""
    x, y = head_xy(next_state)[0], head_xy(next_state)[1]
    kill = x * x + y * y < KILL_RADIUS**2
    return jnp.stack([kill, (x < 0) & (y >= 0), (x < 0) & (y < 0), (x >= 0) & (y < 0),
                      (x >= 0) & (y >= 0)])


def feature_fn(state: State, action: jax.Array, next_state: State):
    a = jnp.clip(action, -1.0, 1.0)
    return {"control": (-CTRL_COST_WEIGHT * jnp.sum(jnp.square(a))).astype(jnp.float32)}


def _event_fn(lap_from: int, lap_to: int, terminal: int):
    def event_fn(rm_state, next_rm_state, label):
        return {"laps": ((rm_state == lap_from) & (next_rm_state == lap_to)).astype(jnp.float32),
                "killed": ((next_rm_state == terminal) & (rm_state != terminal)).astype(
                    jnp.float32)}

    return event_fn


GAMMA_RS = 0.9  # the RS potential's discount (compile_rm's default)


def make_task(rm=None, *, episode_length: int = EPISODE_LENGTH, gamma_rs: float = GAMMA_RS,
              time_limit_terminal: bool = False, **env_kwargs):
    """The ``swimmer-circle`` task.

    ``rm``: an RM file in either format (``.txt`` original, ``.rm`` native), a built-in RM's
    name, a list of them (a round robin, the next RM at every reset), a ``RewardMachine`` or
    a ``CompiledRM``; default the built-in ``swimmer_circle``. Its propositions must be among
    :data:`PROP_NAMES` and its reward terms ``control`` only. ``gamma_rs``: the RS potential's
    discount. ``time_limit_terminal``: the time limit's step counts as a termination
    (diagnostic, docs/tasks.md). Other keywords go to :class:`SwimmerEnv`. Laps are counted
    when the RM has the built-in's ``wait_a`` and ``wait_b`` states.
    """
    from rmjax.envs import task_options
    from rmjax.envs.base import Task
    from rmjax.envs.cheetah import NanGuard

    name = "swimmer-circle"
    options = {"episode_length": episode_length, "gamma_rs": gamma_rs,
               "time_limit_terminal": time_limit_terminal}
    rm, sources = task_options.task_rm(
        name, rm, ("swimmer_circle",), PROP_NAMES, "the swimmer", features=("control",),
        gamma_rs=task_options.gamma_rs(name, options, GAMMA_RS))
    names = tuple(rm.state_names)
    try:
        lap_from, lap_to = names.index("wait_a"), names.index("wait_b")
    except ValueError:  # an RM without the standard state names: no lap counting
        lap_from, lap_to = -1, -1
    desc = ("2D Swimmer circling the origin A->B->C->D->A (+1000 a lap), "
            "kill zone |head|<0.25 (-1000, ends)")
    if sources != ["swimmer_circle"]:
        desc = f"2D Swimmer (quadrants A..D, kill zone |head|<0.25), RM {', '.join(sources)}"
    return Task(
        name=name,
        env=NanGuard(SwimmerEnv(**env_kwargs)),
        prop_names=PROP_NAMES,
        label_fn=label_fn,
        feature_fn=feature_fn,
        rm=rm,
        episode_length=task_options.episode_length(name, options, EPISODE_LENGTH),
        time_limit_terminal=task_options.time_limit_terminal(name, options),
        event_fn=_event_fn(lap_from, lap_to, rm.terminal_index),
        description=desc,
    )
