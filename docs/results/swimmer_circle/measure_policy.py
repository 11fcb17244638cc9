"""What a trained swimmer policy does: greedy episodes of one seed of a run, measured.

    python docs/results/swimmer_circle/measure_policy.py RUN_DIR [--seed I] [--episodes N]
        [--plot out.png]

For each greedy episode (keys 0..N-1) it replays the positions (MuJoCo's ``qpos`` before each
step) through MuJoCo C and prints, as JSON: the laps (the RM's wait_a -> wait_b moves) and the
steps between them; the head's (``qpos[0:2]``, what the labels read) and the body's centre of
mass's distance from the origin (median, 5th and 95th percentiles); how far each turns about
the origin (unwrapped angle, in turns); the same for the swimmer's two ends (the torso
capsule's front, "nose", and the back capsule's end, "tail"); how far the torso's heading
turns; the time the head spends in each quadrant; and the head's distance from the centre of
mass. The "head" is the torso frame's origin, the point the labels read: on the torso's axis
half a unit behind the torso capsule (on the middle capsule while the first joint is straight;
assets/swimmer.xml). ``--plot`` draws the first episode's head, nose and centre-of-mass paths
over the quadrants and the kill zone.
"""

from __future__ import annotations

import argparse
import json
import pathlib

import numpy as np


def measure(ep: dict, model) -> dict:
    import mujoco

    from rmjax.envs.swimmer import KILL_RADIUS

    data = mujoco.MjData(model)
    qpos = np.asarray(ep["frame"], dtype=np.float64)
    com, nose, tail = (np.empty((len(qpos), 2)) for _ in range(3))
    for t, q in enumerate(qpos):
        data.qpos[:] = q
        mujoco.mj_kinematics(model, data)
        mujoco.mj_comPos(model, data)
        com[t] = data.subtree_com[1, :2]  # body 1 (torso) carries the whole swimmer
        # The capsules' far ends: the torso's runs 0.5..1.5 ahead of its frame, the back's
        # 0..1 behind its own (assets/swimmer.xml).
        nose[t] = (data.xpos[1] + data.xmat[1].reshape(3, 3) @ [1.5, 0, 0])[:2]
        tail[t] = (data.xpos[3] + data.xmat[3].reshape(3, 3) @ [-1.0, 0, 0])[:2]
    head = qpos[:, :2]
    laps = np.flatnonzero(np.asarray(ep["events"]["laps"]) > 0)

    def radius(xy):
        r = np.hypot(xy[:, 0], xy[:, 1])
        return {"median": float(np.median(r)), "p5": float(np.percentile(r, 5)),
                "p95": float(np.percentile(r, 95))}

    def turns(xy):
        return float(np.unwrap(np.arctan2(xy[:, 1], xy[:, 0]))[[0, -1]] @ [-1, 1] / (2 * np.pi))

    quad = {"A": (head[:, 0] < 0) & (head[:, 1] >= 0), "B": (head[:, 0] < 0) & (head[:, 1] < 0),
            "C": (head[:, 0] >= 0) & (head[:, 1] < 0), "D": (head[:, 0] >= 0) & (head[:, 1] >= 0)}
    gaps = np.diff(laps)
    return {
        "steps": int(len(qpos)), "end": ep["end"], "return": float(np.sum(ep["reward"])),
        "laps": int(len(laps)), "first_lap_step": int(laps[0]) + 1 if len(laps) else None,
        "steps_per_lap": ({"mean": float(gaps.mean()), "min": int(gaps.min()),
                           "max": int(gaps.max())} if len(gaps) else None),
        "head_radius": radius(head), "com_radius": radius(com),
        "nose_radius": radius(nose), "tail_radius": radius(tail),
        "head_turns": turns(head), "com_turns": turns(com), "nose_turns": turns(nose),
        "body_heading_turns": float((qpos[-1, 2] - qpos[0, 2]) / (2 * np.pi)),
        "head_in_kill_zone_steps": int(np.sum(np.hypot(*head.T) < KILL_RADIUS)),
        "com_extent": {"x": [float(com[:, 0].min()), float(com[:, 0].max())],
                       "y": [float(com[:, 1].min()), float(com[:, 1].max())]},
        "head_to_com": radius(head - com),
        "head_quadrant_share": {k: round(float(v.mean()), 3) for k, v in quad.items()},
        "_paths": (head, com, nose),
    }


def plot(head, com, nose, path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from rmjax.report.plots import swimmer_arena

    lim = max(1.5, float(np.abs(np.concatenate([head, nose])).max()) * 1.1)
    fig, ax = plt.subplots(figsize=(5.0, 5.0), dpi=110)
    swimmer_arena(ax, lim)
    ax.plot(nose[:, 0], nose[:, 1], lw=0.6, color="tab:orange", alpha=0.7,
            label="nose (torso capsule's front)")
    ax.plot(head[:, 0], head[:, 1], lw=0.8, color="tab:blue", label="head (qpos[0:2], labelled)")
    ax.plot(com[:, 0], com[:, 1], lw=1.2, color="k", label="centre of mass")
    ax.set(xlim=(-lim, lim), ylim=(-lim, lim), aspect="equal", xlabel="x", ylabel="y",
           title=title)
    ax.legend(loc="lower center", fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run_dir")
    ap.add_argument("--seed", type=int, default=0, help="seed index in the run")
    ap.add_argument("--episodes", type=int, default=3)
    ap.add_argument("--plot", type=pathlib.Path)
    args = ap.parse_args()

    import rmjax  # noqa: F401 - before JAX starts
    from rmjax.train.greedy import greedy_episode, load_policy

    policy = load_policy(args.run_dir, args.seed)
    model = policy.env.unwrapped.mj_model
    out = []
    for key in range(args.episodes):
        res = measure(greedy_episode(policy, key=key, frames=True), model)
        head, com, nose = res.pop("_paths")
        if key == 0 and args.plot:
            plot(head, com, nose, args.plot, f"greedy episode, key 0: {res['laps']} laps")
        out.append(res)
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
