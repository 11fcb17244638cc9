"""notebooks/explore.ipynb runs headless top to bottom (small budgets) and is stored with the
outputs of a run at its default budgets (``python notebooks/make_explore.py --execute``)."""

from __future__ import annotations

import pathlib

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
NOTEBOOK = ROOT / "notebooks" / "explore.ipynb"



@pytest.fixture(scope="module")
def nbformat():
    # imported here, not at module level: importing them takes seconds, and collection
    # imports every test module in every xdist worker
    return pytest.importorskip("nbformat")


@pytest.fixture(scope="module")
def nbclient():
    return pytest.importorskip("nbclient")


def test_notebook_is_stored_with_its_outputs(nbformat):
    nb = nbformat.read(NOTEBOOK, as_version=4)
    code = [c for c in nb.cells if c.cell_type == "code"]
    # Run top to bottom in one kernel, every cell, none failed.
    assert [c.execution_count for c in code] == list(range(1, len(code) + 1)), \
        "store it executed: python notebooks/make_explore.py --execute"
    outputs = [o for c in code for o in c.outputs]
    assert not [o for o in outputs if o.output_type == "error"]
    text = "".join(o.get("text", "") for o in outputs)
    assert "shortest episode: 29 steps" in text and "the same tables as the built-in office_t2: True" in text
    assert "cpb:" in text and "crm:" in text and "RM deliver_mail.rm" in text
    kinds = {k for o in outputs for k in o.get("data", {})}
    assert "image/svg+xml" in kinds and "image/png" in kinds  # the RM drawing, the curves


def test_notebook_matches_its_generator(nbformat):
    import importlib.util

    spec = importlib.util.spec_from_file_location("make_explore",
                                                  ROOT / "notebooks" / "make_explore.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    stored = nbformat.read(NOTEBOOK, as_version=4)
    assert [c.source for c in stored.cells] == [c.source for c in mod.build().cells], \
        "regenerate with: python notebooks/make_explore.py"


def test_notebook_executes(monkeypatch, tmp_path, nbformat, nbclient):
    monkeypatch.setenv("RMJAX_NOTEBOOK_STEPS", "2000")
    monkeypatch.setenv("RMJAX_NOTEBOOK_SEEDS", "2")
    monkeypatch.setenv("MPLBACKEND", "Agg")
    nb = nbformat.read(NOTEBOOK, as_version=4)
    client = nbclient.NotebookClient(nb, timeout=300, kernel_name="python3",
                                     resources={"metadata": {"path": str(tmp_path)}})
    client.execute()  # raises CellExecutionError (with the cell and traceback) on failure
    errors = [o for c in nb.cells if c.cell_type == "code" for o in c.outputs
              if o.output_type == "error"]
    assert not errors
    text = "".join(o.get("text", "") for c in nb.cells if c.cell_type == "code"
                   for o in c.outputs)
    assert "shortest episode: 29 steps" in text and "crm:" in text and "cpb:" in text
    assert "the same tables as the built-in office_t2: True" in text
