"""rmjax's import graph from the source (every ``import`` statement, also those inside
functions), checked against the layers of docs/architecture.md.

    python tests/import_graph.py      # prints circles and upward imports, exit 1 if any

A module's layer is that of its package (``rmjax/<package>/...``) or, for a top-level module,
its own entry in :data:`LAYERS`; a module may import modules of its own layer or below.
"""

from __future__ import annotations

import ast
import pathlib
import sys

ROOT = pathlib.Path(__file__).resolve().parents[1] / "rmjax"

# Lower numbers are lower layers. Same number: may import each other, but not in a circle.
LAYERS = {
    "errors": 0, "_quiet": 0, "storage": 0, "rm": 0,
    "envs": 1, "experience": 1,
    "hostenv": 2,
    "agents": 3,
    "store": 4,
    "train": 5,
    "report": 6, "sweep": 6, "render": 6, "export": 6, "export_loader": 6, "gym": 6,
    "api": 7, "results": 7, "cli": 7, "__init__": 7, "__main__": 8,
}


def module_name(path: pathlib.Path) -> str:
    parts = list(path.relative_to(ROOT.parent).with_suffix("").parts)
    if parts[-1] == "__init__" and len(parts) > 1:
        parts = parts[:-1]
    return ".".join(parts)


def imports(path: pathlib.Path, name: str, modules: set[str]) -> set[str]:
    """The rmjax modules ``path`` imports (``from rmjax.x import y`` names the module
    ``rmjax.x.y`` where that is a module, else ``rmjax.x``)."""
    tree = ast.parse(path.read_text(), str(path))
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")
                anchor = anchor[:len(anchor) - node.level + 1]
                base = ".".join(anchor + ([base] if base else []))
            targets = [f"{base}.{a.name}" if f"{base}.{a.name}" in modules else base
                       for a in node.names]
        else:
            continue
        for t in targets:
            while t and t not in modules:
                t = t.rpartition(".")[0]
            if t.startswith("rmjax") and t != name and t != "rmjax":
                out.add(t)
    return out


def layer(mod: str) -> int:
    parts = mod.split(".")
    return LAYERS[parts[1] if len(parts) > 1 else "__init__"]


def graph() -> dict[str, set[str]]:
    files = {module_name(p): p for p in ROOT.rglob("*.py")}
    return {m: imports(p, m, set(files)) for m, p in files.items()}


def upward(g: dict[str, set[str]]) -> list[tuple[str, str]]:
    # a package's __init__ re-exporting its own modules is not upward
    return sorted((a, b) for a, deps in g.items() for b in deps
                  if layer(b) > layer(a) and not b.startswith(a + "."))


def circles(g: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components of more than one module (Tarjan), ignoring the edges
    from a package's ``__init__`` to its own modules (re-exports)."""
    edges = {a: {b for b in deps if not b.startswith(a + ".")} for a, deps in g.items()}
    index, low, on, stack, out = {}, {}, set(), [], []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in edges.get(v, ()):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    sys.setrecursionlimit(10_000)
    for v in sorted(edges):
        if v not in index:
            visit(v)
    return sorted(out)


def main() -> int:
    g = graph()
    up, circ = upward(g), circles(g)
    for a, b in up:
        print(f"upward: {a} -> {b}")
    for c in circ:
        print("circle: " + " <-> ".join(c))
    print(f"{len(g)} modules, {sum(map(len, g.values()))} imports: "
          f"{len(up)} upward, {len(circ)} circles")
    return 1 if up or circ else 0


if __name__ == "__main__":
    sys.exit(main())
