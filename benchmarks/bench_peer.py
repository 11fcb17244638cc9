"""Peer comparison: rmjax against Stable-Baselines3 DDPG on the swimmer circling task.

The same work on both sides: DDPG with 2 x 256 ReLU actor and critic, batches of 64 rows (no
CRM batch scaling), the Baselines schedule of 100 env steps then 50 gradient steps, no
evaluation, on the swimmer of ``rmjax/envs/assets/swimmer.xml`` (frame skip 4, the same
observation, start state, labels and reward machine).

- Peer: SB3 DDPG on native MuJoCo, with the reward machine written by hand as a Gymnasium
  env (``peer_swimmer_env.py``), what a user of SB3 would write; one seed. Measured by
  ``peer_sb3.py`` in the peer's own virtual environment: env steps/s over ``--peer-steps``
  steps after the first training phase (set-up and the random-action warm-up excluded),
  median of 3 runs (quick: 1 run, fewer steps). Torch keeps its default thread count
  (recorded).
- rmjax: ``swimmer-circle --algo crm`` with ``scale_with_rm_states=false`` (64-row batches),
  ``eval_episodes=0``, 5 seeds through ``rmjax.train.processes.train_in_processes`` (the
  CLI's layout: one single-device process per core, 5 seeds on 2 cores as 3 + 3 with one
  padding seed). Aggregate env steps/s of the 5 real seeds between the first and the last
  chunk callback (the first chunk includes start-up and compilation), median of 3 runs
  (quick: 1). In full mode the same runs again with bfloat16 matmuls (``ddpg.matmul_dtype``;
  the same work in reduced precision, so its ratio is reported beside the goal's float32 one,
  not instead of it). rmjax's DDPG keeps Baselines' defaults (adaptive parameter noise 0.2,
  observation normalisation, actor lr 1e-4 / critic lr 1e-3); SB3 has Gaussian action noise
  and one learning rate (1e-3). Neither changes the amount of work.
- Ratio rmjax / SB3: aggregate (5 seeds of rmjax against SB3's one, the project's goal is
  >= 5x), per seed, and per core (rmjax keeps one core per process busy, SB3 one per torch
  thread). Two SB3 cases: torch's default thread count (2 here, what a user gets) and one
  thread, which on a loaded machine is many times faster (a multi-threaded torch op waits for
  its slowest thread, and other work keeps taking the cores away).

The peer is installed by this benchmark into ``benchmarks/.peer-venv`` (or
``$RMJAX_PEER_VENV``) with pinned versions (:data:`PEER_REQUIREMENTS`), reused while its
stamp file matches. If the install or a peer run fails or times out, the peer is skipped: the
log says why, the JSON records the skip, and the rmjax side is still measured.
"""

from __future__ import annotations

import json
import os
import pathlib
import shutil
import statistics
import subprocess
import sys
import time

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
import common  # noqa: E402

PEER_REQUIREMENTS = ("stable-baselines3==2.9.2", "gymnasium==1.4.0", "torch==2.13.0",
                     "mujoco==3.17.0", "numpy==2.4.6")
PEER_VENV = common.BENCH_DIR / ".peer-venv"
STAMP = "rmjax-peer-requirements.txt"
INSTALL_TIMEOUT_S = 1200.0
PEER_RUN_TIMEOUT_S = 600.0
RMJAX_SEEDS = 5
ITERATIONS_PER_CHUNK = 4
STEPS_PER_ITERATION = 100
UPDATES_PER_ITERATION = 50
BATCH_ROWS = 64
GOAL = 5.0  # the project's goal: rmjax >= 5 x SB3's env steps/s
# torch threads of the peer cases: 0 is torch's default (as a user runs it; on this 2-core
# machine 2), 1 a single thread (much faster when other work loads the cores: see README).
PEER_THREADS = (0, 1)


def extend(parser) -> None:
    parser.add_argument("--peer-steps", type=int, default=None,
                        help="timed SB3 env steps per run (default 4000, quick 1000)")
    parser.add_argument("--peer-python", default=None,
                        help="use this Python (with SB3, gymnasium, torch, mujoco) instead of "
                             "installing benchmarks/.peer-venv")
    parser.add_argument("--skip-peer", action="store_true", help="measure only rmjax")
    parser.add_argument("--skip-rmjax", action="store_true", help="measure only the peer")


# -- the peer's virtual environment -----------------------------------------------------------
def venv_python(venv: pathlib.Path) -> pathlib.Path:
    return venv / "bin" / "python"


def dir_bytes(path: pathlib.Path) -> int:
    total = 0
    for root, _, files in os.walk(path):
        for f in files:
            try:
                total += os.lstat(os.path.join(root, f)).st_size
            except OSError:
                pass
    return total


def _imports_ok(python: pathlib.Path) -> bool:
    try:
        return subprocess.run(
            [str(python), "-c", "import stable_baselines3, gymnasium, torch, mujoco"],
            capture_output=True, timeout=300).returncode == 0
    except (OSError, subprocess.TimeoutExpired):
        return False


def ensure_peer_venv(venv: pathlib.Path, timeout_s: float) -> dict:
    """Create or reuse ``venv`` with :data:`PEER_REQUIREMENTS`. Never raises: returns
    ``{"status": "reused" | "installed" | "failed", "python", "install_s", "venv_bytes",
    "error"}``."""
    wanted = "\n".join(PEER_REQUIREMENTS) + "\n"
    python = venv_python(venv)
    stamp = venv / STAMP
    if stamp.is_file() and stamp.read_text() == wanted and _imports_ok(python):
        return {"status": "reused", "python": str(python), "install_s": 0.0,
                "venv_bytes": dir_bytes(venv), "error": None}
    common.log(f"peer: installing {' '.join(PEER_REQUIREMENTS)} into {venv} "
               f"(timeout {timeout_s:.0f} s) ...")
    t0 = time.perf_counter()
    log_path = venv / "install.log"
    try:
        if venv.exists():
            shutil.rmtree(venv)
        subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True,
                       capture_output=True, text=True, timeout=300)
        left = max(1.0, timeout_s - (time.perf_counter() - t0))
        with open(log_path, "w") as log_file:
            proc = subprocess.run(
                [str(python), "-m", "pip", "install", "--disable-pip-version-check",
                 "--no-input", *PEER_REQUIREMENTS],
                stdout=log_file, stderr=subprocess.STDOUT, timeout=left)
        if proc.returncode != 0:
            raise RuntimeError(f"pip install failed (rc {proc.returncode}): "
                               + log_path.read_text()[-1500:])
        if not _imports_ok(python):
            raise RuntimeError("installed, but importing stable_baselines3, gymnasium, torch, "
                               "mujoco fails")
        stamp.write_text(wanted)
    except subprocess.TimeoutExpired:
        error = f"install timed out after {timeout_s:.0f} s (log: {log_path})"
    except (OSError, RuntimeError, subprocess.CalledProcessError) as exc:
        error = f"install failed: {exc}"[:2000]
    else:
        seconds = time.perf_counter() - t0
        size = dir_bytes(venv)
        common.log(f"peer: installed in {seconds:.0f} s, {size / 2**20:.0f} MiB on disk")
        return {"status": "installed", "python": str(python), "install_s": seconds,
                "venv_bytes": size, "error": None}
    return {"status": "failed", "python": str(python), "install_s": time.perf_counter() - t0,
            "venv_bytes": dir_bytes(venv) if venv.exists() else 0, "error": error}


def peer_run(python: str, steps: int, seed: int, threads: int, max_seconds: float) -> dict:
    """One SB3 training run in a fresh process; the JSON line ``peer_sb3.py`` prints."""
    cmd = [python, str(common.BENCH_DIR / "peer_sb3.py"), "--steps", str(steps),
           "--seed", str(seed), "--threads", str(threads), "--max-seconds", str(max_seconds)]
    proc = subprocess.run(cmd, cwd=common.ROOT, capture_output=True, text=True,
                          timeout=PEER_RUN_TIMEOUT_S)
    if proc.returncode != 0:
        raise RuntimeError(f"peer run failed (rc {proc.returncode}): {' '.join(cmd)}\n"
                           f"{proc.stderr[-1500:]}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def spread_of(values) -> dict:
    values = [float(v) for v in values]
    return {"median": statistics.median(values), "min": min(values), "max": max(values),
            "n": len(values), "samples": values}


def peer_install(opts: common.Options) -> dict:
    if opts.extra["peer_python"]:
        return {"status": "given", "python": opts.extra["peer_python"], "install_s": 0.0,
                "venv_bytes": None, "error": None}
    venv = pathlib.Path(os.environ.get("RMJAX_PEER_VENV") or PEER_VENV)
    return ensure_peer_venv(venv, INSTALL_TIMEOUT_S)


def measure_peer(opts: common.Options, install: dict, threads: int) -> tuple[dict, dict]:
    """``(params, metrics)`` of one peer case (``threads`` 0: torch's default);
    ``metrics["skipped"]`` says why when skipped."""
    steps = opts.extra["peer_steps"] or opts.pick(1000, 4000)
    max_seconds = opts.pick(20.0, 30.0)
    repeats = opts.pick(1, 3)
    params = {"library": "stable-baselines3", "algo": "ddpg", "env": "swimmer-circle",
              "physics": "mujoco (C)", "seeds": 1, "batch_rows": BATCH_ROWS,
              "steps_per_iteration": STEPS_PER_ITERATION,
              "updates_per_iteration": UPDATES_PER_ITERATION, "requested_env_steps": steps,
              "max_timed_s": max_seconds, "torch_threads": threads or "default",
              "repeats": repeats, "requirements": list(PEER_REQUIREMENTS), "install": install}
    if install["status"] == "failed":
        return params, {"skipped": True, "reason": install["error"]}
    runs = []
    try:
        for r in range(repeats):
            load = os.getloadavg()[0]
            out = peer_run(install["python"], steps, seed=0, threads=threads,
                           max_seconds=max_seconds)
            out["load_avg_1m_before"] = load
            runs.append(out)
            common.log(f"peer: SB3 DDPG (torch threads {out['torch_num_threads']}"
                       f"{'' if threads else ', the default'}) run {r + 1}/{repeats}: "
                       f"{out['env_steps_per_s']:.0f} env steps/s, {out['updates_per_s']:.0f} "
                       f"updates/s over {out['timed_env_steps']} steps (load {load:.1f})")
    except (OSError, RuntimeError, ValueError, KeyError, subprocess.TimeoutExpired) as exc:
        reason = f"peer run failed: {exc}"[:2000]
        common.log(f"peer: SKIPPED, {reason}")
        return params, {"skipped": True, "reason": reason, "runs": runs}
    params["versions"] = runs[0]["versions"]
    params["ddpg"] = runs[0]["ddpg"]
    rates = spread_of(r["env_steps_per_s"] for r in runs)
    return params, {"skipped": False, "env_steps_per_s": rates,
                    "env_steps_per_s_per_seed": rates,
                    "updates_per_s": spread_of(r["updates_per_s"] for r in runs),
                    "timed_env_steps": [r["timed_env_steps"] for r in runs],
                    "stopped_by_time": any(r["stopped_by_time"] for r in runs),
                    "torch_num_threads": runs[0]["torch_num_threads"],
                    "torch_num_interop_threads": runs[0]["torch_num_interop_threads"],
                    "setup_s": statistics.median(r["setup_s"] for r in runs),
                    "import_s": statistics.median(r["import_s"] for r in runs), "runs": runs}


# -- rmjax ------------------------------------------------------------------------------------
def rmjax_run(chunks: int, timeout_s: float, matmul_dtype: str = "float32") -> dict:
    load = os.getloadavg()[0]
    out = common.timed_process_run(rmjax_config(chunks, matmul_dtype), timeout_s)
    stamps, t0 = out.pop("stamps"), out.pop("t0")
    out["load_avg_1m_before"] = load
    if out["outcome"] == "finished":
        out.update(common.chunk_rate(
            stamps, ITERATIONS_PER_CHUNK * STEPS_PER_ITERATION * RMJAX_SEEDS, t0))
    return out


def rmjax_config(chunks: int, matmul_dtype: str = "float32"):
    return common.train_config("swimmer-circle", "crm", RMJAX_SEEDS,
                               iterations=ITERATIONS_PER_CHUNK * chunks, eval_points=chunks,
                               eval_episodes=0, scale_with_rm_states=False,
                               ddpg={"matmul_dtype": matmul_dtype})


def measure_rmjax(opts: common.Options, matmul_dtype: str = "float32") -> tuple[dict, dict]:
    chunks, repeats = opts.pick(4, 6), opts.pick(1, 3)
    config = rmjax_config(chunks, matmul_dtype)
    params = {"library": "rmjax", "algo": "crm", "env": "swimmer-circle", "physics": "mjx",
              "seeds": RMJAX_SEEDS, "batch_rows": BATCH_ROWS,
              "scale_with_rm_states": config.scale_with_rm_states,
              "replay_mode": config.replay_mode, "replay_capacity": config.replay_capacity,
              "eval_episodes": config.eval_episodes, "ddpg": dict(config.ddpg),
              "steps_per_iteration": STEPS_PER_ITERATION,
              "updates_per_iteration": UPDATES_PER_ITERATION,
              "iterations_per_chunk": ITERATIONS_PER_CHUNK, "chunks": chunks,
              "repeats": repeats, "layout": "processes", "matmul_dtype": matmul_dtype}
    runs = []
    for r in range(repeats):
        m = rmjax_run(chunks, timeout_s=900.0, matmul_dtype=matmul_dtype)
        rate = m.get("env_steps_per_s")
        common.log(f"peer: rmjax CRM 5 seeds (64-row batches, {matmul_dtype} matmuls) run "
                   f"{r + 1}/{repeats}: "
                   f"{m['outcome']}, " + (f"{rate:.0f} env steps/s in total" if rate
                                           else "no rate") + f" ({m['wall_s']:.0f} s)")
        runs.append(m)
    timed = [m for m in runs if m.get("env_steps_per_s")]
    metrics: dict = {"runs": runs, "finished": sum(m["outcome"] == "finished" for m in runs)}
    if timed:
        steps = timed[0]["timed_env_steps"]
        t = common.timing(m["timed_s"] for m in timed)
        metrics.update(env_steps_per_s=common.rate(steps, t),
                       env_steps_per_s_per_seed=common.rate(steps / RMJAX_SEEDS, t),
                       updates_per_s=common.rate(
                           steps / STEPS_PER_ITERATION * UPDATES_PER_ITERATION, t),
                       timed_s=t, processes=timed[0]["processes"],
                       padding_seeds=timed[0]["padding_seeds"])
    return params, metrics


def ratios(peer: dict | None, ours: dict | None) -> dict:
    if not peer or peer.get("skipped", True) or not ours or "env_steps_per_s" not in ours:
        return {}
    agg = ours["env_steps_per_s"]["median"] / peer["env_steps_per_s"]["median"]
    per_seed = (ours["env_steps_per_s_per_seed"]["median"]
                / peer["env_steps_per_s_per_seed"]["median"])
    # Cores each side keeps busy: rmjax one process per core, SB3 its torch threads.
    cores = {"rmjax": ours.get("processes") or 1, "sb3": peer.get("torch_num_threads") or 1}
    return {"aggregate": agg, "per_seed": per_seed,
            "per_core": agg * cores["sb3"] / cores["rmjax"], "cores": cores,
            "goal": GOAL, "goal_met": agg >= GOAL}


def main() -> None:
    opts = common.parse_args("peer", __doc__, extend=extend)
    common.configure(devices=1, cache_dir=opts.cache_dir)
    started = time.perf_counter()
    records, peers, ours_m = [], {}, None
    skipped = None
    if not opts.extra["skip_peer"]:
        install = peer_install(opts)
        if install["status"] == "failed":
            skipped = install["error"]
            common.log(f"peer: SKIPPED, {skipped}")
        for threads in PEER_THREADS:
            name = "default" if threads == 0 else str(threads)
            params, m = measure_peer(opts, install, threads)
            peers[name] = m
            records.append(common.record(opts, f"sb3/ddpg/swimmer-circle/seeds=1/threads={name}",
                                         params, m))
            if m.get("skipped"):
                skipped = skipped or m["reason"]
                break
    ours_bf16 = None
    if not opts.extra["skip_rmjax"]:
        params, ours_m = measure_rmjax(opts)
        records.append(common.record(opts, "rmjax/crm-64/swimmer-circle/seeds=5", params,
                                     ours_m))
        if not opts.quick:  # reduced precision, the same work: reported beside, not the goal
            params, ours_bf16 = measure_rmjax(opts, "bfloat16")
            records.append(common.record(opts, "rmjax/crm-64/swimmer-circle/seeds=5/bfloat16",
                                         params, ours_bf16))
    ratio = {name: r for name, m in peers.items() if (r := ratios(m, ours_m))}
    ratio_bf16 = {name: r for name, m in peers.items() if (r := ratios(m, ours_bf16))}
    for name, r in ratio.items():
        common.log(f"peer: rmjax / SB3 (torch threads {name}) env steps/s: "
                   f"{r['aggregate']:.2f} x aggregate (5 seeds vs 1), {r['per_seed']:.2f} x per "
                   f"seed, {r['per_core']:.2f} x per core (goal >= {GOAL:g} x aggregate: {'met' if r['goal_met'] else 'not met'})")
    for name, r in ratio_bf16.items():
        common.log(f"peer: rmjax with bfloat16 matmuls / SB3 (torch threads {name}): "
                   f"{r['aggregate']:.2f} x aggregate")
    notes = {"ratio_rmjax_over_sb3": ratio, "ratio_rmjax_bfloat16_over_sb3": ratio_bf16,
             "peer_skipped": skipped,
             "load_avg_end": os.getloadavg()}
    common.finish(opts, records, started, notes=notes)


if __name__ == "__main__":
    main()
