"""Two runs of the same seeds side by side at one step: a Markdown table, one row per seed.

For paired experiments that differ in one setting (e.g. experiments/cheetah_rm1_time_limit.toml
against cheetah_rm1_cpu's CPB run): each seed starts from the same parameters and noise in
both, so a per-seed table shows what the setting changed better than medians over 6 seeds.
Values are each seed's metric (metrics.csv) and learner statistic (learner.csv) at the last
point not after STEP; ``bonus`` is the cumulative count of the task's +1000 rewards.

    python experiments/paired_seeds.py results/cheetah_rm1_cpu/cheetah-rm1__cpb \\
        results/cheetah_rm1_time_limit/cheetah-rm1__cpb --step 100000
"""

from __future__ import annotations

import argparse
import pathlib
import sys

import pandas as pd

METRICS = ["reward_per_step", "eval_reward_per_step", "bonus", "env_terminations"]
LEARNER = ["q_mean", "td_loss"]


def at_step(run_dir: pathlib.Path, name: str, step: int, columns: list[str]) -> pd.DataFrame:
    """``columns`` of ``run_dir/name`` for each seed at the last step not after ``step``,
    indexed by seed."""
    path = run_dir / name
    if not path.is_file():
        raise SystemExit(f"error: {path}: no such file (expected a run directory)")
    frame = pd.read_csv(path)
    missing = [c for c in columns if c not in frame.columns]
    if missing:
        raise SystemExit(f"error: {path}: no column(s) {', '.join(missing)}")
    # the last row per seed (groupby().last() would take each column's last non-empty value)
    rows = frame[frame.step <= step].sort_values("step").groupby("seed").tail(1)
    return rows.set_index("seed").sort_index()[columns]


def table(runs: list[pathlib.Path], labels: list[str], step: int) -> str:
    parts = []
    for run, label in zip(runs, labels):
        both = at_step(run, "metrics.csv", step, METRICS).join(
            at_step(run, "learner.csv", step, LEARNER))
        parts.append(both.add_prefix(f"{label} "))
    joined = pd.concat(parts, axis=1, join="inner")
    head = ["seed"] + list(joined.columns)
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for seed, row in joined.iterrows():
        cells = [str(seed)] + [f"{v:.4g}" if isinstance(v, float) else str(v) for v in row]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run_a", type=pathlib.Path)
    parser.add_argument("run_b", type=pathlib.Path)
    parser.add_argument("--step", type=int, required=True, help="compare at this step")
    parser.add_argument("--labels", nargs=2, default=["A", "B"], metavar=("A", "B"))
    args = parser.parse_args(argv)
    print(f"At step {args.step:,} (A: {args.run_a}; B: {args.run_b})\n")
    print(table([args.run_a, args.run_b], args.labels, args.step))
    return 0


if __name__ == "__main__":
    sys.exit(main())
