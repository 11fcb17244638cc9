"""``rmjax eval RUN_DIR [--seed i] [--episodes N] [--video out.gif|out.mp4] [--json]``: greedy
episodes of a stored policy (see docs/eval.md)."""

from __future__ import annotations

import json
import math

import click

from rmjax.cli import cli


@cli.command("eval")
@click.argument("run_dir", type=click.Path(file_okay=False))
@click.option("--seed", "seed_index", type=int, default=0, show_default=True,
              help="which of the run's seeds (0-based index)")
@click.option("--episodes", type=click.IntRange(min=1), default=1, show_default=True,
              help="greedy episodes to run (a round robin cycles through its tasks)")
@click.option("--key", type=int, default=0, show_default=True,
              help="PRNG key of the first episode (episode i uses key + i)")
@click.option("--video", type=click.Path(dir_okay=False), default=None,
              help="write the first episode as a video, .gif or .mp4 by the suffix (grid "
                   "image or MuJoCo render with the RM state overlaid)")
@click.option("--max-frames", type=click.IntRange(min=1), default=300, show_default=True,
              help="video: at most this many frames (every k-th step)")
@click.option("--fps", type=click.FloatRange(min=0.1), default=10.0, show_default=True)
@click.option("--json", "as_json", is_flag=True, help="print the results as JSON")
def eval_command(run_dir, seed_index, episodes, key, video, max_frames, fps, as_json):
    """Run greedy episodes of seed SEED of the run in RUN_DIR; print return, reward per step
    and RM events (laps ...) per episode and their mean."""
    from rmjax import render

    if video is not None:
        render.mujoco_backend()  # MUJOCO_GL before anything imports mujoco or PyOpenGL
    from rmjax.train.compile_cache import enable_compilation_cache
    from rmjax.train import host_greedy
    from rmjax.train.greedy import episode_summary, greedy_episode, load_stored_policy

    if video is not None:
        render.check_video_path(video)  # a bad suffix fails before any work
    enable_compilation_cache()

    policy = load_stored_policy(run_dir, seed_index)
    if isinstance(policy, host_greedy.HostPolicy):  # episodes in a pool of one environment
        if video is not None:
            render.drawer_for(policy.env)  # no renderer: one line before any episode runs
        eps = host_greedy.host_greedy_episodes(policy, episodes, key=key,
                                               frames_of_first=video is not None)
    else:
        eps = [greedy_episode(policy, key=key + i, episode=i,
                              frames=video is not None and i == 0) for i in range(episodes)]
    first = eps[0]
    rows = [{"episode": i, **episode_summary(ep)} for i, ep in enumerate(eps)]
    event_names = sorted({k for r in rows for k in r["events"]})
    mean = {"return": _mean(r["return"] for r in rows),
            "reward_per_step": _mean(r["reward_per_step"] for r in rows),
            "steps": _mean(r["steps"] for r in rows),
            "events": {k: _mean(r["events"].get(k, 0.0) for r in rows) for k in event_names}}
    from rmjax.train import inputs

    rm_name = inputs.rm_identity({"config": policy.config.model_dump(mode="json")}, None)[0]
    out = {"run_dir": str(run_dir), "env": policy.config.env, "rm": rm_name,
           "algo": policy.config.algo, "seed": seed_index, "episodes": rows, "mean": mean}
    if video is not None:
        frames, backend = render.episode_frames(policy.env, first, max_frames=max_frames,
                                                rm_name=rm_name)
        from rmjax.cli.outdir import output_errors

        with output_errors(video, "--video"):
            render.write_video(frames, video, fps=fps)
        out["video"] = {"path": str(video), "frames": len(frames), "backend": backend}
    if as_json:
        click.echo(json.dumps(out, indent=2))
        return
    _print_table(out, event_names, policy.num_tasks > 1)


def _mean(values) -> float:
    vals = [float(v) for v in values]
    return sum(vals) / len(vals) if vals else math.nan


def _print_table(out: dict, event_names: list[str], round_robin: bool) -> None:
    from rich.console import Console
    from rich.table import Table

    rm = f" (RM {out['rm']})" if out.get("rm") else ""
    t = Table(title=f"{out['env']}{rm} {out['algo']}, seed {out['seed']} ({out['run_dir']})",
              title_justify="left")
    cols = ["episode"] + (["task"] if round_robin else []) + ["steps", "return",
                                                              "reward/step"] + event_names + ["end"]
    for c in cols:
        t.add_column(c, justify="left" if c in ("end",) else "right")
    for r in out["episodes"]:
        t.add_row(str(r["episode"]), *([str(r["task"] + 1)] if round_robin else []),
                  str(r["steps"]), f"{r['return']:.4g}", f"{r['reward_per_step']:.4g}",
                  *[f"{r['events'].get(k, 0):g}" for k in event_names], r["end"])
    m = out["mean"]
    t.add_row("mean", *([""] if round_robin else []), f"{m['steps']:.4g}",
              f"{m['return']:.4g}", f"{m['reward_per_step']:.4g}",
              *[f"{m['events'][k]:.3g}" for k in event_names], "", style="bold")
    console = Console()
    console.print(t)
    if "video" in out:
        v = out["video"]
        console.print(f"video: {v['path']} ({v['frames']} frames, {v['backend']})")
