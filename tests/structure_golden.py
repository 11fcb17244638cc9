"""Bit-identical check for behaviour-preserving restructuring (issue 27).

Short fixed-seed office, swimmer, water and Doom runs through ``rmjax train`` (the CLI, so
the whole path from flags to metrics.csv is covered). ``record`` writes every metric and
the final summary's numbers to a JSON file; ``check`` runs them again and compares them
exactly, not up to a tolerance. XLA rounds differently on other CPUs, so a recording is only
comparable on the CPU model it names (``tests/golden_runs.py`` is the cross-machine test).

    python tests/structure_golden.py record benchmarks/local/structure_golden.json
    python tests/structure_golden.py check  benchmarks/local/structure_golden.json
"""

from __future__ import annotations

import csv
import json
import pathlib
import platform
import subprocess
import sys
import tempfile

ROOT = pathlib.Path(__file__).resolve().parents[1]

CASES = {
    "office-t3/crm": ["office-t3", "--algo", "crm", "--seeds", "2", "--steps", "3000",
                      "--set", "eval_points=3"],
    "office-t3/crm-rs": ["office-t3", "--algo", "crm-rs", "--seeds", "2", "--steps", "3000",
                         "--set", "eval_points=3"],
    "swimmer/crm": ["swimmer-circle", "--algo", "crm", "--seeds", "2", "--steps", "120",
                    "--set", "steps_per_iteration=20", "--set", "updates_per_iteration=4",
                    "--set", "eval_points=3", "--set", "eval_episodes=1",
                    "--set", "replay_capacity=1000", "--set", "ddpg.hidden=[16,16]",
                    "--set", "ddpg.batch_size=8"],
    "water/ddqn-crm": ["water-single-m1", "--algo", "crm", "--seeds", "2", "--steps", "120",
                       "--set", "eval_points=3", "--set", "eval_episodes=1",
                       "--set", "replay_capacity=100", "--set", "env_options.episode_length=40",
                       "--set", "dqn.hidden=[8]", "--set", "dqn.head_hidden=[4]",
                       "--set", "dqn.batch_size=4", "--set", "dqn.learning_starts=20"],
    "doom-basic/dqn-crm": ["doom-basic", "--algo", "crm", "--seeds", "1", "--steps", "48",
                           "--set", "eval_points=2", "--set", "num_envs=2",
                           "--set", "replay_capacity=64", "--set", "env_options.workers=2",
                           "--set", "dqn.batch_size=4", "--set", "dqn.learning_starts=8",
                           "--set", "dqn.hidden=[16]", "--set", "dqn.head_hidden=[8]"],
}
DROP = ("wall_time_s", "elapsed", "steps_per_s", "fps", "compile")


def _clean(row: dict) -> dict:
    return {k: v for k, v in row.items() if not any(d in k for d in DROP)}


def run(name: str) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        out = pathlib.Path(tmp) / "run"
        cmd = [sys.executable, "-m", "rmjax", "train", *CASES[name], "--out", str(out),
               "--processes", "inline", "--no-progress", "--no-tensorboard"]
        done = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True)
        if done.returncode:
            raise SystemExit(f"{name}: rmjax train failed:\n{done.stdout}{done.stderr}")
        with open(out / "metrics.csv") as f:
            rows = [_clean(r) for r in csv.DictReader(f)]
        learner = []
        if (out / "learner.csv").exists():
            with open(out / "learner.csv") as f:
                learner = [_clean(r) for r in csv.DictReader(f)]
        return {"metrics": rows, "learner": learner}


def cpu() -> str:
    try:
        for line in open("/proc/cpuinfo"):
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor()


def main(argv: list[str]) -> int:
    mode, path = argv[0], pathlib.Path(argv[1])
    names = argv[2:] or list(CASES)
    got = {"cpu": cpu(), "runs": {n: run(n) for n in names}}
    if mode == "record":
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(got, indent=1))
        print(f"recorded {len(names)} runs on {got['cpu']} to {path}")
        return 0
    want = json.loads(path.read_text())
    if want["cpu"] != got["cpu"]:
        print(f"warning: recorded on {want['cpu']}, checking on {got['cpu']}")
    bad = [n for n in names if got["runs"][n] != want["runs"][n]]
    for n in names:
        print(f"{n}: {'DIFFERENT' if n in bad else 'bit-identical'}")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
