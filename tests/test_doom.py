"""ViZDoom as host environments (rmjax.hostenv.doom, rmjax.hostenv.tasks): the Doom RMs
through ``rmjax rm show``, the labels from game variables, the conv torso; with the ``doom``
extra installed (``make venv-doom``) also the engine itself: seed 001's preprocessing, seeded
episodes, the pool against one game alone, a killed game worker, and a short host-loop
training run with checkpoint and resume."""

from __future__ import annotations

import json
import os
import signal

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import rmjax.envs
from rmjax.agents.conv import ConvConfig, ConvQNetwork, conv_output_shape, make_torso
from rmjax.cli import main
from rmjax.hostenv import doom
from rmjax.hostenv.tasks import DOOM_TASKS
from rmjax.train.defaults import task_defaults

DOOM_RMS = ("doom_basic", "doom_defend_the_center", "doom_health_gathering", "doom_plain",
            "doom_health_subgoals", "doom_deathmatch", "doom_my_way_home")


def _need_vizdoom():
    return pytest.importorskip(
        "vizdoom", reason="ViZDoom is an optional extra: `make venv-doom` (or "
        "`.venv/bin/pip install vizdoom==1.3.2`) installs it")


# -- without the engine ---------------------------------------------------------------------
@pytest.mark.parametrize("name", DOOM_RMS)
def test_doom_rms_show(capsys, name):
    with pytest.raises(SystemExit) as info:
        main(["rm", "show", name])
    out = capsys.readouterr().out
    assert info.value.code == 0, out
    assert "game_reward" in out and "impossible (guards cover every label)" in out


@pytest.mark.parametrize("task", list(DOOM_TASKS))
def test_doom_tasks_compile_without_the_engine(task):
    t = rmjax.envs.make_task(task)
    assert t.obs_shape == (60 * 80 * 4,) and t.frame_shape == (60, 80, 4)
    assert set(t.rm.props) <= set(t.labeller.prop_names)
    assert set(doom.DoomLabeller.prop_names) <= set(t.labeller.prop_names)
    assert t.rm.feature_names[0] == "game_reward" and t.rm.num_states >= 2
    assert t.num_actions == len(doom.SCENARIOS[DOOM_TASKS[task]]["actions"])
    assert t.episode_length * 4 > doom.SCENARIO_TIMEOUTS[DOOM_TASKS[task]]
    # scenarios paying in the hundreds scale the TD target's reward (docs/host_envs.md)
    scale = task_defaults(task)["dqn"]["reward_scale"]
    assert scale == (0.01 if task in ("doom-basic", "doom-health") else 1.0)


def _vars(**kw):
    v = np.zeros(len(doom.VARIABLES))
    defaults = {"HEALTH": 100, "AMMO2": 50, "SELECTED_WEAPON_AMMO": 50}
    for k, x in {**defaults, **kw}.items():
        v[doom.VARIABLES.index(k)] = x
    return {"vars": v}


def _props(before, after, reward=0.0, **kw):
    lab = doom.DoomLabeller(**kw)
    props, feats, events = lab(before, 0, reward, after)
    return ({n for n, p in zip(lab.prop_names, props) if p}, dict(zip(lab.feature_names, feats)),
            dict(zip(lab.event_names, events)))


def test_labels_from_game_variables():
    base = _vars()
    assert _props(base, _vars())[0] == set()
    props, feats, events = _props(base, _vars(HEALTH=70, DAMAGE_TAKEN=30), reward=-1.0)
    assert props == {"hurt"} and feats == {"game_reward": -1.0, "kills": 0.0,
                                           "health_gain": 0.0, "damage": 30.0}
    assert events["damage_taken"] == 30 and events["game_reward"] == -1.0
    props, feats, events = _props(base, _vars(KILLCOUNT=2, AMMO2=49, SELECTED_WEAPON_AMMO=49))
    assert props == {"kill", "shoot"} and feats["kills"] == 2 and events["frags"] == 2
    assert events["shots"] == 1
    low = _vars(HEALTH=30)
    props, feats, events = _props(low, _vars(HEALTH=55, ITEMCOUNT=1))
    assert props == {"picked_health", "picked_item"} and feats["health_gain"] == 25
    assert events["health_pickups"] == 1 and events["items"] == 1
    assert _props(low, _vars(HEALTH=55))[2]["health_pickups"] == 1  # a medikit: no ITEMCOUNT
    assert _props(_vars(HEALTH=0, DEAD=1), _vars())[2]["health_pickups"] == 0  # a respawn
    assert _props(low, low)[0] == {"low_health"}
    assert _props(base, _vars(AMMO2=60, SELECTED_WEAPON_AMMO=60))[0] == {"picked_ammo"}
    assert _props(base, _vars(AMMO2=3, SELECTED_WEAPON_AMMO=3))[0] == {"low_ammo", "shoot"}
    assert _props(base, _vars(POSITION_X=3.0))[0] == {"moved"}
    props, _, events = _props(base, _vars(HEALTH=-5, DEAD=1, FRAGCOUNT=-1))
    assert props == {"hurt", "dead"}  # dead: neither low_health nor picked_health
    assert events["deaths"] == 1 and events["suicides"] == 1 and events["frags"] == -1
    assert events["health_pickups"] == 0
    assert _props(low, low, low_health=20)[0] == set()  # the thresholds are options


def test_wayhome_labels_rooms_and_the_vest():
    lab = doom.WayhomeLabeller()
    rooms = [p for p in lab.prop_names if p.startswith("room_")]
    assert rooms == list(doom.WAYHOME_ROOMS) and len(rooms) == 10

    def labels(before, after, reward=0.0):
        props, _, events = lab(before, 0, reward, after)
        return {n for n, p in zip(lab.prop_names, props) if p}, dict(zip(lab.event_names, events))

    base = _vars(POSITION_X=0.0, POSITION_Y=0.0)
    for name, (x0, x1, y0, y1) in doom.WAYHOME_ROOMS.items():
        for x, y in (((x0 + x1) / 2, (y0 + y1) / 2), (x0, y0), (x1 - 0.5, y1 - 0.5)):
            got, _ = labels(base, _vars(POSITION_X=x, POSITION_Y=y))
            assert got - {"moved"} == {name}, (name, x, y, got)
        assert doom.wayhome_room(x1, (y0 + y1) / 2) != name  # half-open: the wall beyond
    # the corridors between rooms, and outside the map: no room
    for x, y in ((1040, -64), (864, 48), (576, 48), (352, -176), (0, 0), (2000, -352)):
        assert labels(base, _vars(POSITION_X=x, POSITION_Y=y))[0] - {"moved"} == set()
    # rooms sharing a wall (room_d above room_e at y = -544) never fire together
    assert labels(base, _vars(POSITION_X=500, POSITION_Y=-544))[0] - {"moved"} == {"room_d"}
    # the vest: ARMOR went up (it ends the episode; +1 from the scenario)
    at_j = _vars(POSITION_X=1040, POSITION_Y=-320)
    got, events = labels(at_j, _vars(POSITION_X=1040, POSITION_Y=-330, ARMOR=100), 0.9996)
    assert got == {"room_j", "picked_armor", "moved"} and events["vests"] == 1
    assert events["game_reward"] == pytest.approx(0.9996)
    assert labels(at_j, at_j)[1]["vests"] == 0 and "picked_armor" not in labels(at_j, at_j)[0]


def test_wayhome_rm_follows_the_route():
    t = rmjax.envs.make_task("doom-wayhome")
    rm, lab = t.rm, t.labeller
    assert t.num_actions == 3 and type(lab) is doom.WayhomeLabeller
    assert set(rm.props) == {"room_g", "room_h", "room_i", "picked_armor"}
    assert rm.state_names == ("explore", "reached_g", "reached_h", "reached_i")
    next_state = np.asarray(rm.next_state)

    def label(x, y, armor=0):
        props, _, _ = lab(_vars(), 0, 0.0, _vars(POSITION_X=x, POSITION_Y=y, ARMOR=armor))
        on = {n for n, p in zip(lab.prop_names, props) if p}
        return sum(1 << i for i, p in enumerate(rm.props) if p in on)

    # room_c, a corridor, room_g, room_h, back to room_g, room_i, the vest in room_j
    route = [(464, 48), (576, 48), (688, 48), (1040, 48), (688, 48), (1040, -176),
             (1040, -320), (1040, -340, 100)]
    u, seen = int(rm.initial_state), []
    for point in route:
        u = int(next_state[u, label(*point)])
        seen.append(rm.state_names[u] if u < rm.num_states else "home")
    assert seen == ["explore", "explore", "reached_g", "reached_h", "reached_h", "reached_i",
                    "reached_i", "home"]
    # a start next to the vest skips the rooms before it
    assert int(next_state[rm.initial_state, label(1040, -176)]) == 3


def test_nature_torso_layout_and_shapes():
    cfg = ConvConfig(frame_shape=(60, 80, 4), byte_inputs=60 * 80 * 4 + 2, dense=64)
    assert conv_output_shape(cfg.frame_shape) == (4, 6, 64)
    net = ConvQNetwork(make_torso(cfg), num_actions=3, dueling=True)
    D = cfg.byte_inputs + 3  # two game-variable bytes, then a 3-state RM one-hot
    x = jax.random.randint(jax.random.PRNGKey(0), (5, D), 0, 256).astype(jnp.float32)
    x = x.at[:, -3:].set(jnp.eye(3)[jnp.array([0, 1, 2, 0, 1])])
    params = jax.jit(net.init)(jax.random.PRNGKey(1), x[:1])
    apply = jax.jit(net.apply)
    q = apply(params, x)
    assert q.shape == (5, 3) and bool(jnp.all(jnp.isfinite(q)))
    dense = params["params"]["torso"]["dense"]["kernel"]
    assert dense.shape == (4 * 6 * 64 + 2 + 3, 64)
    # The RM one-hot and the game variables reach Q (after the convs), the frames too.
    assert not jnp.allclose(apply(params, x.at[:, -3:].set(0.0)), q)
    assert not jnp.allclose(apply(params, x.at[:, -5].add(100.0)), q)
    assert not jnp.allclose(apply(params, x.at[:, :100].set(0.0)), q)
    with pytest.raises(ValueError, match="frame_shape"):
        ConvConfig(frame_shape=(60, 80))


# -- with the engine ------------------------------------------------------------------------
def test_doom_env_preprocessing_and_seeded_episodes():
    _need_vizdoom()
    env = doom.DoomEnv("basic")
    try:
        obs, info = env.reset(seed=11)
        assert obs.shape == (19200,) and obs.dtype == np.uint8
        frames = obs.reshape(60, 80, 4)
        assert all(np.array_equal(frames[..., i], frames[..., 0]) for i in range(4))
        assert frames.std() > 0  # a grey picture, not a blank
        actions = [2, 0, 0, 1, 2, 1, 0, 2, 0, 0, 1, 1]
        run = []
        for a in actions:
            obs2, r, term, trunc, info = env.step(a)
            run.append((obs2, r, term))
            if term or trunc:
                break
        f = run[0][0].reshape(60, 80, 4)
        assert np.array_equal(f[..., :3], frames[..., 1:])  # the stack shifts by one frame
        assert run[0][1] < 0  # basic: -1 per tic alive (x4), and -5 for the missed shot
        env.reset(seed=11)
        again = [env.step(a)[:3] for a in actions[:len(run)]]
        assert all(np.array_equal(o, p[0]) and r == p[1] for (o, r, _), p in zip(again, run))
    finally:
        env.close()


def test_doom_pool_matches_one_game_alone_and_survives_a_kill():
    _need_vizdoom()
    from rmjax.hostenv.pool import HostEnvPool, episode_seed

    task = rmjax.envs.make_task("doom-defend")
    rng = np.random.default_rng(0)
    actions = rng.integers(0, task.num_actions, (25, 2))
    with HostEnvPool(task.env_fn, task.labeller, 2, obs_shape=task.obs_shape,
                     num_workers=2, seed=5) as pool:
        got = [pool.step(a) for a in actions]
        alone = task.env_fn()
        try:
            alone.reset(seed=episode_seed(5, 1, 0))
            for t, a in enumerate(actions[:, 1]):
                obs, r, term, trunc, _ = alone.step(a)
                assert np.array_equal(got[t].obs[1], obs) and got[t].reward[1] == r, t
        finally:
            alone.close()
        os.kill(pool.pids[0], signal.SIGKILL)
        res = pool.step(actions[0])
        assert res.dropped.tolist() == [True, False]
        assert pool.counters() == {"worker_restarts": 1, "dropped_episodes": 1}
        assert not pool.step(actions[1]).dropped.any()


def test_short_doom_training_run_checkpoint_and_resume(monkeypatch, tmp_path):
    _need_vizdoom()
    from test_host_loop import install_learner

    from rmjax.train.config import merge, resolve_config
    from rmjax.train.defaults import task_defaults
    from rmjax.train.host_loop import make_host_train, train_host

    task = rmjax.envs.make_task("doom-basic")
    cfg_conv = ConvConfig(frame_shape=task.frame_shape, dense=32)
    install_learner(monkeypatch, "tinyq_conv",
                    lambda A: ConvQNetwork(make_torso(cfg_conv), A), batch_size=4,
                    learning_starts=8)
    values = merge(task_defaults("doom-basic", "qlearning"),
                   {"env": "doom-basic", "algo": "crm", "learner": "tinyq_conv",
                    "steps": 48, "eval_points": 2, "num_envs": 2, "replay_capacity": 64,
                    "env_options": {"workers": 2}})
    values.pop("qlearning", None)
    cfg = resolve_config(values)
    trainer = make_host_train(cfg)  # built once: the resume reuses its compiled programs
    first = train_host(cfg, out_dir=str(tmp_path), trainer=trainer, stop_after_chunks=1)
    assert first.summary["chunks_done"] == 1
    done = train_host(cfg, out_dir=str(tmp_path), trainer=trainer)
    assert done.summary["complete"] and [r["step"] for r in done.rows] == [24, 48]
    assert done.rows[-1]["shots"] >= 0 and "kills" in done.rows[-1]
    assert json.dumps(done.rows[0]) == json.dumps(first.rows[0])
    # greedy episodes of the stored policy, with the frames rmjax eval --video draws
    from rmjax import render
    from rmjax.train.host_greedy import host_greedy_episodes, load_host_policy

    policy = load_host_policy(tmp_path, cfg)
    eps = host_greedy_episodes(policy, 2, key=3, frames_of_first=True)
    assert len(eps) == 2 and "frame" in eps[0] and "frame" not in eps[1]
    T = len(eps[0]["reward"])
    assert eps[0]["frame"].shape == (T, task.obs_shape[0]) and len(eps[0]["rm_state"]) == T + 1
    assert eps[0]["end"] in ("goal", "failure", "env", "time limit")
    frames, backend = render.episode_frames(policy.env, eps[0], max_frames=5)
    assert backend == "observation frames" and 1 <= len(frames) <= 6
    assert frames[0].size[0] == 4 * task.frame_shape[1]  # 80 x 60 frames scaled 4 times


def test_wayhome_env_steps():
    _need_vizdoom()
    task = rmjax.envs.make_task("doom-wayhome")
    env = task.env_fn()
    try:
        obs, info = env.reset(seed=3)
        assert obs.shape == task.obs_shape == (19200,) and env.num_actions == 3
        v = doom.VARIABLES.index("POSITION_X")
        for a in (2, 2, 0, 2, 1, 2):
            obs2, r, term, trunc, info2 = env.step(a)
            props, feats, events = task.labeller(info, a, r, info2)
            assert r == pytest.approx(-0.0004) and not (term or trunc)  # 4 tics x -0.0001
            assert feats[0] == pytest.approx(r) and events[-1] == 0  # no vest
            x, y = info2["vars"][v], info2["vars"][v + 1]
            on = [n for n, p in zip(task.labeller.prop_names, props) if p]
            room = doom.wayhome_room(x, y)
            assert [n for n in on if n.startswith("room_")] == ([room] if room else [])
            info = info2
        assert info["vars"][doom.VARIABLES.index("ARMOR")] == 0  # the vest is the armour
    finally:
        env.close()
