"""The registered host tasks: the ViZDoom scenarios (``doom-basic``, ``doom-defend``,
``doom-health``, ``doom-deathmatch``, ``doom-wayhome``: my_way_home, labelled with its rooms)
and the toy corridor (``host-corridor``), their options and run defaults.

Task options (``env_options``; unknown keys are one-line errors):

- ``rm``: an RM file (either format) or built-in name (default: the scenario's
  ``doom_<scenario>``; e.g. ``doom_health_subgoals`` for health gathering with the subgoal
  reward);
- ``obs_variables``: game variables appended to the frames as bytes (``health``, ``ammo``,
  ``weapon_ammo``, ``kills``, ``items``: seed 001's augmented network);
- ``frame_skip`` (4), ``low_health`` (40), ``low_ammo`` (5), ``doom_skill`` (the cfg's),
  ``episode_timeout`` (tics; the cfg's), ``episode_length`` (agent steps; default just above
  the timeout, so the engine's own timeout truncates), ``gamma_rs`` (0.9);
- the pool: ``workers`` (default: min(num_envs, cores)), ``step_timeout_s`` (60: a worker
  silent that long is hung, killed and restarted).
"""

from __future__ import annotations

import functools
import math

import numpy as np

from rmjax.errors import UserError
from rmjax.hostenv import doom, toy
from rmjax.hostenv.task import HostTask, host_task, register_host_task

DOOM_TASKS = {"doom-basic": "basic", "doom-defend": "defend_the_center",
              "doom-health": "health_gathering", "doom-deathmatch": "deathmatch",
              "doom-wayhome": "my_way_home"}
POOL_OPTIONS = ("workers", "step_timeout_s")
# Environment steps per seed by default (seed 001 trains 10k episodes; budgets in
# docs/host_envs.md).
DOOM_STEPS = {"doom-basic": 200_000, "doom-defend": 500_000, "doom-health": 500_000,
              "doom-deathmatch": 1_000_000, "doom-wayhome": 500_000}
# Scenarios whose labeller adds map-specific propositions (the rest: DoomLabeller).
DOOM_LABELLERS = {"my_way_home": doom.WayhomeLabeller}


def _pool_options(name: str, options: dict) -> dict:
    pool = {k: options[k] for k in POOL_OPTIONS if k in options}
    w = pool.get("workers")
    if w is not None and (isinstance(w, bool) or not isinstance(w, int) or w < 1):
        raise UserError(f"environment '{name}': option 'workers': expected a positive integer, "
                        f"got {w!r}")
    t = pool.get("step_timeout_s")
    if t is not None and (isinstance(t, bool) or not isinstance(t, (int, float)) or t <= 0):
        raise UserError(f"environment '{name}': option 'step_timeout_s': expected a positive "
                        f"number, got {t!r}")
    return pool


def make_doom_task(name: str, **options) -> HostTask:
    from rmjax.envs import task_options as opts  # here: rmjax.envs registers these tasks

    scenario = DOOM_TASKS[name]
    valid = ("rm", "obs_variables", "frame_skip", "low_health", "low_ammo", "doom_skill",
             "episode_timeout", "episode_length", "gamma_rs", *POOL_OPTIONS)
    opts.check_options(name, options, valid)
    obs_variables = options.get("obs_variables", ())
    if isinstance(obs_variables, str):
        obs_variables = (obs_variables,)
    try:
        env_kw = {"obs_variables": tuple(obs_variables),
                  "frame_skip": int(options.get("frame_skip", 4)),
                  "episode_timeout": options.get("episode_timeout"),
                  "doom_skill": options.get("doom_skill")}
        probe = doom.DoomEnv(scenario, **env_kw)
        labeller = DOOM_LABELLERS.get(scenario, doom.DoomLabeller)(
            low_health=float(options.get("low_health", 40.0)),
            low_ammo=float(options.get("low_ammo", 5.0)))
    except (TypeError, ValueError) as exc:
        raise UserError(f"environment '{name}': {exc}") from None
    default_length = math.ceil(probe.episode_timeout / probe.frame_skip) + 1
    rm, sources = opts.task_rm(name, options.get("rm"), [f"doom_{scenario}"],
                               labeller.prop_names, f"ViZDoom {scenario}",
                               features=labeller.feature_names,
                               gamma_rs=opts.gamma_rs(name, options, 0.9))
    return host_task(
        name, functools.partial(doom.DoomEnv, scenario, **env_kw), labeller, rm,
        probe.obs_shape, probe.num_actions, opts.episode_length(name, options, default_length),
        frame_shape=probe.frame_shape, byte_inputs=probe.obs_shape[0],
        pool=_pool_options(name, options), rm_sources=tuple(sources),
        description=f"ViZDoom {scenario} (seed 001 preprocessing: grey 80x60, frame skip "
                    f"{probe.frame_skip}, 4 stacked frames)")


def make_corridor_task(name: str = "host-corridor", **options) -> HostTask:
    """The toy corridor with an RM "coin, then goal" (docs and smoke runs)."""
    from rmjax import rm as rm_lib
    from rmjax.envs import task_options as opts

    valid = ("length", "max_steps", "delay_s", "episode_length", *POOL_OPTIONS)
    opts.check_options(name, options, valid)
    length = int(options.get("length", 8))
    max_steps = int(options.get("max_steps", 40))
    machine = rm_lib.loads(CORRIDOR_RM, "native", "<host-corridor>")
    env_fn = functools.partial(toy.Corridor, length, max_steps, float(options.get("delay_s", 0)))
    return host_task(
        name, env_fn, toy.CorridorLabeller(), rm_lib.compile_rm(machine), (2 * length,), 3,
        opts.episode_length(name, options, max_steps + 1), obs_dtype=np.float32,
        pool=_pool_options(name, options), description="toy corridor: coin, then goal")


CORRIDOR_RM = """
rm corridor_coin_goal
props coin goal
states no_coin has_coin
initial no_coin
terminal done
no_coin  -> has_coin : coin          reward env_reward
no_coin  -> no_coin  : !coin         reward env_reward
has_coin -> done     : goal          reward env_reward + 1
has_coin -> has_coin : !goal         reward env_reward
"""


def run_defaults(name: str) -> dict:
    """Run settings a host task starts from (over its learner's defaults): the pool size, the
    schedule (one update per 4 environment steps, Nature DQN's), the replay, no greedy
    evaluation (the curve is the last 100 episodes' training reward, seed 001 section 4.2)."""
    out = {"num_envs": 4, "steps_per_iteration": 1, "updates_per_iteration": 1,
           "replay_capacity": 50_000, "eval_episodes": 0, "stats_window": 100,
           "eval_every": 10_000}
    if name in DOOM_STEPS:
        out["steps"] = DOOM_STEPS[name]
    return out


# The DQN family on the Doom tasks (the dqn table, over its own defaults): the Nature conv
# torso over the 4 stacked 80 x 60 frames, then the Q head (no further hidden layers). With
# ``obs_variables`` set, give ``dqn.torso.byte_inputs = 19200 + len(obs_variables)`` so the
# variables are scaled as bytes too (otherwise they join after the convs unscaled).
DOOM_DQN = {"hidden": [], "torso": {"kind": "nature", "frame_shape": [60, 80, 4]},
            "lr": 1e-4, "gamma": 0.99, "batch_size": 32,
            "learning_starts": 5_000, "target_update_every": 1_000,
            "exploration_fraction": 0.1, "exploration_final_eps": 0.05}
# The TD target's reward scale (``dqn.reward_scale``) where a scenario pays in the hundreds:
# basic (+101 a kill, -1 a tic, -5 a missed shot) and health gathering (+1 a tic, -100 for
# dying). Unscaled, basic was not learnt in 60k steps (returns near -180, Q still drifting
# towards its -100s); at 0.01 the same run passed +50 by 40k steps (docs/results/doom).
# Defend the center and deathmatch pay about 1 a kill and keep 1.
DOOM_REWARD_SCALE = {"doom-basic": 0.01, "doom-health": 0.01}

# PPO on the Doom tasks (the ppo table, over its own defaults): CleanRL's Atari PPO
# (``ppo_atari.py``): the Nature torso shared by the policy and value heads, lr 2.5e-4 annealed,
# 4 epochs of 4 minibatches, clip 0.1, entropy 0.01; inputs not normalised (the torso scales
# the bytes), rewards by the ppo default (Atari clips their sign instead). Its rollout is 128
# steps per environment: give ``steps_per_iteration = 128`` (these tasks' run defaults set 1,
# DQN's schedule, for every learner).
DOOM_PPO = {"hidden": [], "torso": {"kind": "nature", "frame_shape": [60, 80, 4]},
            "normalize_obs": False, "lr": 2.5e-4, "epochs": 4, "minibatches": 4,
            "clip_eps": 0.1, "ent_coef": 0.01}


# A2C on the Doom tasks (the a2c table, over its own defaults: seed 000's lr and gamma): the
# Nature torso shared by the policy and value heads, as DOOM_PPO, and the DQN's reward scale.
# Its rollout is A3C's t_max: give ``steps_per_iteration = 5`` (these tasks' run defaults set
# 1, DQN's schedule, for every learner).
DOOM_A2C = {"hidden": [], "torso": {"kind": "nature", "frame_shape": [60, 80, 4]}}


def doom_a2c_defaults(name: str) -> dict:
    """The ``a2c`` table a Doom task starts from (:data:`DOOM_A2C` and its reward scale)."""
    return dict(DOOM_A2C, reward_scale=DOOM_REWARD_SCALE.get(name, 1.0))


def doom_dqn_defaults(name: str) -> dict:
    """The ``dqn`` table a Doom task starts from (:data:`DOOM_DQN` and its reward scale)."""
    return dict(DOOM_DQN, reward_scale=DOOM_REWARD_SCALE.get(name, 1.0))


def doom_hrm_defaults(name: str) -> dict:
    """The ``hrm`` table a Doom task starts from (deep HRM, the hierarchical DQN of seed 001
    section 3.4 over the task's RM): options and controller are both the Doom DQN (the Nature
    torso over the frames; the option's or RM state's one-hot joins after the convolutions),
    gamma 0.99 as the DQN's; the controller's replay holds 10k option transitions, and it starts
    learning and copies its target after 100 option terminations. ``r_max``
    is 100, in the game's units as the original's cheetah runs set it to theirs (1000): the
    options' rewards are scaled by ``reward_scale`` with the game's, so 1 would vanish."""
    dqn_table = doom_dqn_defaults(name)
    controller = {k: dqn_table[k] for k in ("hidden", "torso", "lr", "batch_size",
                                            "reward_scale")}
    # The controller's counters count option terminations (as the original dhrm's): its
    # learning start and target copy are the original's 100 of them, not the DQN's 5k / 1k
    # environment steps (at ~20 steps an option those would start it near 100k steps).
    return {"gamma": dqn_table["gamma"], "r_max": 100.0,
            "options": {k: v for k, v in dqn_table.items() if k != "gamma"},
            "controller": dict(controller, epsilon=0.05, buffer_size=10_000,
                               learning_starts=100, target_update_every=100)}


def register_builtin() -> None:
    for name in DOOM_TASKS:
        register_host_task(name, functools.partial(make_doom_task, name),
                           default_learner="ddqn", run_defaults=run_defaults(name),
                           learner_defaults={"dqn": doom_dqn_defaults(name),
                                             "ppo": dict(DOOM_PPO),
                                             "a2c": doom_a2c_defaults(name),
                                             "hrm": doom_hrm_defaults(name)})
    register_host_task("host-corridor", make_corridor_task, default_learner="qlearning",
                       run_defaults=run_defaults("host-corridor"))
