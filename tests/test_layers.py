"""The package's import graph keeps its layers (docs/architecture.md): no module imports one
of a higher layer, and no modules import each other in a circle (tests/import_graph.py)."""

from __future__ import annotations

from import_graph import circles, graph, upward

# What issue 27 has not untangled yet; the list may only shrink.
KNOWN_UPWARD = {("rmjax.train.host_loop", "rmjax.sweep.runner"),
                ("rmjax.train.host_loop", "rmjax.sweep.store")}
KNOWN_CIRCLES = [["rmjax.sweep.runner", "rmjax.train.host_loop"]]


def test_no_new_upward_imports():
    assert set(upward(graph())) <= KNOWN_UPWARD


def test_no_new_import_circles():
    assert all(c in KNOWN_CIRCLES for c in circles(graph()))


def test_the_checker_sees_function_level_imports(tmp_path):
    import ast

    from import_graph import imports

    src = tmp_path / "m.py"
    src.write_text("def f():\n    from rmjax.cli import main\n")
    ast.parse(src.read_text())
    assert imports(src, "rmjax.envs.m", {"rmjax.cli", "rmjax.envs.m"}) == {"rmjax.cli"}
