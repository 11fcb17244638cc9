"""Drawings of a reward machine: Graphviz DOT text, and images (PNG, SVG, PDF).

- :func:`to_dot`: the DOT source (one node per state, terminal states as double circles, an
  arrow into the initial state, each edge labelled ``guard / reward``).
- :func:`draw`: an image file by the path's suffix. ``engine="graphviz"`` renders the DOT
  with Graphviz's ``dot`` program; ``engine="matplotlib"`` lays the states out in columns by
  their distance from the initial state and draws them with matplotlib, so it needs no
  system binary; ``"auto"`` (the default) takes Graphviz where ``dot`` is on PATH, else
  matplotlib. SVG text stays text (searchable, selectable).

``rmjax rm dot`` and the notebook use these; neither needs Graphviz installed.
"""

from __future__ import annotations

import math
import pathlib
import shutil
import subprocess
from collections import deque

from rmjax.errors import UserError
from rmjax.rm.machine import RewardMachine

IMAGE_FORMATS = ("png", "svg", "pdf")
ENGINES = ("auto", "graphviz", "matplotlib")

# Layout, in data units (the axes have equal aspect): column and row spacing, node radius.
_DX, _DY, _R = 3.0, 1.7, 0.42


def _reward_text(edge) -> str:
    return edge.reward.function or edge.reward.to_text()


def to_dot(rm: RewardMachine) -> str:
    """Graphviz DOT of ``rm``: one node per state (terminal: double circle), labelled edges."""
    import graphviz

    g = graphviz.Digraph(rm.name, graph_attr={"rankdir": "LR"}, node_attr={"shape": "circle"})
    g.node("__start__", label="", shape="point")
    for u in rm.states:
        g.node(f"s_{u}", label=str(u))
    for u in rm.terminal:
        g.node(f"s_{u}", label=str(u), shape="doublecircle")
    g.edge("__start__", f"s_{rm.initial}")
    for e in rm.edges:
        g.edge(f"s_{e.source}", f"s_{e.target}", label=f"{e.formula_text} / {_reward_text(e)}")
    return g.source


def image_format(path: str | pathlib.Path) -> str:
    """``png``, ``svg`` or ``pdf`` from ``path``'s suffix; UserError otherwise."""
    suffix = pathlib.Path(path).suffix.lower()
    if suffix.lstrip(".") not in IMAGE_FORMATS:
        raise UserError(f"unknown image type {suffix or '(none)'!r}: expected "
                        + ", ".join("." + f for f in IMAGE_FORMATS), path=str(path))
    return suffix[1:]


def draw(rm: RewardMachine, path: str | pathlib.Path, engine: str = "auto") -> str:
    """Write ``rm`` as an image to ``path`` (``.png``, ``.svg`` or ``.pdf``); returns the engine
    that drew it (``"graphviz"`` or ``"matplotlib"``)."""
    fmt = image_format(path)
    if engine not in ENGINES:
        raise UserError(f"unknown drawing engine {engine!r}: expected one of "
                        f"{', '.join(ENGINES)}")
    dot_exe = shutil.which("dot") if engine != "matplotlib" else None
    if engine == "graphviz" and dot_exe is None:
        raise UserError("Graphviz is not installed (no `dot` program on PATH); the "
                        "matplotlib engine needs no system program (--engine matplotlib)",
                        path=str(path))
    if dot_exe is not None:
        _render_graphviz(dot_exe, to_dot(rm), path, fmt)
        return "graphviz"
    _draw_matplotlib(rm, path, fmt)
    return "matplotlib"


def _render_graphviz(dot_exe: str, source: str, path, fmt: str) -> None:
    try:
        subprocess.run([dot_exe, f"-T{fmt}", "-o", str(path)], input=source.encode(),
                       check=True, capture_output=True, timeout=60)
    except subprocess.CalledProcessError as exc:
        msg = exc.stderr.decode(errors="replace").strip().splitlines()
        raise UserError(f"Graphviz failed: {msg[0] if msg else exc}", path=str(path)) from None
    except subprocess.TimeoutExpired:
        raise UserError("Graphviz took more than 60 s", path=str(path)) from None


# -- the matplotlib drawing ---------------------------------------------------------------------

def layout(rm: RewardMachine) -> dict:
    """State -> (x, y): columns by breadth-first distance from the initial state (states it
    cannot reach after the rest), each column centred on y = 0; terminal states in a column
    of their own at the right, below the others."""
    succ: dict = {}
    for e in rm.edges:
        succ.setdefault(e.source, []).append(e.target)
    terminal = set(rm.terminal)
    rank = {rm.initial: 0}
    queue = deque([rm.initial])
    while queue:
        u = queue.popleft()
        for v in succ.get(u, []):
            if v not in rank and v not in terminal:
                rank[v] = rank[u] + 1
                queue.append(v)
    last = max(rank.values())
    for u in rm.states:
        if u not in rank:
            rank[u] = last + 1
    columns: dict[int, list] = {}
    for u in rm.states:
        columns.setdefault(rank[u], []).append(u)
    pos = {}
    for r, us in columns.items():
        for i, u in enumerate(us):
            pos[u] = (r * _DX, ((len(us) - 1) / 2 - i) * _DY)
    if rm.terminal:
        r = max(columns) + 1
        n = len(rm.terminal)
        for i, u in enumerate(rm.terminal):
            pos[u] = (r * _DX, -_DY * (1.3 + i))
    return pos


def _unit(dx: float, dy: float) -> tuple[float, float]:
    n = math.hypot(dx, dy) or 1.0
    return dx / n, dy / n


def _draw_matplotlib(rm: RewardMachine, path, fmt: str) -> None:
    # A Figure without pyplot: no backend is chosen or changed (a notebook keeps its own).
    import matplotlib
    from matplotlib.figure import Figure
    from matplotlib.patches import Circle, FancyArrowPatch
    from matplotlib.path import Path

    pos = layout(rm)
    # One arrow per (source, target); its label holds every edge's guard / reward, a line each.
    groups: dict = {}
    for e in rm.edges:
        groups.setdefault((e.source, e.target), []).append(
            f"{e.formula_text} / {_reward_text(e)}")
    # Geometry first (arrows as paths, labels as anchor points), so that the figure can be
    # sized to what is drawn: about an inch per layout unit.
    arrows, labels = [], []  # Path; (x, y, text, vertical alignment)
    pts = [(x + sx * _R, y + sy * _R) for x, y in pos.values() for sx in (-1, 1) for sy in (-1, 1)]
    for (u, v), lines in groups.items():
        text = "\n".join(lines)
        (x0, y0), (x1, y1) = pos[u], pos[v]
        if u == v:  # a loop over the top of the node
            a = (x0 + _R * math.cos(2.2), y0 + _R * math.sin(2.2))
            b = (x0 + _R * math.cos(0.94), y0 + _R * math.sin(0.94))
            arrows.append(Path([a, (x0 - 1.3 * _R, y0 + 3.0 * _R), (x0 + 1.3 * _R, y0 + 3.0 * _R),
                                b], [Path.MOVETO, Path.CURVE4, Path.CURVE4, Path.CURVE4]))
            labels.append((x0, y0 + 2.35 * _R, text, "bottom"))
            pts.append((x0, y0 + 2.35 * _R + 0.3 * len(lines)))
            continue
        dx, dy = x1 - x0, y1 - y0
        # Curve an edge that has a reverse twin, or that would cross nodes of its row.
        bend = 0.0
        if (v, u) in groups:
            bend = 0.18
        elif v in rm.terminal:  # below the row, clear of the nodes between
            bend = 0.06 if dx > 0 else -0.06
        elif abs(dy) < 1e-9 and abs(dx) > 1.5 * _DX:
            bend = 0.22 if dx < 0 else -0.22
        c = ((x0 + x1) / 2 + bend * dy * 2, (y0 + y1) / 2 - bend * dx * 2)
        ua, ub = _unit(c[0] - x0, c[1] - y0), _unit(c[0] - x1, c[1] - y1)
        a = (x0 + _R * ua[0], y0 + _R * ua[1])
        b = (x1 + _R * ub[0], y1 + _R * ub[1])
        arrows.append(Path([a, c, b], [Path.MOVETO, Path.CURVE3, Path.CURVE3]))
        mid = (0.25 * a[0] + 0.5 * c[0] + 0.25 * b[0], 0.25 * a[1] + 0.5 * c[1] + 0.25 * b[1])
        labels.append((mid[0], mid[1], text, "center"))
        pts += [(mid[0], mid[1] + 0.2 * len(lines)), (mid[0], mid[1] - 0.2 * len(lines))]
    x, y = pos[rm.initial]
    arrows.append(Path([(x - 2.2 * _R, y), (x - _R, y)], [Path.MOVETO, Path.LINETO]))
    pts.append((x - 2.4 * _R, y))
    x_lo, x_hi = min(p[0] for p in pts) - 0.3, max(p[0] for p in pts) + 0.3
    y_lo, y_hi = min(p[1] for p in pts) - 0.2, max(p[1] for p in pts) + 0.2
    with matplotlib.rc_context({"svg.fonttype": "none"}):
        fig = Figure(figsize=(max(2.0, x_hi - x_lo), max(1.5, y_hi - y_lo)))
        ax = fig.add_axes((0, 0, 1, 1))
        ax.set_aspect("equal")
        ax.axis("off")
        label_box = {"boxstyle": "round,pad=0.15", "fc": "white", "ec": "none", "alpha": 0.85}
        arrow = {"arrowstyle": "-|>", "mutation_scale": 12, "lw": 1.0, "color": "0.2"}
        for curve in arrows:
            ax.add_patch(FancyArrowPatch(path=curve, **arrow))
        for lx, ly, text, va in labels:
            ax.text(lx, ly, text, ha="center", va=va, fontsize=7, bbox=label_box)
        for u, (x, y) in pos.items():
            ax.add_patch(Circle((x, y), _R, fc="white", ec="0.1", lw=1.2, zorder=3))
            if u in rm.terminal:
                ax.add_patch(Circle((x, y), _R * 0.82, fc="none", ec="0.1", lw=1.0, zorder=3))
            ax.text(x, y, str(u), ha="center", va="center", fontsize=8, zorder=4)
        ax.set_xlim(x_lo, x_hi)
        ax.set_ylim(y_lo, y_hi)
        ax.text(x_lo + 0.1, y_hi - 0.1, rm.name, ha="left", va="top", fontsize=9,
                fontweight="bold")
        pathlib.Path(path).parent.mkdir(parents=True, exist_ok=True)
        try:
            fig.savefig(path, format=fmt, bbox_inches="tight", dpi=150)
        except OSError as exc:
            raise UserError(f"cannot write: {exc.strerror or exc}", path=str(path)) from None
