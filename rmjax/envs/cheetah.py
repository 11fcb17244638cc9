"""Half-cheetah RM tasks (SPEC 2.2) on MJX: the original's gym model, and the NaN guard.

:class:`CheetahEnv` is gym's ``HalfCheetahEnv`` v3, which the original code runs, as a plain
brax ``Env`` over ``mujoco.mjx`` (like :class:`rmjax.envs.swimmer.SwimmerEnv`): Gymnasium's
``half_cheetah.xml`` shipped unchanged in ``assets/`` (every body geom collides with the floor;
MuJoCo's solver defaults), frame skip 5, actions clipped to the actuators' ``[-1, 1]``, reset
``qpos0 + U(-0.1, 0.1)`` and ``0.1 * N(0, 1)`` velocities, observation ``concat(qpos, qvel)``
(18, root x first), reward ``x velocity - 0.1 * sum(a^2)`` (ignored by the RM product).
``model="brax"`` (``env_options.model``) selects brax's file instead (5 colliding geoms, 4 Newton
iterations), for comparisons only. MJX's line search runs as an early-exit ``while_loop``
(:func:`early_exit_linesearch`: the same iterations, stopping when converged). Agreement with
MuJoCo C: ``tests/test_env_cheetah.py`` and docs/cheetah_physics.md.

Labels from the root x after the step: a x>10, b x<-10, c x>2, d x<-2, e x>4, f x>6, g x>8.
Reward features ``control`` (``-0.1 * sum(a^2)``, clipped action) and ``forward`` (root x
velocity). RMs ``cheetah_t1`` (task ``cheetah-rm1``) and ``cheetah_t2`` (``cheetah-rm2``);
event ``bonus`` counts the steps whose RM edge pays a positive constant.
"""

from __future__ import annotations

import contextlib
import sys

import jax
import jax.numpy as jnp
import mujoco
from brax.envs.base import State, Wrapper
from mujoco import mjx

from rmjax.envs.mjx_env import MjxEnv

CTRL_COST_WEIGHT = 0.1
EPISODE_LENGTH = 1000
GYM_ASSET = "assets/half_cheetah.xml"  # beside this module: Gymnasium's file, unchanged
BRAX_ASSET = "envs/assets/half_cheetah.xml"  # inside the brax package
MODELS = ("gym", "brax")
FRAME_SKIP = 5
RESET_NOISE_SCALE = 0.1
BRAX_LS_ITERATIONS = 4  # brax's model only: bit-identical to its 50 (tests/test_env_cheetah.py)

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


# Both XML files set <compiler settotalmass=...>, which MuJoCo 3.17 compiles as before but
# warns about on stderr in every worker; the files are gym's and brax's, so we keep them as they
# are and drop that one line.
SETTOTALMASS_DEPRECATION = "compiler attribute 'settotalmass' is deprecated"


@contextlib.contextmanager
def _without_warning(prefix: str):
    """Silence MuJoCo warnings starting with ``prefix``; others print as MuJoCo prints them."""
    previous = mujoco.get_mju_user_warning()

    def handler(message: str) -> None:
        if message.startswith(prefix):
            return
        if previous is not None:
            previous(message)
        else:
            print(f"WARNING: {message}", file=sys.stderr)

    mujoco.set_mju_user_warning(handler)
    try:
        yield
    finally:
        mujoco.set_mju_user_warning(previous)


def load_mj_model(model: str = "gym", iterations: int | None = None,
                  ls_iterations: int | None = None) -> mujoco.MjModel:
    """The half-cheetah as a MuJoCo C model: gym's (``"gym"``) or brax's (``"brax"``).

    gym's is the original's ``HalfCheetahEnv`` v3 file (MuJoCo's solver defaults: 100 Newton
    and 50 line-search iterations); brax's is loaded as brax loads it (its XML sets 4 Newton
    iterations). ``None`` keeps the model's own setting.
    """
    if model == "gym":
        import pathlib

        with _without_warning(SETTOTALMASS_DEPRECATION):
            m = mujoco.MjModel.from_xml_path(str(pathlib.Path(__file__).parent / GYM_ASSET))
    elif model == "brax":
        from brax.io import mjcf
        from etils import epath

        with _without_warning(SETTOTALMASS_DEPRECATION):
            m = mjcf.load_mjmodel(epath.resource_path("brax") / BRAX_ASSET)
    else:
        raise ValueError(f"model must be one of {', '.join(MODELS)}, got {model!r}")
    if iterations is not None:
        m.opt.iterations = int(iterations)
    if ls_iterations is not None:
        m.opt.ls_iterations = int(ls_iterations)
    return m


class CheetahEnv(MjxEnv):
    """gym's ``HalfCheetahEnv`` v3 on MJX (``model="brax"``: brax's file); see the module docstring.

    The first four keywords are gym's (``n_frames`` its frame skip). ``iterations`` /
    ``ls_iterations``: the solver's Newton / line-search iteration limits (``None``: the
    model's own; ``"auto"``: the model's own for gym's, :data:`BRAX_LS_ITERATIONS` for brax's). ``early_exit``: trace MJX's line search as a
    ``while_loop`` (:func:`early_exit_linesearch`); ``False`` keeps MJX's ``scan``, which
    reverse-mode differentiation through the physics needs. ``reset_forward``: run
    ``mjx.forward`` in ``reset`` (fills in the derived quantities of the start state).
    """

    camera_view = "side"

    def __init__(self, *, forward_reward_weight: float = 1.0,
                 ctrl_cost_weight: float = CTRL_COST_WEIGHT,
                 reset_noise_scale: float = RESET_NOISE_SCALE,
                 exclude_current_positions_from_observation: bool = False,
                 n_frames: int = FRAME_SKIP, model: str = "gym",
                 iterations: int | None = None, ls_iterations: int | str | None = "auto",
                 early_exit: bool = True, reset_forward: bool = False):
        if ls_iterations == "auto":  # brax's model: its bit-identical 4; gym's: MuJoCo's 50
            ls_iterations = BRAX_LS_ITERATIONS if model == "brax" else None
        self.model = model
        self.mj_model = load_mj_model(model, iterations, ls_iterations)
        self.sys = _put_model(self.mj_model)
        self._forward_reward_weight = float(forward_reward_weight)
        self._ctrl_cost_weight = float(ctrl_cost_weight)
        self._noise = float(reset_noise_scale)
        self._exclude_x = bool(exclude_current_positions_from_observation)
        self._frame_skip = int(n_frames)
        self._reset_forward = bool(reset_forward)
        self._early_exit = bool(early_exit) and _HAVE_SOLVER_INTERNALS

    # -- sizes -------------------------------------------------------------------------------
    @property
    def observation_size(self) -> int:
        return int(self.mj_model.nq + self.mj_model.nv - self._exclude_x)

    # -- physics -----------------------------------------------------------------------------
    def physics_step(self, data: mjx.Data, action: jax.Array) -> mjx.Data:
        """``n_frames`` MJX steps with the action held (clipped to the actuators' [-1, 1])."""
        ctrl = jnp.clip(jnp.asarray(action, data.ctrl.dtype), -1.0, 1.0)

        def body(d, _):
            return mjx.step(self.sys, d), None

        with early_exit_linesearch(self._early_exit):
            return jax.lax.scan(body, data.replace(ctrl=ctrl), (), self._frame_skip)[0]

    def get_obs(self, d: mjx.Data) -> jax.Array:
        q = d.qpos[1:] if self._exclude_x else d.qpos
        return jnp.concatenate([q, d.qvel]).astype(jnp.float32)

    # -- brax Env ----------------------------------------------------------------------------
    def reset(self, rng: jax.Array) -> State:
        # brax's Halfcheetah.reset: the same key split and draws, so the same start states.
        _, rng1, rng2 = jax.random.split(rng, 3)
        nq, nv, s = self.mj_model.nq, self.mj_model.nv, self._noise
        qpos = jnp.asarray(self.mj_model.qpos0) + jax.random.uniform(
            rng1, (nq,), minval=-s, maxval=s)
        qvel = s * jax.random.normal(rng2, (nv,))
        d = self.init_data(qpos, qvel, forward=self._reset_forward)
        zero = jnp.float32(0)
        metrics = {"x_position": zero, "x_velocity": zero, "reward_ctrl": zero,
                   "reward_run": zero}
        return State(pipeline_state=d, obs=self.get_obs(d), reward=zero, done=zero,
                     metrics=metrics, info={})

    def step(self, state: State, action: jax.Array) -> State:
        d0 = state.pipeline_state
        d = self.physics_step(d0, action)
        x_vel = ((d.qpos[0] - d0.qpos[0]) / self.dt).astype(jnp.float32)
        run = self._forward_reward_weight * x_vel
        ctrl_cost = (self._ctrl_cost_weight * jnp.sum(jnp.square(action))).astype(jnp.float32)
        metrics = dict(state.metrics)
        metrics.update(x_position=d.qpos[0].astype(jnp.float32), x_velocity=x_vel,
                       reward_run=run, reward_ctrl=-ctrl_cost)
        return state.replace(pipeline_state=d, obs=self.get_obs(d), reward=run - ctrl_cost,
                             metrics=metrics)


try:  # MJX internals (mujoco-mjx 3.17) for the early-exit line search; else MJX's own loop.
    from mujoco.mjx._src import solver as _mjx_solver

    _HAVE_SOLVER_INTERNALS = callable(getattr(_mjx_solver, "_while_loop_scan", None))
except ImportError:  # pragma: no cover - other MJX versions
    _HAVE_SOLVER_INTERNALS = False


def _while_loop_early_exit(cond_fun, body_fun, init_val, max_iter):
    """MJX's ``_while_loop_scan`` as a ``while_loop``: the same iterations, stopping early.

    MJX runs the line search as a ``scan`` of ``max_iter`` steps whose body is a ``cond``
    (so that it can be differentiated in reverse mode); under ``vmap`` the ``cond`` becomes a
    ``select`` and every step computes the full body. This loop applies ``body_fun`` exactly
    while ``cond_fun`` holds and at most ``max_iter`` times, like the scan, so the result is
    the same; under ``vmap`` it runs until the batch's last member is done.
    """

    def cond(carry):
        i, val = carry
        return (i < max_iter) & cond_fun(val)

    def body(carry):
        i, val = carry
        return i + 1, body_fun(val)

    return jax.lax.while_loop(cond, body, (jnp.int32(0), init_val))[1]


@contextlib.contextmanager
def early_exit_linesearch(enabled: bool = True):
    """While tracing inside this block, MJX's line search uses :func:`_while_loop_early_exit`."""
    if not (enabled and _HAVE_SOLVER_INTERNALS):
        yield
        return
    original = _mjx_solver._while_loop_scan
    _mjx_solver._while_loop_scan = _while_loop_early_exit
    try:
        yield
    finally:
        _mjx_solver._while_loop_scan = original


def _put_model(m: mujoco.MjModel):
    try:
        return mjx.put_model(m, impl="jax")
    except TypeError:  # older MJX without the impl argument
        return mjx.put_model(m)


def make_base_env(engine: str = "rmjax", **kwargs):
    """The base environment: :class:`CheetahEnv` (``engine="rmjax"``, default) or brax's own
    ``halfcheetah`` on MJX (``engine="brax"``, the root x in the observation; brax keywords)."""
    if engine == "rmjax":
        return CheetahEnv(**kwargs)
    if engine != "brax":
        raise ValueError(f"engine must be 'rmjax' or 'brax', got {engine!r}")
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


GAMMA_RS = 0.9  # the RS potential's discount (compile_rm's default)


def make_task(which: int = 1, rm=None, *, episode_length: int = EPISODE_LENGTH,
              gamma_rs: float = GAMMA_RS, time_limit_terminal: bool = False,
              **env_kwargs):
    """Task ``cheetah-rm1`` (``which=1``, RM cheetah_t1) or ``cheetah-rm2`` (cheetah_t2).

    ``rm``: an RM file in either format, a built-in RM's name, a list of them (a round robin),
    a ``RewardMachine`` or a ``CompiledRM``; default the task's built-in. Its propositions
    must be among :data:`PROP_NAMES` (``a`` .. ``g``) and its reward terms among ``control``
    and ``forward``. ``gamma_rs``: the RS potential's discount. ``time_limit_terminal``:
    the time limit's step counts as a termination (diagnostic, docs/tasks.md). Other keywords
    go to :func:`make_base_env`.
    """
    from rmjax.envs import task_options
    from rmjax.envs.base import Task

    if which not in (1, 2):
        raise ValueError(f"which must be 1 or 2, got {which!r}")
    name = f"cheetah-rm{which}"
    options = {"episode_length": episode_length, "gamma_rs": gamma_rs,
               "time_limit_terminal": time_limit_terminal}
    builtin = f"cheetah_t{which}"
    rm, sources = task_options.task_rm(
        name, rm, (builtin,), PROP_NAMES, "the half-cheetah", features=("control", "forward"),
        gamma_rs=task_options.gamma_rs(name, options, GAMMA_RS))
    env = make_base_env(**env_kwargs)
    desc = {1: "run to x>2 then back to x<-2, +1000 each time, forever",
            2: "pass x>2, 4, 6, 8, then +1000 at x>10 and stop"}[which]
    if sources != [builtin]:
        desc = f"labels a..g on the root x, RM {', '.join(sources)}"
    return Task(
        name=name,
        env=NanGuard(env),
        prop_names=PROP_NAMES,
        label_fn=label_fn,
        feature_fn=_feature_fn(float(env.dt)),
        rm=rm,
        episode_length=task_options.episode_length(name, options, EPISODE_LENGTH),
        time_limit_terminal=task_options.time_limit_terminal(name, options),
        event_fn=_event_fn(rm),
        description=f"HalfCheetah (MJX): {desc}",
    )
