"""The package's import graph keeps its layers (docs/architecture.md): no module imports one
of a higher layer, and no modules import each other in a circle (tests/import_graph.py)."""

from __future__ import annotations

from import_graph import circles, graph, upward


def test_no_upward_imports():
    assert upward(graph()) == []


def test_no_import_circles():
    assert circles(graph()) == []


def test_the_checker_sees_function_level_imports(tmp_path):
    import ast

    from import_graph import imports

    src = tmp_path / "m.py"
    src.write_text("def f():\n    from rmjax.cli import main\n")
    ast.parse(src.read_text())
    assert imports(src, "rmjax.envs.m", {"rmjax.cli", "rmjax.envs.m"}) == {"rmjax.cli"}


def test_the_checker_finds_circles_and_upward_imports():
    g = {"rmjax.envs.a": {"rmjax.train.b"}, "rmjax.train.b": {"rmjax.envs.a"},
         "rmjax.rm.c": set()}
    assert circles(g) == [["rmjax.envs.a", "rmjax.train.b"]]
    assert upward(g) == [("rmjax.envs.a", "rmjax.train.b")]

