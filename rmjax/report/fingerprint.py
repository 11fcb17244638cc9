"""Whether a stored report is still up to date: a fingerprint of everything it is made from.

``rmjax sweep`` rewrites ``report.md`` and ``plots/`` at the end of every sweep; on a finished,
unchanged experiment that was most of a rerun's time (the bootstrap statistics, matplotlib,
the swimmer rollout). :func:`inputs_fingerprint` hashes the report's inputs: every run
directory's ``config.json``, ``metrics.csv`` and ``summary.json`` (contents), the
``experiment.toml`` copy, the ``[report]`` settings and the report's own options, the rmjax
version and source (so a change of the report code regenerates it), and the files of a
user ``reference`` directory (size and mtime). :func:`write` stores it in
``report.inputs.json`` next to the report with the files the report wrote; :func:`is_current`
says whether the stored one matches and those files are all still there.
"""

from __future__ import annotations

import hashlib
import json
import pathlib
from typing import Any

FILE = "report.inputs.json"
RUN_FILES = ("config.json", "metrics.csv", "summary.json")
_PACKAGE = pathlib.Path(__file__).resolve().parents[1]  # rmjax/


def _file_digest(path: pathlib.Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _source_digest() -> str:
    """The rmjax package's Python files and shipped report data, by content."""
    h = hashlib.sha256()
    files = sorted(p for p in _PACKAGE.rglob("*") if p.is_file() and p.suffix != ".pyc"
                   and "__pycache__" not in p.parts)
    for p in files:
        h.update(str(p.relative_to(_PACKAGE)).encode())
        h.update(_file_digest(p).encode())
    return h.hexdigest()


def _reference_files(setting: Any) -> list[list]:
    """(path, size, mtime_ns) of every file of a user reference directory the setting names
    (the shipped sources are part of the package source)."""
    from rmjax.report import reference

    out = []
    for value in sorted(setting.values() if isinstance(setting, dict) else
                        [setting] if setting else []):
        source, _ = reference._split(value)
        if source in reference.SOURCES:
            continue
        root = reference._source_dir(source)
        if root is None:
            out.append([source, None, None])
            continue
        for p in sorted(q for q in root.rglob("*") if q.is_file()):
            st = p.stat()
            out.append([str(p), st.st_size, st.st_mtime_ns])
    return out


def inputs_fingerprint(exp_dir: pathlib.Path, spec, options: dict[str, Any]) -> dict[str, Any]:
    """The report's inputs under ``exp_dir``: ``{"digest": <sha256>, "parts": {...}}``."""
    import rmjax

    runs = {}
    for d in sorted(p for p in exp_dir.iterdir() if p.is_dir()):
        files = {name: _file_digest(d / name) for name in RUN_FILES if (d / name).is_file()}
        if "config.json" in files and "metrics.csv" in files:  # what collect_runs reads
            runs[d.name] = files
    exp_file = exp_dir / "experiment.toml"
    parts = {"rmjax": rmjax.__version__, "source": _source_digest(),
             "experiment.toml": _file_digest(exp_file) if exp_file.is_file() else None,
             "report": spec.model_dump(mode="json"), "options": options,
             "reference_files": _reference_files(spec.reference), "runs": runs}
    text = json.dumps(parts, sort_keys=True, default=str)
    return {"digest": hashlib.sha256(text.encode()).hexdigest(), "parts": parts}


def _outputs(exp_dir: pathlib.Path, report: pathlib.Path, plot_dir: pathlib.Path) -> list[str]:
    files = [report] + sorted(p for p in plot_dir.glob("*") if p.is_file())
    return [str(p.relative_to(exp_dir)) for p in files]


def write(exp_dir: pathlib.Path, fingerprint: dict, report: pathlib.Path,
          plot_dir: pathlib.Path) -> None:
    """Store ``fingerprint`` (taken before the report was made) and the files it wrote."""
    from rmjax.store.checkpoint import atomic_write_text

    record = {**fingerprint, "outputs": _outputs(exp_dir, report, plot_dir)}
    atomic_write_text(exp_dir / FILE, json.dumps(record, indent=1, sort_keys=True) + "\n")


def is_current(exp_dir: pathlib.Path, fingerprint: dict) -> bool:
    """The stored fingerprint equals ``fingerprint`` and every file it lists still exists."""
    try:
        stored = json.loads((exp_dir / FILE).read_text())
    except (OSError, ValueError):
        return False
    if not isinstance(stored, dict) or stored.get("digest") != fingerprint["digest"]:
        return False
    outputs = stored.get("outputs") or []
    return "report.md" in outputs and all((exp_dir / rel).is_file() for rel in outputs)
