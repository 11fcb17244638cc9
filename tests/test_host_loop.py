"""The host training loop (rmjax.train.host_loop) on the toy corridor: registered learners
through the drivers (tabular Q-learning online; a small off-policy Q-learner defined here,
a genuine learner implementing the Learner functions), CRM rows from the jitted RM side, a
worker killed during training, checkpoint and resume, and the CLI path."""

from __future__ import annotations

import dataclasses
import json
import os
import signal
import sys
import types

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import optax
import pytest

from rmjax.agents import registry
from rmjax.agents.base import Learner, LearnerSpec, Sizes, Transition, all_finite
from rmjax.store import checkpoint
from rmjax.train.config import merge, resolve_config
from rmjax.train.defaults import task_defaults
from rmjax.train.host_loop import make_host_train, train_host


# -- a small off-policy Q-learner (one-step Q-learning on replayed rows) -----------------------
@dataclasses.dataclass(frozen=True)
class TinyQConfig:
    pass


def build_tiny_q(make_net, *, lr=3e-3, batch_size=8, learning_starts=16, eps=0.2,
                 gamma=0.9):
    def build(options: dict, sizes: Sizes) -> Learner:
        net = make_net(sizes.num_actions)
        opt = optax.adam(lr)

        def init(key):
            params = net.init(key, jnp.zeros((1, sizes.obs_size), jnp.float32))
            return {"params": params, "opt": opt.init(params)}

        def act(state, obs, actor_state, key, explore):
            q = net.apply(state["params"], jnp.asarray(obs, jnp.float32))
            greedy = jnp.argmax(q, axis=-1).astype(jnp.int32)
            if explore is False:
                return greedy, actor_state
            k1, k2 = jax.random.split(key)
            rand = jax.random.randint(k1, greedy.shape, 0, sizes.num_actions, jnp.int32)
            return jnp.where(jax.random.uniform(k2, greedy.shape) < eps, rand, greedy), \
                actor_state

        def update(state, batch: Transition, key):
            obs = batch.obs.reshape(-1, batch.obs.shape[-1])
            nxt = batch.next_obs.reshape(obs.shape)
            a = batch.action.reshape(-1).astype(jnp.int32)
            y = batch.reward.reshape(-1) + gamma * (1 - batch.terminal.reshape(-1)) * \
                jnp.max(net.apply(state["params"], nxt), -1)
            y = jax.lax.stop_gradient(y)

            def loss(p):
                q = jnp.take_along_axis(net.apply(p, obs), a[:, None], -1)[:, 0]
                return jnp.mean((q - y) ** 2)

            value, grads = jax.value_and_grad(loss)(state["params"])
            upd, o = opt.update(grads, state["opt"])
            return {"params": optax.apply_updates(state["params"], upd), "opt": o}, \
                {"loss": value}

        return Learner(init=init, act=act, update=update,
                       is_finite=lambda s: all_finite(s["params"]), batch_size=batch_size,
                       gamma=gamma, learning_starts=learning_starts)

    return build


def install_learner(monkeypatch, name: str, make_net, **kw) -> None:
    """Register a learner module ``name`` (a module object holding its LEARNER spec)."""
    spec = LearnerSpec(name=name, table="dqn", config_cls=TinyQConfig,
                       build=build_tiny_q(make_net, **kw), action_spaces=("discrete",),
                       driver="off-policy", schedule=(1, 1))
    module = types.ModuleType(f"_test_learner_{name}")
    module.LEARNER = spec
    monkeypatch.setitem(sys.modules, module.__name__, module)
    monkeypatch.setitem(registry._LEARNERS, name, (module.__name__, {}))


def linear_net(num_actions):
    return nn.Dense(num_actions, kernel_init=nn.initializers.zeros)


def corridor_config(**over):
    values = merge(task_defaults("host-corridor", "qlearning"),
                   {"env": "host-corridor", "algo": "crm", "steps": 1200, "eval_points": 3,
                    "num_envs": 4, "env_options": {"workers": 2, "length": 6,
                                                   "max_steps": 20}})
    return resolve_config(merge(values, over))


def test_qlearning_crm_on_host_corridor_checkpoint_and_resume(tmp_path):
    cfg = corridor_config()
    trainer = make_host_train(cfg)
    assert trainer.learner.name == "qlearning" and trainer.schedule.num_chunks == 3
    first = train_host(cfg, out_dir=str(tmp_path), trainer=trainer, stop_after_chunks=1)
    assert first.summary["chunks_done"] == 1 and checkpoint.exists(tmp_path)
    saved, progress = checkpoint.restore(tmp_path, jax.eval_shape(lambda: first.carry))
    assert progress["host"]["episodes"] and progress["chunks_done"] == 1
    done = train_host(cfg, out_dir=str(tmp_path), trainer=trainer)
    assert done.resumed_from_chunk == 1 and done.summary["complete"]
    assert [r["step"] for r in done.rows] == [400, 800, 1200]
    assert json.dumps(done.rows[0]) == json.dumps(first.rows[0])  # (NaN eval columns)
    assert done.summary["interrupted_episodes"] == 4  # the episodes running at the checkpoint
    assert done.rows[-1]["episodes"] > done.rows[0]["episodes"] > 5
    # the learner's diagnostics resume with the rows: none lost, none twice
    assert [r["step"] for r in done.learner_rows] == [400, 800, 1200]
    assert done.learner_rows[0] == first.learner_rows[0]
    assert {"epsilon", "q_mean", "td_abs_mean"} <= set(done.learner_rows[-1])
    assert all(np.isfinite(v) for v in done.learner_rows[-1].values())
    assert done.rows[-1]["coins"] > 0 and done.rows[-1]["env_terminations"] > 0  # goal reached
    q = np.asarray(done.carry.learner.q if hasattr(done.carry.learner, "q")
                   else jax.tree.leaves(done.carry.learner)[0])
    assert np.abs(q).sum() > 0  # learned something from the rows


@pytest.mark.parametrize("kind", [pytest.param("tabular", marks=pytest.mark.slow), "deep"])
def test_hrm_runs_on_a_host_task_and_resumes(tmp_path, kind):
    """The hierarchical driver through the host loop: the options and the controller learn,
    the running options are carried in the acting state and checkpointed."""
    hrm = ({"kind": "tabular"} if kind == "tabular" else {
        "kind": "deep", "buffer_size": 256,
        "options": {"hidden": [8], "learning_starts": 20, "batch_size": 4},
        "controller": {"hidden": [8], "learning_starts": 10, "batch_size": 2,
                       "buffer_size": 32}})
    cfg = resolve_config(merge(task_defaults("host-corridor", "hrm"), {
        "env": "host-corridor", "learner": "hrm", "algo": "cpb", "hrm": hrm, "steps": 1200,
        "eval_points": 3, "num_envs": 4,
        "env_options": {"workers": 2, "length": 6, "max_steps": 20}}))
    trainer = make_host_train(cfg)
    assert trainer.learner.name == "hrm" and trainer.learner.learn_acting is not None
    first = train_host(cfg, out_dir=str(tmp_path), trainer=trainer, stop_after_chunks=1)
    done = train_host(cfg, out_dir=str(tmp_path), trainer=trainer)
    assert done.resumed_from_chunk == 1 and done.summary["complete"]
    assert [r["step"] for r in done.rows] == [400, 800, 1200]
    assert done.rows[-1]["episodes"] > 5 and done.rows[-1]["coins"] > 0
    assert done.learner_rows[0] == first.learner_rows[0]
    assert all(np.isfinite(v) for v in done.learner_rows[-1].values())
    if kind == "deep":
        st = done.carry.learner
        assert int(st.controller.updates) > 0 and int(st.options.updates) > 0
        assert int(st.controller_replay.size) > 0  # options ran to their end


def test_off_policy_learner_learns_and_survives_a_killed_worker(monkeypatch, tmp_path):
    install_learner(monkeypatch, "tinyq", linear_net)
    # 1,200 steps (was 4,000): 310 terminations against the 20 asked for (1,058 at 4,000)
    cfg = corridor_config(learner="tinyq", steps=1200, eval_points=2, algo="crm")
    killed = {}

    def kill_one(pool):  # a worker dies before the first step: the run goes on
        killed["pid"] = pool.pids[0]
        os.kill(pool.pids[0], signal.SIGKILL)

    trainer = make_host_train(cfg)  # built once: the run's learner reports its replay
    res = train_host(cfg, out_dir=str(tmp_path), trainer=trainer, on_pool=kill_one)
    assert res.summary["complete"]
    last = res.rows[-1]
    assert last["worker_restarts"] == 1 and last["dropped_episodes"] == 2
    info = trainer.learner.info["replay"]
    assert info["mode"] == "ground" and info["batch_size"] == 8 * 2  # x U under CRM
    assert last["env_terminations"] > 20 and np.isfinite(last["episode_return"])



@pytest.mark.parametrize("learner", [pytest.param("qlearning", marks=pytest.mark.slow), "ppo"])
def test_online_and_on_policy_learners_survive_a_killed_worker(tmp_path, learner):
    """The online (tabular) and on-policy (PPO) drivers through the host loop, a worker
    killed before the first step: the run completes, the dropped episodes are counted, and
    the dropped steps' rows reach the learner with weight 0 (drivers._row_weights)."""
    over = {"learner": learner, "algo": "cpb", "steps": 800, "eval_points": 2}
    if learner == "ppo":
        over.update(steps_per_iteration=20, ppo={"hidden": [8], "minibatches": 2,
                                                 "epochs": 1})
    cfg = corridor_config(**over)
    trainer = make_host_train(cfg)
    steps = {"transition": {"crm_valid": jnp.array([[[True, True]], [[False, False]]])}}
    from rmjax import experience
    from rmjax.train import drivers

    exp = experience.make("cpb", trainer.product.rm, obs_kind="vector", gamma=0.9)
    weights = drivers._row_weights(exp, trainer.product)
    np.testing.assert_array_equal(weights(steps["transition"]), [[1.0], [0.0]])

    def kill_one(pool):
        os.kill(pool.pids[0], signal.SIGKILL)

    res = train_host(cfg, out_dir=str(tmp_path), trainer=trainer, on_pool=kill_one)
    last = res.rows[-1]
    assert res.summary["complete"] and last["worker_restarts"] == 1
    assert last["dropped_episodes"] == 2 and np.isfinite(last["episode_return"])
    assert all(np.isfinite(v) for v in res.learner_rows[-1].values())

def test_cli_trains_and_resumes_a_host_task(tmp_path, capsys):
    from click.testing import CliRunner

    from rmjax.cli import cli

    out = tmp_path / "run"
    args = ["train", "host-corridor", "--steps", "800", "--no-progress", "--out", str(out),
            "--set", "env_options.workers=1", "--set", "eval_points=2"]
    r = CliRunner().invoke(cli, args)
    assert r.exit_code == 0, r.output
    assert json.loads(r.output.strip().splitlines()[-1])["complete"] is True
    summary = json.loads((out / "summary.json").read_text())
    assert summary["complete"] and summary["chunks_done"] == 2
    config = json.loads((out / "config.json").read_text())
    assert config["record"]["host"]["num_envs"] == 4 if "record" in config else True
    r = CliRunner().invoke(cli, args)  # complete: resumes and does nothing more
    assert r.exit_code == 0, r.output
    # rmjax eval: greedy episodes in a pool of one environment (rmjax.train.host_greedy)
    r = CliRunner().invoke(cli, ["eval", str(out), "--episodes", "2", "--json"])
    assert r.exit_code == 0, r.output
    res = json.loads(r.output)
    assert [e["episode"] for e in res["episodes"]] == [0, 1]
    for e in res["episodes"]:
        assert 1 <= e["steps"] <= 200 and e["end"] in ("goal", "env", "time limit")
        assert e["return"] == pytest.approx(e["reward_per_step"] * e["steps"], rel=1e-5)
        assert set(e["events"]) >= {"coins"}
    from rmjax.cli import main

    for bad, message in ([["--video", str(tmp_path / "x.gif")], "no renderer"],
                         [["--seed", "1"], "out of range"]):
        with pytest.raises(SystemExit) as exc:
            main(["eval", str(out), *bad])
        err = capsys.readouterr().err
        assert exc.value.code == 2 and message in err and len(err.strip().splitlines()) == 1


def test_host_task_errors_are_one_line():
    from rmjax.errors import UserError

    with pytest.raises(UserError, match="one seed per run"):
        make_host_train(corridor_config(seeds=2))
    with pytest.raises(UserError, match="unknown option 'wrokers'"):
        make_host_train(corridor_config(env_options={"wrokers": 2}))


def test_env_show_describes_a_host_task():
    from click.testing import CliRunner

    from rmjax.cli import cli

    r = CliRunner().invoke(cli, ["env", "show", "host-corridor"])
    assert r.exit_code == 0, r.output
    assert "labeller events" in r.output and "coins" in r.output
    assert "no_coin, has_coin" in r.output and "qlearning" in r.output
