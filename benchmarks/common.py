"""Shared machinery of the benchmarks: process setup, timing, records, JSON, sub-processes.

Every benchmark script (``bench_*.py``) is a plain program that ``run_all.py`` starts in its own
process, so each one chooses its JAX device count and compilation cache before JAX starts:

    import common
    opts = common.parse_args("training", __doc__)       # --quick --results --cache-dir ...
    common.configure(devices=1, cache_dir=opts.cache_dir)  # before anything imports jax

Timings are medians of ``repeats`` calls with their min and max (:func:`timing`); a rate
``count / seconds`` turns the slowest call into the minimum rate (:func:`rate`). Compilation is
never inside a timed call: the benchmarks lower and compile explicitly, then run one untimed
warm-up call, then the timed ones (:func:`measure_chunk`).

Records: one dict per measured case, ``{"benchmark", "case", "params", "metrics", "machine",
"date", "mode"}``; ``machine`` is :func:`rmjax.store.environment_record` of the process
that measured it (device count, CPU model, cores, versions, git commit).
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import json
import os
import pathlib
import statistics
import subprocess
import sys
import tempfile
import time
from typing import Any, Callable, Iterable

ROOT = pathlib.Path(__file__).resolve().parents[1]
BENCH_DIR = ROOT / "benchmarks"
RESULTS_DIR = BENCH_DIR / "results"  # the published figures (tracked; run_all.py --publish)
LOCAL_DIR = BENCH_DIR / "local"  # a user's own runs (git-ignored): the default
WORKER_FLAG = "--worker-out"


# -- options ----------------------------------------------------------------------------------
@dataclasses.dataclass
class Options:
    name: str
    quick: bool
    results: pathlib.Path
    cache_dir: str | None
    worker_out: pathlib.Path | None  # set in a worker sub-process: write records here
    devices: int | None  # the worker's RMJAX_CPU_DEVICES
    extra: dict
    merge: bool = False  # keep the other cases' records of an existing <name>.json

    @property
    def mode(self) -> str:
        return "quick" if self.quick else "full"

    def pick(self, quick, full):
        return quick if self.quick else full


def add_common_args(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--quick", action="store_true",
                        help="tiny step counts and few repeats (a smoke run)")
    parser.add_argument("--results", type=pathlib.Path, default=LOCAL_DIR,
                        help="directory for <name>.json (default benchmarks/local, git-ignored; "
                             "the published figures are benchmarks/results)")
    parser.add_argument("--cache-dir", default=None,
                        help="persistent JAX compilation cache (default: rmjax's, "
                             "$JAX_COMPILATION_CACHE_DIR or ~/.cache/rmjax/jax)")
    parser.add_argument("--merge", action="store_true",
                        help="rerun some cases only: keep the records of the other cases "
                             "already in <name>.json (each record has its own date)")
    parser.add_argument(WORKER_FLAG, type=pathlib.Path, default=None, help=argparse.SUPPRESS)
    parser.add_argument("--devices", type=int, default=None, help=argparse.SUPPRESS)


def parse_args(name: str, description: str | None = None,
               extend: Callable[[argparse.ArgumentParser], None] | None = None,
               argv: list[str] | None = None) -> Options:
    parser = argparse.ArgumentParser(description=description,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    add_common_args(parser)
    if extend is not None:
        extend(parser)
    ns = vars(parser.parse_args(argv))
    common = {k: ns.pop(k) for k in ("quick", "results", "cache_dir", "worker_out", "devices",
                                     "merge")}
    return Options(name=name, **common, extra=ns)


def forwarded_args(opts: Options) -> list[str]:
    """The common flags to pass on to a worker sub-process."""
    out = ["--results", str(opts.results)]
    if opts.quick:
        out.append("--quick")
    if opts.cache_dir:
        out += ["--cache-dir", str(opts.cache_dir)]
    return out


# -- process setup ----------------------------------------------------------------------------
def configure(devices: int | None = None, cache_dir: str | None = None) -> None:
    """Fix the JAX CPU device count and the persistent compilation cache for this process
    (``import rmjax`` also sets the XLA flag that avoids the CPU scheduler deadlock).

    Must run before anything imports jax: the device count is read once, at start-up
    (``rmjax/__init__.py`` reads ``RMJAX_CPU_DEVICES``), the XLA flags when the backend starts."""
    if "jax" in sys.modules:
        raise RuntimeError("configure() must run before jax is imported")
    if devices is not None:
        os.environ["RMJAX_CPU_DEVICES"] = str(int(devices))
    if cache_dir:
        os.environ["JAX_COMPILATION_CACHE_DIR"] = str(cache_dir)
    os.environ.setdefault("MPLBACKEND", "Agg")
    import rmjax  # noqa: F401  (sets jax_num_cpu_devices)
    from rmjax.train.compile_cache import enable_compilation_cache

    enable_compilation_cache()


def log(message: str) -> None:
    stamp = time.strftime("%H:%M:%S")
    print(f"[{stamp}] {message}", file=sys.stderr, flush=True)


# -- timing -----------------------------------------------------------------------------------
def block(tree):
    import jax

    return jax.block_until_ready(tree)


def timing(samples: Iterable[float]) -> dict:
    """``{"median", "min", "max", "n", "samples"}`` of wall-clock seconds."""
    samples = [float(s) for s in samples]
    return {"median": statistics.median(samples), "min": min(samples), "max": max(samples),
            "n": len(samples), "samples": samples}


def rate(count: float, t: dict) -> dict:
    """``count`` per second from a :func:`timing`: median, and min/max from the slowest/fastest."""
    return {"median": count / t["median"], "min": count / t["max"], "max": count / t["min"]}


def time_calls(fn: Callable[[], Any], repeats: int) -> dict:
    """Time ``repeats`` calls of ``fn`` (which must return once its work is done)."""
    samples = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        samples.append(time.perf_counter() - t0)
    return timing(samples)


class Stopwatch:
    def __enter__(self):
        self.t0 = time.perf_counter()
        return self

    def __exit__(self, *exc):
        self.seconds = time.perf_counter() - self.t0


# -- training-loop helpers ----------------------------------------------------------------------
BENCH_REPLAY_CAPACITY = 100_000  # real transitions; small so benchmarks stay light on memory


def train_config(env: str, algo: str, seeds: int, *, iterations: int, **overrides):
    """The task's default config (with ``learner=...`` among the overrides: that learner's
    defaults), sized so one chunk is ``iterations`` learner iterations.

    ``steps = iterations * steps_per_iteration`` and ``eval_points = 1`` make the schedule one
    chunk of exactly ``iterations`` iterations; a run of the same chunk with more steps (more
    evaluation points) compiles to the same program."""
    from rmjax.train.config import merge, resolve_config
    from rmjax.train.defaults import task_defaults

    base = task_defaults(env, overrides.get("learner"))  # the learner's own defaults
    k = int(overrides.get("steps_per_iteration") or base.get("steps_per_iteration") or 1)
    values = merge(base, {"env": env, "algo": algo, "seeds": seeds,
                          "steps": iterations * k, "eval_points": 1})
    values.setdefault("replay_capacity", BENCH_REPLAY_CAPACITY)  # DDPG's default is 1M
    return resolve_config(merge(values, overrides), source=f"benchmark {env}/{algo}")


def measure_chunk(trainer, repeats: int) -> dict:
    """Time the jitted, vmapped, sharded chunk of ``trainer`` over its ``config.seeds`` seeds.

    Returns the compile-side timings (``init_first_call_s`` includes compiling the init,
    ``trace_s`` / ``compile_s`` the chunk's lowering and XLA compilation, or its load from the
    persistent cache), one untimed warm-up call, then ``repeats`` timed calls: ``chunk_s``,
    environment steps/s and learner updates/s (totals over the seeds), and the devices the
    seed axis was actually sharded over."""
    import jax

    from rmjax.train.run import seed_keys

    seeds = trainer.config.seeds
    init, chunk, _, _, sharding = trainer.batched(seeds)
    keys = jax.device_put(seed_keys(trainer.config), sharding)
    with Stopwatch() as t_init:
        carry = block(init(keys))
    with Stopwatch() as t_trace:
        lowered = chunk.lower(carry)
    with Stopwatch() as t_compile:
        compiled = lowered.compile()
    state = {"carry": carry}

    def call():
        state["carry"] = block(compiled(state["carry"])[0])  # (carry, learner diagnostics)

    with Stopwatch() as t_first:
        call()
    t = time_calls(call, repeats)
    sched = trainer.schedule
    steps = sched.steps_per_chunk * seeds
    updates = sched.iterations_per_chunk * trainer.learner.updates_per_iteration * seeds
    return {
        "devices_used": int(sharding.mesh.devices.size),
        "steps_per_call": steps,
        "updates_per_call": updates,
        "init_first_call_s": t_init.seconds,
        "trace_s": t_trace.seconds,
        "compile_s": t_compile.seconds,
        "first_call_s": t_first.seconds,
        "chunk_s": t,
        "env_steps_per_s": rate(steps, t),
        "env_steps_per_s_per_seed": rate(steps / seeds, t),
        "updates_per_s": rate(updates, t),
        "_carry": state["carry"],
    }


def timed_process_run(config, timeout_s: float) -> dict:
    """``train_in_processes(config)`` (the CLI's layout) with the parent's chunk callbacks
    timed: ``outcome`` ("finished" / "stalled"), ``restarts``, ``wall_s``, ``processes``,
    ``padding_seeds`` and ``stamps``, the ``(chunk, perf_counter)`` of every callback (the
    first includes start-up and compilation); ``t0`` is the start."""
    from rmjax.train.processes import TrainingStalled, train_in_processes

    stamps: list[tuple[int, float]] = []
    t0 = time.perf_counter()
    outcome, summary = "finished", {}
    with tempfile.TemporaryDirectory(prefix="rmjax-bench-") as tmp:
        try:
            summary = train_in_processes(
                config, tmp, progress_fn=lambda info: stamps.append(
                    (info["chunk"], time.perf_counter())),
                watchdog_s=min(300.0, timeout_s), startup_s=timeout_s).summary
        except TrainingStalled:
            outcome = "stalled"
    return {"outcome": outcome, "restarts": summary.get("restarts", 0),
            "wall_s": time.perf_counter() - t0, "processes": summary.get("processes"),
            "padding_seeds": summary.get("padding_seeds"), "stamps": stamps, "t0": t0}


def process_run_rates(config, env_steps_per_chunk: int, timeout_s: float) -> dict:
    """:func:`timed_process_run` of ``config`` (one single-device process per core), with the
    layout (``devices``, ``cores``) and, when it finished, :func:`chunk_rate` over all seeds
    plus ``env_steps_per_s_per_seed``."""
    from rmjax.train.processes import default_processes

    run = timed_process_run(config, timeout_s)
    stamps, t0 = run.pop("stamps"), run.pop("t0")
    metrics = {**run, "devices": 1, "cores": default_processes()}
    if run["outcome"] == "finished":
        out = chunk_rate(stamps, env_steps_per_chunk, t0)
        if out:
            out["env_steps_per_s_per_seed"] = out["env_steps_per_s"] / config.seeds
        metrics.update(out)
    return metrics


def inline_run_rates(config, env_steps_per_chunk: int) -> dict:
    """``train(config)`` in this process on all its JAX devices (the seed axis shard_mapped
    over them, ``--processes inline``; no watchdog), with :func:`chunk_rate` over all seeds
    plus ``env_steps_per_s_per_seed``, in the shape of :func:`process_run_rates`."""
    import jax

    from rmjax.train.run import train

    stamps: list[tuple[int, float]] = []
    t0 = time.perf_counter()
    train(config, progress_fn=lambda info: stamps.append((info["chunk"], time.perf_counter())))
    metrics = {"outcome": "finished", "restarts": 0, "wall_s": time.perf_counter() - t0,
               "processes": 1, "devices": len(jax.devices()), "padding_seeds": 0}
    out = chunk_rate(stamps, env_steps_per_chunk, t0)
    if out:
        out["env_steps_per_s_per_seed"] = out["env_steps_per_s"] / config.seeds
    return {**metrics, **out}


def inline_layout_records(opts: Options, script: str, failed_case: str,
                          failed_params: dict) -> list[dict]:
    """Run ``script``'s in-process layout in a worker with two CPU devices and return its
    records; if the worker crashes or hangs (the timeout), one ``failed_case`` record saying
    so instead: a failure of that layout is a result, not a crash of the benchmark."""
    try:
        return run_worker(script, forwarded_args(opts), devices=2, cache_dir=opts.cache_dir,
                          timeout=1800)
    except Exception as exc:
        log(f"{opts.name} inline two-device layout failed: {exc}")
        return [record(opts, failed_case, {**failed_params, "layout": "inline, 2 devices"},
                       {"outcome": f"failed: {type(exc).__name__}", "restarts": 0,
                        "wall_s": float("nan"), "processes": 1, "devices": 2,
                        "padding_seeds": 0})]


def chunk_rate(stamps: list[tuple[int, float]], env_steps_per_chunk: int, t0: float) -> dict:
    """Env steps/s between the first and the last chunk callback of ``stamps`` (the first
    chunk includes start-up and compilation, so it is not timed); {} with fewer than two."""
    if len(stamps) < 2:
        return {}
    (c0, t_first), (c1, t_last) = stamps[0], stamps[-1]
    steps = (c1 - c0) * env_steps_per_chunk
    return {"timed_env_steps": steps, "timed_s": t_last - t_first,
            "env_steps_per_s": steps / (t_last - t_first), "first_chunk_s": t_first - t0,
            "chunk_s": [b - a for (_, a), (_, b) in zip(stamps, stamps[1:])]}


def trainer_params(trainer) -> dict:
    """The static facts of a trainer that a record's ``params`` should show."""
    replay = trainer.learner.info.get("replay", {})
    config = trainer.config
    return {"env": config.env, "algo": config.algo, "seeds": config.seeds,
            "learner": trainer.learner.name, "rm_states": trainer.env.rm.num_states,
            "steps_per_iteration": trainer.schedule.steps_per_iteration,
            "updates_per_iteration": trainer.learner.updates_per_iteration,
            "iterations_per_call": trainer.schedule.iterations_per_chunk,
            "batch_rows": replay.get("batch_size"), "replay_mode": replay.get("mode"),
            "replay_capacity_steps": replay.get("capacity_steps"),
            "scale_with_rm_states": config.scale_with_rm_states}


def public(metrics: dict) -> dict:
    """Drop private entries (``_carry``) before a dict goes into a record."""
    return {k: v for k, v in metrics.items() if not k.startswith("_")}


# -- records and files --------------------------------------------------------------------------
_MACHINE: dict | None = None


def machine() -> dict:
    global _MACHINE
    if _MACHINE is None:
        from rmjax.store import environment_record

        _MACHINE = environment_record()
        _MACHINE["jax_devices"] = _device_count()
        _MACHINE["xla_flags"] = os.environ.get("XLA_FLAGS", "")
    return _MACHINE


def _device_count() -> int:
    import jax

    return len(jax.devices())


def now() -> str:
    return datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")


def record(opts: Options, case: str, params: dict, metrics: dict) -> dict:
    return {"benchmark": opts.name, "case": case, "mode": opts.mode, "params": params,
            "metrics": public(metrics), "machine": machine(), "date": now()}


def write_json(path: pathlib.Path, obj: Any) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(obj, indent=2, default=_jsonable) + "\n")
    os.replace(tmp, path)


def _jsonable(x):
    try:
        import numpy as np

        if isinstance(x, np.generic):
            return x.item()
        if isinstance(x, np.ndarray):
            return x.tolist()
    except ImportError:  # pragma: no cover
        pass
    if isinstance(x, pathlib.Path):
        return str(x)
    raise TypeError(f"not JSON serialisable: {type(x).__name__}")


def finish(opts: Options, records: list[dict], started: float, notes: dict | None = None):
    """Worker: hand the records to the parent. Benchmark: write ``<results>/<name>.json``."""
    if opts.worker_out is not None:
        write_json(opts.worker_out, records)
        return
    path = opts.results / f"{opts.name}.json"
    doc = {"benchmark": opts.name, "mode": opts.mode, "command": command_line(),
           "date": now(), "wall_time_s": time.perf_counter() - started,
           "notes": notes or {}, "records": records}
    if opts.merge and path.exists():
        doc = merged(json.loads(path.read_text()), doc)
    write_json(path, doc)
    log(f"{opts.name}: {len(records)} records -> {opts.results / (opts.name + '.json')} "
        f"({doc['wall_time_s']:.0f} s)")


def merged(old: dict, new: dict) -> dict:
    """``new`` with the records of ``old`` whose case ``new`` did not rerun, old ones first;
    ``merged_from`` keeps the earlier runs' command and date."""
    rerun = {r["case"] for r in new["records"]}
    kept = [r for r in old.get("records", []) if r["case"] not in rerun]
    runs = old.get("merged_from", []) + [{k: old.get(k) for k in ("command", "date", "mode")}]
    # An earlier run is named while a kept record was measured by it: after the run before
    # it finished (records carry their own date), by the time it finished.
    earlier, since = [], ""
    for run in runs:
        until = run.get("date") or ""
        if any(since < (r.get("date") or "") <= until for r in kept):
            earlier.append(run)
        since = until
    return {**new, "notes": {**old.get("notes", {}), **new["notes"]},
            "records": kept + new["records"], "merged_from": earlier}


def command_line() -> str:
    return os.environ.get("RMJAX_BENCH_COMMAND") or " ".join(
        [pathlib.Path(sys.executable).name, *sys.argv])


def run_worker(script: str, args: list[str], *, devices: int | None = None,
               cache_dir: str | None = None, timeout: float | None = None) -> list[dict]:
    """Run ``benchmarks/<script> args`` in a fresh process (own device count and cache) and
    return the records it wrote. The worker's stderr (its progress log) passes through."""
    with tempfile.TemporaryDirectory(prefix="rmjax-bench-") as tmp:
        out = pathlib.Path(tmp) / "records.json"
        cmd = [sys.executable, str(BENCH_DIR / script), *args, WORKER_FLAG, str(out)]
        env = dict(os.environ)
        if devices is not None:
            cmd += ["--devices", str(devices)]
            env["RMJAX_CPU_DEVICES"] = str(devices)
        if cache_dir:
            env["JAX_COMPILATION_CACHE_DIR"] = str(cache_dir)
        proc = subprocess.run(cmd, env=env, cwd=ROOT, timeout=timeout,
                              stdout=subprocess.PIPE, text=True)
        if proc.returncode != 0:
            raise RuntimeError(f"benchmark worker failed (rc {proc.returncode}): "
                               f"{' '.join(cmd)}\n{proc.stdout[-2000:]}")
        return json.loads(out.read_text())
