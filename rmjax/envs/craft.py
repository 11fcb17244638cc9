"""The craft world of Toro Icarte et al. (SPEC 2.4) as a pure-JAX brax ``Env``.

Maps are the original code's text files (``assets/craft/map_0.txt`` .. ``map_10.txt``, or a
user's file in the same format: ``X`` obstacles, ``A`` the start, lower-case letters items).
:class:`CraftEnv` follows the office world's conventions (:mod:`rmjax.envs.office`: the cell
index as state, its one-hot as observation, four deterministic moves, the item under the
agent as label) on the 39 x 39 playable area inside the border. :func:`make_craft_task`
builds ``craft-m1`` (t1..t10 in turn on map 1) and ``craft-single-m1`` (t10 alone), the
original's ``Craft-M1-v0`` and ``Craft-single-M1-v0``; its exact oracle is
:mod:`rmjax.envs.grid_oracle`. The coordinates, cells and options: docs/worlds.md, "Craft"
and "Module notes: craft".
"""

from __future__ import annotations

import dataclasses
import functools
import os
import pathlib

import numpy as np

from rmjax.envs import task_options
from rmjax.envs.base import Task
from rmjax.envs.grid import GridEnv, cell_label_fn, no_features
from rmjax.errors import UserError

NUM_ACTIONS = 4
UP, RIGHT, DOWN, LEFT = 0, 1, 2, 3
EPISODE_LENGTH = 1000
GAMMA = 0.9
NUM_MAPS = 11
DEFAULT_MAP = 1
_DELTAS = {UP: (-1, 0), RIGHT: (0, 1), DOWN: (1, 0), LEFT: (0, -1)}

TASK_RMS = {
    "craft-m1": tuple(f"craft_t{i}" for i in range(1, 11)),
    "craft-single-m1": ("craft_t10",),
}
TASK_NAMES = tuple(TASK_RMS)
OPTIONS = ("episode_length", "gamma_rs", "map", "rm")


@dataclasses.dataclass(frozen=True)
class CraftMap:
    """A parsed craft map (host-side, numpy)."""

    name: str  # "map_1" for a built-in map, else the file path
    lines: tuple[str, ...]  # the map's rows as written, border included

    @property
    def height(self) -> int:
        return len(self.lines)

    @property
    def width(self) -> int:
        return len(self.lines[0])

    @property
    def inner_width(self) -> int:
        return self.width - 2

    @property
    def num_cells(self) -> int:
        return (self.height - 2) * (self.width - 2)

    @functools.cached_property
    def start(self) -> tuple[int, int]:
        (pos,) = [(r, c) for r, line in enumerate(self.lines) for c, ch in enumerate(line)
                  if ch == "A"]
        return pos

    @property
    def start_cell(self) -> int:
        return self.cell_of(*self.start)

    @functools.cached_property
    def prop_names(self) -> tuple[str, ...]:
        return tuple(sorted({ch for line in self.lines for ch in line if ch.islower()}))

    def cell_of(self, row: int, col: int) -> int:
        return (row - 1) * self.inner_width + (col - 1)

    def rowcol_of(self, cell: int) -> tuple[int, int]:
        return cell // self.inner_width + 1, cell % self.inner_width + 1

    def char_at(self, cell: int) -> str:
        r, c = self.rowcol_of(cell)
        return self.lines[r][c]

    @functools.cached_property
    def _transition_table(self) -> np.ndarray:
        table = np.zeros((self.num_cells, NUM_ACTIONS), np.int32)
        for cell in range(self.num_cells):
            r, c = self.rowcol_of(cell)
            for a, (dr, dc) in _DELTAS.items():
                blocked = self.lines[r + dr][c + dc] == "X"
                table[cell, a] = cell if blocked else self.cell_of(r + dr, c + dc)
        table.setflags(write=False)
        return table

    def transition_table(self) -> np.ndarray:
        """int32[num_cells, 4]: the next cell of every (cell, action)."""
        return self._transition_table

    @functools.cached_property
    def _label_table(self) -> np.ndarray:
        table = np.zeros((self.num_cells, len(self.prop_names)), bool)
        for cell in range(self.num_cells):
            ch = self.char_at(cell)
            if ch in self.prop_names:
                table[cell, self.prop_names.index(ch)] = True
        table.setflags(write=False)
        return table

    def label_table(self) -> np.ndarray:
        """bool[num_cells, len(prop_names)]: the item on each cell."""
        return self._label_table

    def label_bits_table(self, props: tuple[str, ...]) -> np.ndarray:
        """int32[num_cells]: each cell's label as a bitmask over ``props`` (an RM's props)."""
        bits = np.zeros(self.num_cells, np.int64)
        for i, p in enumerate(props):
            if p in self.prop_names:
                bits |= self._label_table[:, self.prop_names.index(p)].astype(np.int64) << i
        return bits.astype(np.int32)


def parse_map(text: str, path: str = "<string>", name: str | None = None) -> CraftMap:
    """Parse a craft map; errors are one-line UserErrors ``path:line:col: ...``."""
    rows: list[tuple[int, str]] = []
    for number, raw in enumerate(text.splitlines(), start=1):
        line = raw.rstrip("\r")
        if not line.strip():
            continue  # the original code skips empty lines
        for col, ch in enumerate(line, start=1):
            if not (ch in " AX" or "a" <= ch <= "z"):
                raise UserError(f"unknown map character {ch!r}: expected 'X' (obstacle), "
                                "'A' (the agent's start), a lower-case item letter or a space",
                                path=path, line=number, column=col)
        rows.append((number, line))
    if len(rows) < 3:
        raise UserError("expected a map of at least 3 rows (a border of X around the playable "
                        "area)", path=path)
    width = len(rows[0][1])
    for number, line in rows:
        if len(line) != width:
            raise UserError(f"row of {len(line)} characters, expected {width} as the first row "
                            "(every row of a map has the same length)", path=path, line=number)
    if width < 3:
        raise UserError("expected a map at least 3 characters wide", path=path)
    for i, (number, line) in enumerate(rows):
        border = line if i in (0, len(rows) - 1) else line[0] + line[-1]
        if set(border) != {"X"}:
            col = next(c for c, ch in enumerate(line, 1)
                       if (i in (0, len(rows) - 1) or c in (1, width)) and ch != "X")
            raise UserError("the map needs a full border of 'X'", path=path, line=number,
                            column=col)
    starts = [(n, c) for n, line in rows for c, ch in enumerate(line, 1) if ch == "A"]
    if len(starts) != 1:
        where = ", ".join(f"line {n} column {c}" for n, c in starts[:3])
        raise UserError(f"expected exactly one 'A' (the agent's start), found {len(starts)}"
                        + (f" ({where})" if where else ""), path=path)
    return CraftMap(name=name or path, lines=tuple(line for _, line in rows))


def read_map(path: str | os.PathLike, name: str | None = None) -> CraftMap:
    path = str(path)
    try:
        text = pathlib.Path(path).read_text(encoding="utf-8")
    except FileNotFoundError:
        raise UserError("no such map file", path=path) from None
    except UnicodeDecodeError as exc:
        raise UserError(f"not UTF-8 text ({exc.reason})", path=path) from None
    except OSError as exc:
        raise UserError(f"cannot read the map: {exc.strerror}", path=path) from None
    return parse_map(text, path, name)


@functools.lru_cache(maxsize=None)
def builtin_map(index: int) -> CraftMap:
    """Built-in map ``index`` (0..10), the original code's ``maps/map_<index>.txt``."""
    return read_map(task_options.ASSETS / "craft" / f"map_{index}.txt", name=f"map_{index}")


def load_map(option=None, task: str = "craft") -> CraftMap:
    """The map of the ``map`` option: ``None`` (map 1), ``0..10`` or a map file path."""
    option = DEFAULT_MAP if option is None else option
    path = task_options.map_path(task, option, "craft", "map_{}.txt", NUM_MAPS)
    if path.parent == task_options.ASSETS / "craft":
        return builtin_map(int(path.stem.split("_")[1]))
    return read_map(path)


class CraftEnv(GridEnv):
    """A craft map as a grid environment; see the module docstring for the conventions."""

    def __init__(self, grid: CraftMap | None = None):
        self.grid = builtin_map(DEFAULT_MAP) if grid is None else grid
        super().__init__(self.grid.transition_table(), self.grid.start_cell)

    # The grid protocol of the exact oracle (rmjax.envs.grid_oracle).
    def transition_table(self) -> np.ndarray:
        return self.grid.transition_table()

    def label_bits_table(self, props: tuple[str, ...]) -> np.ndarray:
        return self.grid.label_bits_table(props)


def make_craft_task(name: str, **options) -> Task:
    """The craft task ``name`` (``craft-m1`` or ``craft-single-m1``); see the module doc.

    ``options``: ``map`` (0..10 or a map file; default 1), ``rm`` (an RM file or a list of
    RM files, either format; default the task's built-in RMs), ``episode_length`` (1000),
    ``gamma_rs`` (0.9, the RS potential's discount).
    """
    if name not in TASK_RMS:
        raise UserError(f"unknown craft task '{name}': expected one of {list(TASK_NAMES)}")
    task_options.check_options(name, options, OPTIONS)
    grid = load_map(options.get("map"), name)
    where = f"craft map {grid.name}"
    compiled, sources = task_options.task_rm(name, options.get("rm"), TASK_RMS[name],
                                             grid.prop_names, where,
                                             gamma_rs=task_options.gamma_rs(name, options, GAMMA))
    desc = task_options.rm_description(where, sources)
    return Task(
        name=name,
        env=CraftEnv(grid),
        prop_names=grid.prop_names,
        label_fn=cell_label_fn(grid.label_table()),
        feature_fn=no_features,
        rm=compiled,
        episode_length=task_options.episode_length(name, options, EPISODE_LENGTH),
        description=desc,
        has_oracle=True,
    )
