"""The peer side of ``bench_peer.py``: Stable-Baselines3 DDPG on the hand-written swimmer task.

Runs in the peer's own virtual environment (``benchmarks/.peer-venv``: torch, SB3, gymnasium,
mujoco; no JAX, no rmjax), started by ``bench_peer.py``; prints one JSON line on stdout.

    benchmarks/.peer-venv/bin/python benchmarks/peer_sb3.py --steps 4000 [--seed 0]

DDPG as close as SB3 allows to rmjax's swimmer DDPG at the Baselines schedule: actor and
critic 2 x 256 ReLU, batch 64, tau 0.01, gamma 0.99, 100 env steps then 50 gradient steps
(``train_freq=(100, "step")``, ``gradient_steps=50``), ``learning_starts=100``, Gaussian
action noise 0.2, replay 100k, CPU. SB3 has one ``learning_rate`` for both networks: 1e-3
(rmjax: actor 1e-4, critic 1e-3; the rate does not change the cost). Torch keeps its default
thread count, as a user would run it (recorded).

Timing: SB3 trains after a rollout once ``num_timesteps > learning_starts``, i.e. first after
the rollout that ends at step ``learning_starts + 100``. A callback stamps the clock at that
step and again ``--steps`` steps later (a multiple of 100): the interval holds ``--steps`` env
steps and ``--steps / 2`` gradient steps of batch 64, and excludes the set-up (imports,
model construction) and the random-action warm-up. ``--max-seconds`` ends the run early at a
rollout boundary (a loaded machine can make the default thread count very slow).
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import sys
import time

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))

STEPS_PER_ROLLOUT = 100
GRADIENT_STEPS = 50
LEARNING_STARTS = 100


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=4000,
                        help="timed env steps after the first training phase (multiple of 100)")
    parser.add_argument("--max-seconds", type=float, default=None,
                        help="stop timing at the first rollout boundary after this many "
                             "seconds (a loaded machine); the record says how many steps ran")
    parser.add_argument("--threads", type=int, default=0,
                        help="torch.set_num_threads (0: torch's default, as a user runs it)")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    if args.steps <= 0 or args.steps % STEPS_PER_ROLLOUT:
        parser.error(f"--steps must be a positive multiple of {STEPS_PER_ROLLOUT}")

    t_start = time.perf_counter()
    import gymnasium
    import mujoco
    import numpy as np
    import stable_baselines3
    import torch
    from stable_baselines3 import DDPG
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.noise import NormalActionNoise

    import peer_swimmer_env

    if args.threads > 0:
        torch.set_num_threads(args.threads)
    t_imported = time.perf_counter()
    env = peer_swimmer_env.SwimmerCircleEnv()
    n_actions = env.action_space.shape[0]
    model = DDPG(
        "MlpPolicy", env,
        learning_rate=1e-3, buffer_size=100_000, learning_starts=LEARNING_STARTS, batch_size=64,
        tau=0.01, gamma=0.99, train_freq=(STEPS_PER_ROLLOUT, "step"),
        gradient_steps=GRADIENT_STEPS,
        action_noise=NormalActionNoise(np.zeros(n_actions), 0.2 * np.ones(n_actions)),
        policy_kwargs={"net_arch": {"pi": [256, 256], "qf": [256, 256]},
                       "activation_fn": torch.nn.ReLU},
        seed=args.seed, device="cpu", verbose=0)
    t_built = time.perf_counter()

    first = LEARNING_STARTS + STEPS_PER_ROLLOUT  # the first rollout followed by training
    last = first + args.steps
    stamps: dict[int, float] = {}

    class Clock(BaseCallback):
        def _on_step(self) -> bool:
            n = self.num_timesteps
            if n >= first and (n - first) % STEPS_PER_ROLLOUT == 0:
                now = stamps[n] = time.perf_counter()
                if args.max_seconds is not None and now - stamps[first] > args.max_seconds:
                    return False  # stops learn() before this rollout's training phase
            return True

    model.learn(total_timesteps=last, callback=Clock(), progress_bar=False)
    t_done = time.perf_counter()
    end = max(stamps)
    steps = end - first
    seconds = stamps[end] - stamps[first]
    updates = steps // STEPS_PER_ROLLOUT * GRADIENT_STEPS
    out = {
        "env_steps_per_s": steps / seconds,
        "updates_per_s": updates / seconds,
        "timed_env_steps": steps,
        "requested_env_steps": args.steps,
        "stopped_by_time": steps < args.steps,
        "timed_updates": updates,
        "timed_s": seconds,
        "first_timed_step": first,
        "import_s": t_imported - t_start,
        "setup_s": t_built - t_imported,
        "learn_s": t_done - t_built,
        "torch_threads_requested": args.threads or "default",
        "torch_num_threads": torch.get_num_threads(),
        "torch_num_interop_threads": torch.get_num_interop_threads(),
        "cpu_count": os.cpu_count(),
        "versions": {"python": sys.version.split()[0], "torch": torch.__version__,
                     "stable_baselines3": stable_baselines3.__version__,
                     "gymnasium": gymnasium.__version__, "mujoco": mujoco.__version__,
                     "numpy": np.__version__},
        "ddpg": {"net_arch": [256, 256], "activation": "relu", "learning_rate": 1e-3,
                 "batch_size": 64, "tau": 0.01, "gamma": 0.99,
                 "train_freq": [STEPS_PER_ROLLOUT, "step"], "gradient_steps": GRADIENT_STEPS,
                 "learning_starts": LEARNING_STARTS, "action_noise": "normal 0.2",
                 "buffer_size": 100_000, "device": "cpu"},
    }
    print(json.dumps(out), flush=True)


if __name__ == "__main__":
    main()
