"""The water world of Toro Icarte et al. (SPEC 2.4) as a pure-JAX brax ``Env``.

A 400 x 400 box holds the agent and 12 balls of six colours, loaded from the original code's
saved maps (``assets/water/world_0.json`` .. ``world_10.json``) or a user's file in that
format. :class:`WaterEnv` follows the original's ``WaterWorld.execute_action`` step by step
(events, then the action, the move and the wall bounces); labels are the colours the agent
touched, observations the original's ``get_features``. :func:`make_water_task` builds
``water-m1`` (t1..t10 in turn on map 1) and ``water-single-m1`` (t10 alone), the original's
``Water-M1-v0`` and ``Water-single-M1-v0``. The dynamics, the conventions (actions, the
one-step label lag, observation layout), the quirk of the original not reproduced and the
options: docs/worlds.md, "Water" and "Module notes: water".
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import os
import pathlib

import jax
import jax.numpy as jnp
import numpy as np
from brax.envs.base import Env, State
from flax import struct

from rmjax.envs import task_options
from rmjax.envs.base import Task
from rmjax.envs.grid import no_features
from rmjax.errors import UserError

SIZE = 400.0  # the box is [0, SIZE]^2
RADIUS = 15.0  # every body
DT = 0.1  # the original's elapsedTime, one simulation step per environment step
VEL_DELTA = 30.0  # per action
VEL_MAX = 90.0  # agent, per axis
BALL_SPEED = 30.0
REL_VEL_SCALE = BALL_SPEED + VEL_MAX  # 120
NUM_ACTIONS = 5
NONE, UP, RIGHT, DOWN, LEFT = 0, 1, 2, 3, 4
ACTION_DELTAS = ((0.0, 0.0), (0.0, 1.0), (1.0, 0.0), (0.0, -1.0), (-1.0, 0.0))
EPISODE_LENGTH = 600
GAMMA = 0.9
NUM_MAPS = 11
DEFAULT_MAP = 1
PROP_NAMES = ("a", "b", "c", "d", "e", "f")  # the built-in maps' colours

TASK_RMS = {
    "water-m1": tuple(f"water_t{i}" for i in range(1, 11)),
    "water-single-m1": ("water_t10",),
}
TASK_NAMES = tuple(TASK_RMS)
OPTIONS = ("episode_length", "gamma_rs", "map", "rm")


@dataclasses.dataclass(frozen=True)
class WaterMap:
    """A saved water world (host-side, float64 as written)."""

    name: str
    agent_pos: tuple[float, float]
    agent_vel: tuple[float, float]
    ball_pos: tuple[tuple[float, float], ...]
    ball_vel: tuple[tuple[float, float], ...]
    colors: str  # one letter per ball

    @property
    def num_balls(self) -> int:
        return len(self.colors)

    @property
    def prop_names(self) -> tuple[str, ...]:
        return tuple(sorted(set(self.colors)))

    @property
    def observation_size(self) -> int:
        return 4 + 4 * self.num_balls


def _vec2(value, path: str, what: str) -> tuple[float, float]:
    ok = (isinstance(value, (list, tuple)) and len(value) == 2
          and all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
                  for v in value))
    if not ok:
        raise UserError(f"{what}: expected two finite numbers, got {value!r}", path=path)
    return float(value[0]), float(value[1])


def parse_map(data, path: str = "<json>", name: str | None = None) -> WaterMap:
    """A water map from its JSON value ``[agent, [ball, ...]]``; one-line UserErrors."""
    if not (isinstance(data, list) and len(data) == 2 and isinstance(data[0], dict)
            and isinstance(data[1], list)):
        raise UserError("expected a water map [agent, [ball, ...]] (objects with pos, vel, "
                        "and for balls color)", path=path)
    agent, balls = data
    if not balls:
        raise UserError("expected at least one ball", path=path)
    pos, vel, colors = [], [], []
    for i, ball in enumerate(balls):
        if not isinstance(ball, dict):
            raise UserError(f"ball {i}: expected an object with pos, vel and color", path=path)
        for key in ("pos", "vel", "color"):
            if key not in ball:
                raise UserError(f"ball {i}: missing '{key}'", path=path)
        color = ball["color"]
        if not (isinstance(color, str) and len(color) == 1 and "a" <= color <= "z"):
            raise UserError(f"ball {i}: color: expected one lower-case letter, got {color!r}",
                            path=path)
        pos.append(_vec2(ball["pos"], path, f"ball {i}: pos"))
        vel.append(_vec2(ball["vel"], path, f"ball {i}: vel"))
        colors.append(color)
    for key in ("pos", "vel"):
        if key not in agent:
            raise UserError(f"agent: missing '{key}'", path=path)
    return WaterMap(name=name or path, agent_pos=_vec2(agent["pos"], path, "agent: pos"),
                    agent_vel=_vec2(agent["vel"], path, "agent: vel"), ball_pos=tuple(pos),
                    ball_vel=tuple(vel), colors="".join(colors))


def read_map(path: str | os.PathLike, name: str | None = None) -> WaterMap:
    path = str(path)
    try:
        text = pathlib.Path(path).read_text(encoding="utf-8")
    except FileNotFoundError:
        raise UserError("no such map file", path=path) from None
    except UnicodeDecodeError as exc:
        raise UserError(f"not UTF-8 text ({exc.reason})", path=path) from None
    except OSError as exc:
        raise UserError(f"cannot read the map: {exc.strerror}", path=path) from None
    try:
        data = json.loads(text)
    except json.JSONDecodeError as exc:
        raise UserError(f"not valid JSON: {exc.msg}", path=path, line=exc.lineno,
                        column=exc.colno) from None
    return parse_map(data, path, name)


@functools.lru_cache(maxsize=None)
def builtin_map(index: int) -> WaterMap:
    """Built-in map ``index`` (0..10), the original code's ``maps/world_<index>.pkl``."""
    return read_map(task_options.ASSETS / "water" / f"world_{index}.json",
                    name=f"world_{index}")


def load_map(option=None, task: str = "water") -> WaterMap:
    """The map of the ``map`` option: ``None`` (map 1), ``0..10`` or a map file path."""
    option = DEFAULT_MAP if option is None else option
    path = task_options.map_path(task, option, "water", "world_{}.json", NUM_MAPS)
    if path.parent == task_options.ASSETS / "water":
        return builtin_map(int(path.stem.split("_")[1]))
    return read_map(path)


@struct.dataclass
class WaterState:
    agent_pos: jax.Array  # f32[2]
    agent_vel: jax.Array  # f32[2]
    ball_pos: jax.Array  # f32[N, 2]
    ball_vel: jax.Array  # f32[N, 2]
    contacts: jax.Array  # bool[N]: touching at the last event computation
    events: jax.Array  # bool[N]: this step's events (new contacts); all false after reset


def _touching(agent_pos: jax.Array, ball_pos: jax.Array) -> jax.Array:
    dist = jnp.sqrt(jnp.sum(jnp.square(ball_pos - agent_pos), axis=-1))
    return dist <= 2 * RADIUS


def _bounce(pos: jax.Array, vel: jax.Array) -> tuple[jax.Array, jax.Array]:
    low = pos - RADIUS < 0
    high = pos + RADIUS > SIZE
    pos = jnp.where(low, RADIUS, jnp.where(high, SIZE - RADIUS, pos))
    vel = jnp.where(low | high, -vel, vel)
    return pos, vel


class WaterEnv(Env):
    """The water world; see the module docstring for the dynamics and conventions."""

    num_actions = NUM_ACTIONS
    discrete_actions = True

    def __init__(self, world: WaterMap | None = None):
        self.world = builtin_map(DEFAULT_MAP) if world is None else world
        w = self.world
        self._init = WaterState(
            agent_pos=jnp.asarray(w.agent_pos, jnp.float32),
            agent_vel=jnp.asarray(w.agent_vel, jnp.float32),
            ball_pos=jnp.asarray(w.ball_pos, jnp.float32),
            ball_vel=jnp.asarray(w.ball_vel, jnp.float32),
            contacts=jnp.zeros((w.num_balls,), bool),
            events=jnp.zeros((w.num_balls,), bool),
        )
        self._init = self._init.replace(
            contacts=_touching(self._init.agent_pos, self._init.ball_pos))
        self._deltas = jnp.asarray(ACTION_DELTAS, jnp.float32) * VEL_DELTA
        colors = np.array([[c == p for p in w.prop_names] for c in w.colors], bool)
        self._colors = jnp.asarray(colors)  # bool[N, P]

    def observe(self, s: WaterState) -> jax.Array:
        agent = jnp.concatenate([s.agent_pos / SIZE, s.agent_vel / VEL_MAX])
        rel = jnp.concatenate([(s.ball_pos - s.agent_pos) / SIZE,
                               (s.ball_vel - s.agent_vel) / REL_VEL_SCALE], axis=-1)
        return jnp.concatenate([agent, rel.reshape(-1)]).astype(jnp.float32)

    def reset(self, rng: jax.Array) -> State:
        del rng  # every episode starts from the map's state
        s = self._init
        return State(pipeline_state=s, obs=self.observe(s), reward=jnp.float32(0),
                     done=jnp.float32(0), metrics={}, info={})

    def physics_step(self, s: WaterState, action: jax.Array) -> WaterState:
        a = jnp.clip(jnp.reshape(jnp.asarray(action), ()).astype(jnp.int32), 0, NUM_ACTIONS - 1)
        # 1. events, before the move (the one-step lag of the original).
        touching = _touching(s.agent_pos, s.ball_pos)
        events = touching & ~s.contacts
        # 2. the action changes the agent's velocity.
        agent_vel = jnp.clip(s.agent_vel + self._deltas[a], -VEL_MAX, VEL_MAX)
        # 3. move, 4. bounce off the walls.
        agent_pos, agent_vel = _bounce(s.agent_pos + DT * agent_vel, agent_vel)
        ball_pos, ball_vel = _bounce(s.ball_pos + DT * s.ball_vel, s.ball_vel)
        return WaterState(agent_pos=agent_pos, agent_vel=agent_vel, ball_pos=ball_pos,
                          ball_vel=ball_vel, contacts=touching, events=events)

    def step(self, state: State, action: jax.Array) -> State:
        s = self.physics_step(state.pipeline_state, action)
        return state.replace(pipeline_state=s, obs=self.observe(s), reward=jnp.float32(0),
                             done=jnp.float32(0))

    def event_colors(self, events: jax.Array) -> jax.Array:
        """bool[P]: the colours (``world.prop_names``) among the balls in ``events``."""
        return jnp.any(events[..., :, None] & self._colors, axis=-2)

    @property
    def observation_size(self) -> int:
        return self.world.observation_size

    @property
    def action_size(self) -> int:
        return 1

    @property
    def backend(self) -> str:
        return "jax"


def make_label_fn(env: WaterEnv):
    def label_fn(state: State, action: jax.Array, next_state: State) -> jax.Array:
        return env.event_colors(next_state.pipeline_state.events)

    return label_fn


def make_water_task(name: str, **options) -> Task:
    """The water task ``name`` (``water-m1`` or ``water-single-m1``); see the module doc.

    ``options``: ``map`` (0..10 or a map file; default 1), ``rm`` (an RM file or a list of
    RM files, either format; default the task's built-in RMs), ``episode_length`` (600),
    ``gamma_rs`` (0.9, the RS potential's discount).
    """
    if name not in TASK_RMS:
        raise UserError(f"unknown water task '{name}': expected one of {list(TASK_NAMES)}")
    task_options.check_options(name, options, OPTIONS)
    world = load_map(options.get("map"), name)
    where = f"water map {world.name}"
    compiled, sources = task_options.task_rm(name, options.get("rm"), TASK_RMS[name],
                                             world.prop_names, where,
                                             gamma_rs=task_options.gamma_rs(name, options, GAMMA))
    desc = task_options.rm_description(where, sources)
    env = WaterEnv(world)
    return Task(
        name=name,
        env=env,
        prop_names=world.prop_names,
        label_fn=make_label_fn(env),
        feature_fn=no_features,
        rm=compiled,
        episode_length=task_options.episode_length(name, options, EPISODE_LENGTH),
        description=desc,
    )
