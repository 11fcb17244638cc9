"""`rmjax export RUN_DIR -o OUT`: the actor alone, loaded by numpy (rmjax/export_loader.py),
acts as the JAX learner's greedy policy; errors are one line."""

from __future__ import annotations

import contextlib
import io
import json
import pathlib
import subprocess
import sys

import numpy as np
import pytest

from rmjax.cli import main
from rmjax.train.runner import run_to_dir
from rmjax.train.config import merge, resolve_config
from rmjax.train.defaults import task_defaults

ROOT = pathlib.Path(__file__).resolve().parents[1]
SLIDER = f"{ROOT / 'tests' / 'data' / 'slider_task.py'}:make_task"
LINE = f"{ROOT / 'examples' / 'line_task.py'}:make_task"

# Tiny off-policy runs: a few hundred steps, small networks (compiles in seconds).
TINY = {"seeds": 1, "eval_points": 1, "eval_episodes": 0, "replay_capacity": 400}
RUNS = {
    # DDPG as on the cheetah: adaptive parameter noise, no normaliser, raw inputs clipped
    # (at 0.5 here, so that the clip acts on the slider's observations; TD3 and SAC, in the
    # slow tier, export a normaliser).
    "ddpg": (SLIDER, {"steps": 400, "steps_per_iteration": 20, "updates_per_iteration": 4,
                      "ddpg": {"hidden": [16, 16], "batch_size": 8, "normalize_obs": False,
                               "obs_clip": 0.5}}),
    "td3": (SLIDER, {"steps": 400, "steps_per_iteration": 20, "updates_per_iteration": 4,
                     "td3": {"hidden": [16], "batch_size": 8, "normalize_obs": True,
                             "layer_norm": True, "activation": "tanh"}}),
    "sac": (SLIDER, {"steps": 400, "steps_per_iteration": 20, "updates_per_iteration": 4,
                     "sac": {"hidden": [16, 8], "batch_size": 8, "normalize_obs": True,
                             "activation": "elu"}}),
    "dqn": (LINE, {"steps": 400, "algo": "crm",
                   "dqn": {"hidden": [16], "head_hidden": [8], "dueling": True,
                           "layer_norm": True, "batch_size": 8, "learning_starts": 50,
                           "lr": 1e-3}}),
    "qlearning": (LINE, {"steps": 2000, "algo": "crm"}),
    # PPO with its observation normaliser, continuous (the slider) and discrete (the line).
    "ppo": (SLIDER, {"steps": 400, "algo": "cpb", "num_envs": 2, "steps_per_iteration": 20,
                     "ppo": {"hidden": [16, 8], "minibatches": 2, "epochs": 2}}),
    "ppo-discrete": (LINE, {"steps": 400, "algo": "cpb", "num_envs": 2, "steps_per_iteration": 20,
                            "ppo": {"hidden": [16], "minibatches": 2, "epochs": 2,
                                    "activation": "relu", "layer_norm": True}}),
}


def _config(env: str, learner: str, **values):
    return resolve_config(merge(task_defaults(env, learner),
                                {"env": env, "learner": learner, **TINY, **values}))


def _cli(capsys, *args: str) -> tuple[int, str, str]:
    with pytest.raises(SystemExit) as exc:
        main(["export", *args])
    out = capsys.readouterr()
    return exc.value.code, out.out, out.err


def _jax_greedy(policy, obs, u):
    """The learner's own greedy acting (what `rmjax eval` runs), through the driver."""
    import jax
    import jax.numpy as jnp

    act = policy.trainer.learner.act
    return np.asarray(jax.jit(lambda ls, o, s, k: act(ls, o, s, None, k, False)[0])(
        policy.lstate, jnp.asarray(obs, jnp.float32), jnp.asarray(u, jnp.int32),
        jax.random.PRNGKey(3)))


def _inputs(policy, n=200, seed=0):
    """Real observations of a greedy episode, plus random ones with every RM state (and the
    terminal one, U)."""
    from rmjax.train.greedy import greedy_episode

    ep = greedy_episode(policy, key=0)
    U = policy.env.num_rm_states
    D = policy.env.env_observation_size
    rng = np.random.default_rng(seed)
    if hasattr(policy.env.unwrapped, "num_actions"):  # the line task: one-hot cells
        obs = np.eye(D, dtype=np.float32)[rng.integers(0, D, size=n)]
    else:
        x = rng.uniform(-1.2, 1.2, size=n).astype(np.float32)
        obs = np.stack([x, x * x], axis=-1)
    obs = np.concatenate([np.asarray(ep["obs_env"], np.float32), obs])
    u = np.concatenate([np.asarray(ep["rm_state"]), rng.integers(0, U + 1, size=n)])
    return obs, u.astype(np.int32)


_EXPORTS: dict = {}


def _export(learner: str, tmp_path_factory):
    """(learner, policy, run dir, export dir, CLI stdout) of a tiny stored run of ``learner``,
    trained and exported once per test session."""
    from rmjax.train.greedy import load_policy

    if learner not in _EXPORTS:
        env, values = RUNS[learner]
        base = tmp_path_factory.mktemp(learner)
        run_dir = base / "run"
        run_to_dir(_config(env, learner.split("-")[0], **values), run_dir)
        out = base / "actor"
        buf_out, buf_err = io.StringIO(), io.StringIO()
        with contextlib.redirect_stdout(buf_out), contextlib.redirect_stderr(buf_err):
            with pytest.raises(SystemExit) as exc:
                main(["export", str(run_dir), "-o", str(out)])
        assert exc.value.code == 0, buf_err.getvalue()
        _EXPORTS[learner] = (learner, load_policy(run_dir, 0), run_dir, out, buf_out.getvalue())
    return _EXPORTS[learner]


# DDPG and Q-learning run by default; the other learners' exports with the slow tests
# (each is a compile of its own).
@pytest.fixture(scope="module", params=[
    name if name in ("ddpg", "qlearning") else pytest.param(name, marks=pytest.mark.slow)
    for name in RUNS])
def exported(request, tmp_path_factory):
    return _export(request.param, tmp_path_factory)


@pytest.fixture(params=["ddpg", "qlearning"])
def one_of_each_kind(request, tmp_path_factory):
    return _export(request.param, tmp_path_factory)


def test_export_writes_the_files_and_checks_itself(exported):
    learner, policy, _, out, stdout = exported
    assert sorted(p.name for p in out.iterdir()) == ["actor.json", "actor.npz", "load_actor.py"]
    spec = json.loads((out / "actor.json").read_text())
    assert spec["format"] == "rmjax-actor" and spec["learner"] == learner.split("-")[0]
    assert spec["observation"]["rm_states"] == policy.env.num_rm_states
    assert spec["rm"]["state_names"][:2] == ["go_right", "go_left"]
    assert "check:" in stdout
    if spec["kind"] == "continuous":
        assert "differ by at most" in stdout
    else:
        assert "on 100% of" in stdout
    if learner == "ddpg":  # unnormalised, its raw inputs clipped at the run's obs_clip
        assert spec["normaliser"] is None and spec["input_clip"] == 0.5
    if learner in ("td3", "sac"):
        assert spec["normaliser"] is not None and "input_clip" not in spec
        assert spec["network"]["output"] == ("tanh-mean" if learner == "sac" else "tanh")
    if learner.startswith("ppo"):
        assert spec["normaliser"] is not None  # PPO's default
        assert spec["network"]["output"] == ("clip" if learner == "ppo" else "logits")
        assert spec["kind"] == ("continuous" if learner == "ppo" else "discrete")
    if learner == "dqn":
        assert spec["network"]["output"] == "dueling-q"
        assert any("layer_norm" in op for op in spec["network"]["heads"]["state_value"])


def test_numpy_actions_equal_the_jax_greedy_actions(exported):
    from rmjax.export_loader import load_actor

    learner, policy, _, out, _ = exported
    numpy_policy = load_actor(out)
    obs, u = _inputs(policy)
    ref = _jax_greedy(policy, obs, u)
    if numpy_policy.kind == "continuous":
        got = numpy_policy(obs, u)
        assert got.shape == ref.shape == (len(obs), 1) and got.dtype == np.float32
        np.testing.assert_allclose(got, ref, atol=2e-5, rtol=1e-5)
        assert np.ptp(got) > 0  # a trained actor, not a constant
    else:
        q = numpy_policy.q_values(obs, u)
        got = numpy_policy(obs, u)
        ref = ref.reshape(-1)
        # JAX breaks ties uniformly at random: where the maximum is unique, the same action;
        # everywhere, the JAX action is maximal under the numpy Q.
        top2 = np.sort(q, axis=-1)[:, -2:]
        unique = top2[:, 1] - top2[:, 0] > 1e-5
        assert unique.any()
        np.testing.assert_array_equal(got[unique], ref[unique])
        np.testing.assert_allclose(np.take_along_axis(q, ref[:, None], -1)[:, 0],
                                   q.max(axis=-1), rtol=1e-5, atol=1e-6)
    if learner == "qlearning":  # the stored table itself
        from rmjax.export import _learner_state

        np.testing.assert_array_equal(numpy_policy.arrays["q"],
                                      np.asarray(_learner_state(policy.lstate).q))


def test_exported_loader_runs_with_numpy_alone(exported, tmp_path):
    """The copied load_actor.py, in a fresh interpreter where jax, flax and rmjax cannot be
    imported."""
    _, policy, _, out, _ = exported
    obs, u = _inputs(policy, n=20)
    np.savez(tmp_path / "inputs.npz", obs=obs, u=u)
    script = (
        "import sys\n"
        "for m in ('jax', 'jaxlib', 'flax', 'optax', 'rmjax', 'brax', 'mujoco'):\n"
        "    sys.modules[m] = None  # any import of them fails\n"
        f"sys.path.insert(0, {str(out)!r})\n"
        "import numpy as np\n"
        "from load_actor import load_actor\n"
        f"p = load_actor({str(out)!r})\n"
        f"d = np.load({str(tmp_path / 'inputs.npz')!r})\n"
        f"np.save({str(tmp_path / 'actions.npy')!r}, p(d['obs'], d['u']))\n"
        "print(p, p.rm_state_names, p.initial_rm_state())\n")
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                          cwd=tmp_path, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert "go_right" in proc.stdout
    from rmjax.export_loader import load_actor

    np.testing.assert_array_equal(np.load(tmp_path / "actions.npy"), load_actor(out)(obs, u))


def test_export_to_one_npz_file(one_of_each_kind, tmp_path, capsys):
    from rmjax.export_loader import load_actor

    learner, policy, run_dir, out, _ = one_of_each_kind
    npz = tmp_path / "x" / "policy.npz"
    code, stdout, err = _cli(capsys, str(run_dir), "-o", str(npz), "--json")
    assert code == 0, err
    res = json.loads(stdout)
    assert [p.name for p in npz.parent.iterdir()] == ["policy.npz"]
    assert res["spec"]["learner"] == learner and res["check"]["inputs"] == 256
    obs, u = _inputs(policy, n=10)
    np.testing.assert_array_equal(load_actor(npz)(obs, u), load_actor(out)(obs, u))


@pytest.mark.parametrize("args, message", [
    (["{missing}", "-o", "{tmp}/a"], "no such run directory"),
    (["{run}", "--seed", "1", "-o", "{tmp}/a"], "out of range"),
    (["{run}", "-o", "{file}"], "not a directory"),
    (["{run}"], "Missing option"),
])
def test_export_errors_are_one_line(tmp_path_factory, tmp_path, capsys, args, message):
    _, _, run_dir, _, _ = _export("qlearning", tmp_path_factory)
    (tmp_path / "f.txt").write_text("x")
    subs = {"missing": str(tmp_path / "nope"), "run": str(run_dir), "tmp": str(tmp_path),
            "file": str(tmp_path / "f.txt")}
    code, _, err = _cli(capsys, *[a.format(**subs) for a in args])
    assert code == 2 and err.startswith("rmjax: error:") and message in err, err
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err


def test_unsupported_learner_is_one_line():
    from rmjax.errors import UserError
    from rmjax.export import actor_spec

    with pytest.raises(UserError, match="not 'hrm'"):
        actor_spec("hrm", None, {}, 4, 1)
    with pytest.raises(UserError, match="not 'ppo2'"):
        actor_spec("ppo2", None, {}, 4, 1)


def test_conv_torso_export_of_a_host_run(tmp_path, capsys):
    """A DQN with the Nature-style conv torso (as on ViZDoom) on the host corridor, its 16
    observation values read as a 2 x 2 x 4 frame stack: exported through the host trainer's
    checkpoint, the numpy convolutions give the JAX network's Q-values."""
    from rmjax.export_loader import load_actor
    from rmjax.train.host_greedy import load_host_policy
    from rmjax.train.runner import run_to_dir

    torso = {"kind": "nature", "frame_shape": [2, 2, 4], "convs": [[3, 2, 1]], "dense": 8}
    cfg = resolve_config(merge(task_defaults("host-corridor", "dqn"), {
        "env": "host-corridor", "learner": "dqn", "algo": "crm", "steps": 400,
        "eval_points": 1, "num_envs": 2, "replay_capacity": 200,
        "env_options": {"workers": 1},
        "dqn": {"hidden": [8], "dueling": True, "torso": torso, "batch_size": 8,
                "learning_starts": 50, "lr": 1e-2}}))
    run_dir = tmp_path / "run"
    run_to_dir(cfg, run_dir, tensorboard=False)
    code, out, err = _cli(capsys, str(run_dir), "-o", str(tmp_path / "actor"), "--json")
    assert code == 0, err
    res = json.loads(out)
    assert res["check"]["greedy_agreement"] == 1.0
    trunk = res["spec"]["network"]["trunk"]
    assert trunk[0]["torso"] == "nature" and trunk[0]["convs"] == [[3, 2, 1]]
    policy = load_host_policy(run_dir, cfg)
    numpy_policy = load_actor(tmp_path / "actor")
    rng = np.random.default_rng(0)
    obs = rng.integers(0, 256, size=(64, 16)).astype(np.float32)
    u = rng.integers(0, 2, size=64).astype(np.int32)
    import jax
    import jax.numpy as jnp

    from rmjax.train.drivers import OffPolicyState

    lstate = policy.lstate
    inner = lstate.learner if isinstance(lstate, OffPolicyState) else lstate
    from rmjax.agents import dqn

    net = dqn.make_network(dqn.DQNConfig.from_options(dict(cfg.dqn)), 3)
    x = jnp.concatenate([jnp.asarray(obs), jax.nn.one_hot(u, 2)], axis=-1)
    q_jax = np.asarray(net.apply(inner.params, x))
    np.testing.assert_allclose(numpy_policy.q_values(obs, u), q_jax, rtol=1e-4, atol=1e-5)
    assert np.ptp(q_jax) > 0
