"""The office world of Toro Icarte et al. (SPEC 2.3) as a pure-JAX brax ``Env``.

A 12 x 9 grid of 4 x 3 rooms of 3 x 3 cells with walls and doors as the original's map; the
agent starts at ``(2, 1)`` and moves deterministically. Conventions the rest of the code
relies on (the craft world shares them): the state is the int32 cell ``y * WIDTH + x``
(:func:`cell_of`, :func:`xy_of`), the observation its ``float32`` one-hot (:func:`cell_from_obs`
recovers the cell), actions are int32 ``0..3`` (up, right, down, left), the label is the
object on the new cell, and the RM alone rewards and ends episodes. :func:`make_office_task`
builds ``office-t1`` .. ``office-t4`` and ``office``, their round robin. The doors, every
convention in full and the options: docs/worlds.md, "Module notes: office".
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from rmjax.envs.base import Task
from rmjax.envs.grid import GridEnv, cell_label_fn, no_features
from rmjax.errors import UserError

WIDTH, HEIGHT = 12, 9
NUM_CELLS = WIDTH * HEIGHT
NUM_ACTIONS = 4
UP, RIGHT, DOWN, LEFT = 0, 1, 2, 3
START_XY = (2, 1)
EPISODE_LENGTH = 1000
GAMMA = 0.9

PROP_NAMES = ("a", "b", "c", "d", "e", "f", "g", "n")
OBJECTS: dict[str, tuple[tuple[int, int], ...]] = {
    "a": ((1, 1),),
    "b": ((1, 7),),
    "c": ((10, 7),),
    "d": ((10, 1),),
    "e": ((7, 4),),  # mail
    "f": ((8, 2), (3, 6)),  # coffee
    "g": ((4, 4),),  # office
    "n": ((4, 1), (7, 1), (4, 7), (7, 7), (1, 4), (10, 4)),  # plants
}

# Doors, as in SPEC 2.3.
HORIZONTAL_DOOR_YS = (1, 7)  # crossing x = 2|3, 5|6, 8|9
TOP_DOOR_XS = (1, 4, 7, 10)  # middle row <-> top row (crossing y = 5|6)
BOTTOM_DOOR_XS = (1, 10)  # bottom row <-> middle row (crossing y = 2|3)

TASK_RMS = {
    "office-t1": ("office_t1",),
    "office-t2": ("office_t2",),
    "office-t3": ("office_t3",),
    "office-t4": ("office_t4",),
    "office": ("office_t1", "office_t2", "office_t3", "office_t4"),
}
TASK_NAMES = tuple(TASK_RMS)


def cell_of(x: int, y: int) -> int:
    return y * WIDTH + x


def xy_of(cell: int) -> tuple[int, int]:
    return cell % WIDTH, cell // WIDTH


START_CELL = cell_of(*START_XY)
_DELTAS = {UP: (0, 1), RIGHT: (1, 0), DOWN: (0, -1), LEFT: (-1, 0)}


def _open(x: int, y: int, action: int) -> bool:
    """Whether the move ``action`` from ``(x, y)`` is not blocked by a wall."""
    dx, dy = _DELTAS[action]
    nx, ny = x + dx, y + dy
    if not (0 <= nx < WIDTH and 0 <= ny < HEIGHT):
        return False
    if dx != 0 and x // 3 != nx // 3:  # crossing a vertical room border
        return y in HORIZONTAL_DOOR_YS
    if dy != 0 and y // 3 != ny // 3:  # crossing a horizontal room border
        lower = min(y, ny) // 3  # 0: bottom|middle, 1: middle|top
        return x in (BOTTOM_DOOR_XS if lower == 0 else TOP_DOOR_XS)
    return True


@functools.lru_cache(maxsize=None)
def transition_table() -> np.ndarray:
    """int32[NUM_CELLS, 4]: the next cell of every (cell, action)."""
    table = np.zeros((NUM_CELLS, NUM_ACTIONS), np.int32)
    for cell in range(NUM_CELLS):
        x, y = xy_of(cell)
        for a, (dx, dy) in _DELTAS.items():
            table[cell, a] = cell_of(x + dx, y + dy) if _open(x, y, a) else cell
    table.setflags(write=False)
    return table


@functools.lru_cache(maxsize=None)
def label_table() -> np.ndarray:
    """bool[NUM_CELLS, len(PROP_NAMES)]: the propositions true on each cell."""
    table = np.zeros((NUM_CELLS, len(PROP_NAMES)), bool)
    for letter, places in OBJECTS.items():
        for x, y in places:
            table[cell_of(x, y), PROP_NAMES.index(letter)] = True
    table.setflags(write=False)
    return table


def label_bits_table(props: tuple[str, ...]) -> np.ndarray:
    """int32[NUM_CELLS]: each cell's label as a bitmask over ``props`` (an RM's props)."""
    labels = label_table()
    bits = np.zeros(NUM_CELLS, np.int64)
    for i, p in enumerate(props):
        if p in PROP_NAMES:
            bits |= labels[:, PROP_NAMES.index(p)].astype(np.int64) << i
    return bits.astype(np.int32)


def cell_from_obs(obs_env: jax.Array) -> jax.Array:
    """The int32 cell of an office observation: argmax of the one-hot, or the index itself."""
    obs_env = jnp.asarray(obs_env)
    if jnp.issubdtype(obs_env.dtype, jnp.integer):
        return obs_env.astype(jnp.int32)
    return jnp.argmax(obs_env, axis=-1).astype(jnp.int32)


class OfficeEnv(GridEnv):
    """The office grid; see the module docstring for the conventions."""

    def __init__(self):
        super().__init__(transition_table(), START_CELL)


OPTIONS = ("episode_length", "gamma_rs", "rm")


def make_office_task(name: str, **options) -> Task:
    """The office task ``name`` (``office-t1`` .. ``office-t4`` or ``office``).

    ``options``: ``rm`` (an RM file in either format, a built-in RM's name, or a list of
    them for a round robin; default the task's built-in RMs; its propositions must be among
    :data:`PROP_NAMES`, its rewards constant), ``episode_length`` (1000), ``gamma_rs`` (0.9,
    the RS potential's discount).
    """
    from rmjax.envs import task_options

    if name not in TASK_RMS:
        raise UserError(f"unknown office task '{name}': expected one of {list(TASK_NAMES)}")
    task_options.check_options(name, options, OPTIONS)
    compiled, sources = task_options.task_rm(
        name, options.get("rm"), TASK_RMS[name], PROP_NAMES, "the office world",
        gamma_rs=task_options.gamma_rs(name, options, GAMMA))
    if options.get("rm") is not None:
        desc = (f"office world, task {sources[0]}" if len(sources) == 1 else
                f"office world, round robin of {len(sources)} tasks (next task at every reset)")
    elif len(TASK_RMS[name]) > 1:
        desc = "office world, round robin of tasks t1..t4 (next task at every reset)"
    else:
        desc = f"office world, task {name[-2:]}"
    return Task(
        name=name,
        env=OfficeEnv(),
        prop_names=PROP_NAMES,
        label_fn=cell_label_fn(label_table()),
        feature_fn=no_features,
        rm=compiled,
        episode_length=task_options.episode_length(name, options, EPISODE_LENGTH),
        description=desc,
        has_oracle=True,
    )
