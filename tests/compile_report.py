"""Per-test XLA compile counts and seconds for the test suite (opt-in, issue 27).

``RMJAX_COMPILE_REPORT=PREFIX python -m pytest ...`` records, for every test, how many XLA
programs were compiled, how long compiling took, and how many came from the persistent
cache. Each process that imports JAX writes its own ``PREFIX.<pid>.json`` when it exits:
the pytest workers, and the CLI or seed-worker processes the tests start (conftest puts
``tests/compile_report_site`` on their ``PYTHONPATH``; its ``sitecustomize`` installs the
same listeners once JAX is imported). Compiles are charged to the test named by
``PYTEST_CURRENT_TEST``, which child processes inherit.

    python tests/compile_report.py PREFIX [--top 25]   # merged table, most compile CPU first

Trace and lowering times are recorded too (``trace_s``, ``lower_s``): they are Python work
that a shared jitted function also saves.
"""

from __future__ import annotations

import atexit
import collections
import glob
import json
import os
import sys
import threading
import time

_BACKEND = "/jax/core/compile/backend_compile_duration"
_TRACE = "/jax/core/compile/jaxpr_trace_duration"
_LOWER = "/jax/core/compile/jaxpr_to_mlir_module_duration"
_HIT = "/jax/compilation_cache/cache_hits"

_local = threading.local()
_stats: dict = {}
_installed = False


def _test() -> str:
    name = os.environ.get("PYTEST_CURRENT_TEST", "<outside a test>")
    return name.rsplit(" (", 1)[0]


KEYS = ("compiles", "compile_s", "compile_cpu_s", "hits", "hit_s", "trace_s", "lower_s")


def _blank() -> dict:
    return {**{k: 0 if k in ("compiles", "hits") else 0.0 for k in KEYS}, "programs": {}}


def _entry() -> dict:
    return _stats.setdefault(_test(), _blank())


def _on_scalar(event: str, value: float, **kwargs) -> None:
    # JAX records the start of each timed phase as a scalar: note the CPU time there, so
    # that compile seconds can also be read as CPU seconds (wall time grows with the load)
    if event == _BACKEND:
        _local.cpu0 = time.process_time()


def _on_event(event: str, **kwargs) -> None:
    if event == _HIT:
        _local.hit = True


def _on_duration(event: str, secs: float, **kwargs) -> None:
    if event == _BACKEND:
        entry = _entry()
        cpu0 = getattr(_local, "cpu0", None)
        cpu = time.process_time() - cpu0 if cpu0 is not None else 0.0
        _local.cpu0 = None
        if getattr(_local, "hit", False):
            # the duration wraps the cache look-up too, so a hit is a read, not a compile
            _local.hit = False
            entry["hits"] += 1
            entry["hit_s"] += secs
        else:
            entry["compiles"] += 1
            entry["compile_s"] += secs
            entry["compile_cpu_s"] += cpu
            name = str(kwargs.get("fun_name", "?"))
            programs = entry["programs"]
            count, total = programs.get(name, (0, 0.0))
            programs[name] = (count + 1, total + secs)
    elif event == _TRACE:
        _entry()["trace_s"] += secs
    elif event == _LOWER:
        _entry()["lower_s"] += secs


def write() -> None:
    """Writes this process's file (atexit does it too; the pytest processes after each test)."""
    if not _stats:
        return
    prefix = os.environ["RMJAX_COMPILE_REPORT"]
    os.makedirs(os.path.dirname(os.path.abspath(prefix)), exist_ok=True)
    path = f"{prefix}.{os.getpid()}.json"
    with open(path + ".tmp", "w") as f:
        json.dump({"pid": os.getpid(), "argv": sys.argv[:4], "tests": _stats}, f)
    os.replace(path + ".tmp", path)


def install() -> None:
    """Registers the JAX listeners in this process (once) and writes the report at exit."""
    global _installed
    if _installed:
        return
    _installed = True
    from jax import monitoring

    monitoring.register_scalar_listener(_on_scalar)
    monitoring.register_event_listener(_on_event)
    monitoring.register_event_duration_secs_listener(_on_duration)
    atexit.register(write)


def merge(prefix: str) -> tuple[dict, int]:
    """The per-test totals over every process's file, and how many files there were."""
    totals: dict = collections.defaultdict(_blank)
    files = sorted(glob.glob(f"{prefix}.*.json"))
    for path in files:
        with open(path) as f:
            for test, entry in json.load(f)["tests"].items():
                total = totals[test]
                for key in KEYS:
                    total[key] += entry[key]
                for name, (count, secs) in entry["programs"].items():
                    c, s = total["programs"].get(name, (0, 0.0))
                    total["programs"][name] = (c + count, s + secs)
    return dict(totals), len(files)


def main(argv: list[str]) -> int:
    import argparse

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("prefix")
    parser.add_argument("--top", type=int, default=25)
    parser.add_argument("--programs", action="store_true",
                        help="also list the programs compiled most often across tests")
    args = parser.parse_args(argv)
    totals, n_files = merge(args.prefix)
    if not totals:
        print(f"{args.prefix}: no report files ({args.prefix}.<pid>.json)", file=sys.stderr)
        return 1
    rows = sorted(totals.items(), key=lambda kv: -kv[1]["compile_cpu_s"])
    sums = {k: sum(e[k] for _, e in rows) for k in KEYS}
    print(f"{n_files} process files, {len(rows)} tests; compiles {sums['compiles']}, "
          f"compile {sums['compile_s']:.1f} s ({sums['compile_cpu_s']:.1f} s CPU), "
          f"cache hits {sums['hits']} ({sums['hit_s']:.1f} s), trace {sums['trace_s']:.1f} s, "
          f"lower {sums['lower_s']:.1f} s")
    print(f"{'compiles':>8} {'comp_s':>7} {'cpu_s':>7} {'hits':>5} {'trace_s':>7}  test")
    for test, e in rows[:args.top]:
        print(f"{e['compiles']:8d} {e['compile_s']:7.1f} {e['compile_cpu_s']:7.1f} "
              f"{e['hits']:5d} {e['trace_s']:7.1f}  {test}")
    if args.programs:
        progs: dict = collections.defaultdict(lambda: [0, 0.0, 0])
        for _, e in rows:
            for name, (count, secs) in e["programs"].items():
                p = progs[name]
                p[0] += count
                p[1] += secs
                p[2] += 1
        print(f"\n{'compiles':>8} {'comp_s':>7} {'tests':>5}  program")
        for name, (count, secs, n) in sorted(progs.items(), key=lambda kv: -kv[1][1])[:args.top]:
            print(f"{count:8d} {secs:7.1f} {n:5d}  {name}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
