"""Run the benchmarks (``make bench``, ``make bench-quick``) and write the reports.

    .venv/bin/python benchmarks/run_all.py [--quick] [--only NAME[,NAME...]] [--results DIR]

Each benchmark runs as its own process (``benchmarks/bench_*.py``; some start further
processes for other device counts or cache states) and writes ``<results>/<name>.json``.
Afterwards ``report.py`` writes ``<results>/summary.md``. ``<results>`` is ``benchmarks/local``
(git-ignored) unless given; ``--publish`` writes to ``benchmarks/results`` (tracked) and also
rewrites ``docs/performance.md`` and the "Performance" section of ``README.md``. A failing benchmark is reported and the others still run; the exit status is
non-zero if any failed. Budgets on a 2-core CPU, cold compilation cache: full < 20 min,
``--quick`` under 5 (measured: full 18.5 min on a shared, loaded machine, quick 3.7 min;
compilation dominates, a warm persistent cache makes reruns faster). ``peer`` (added later)
comes on top: 4 min in quick mode with a cold cache on a loaded machine, plus about a minute
the first time, to install the peer's virtual environment; its full mode was not timed. The
TD3 and SAC cases of ``training`` (full mode only, added later) come on top too: measured alone
on a loaded 2-core machine, 1 and 1.5 min of compilation plus about 1 min of timed calls.
"""

from __future__ import annotations

import argparse
import os
import pathlib
import resource
import shlex
import subprocess
import sys
import time

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
import common  # noqa: E402
import report  # noqa: E402

# name -> (script, extra arguments). Order matters: sample_efficiency reuses the compiled
# swimmer chunk that training put in the persistent cache.
BENCHMARKS: dict[str, tuple[str, list[str]]] = {
    "learner": ("bench_learner.py", []),
    "training": ("bench_training.py", []),
    "seed_scaling": ("bench_seed_scaling.py", []),
    "cheetah": ("bench_cheetah.py", []),
    "breakdown": ("bench_breakdown.py", []),
    "sample_efficiency": ("bench_sample_efficiency.py", []),
    "crm_scaling": ("bench_crm_scaling.py", []),
    "physics": ("bench_training.py", ["--physics"]),
    "compile": ("bench_compile.py", []),
    "peer": ("bench_peer.py", []),
    "checkpoint": ("bench_checkpoint.py", []),
    "doom_pool": ("bench_doom_pool.py", []),  # no records (and says so) without vizdoom
}


def parse_args(argv=None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    common.add_common_args(parser)
    parser.add_argument("--only", type=lambda s: [x for x in s.split(",") if x], default=None,
                        metavar="NAME[,NAME]", help=f"run only these ({', '.join(BENCHMARKS)})")
    parser.add_argument("--publish", action="store_true",
                        help="write the figures to benchmarks/results (tracked) and update "
                             "docs/performance.md and README.md; without it everything goes "
                             "to --results (default benchmarks/local, git-ignored)")
    parser.add_argument("--docs", choices=("auto", "yes", "no"), default="auto",
                        help="update docs/performance.md and README.md (auto: with --publish)")
    args = parser.parse_args(argv)
    if args.publish:
        args.results = common.RESULTS_DIR
    unknown = [n for n in args.only or [] if n not in BENCHMARKS]
    if unknown:
        parser.error(f"unknown benchmark(s) {unknown}; expected some of {list(BENCHMARKS)}")
    return args


def children_cpu_s() -> float:
    """User + system CPU seconds of the finished child processes (a load-independent measure
    of the work: on an idle 2-core machine the wall time lies between half of it and all)."""
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    return usage.ru_utime + usage.ru_stime


def main(argv=None) -> int:
    args = parse_args(argv)
    names = args.only or list(BENCHMARKS)
    results = args.results.resolve()
    results.mkdir(parents=True, exist_ok=True)
    command = "benchmarks/run_all.py" + "".join(f" {shlex.quote(a)}"
                                                for a in (sys.argv[1:] if argv is None else argv))
    env = dict(os.environ, RMJAX_BENCH_COMMAND=command)
    started = time.perf_counter()
    runs, failed = [], []
    for name in names:
        script, extra = BENCHMARKS[name]
        cmd = [sys.executable, str(common.BENCH_DIR / script), *extra, "--results", str(results)]
        cmd += ["--quick"] if args.quick else []
        cmd += ["--cache-dir", args.cache_dir] if args.cache_dir else []
        common.log(f"run_all: {name} ...")
        t0, cpu0 = time.perf_counter(), children_cpu_s()
        rc = subprocess.run(cmd, env=env, cwd=common.ROOT).returncode
        seconds = time.perf_counter() - t0
        runs.append({"benchmark": name, "returncode": rc, "wall_time_s": seconds,
                     "cpu_time_s": children_cpu_s() - cpu0})
        common.log(f"run_all: {name} {'ok' if rc == 0 else f'FAILED (rc {rc})'} in {seconds:.0f} s")
        if rc != 0:
            failed.append(name)
    total = time.perf_counter() - started
    common.write_json(results / "run_all.json", {
        "command": command, "mode": "quick" if args.quick else "full", "date": common.now(),
        "wall_time_s": total, "cpu_time_s": children_cpu_s(), "benchmarks": runs,
        "failed": failed})
    docs = args.docs == "yes" or (args.docs == "auto" and args.publish)
    written = report.write_reports(results, docs=docs)
    common.log(f"run_all: done in {total:.0f} s; wrote {', '.join(str(p) for p in written)}"
               + (f"; FAILED: {', '.join(failed)}" if failed else ""))
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
