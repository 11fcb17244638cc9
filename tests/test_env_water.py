"""The water world (SPEC 2.4): maps, the dynamics against a plain-Python reference, the label
lag, tasks and RM files through the product wrapper, bad input."""

from __future__ import annotations

import json
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import rmjax.envs
import rmjax.rm as rmlib
from rmjax.envs import water
from rmjax.envs.product import RMProductEnv
from rmjax.envs.water import DOWN, LEFT, NONE, RIGHT, UP, WaterEnv, load_map
from rmjax.errors import UserError

from conftest import SHARED


# -- an independent reference: SPEC 2.4 in plain Python floats -----------------------------
class Reference:
    """The water world step by step, in float64 Python, written from SPEC 2.4 alone."""

    MOVES = {0: (0, 0), 1: (0, 1), 2: (1, 0), 3: (0, -1), 4: (-1, 0)}  # none up right down left

    def __init__(self, agent: dict, balls: list[dict]):
        self.agent = [*map(float, agent["pos"]), *map(float, agent["vel"])]  # x y vx vy
        self.balls = [[*map(float, b["pos"]), *map(float, b["vel"])] for b in balls]
        self.colors = [b["color"] for b in balls]
        self.touching_before = self.touching()  # contacts at reset never count
        self.agent_bounces = 0

    def touching(self) -> set[int]:
        ax, ay = self.agent[0], self.agent[1]
        return {i for i, b in enumerate(self.balls) if math.hypot(b[0] - ax, b[1] - ay) <= 30}

    @staticmethod
    def move(body: list[float]) -> bool:
        body[0] += 0.1 * body[2]
        body[1] += 0.1 * body[3]
        bounced = False
        for k in (0, 1):
            if body[k] - 15 < 0 or body[k] + 15 > 400:
                body[k] = 15.0 if body[k] - 15 < 0 else 385.0
                body[k + 2] = -body[k + 2]
                bounced = True
        return bounced

    def step(self, action: int) -> str:
        now = self.touching()
        label = "".join(sorted({self.colors[i] for i in now - self.touching_before}))
        self.touching_before = now
        dx, dy = self.MOVES[action]
        self.agent[2] = min(90.0, max(-90.0, self.agent[2] + 30 * dx))
        self.agent[3] = min(90.0, max(-90.0, self.agent[3] + 30 * dy))
        self.agent_bounces += self.move(self.agent)
        for b in self.balls:
            self.move(b)
        return label

    def obs(self) -> list[float]:
        ax, ay, avx, avy = self.agent
        out = [ax / 400, ay / 400, avx / 90, avy / 90]
        for bx, by, bvx, bvy in self.balls:
            out += [(bx - ax) / 400, (by - ay) / 400, (bvx - avx) / 120, (bvy - avy) / 120]
        return out

    def chase_action(self, t: int) -> int:
        """A policy that keeps meeting balls: head for the nearest untouched ball."""
        if t % 9 == 8:
            return NONE
        ax, ay = self.agent[0], self.agent[1]
        near = [b for i, b in enumerate(self.balls) if i not in self.touching()]
        bx, by = min(((b[0], b[1]) for b in near),
                     key=lambda p: math.hypot(p[0] - ax, p[1] - ay))
        if abs(bx - ax) > abs(by - ay):
            return RIGHT if bx > ax else LEFT
        return UP if by > ay else DOWN


def _map_json(index: int):
    return json.loads((water.task_options.ASSETS / "water" / f"world_{index}.json").read_text())


def _reference_run(agent, balls, steps: int, actions=None):
    ref = Reference(agent, balls)
    obs0 = ref.obs()
    acts, labels, obs = [], [], []
    for t in range(steps):
        a = ref.chase_action(t) if actions is None else actions[t]
        labels.append(ref.step(a))
        acts.append(a)
        obs.append(ref.obs())
    return ref, obs0, acts, labels, np.array(obs)


def _run_env(env: WaterEnv, actions):
    def body(state, a):
        nxt = env.step(state, a)
        return nxt, (nxt.obs, env.event_colors(nxt.pipeline_state.events))

    s0 = env.reset(jax.random.key(0))
    _, (obs, labels) = jax.jit(lambda acts: jax.lax.scan(body, s0, acts))(
        jnp.asarray(actions, jnp.int32))
    names = env.world.prop_names
    labels = ["".join(p for p, on in zip(names, row) if on) for row in np.asarray(labels)]
    return np.asarray(s0.obs), np.asarray(obs), labels


# -- maps ---------------------------------------------------------------------------------
def test_builtin_maps_as_spec_says():
    for i in range(11):
        agent, balls = _map_json(i)
        world = load_map(i)
        assert world.colors == "aabbccddeeff" and world.prop_names == tuple("abcdef")
        assert world.agent_vel == (0.0, 0.0) and world.observation_size == 52
        assert (agent["radius"], agent["vel_delta"], agent["vel_max"]) == \
            (water.RADIUS, water.VEL_DELTA, water.VEL_MAX)
        assert {b["radius"] for b in balls} == {water.RADIUS}
        for vx, vy in world.ball_vel:
            assert math.hypot(vx, vy) == pytest.approx(water.BALL_SPEED)
        shared = SHARED / "data" / "maps" / "water" / f"world_{i}.json"
        if shared.is_file():  # the packaged copy is the project's data file
            assert json.loads(shared.read_text()) == [agent, balls]
    assert load_map(None) is load_map(1)


def test_env_conventions():
    env = WaterEnv(load_map(1))
    assert (env.observation_size, env.num_actions, env.action_size) == (52, 5, 1)
    assert env.discrete_actions
    s = env.reset(jax.random.key(3))
    assert s.obs.shape == (52,) and s.obs.dtype == jnp.float32
    s1 = jax.jit(env.step)(s, jnp.array([UP], jnp.int32))  # shape-[1] action
    assert float(s1.obs[3]) == pytest.approx(30 / 90) and float(s1.obs[2]) == 0.0


# -- dynamics against the reference -------------------------------------------------------
@pytest.fixture(scope="module")
def map1_run():
    agent, balls = _map_json(1)
    ref, obs0, actions, labels, obs = _reference_run(agent, balls, 300)
    env_obs0, env_obs, env_labels = _run_env(WaterEnv(load_map(1)), actions)
    return ref, obs0, actions, labels, obs, env_obs0, env_obs, env_labels


def test_dynamics_match_the_reference(map1_run):
    ref, obs0, actions, labels, obs, env_obs0, env_obs, env_labels = map1_run
    # The trajectory is a real test: several contacts and wall bounces of the agent.
    assert sum(1 for lab in labels if lab) >= 5 and ref.agent_bounces >= 2
    assert len(set(actions)) == 5
    np.testing.assert_allclose(env_obs0, obs0, atol=1e-6)
    np.testing.assert_allclose(env_obs, obs, atol=2e-5)
    assert env_labels == labels
    assert labels[0] == ""  # the first step of an episode is never labelled


def test_contacts_at_reset_simultaneous_events_and_clipping(tmp_path):
    """A user map: the agent starts touching a, then runs into b and c at once; velocity
    clipping at 90 and a wall bounce of the agent."""
    agent = {"pos": [100.0, 100.0], "vel": [0.0, 0.0]}
    balls = [{"pos": [120.0, 100.0], "vel": [0.0, 0.0], "color": "a"},
             {"pos": [200.0, 110.0], "vel": [-5.0, 0.0], "color": "b"},
             {"pos": [200.0, 90.0], "vel": [-5.0, 0.0], "color": "c"},
             {"pos": [380.0, 380.0], "vel": [3.0, 4.0], "color": "a"}]
    path = tmp_path / "w.json"
    path.write_text(json.dumps([agent, balls]))
    actions = [RIGHT] * 40 + [UP] * 10 + [NONE] * 40
    ref, obs0, _, labels, obs = _reference_run(agent, balls, len(actions), actions)
    env_obs0, env_obs, env_labels = _run_env(WaterEnv(load_map(str(path))), actions)
    np.testing.assert_allclose(env_obs0, obs0, atol=1e-6)
    np.testing.assert_allclose(env_obs, obs, atol=2e-5)
    assert env_labels == labels
    assert "a" not in labels[:3] and "bc" in labels and ref.agent_bounces >= 1
    assert max(abs(o[2]) for o in obs) == 1.0  # |vx| clipped at 90


def test_label_lags_one_step(tmp_path):
    """Touching is reached by step 6's move; the label says so at step 7 (SPEC 2.4)."""
    agent = {"pos": [100.0, 200.0], "vel": [0.0, 0.0]}
    balls = [{"pos": [170.0, 200.0], "vel": [0.0, 0.0], "color": "c"}]
    path = tmp_path / "lag.json"
    path.write_text(json.dumps([agent, balls]))
    env = WaterEnv(load_map(str(path)))
    _, obs, labels = _run_env(env, [RIGHT] * 8)
    gap = 400 * obs[:, 4]  # ball x minus agent x after each step: 67 61 52 43 34 25 ...
    np.testing.assert_allclose(gap[:6], [67, 61, 52, 43, 34, 25], atol=1e-4)
    assert labels == ["", "", "", "", "", "", "c", ""]


# -- tasks through the product wrapper ----------------------------------------------------
def _replay(env: RMProductEnv, actions):
    def body(state, a):
        nxt = env.step(state, a)
        return nxt, (nxt.reward, nxt.done, nxt.info["task_index"], nxt.info["truncation"],
                     nxt.info["transition"]["label"], nxt.obs)

    s0 = env.reset(jax.random.key(0))
    _, out = jax.jit(lambda acts: jax.lax.scan(body, s0, acts))(jnp.asarray(actions, jnp.int32))
    return s0, [np.asarray(x) for x in out]


def _reference_rewards(machine, labels):
    """RM reference semantics on a label sequence, until the episode ends."""
    u, rewards = machine.initial, []
    for lab in labels:
        tr = machine.transition(u, set(lab))
        rewards.append(tr.reward.constant)
        if tr.target is None or machine.is_terminal(tr.target):
            return rewards, True
        u = tr.target
    return rewards, False


def test_registered_tasks_and_t10(map1_run):
    assert {"water-m1", "water-single-m1"} <= set(rmjax.envs.names())
    _, _, actions, labels, _, _, _, _ = map1_run
    env = rmjax.envs.make("water-single-m1")
    assert env.task.episode_length == 600 and env.env_observation_size == 52
    assert env.observation_size == 52 + env.num_rm_states and env.unwrapped.num_actions == 5
    _, (reward, done, _, _, label, _) = _replay(env, actions)
    want, ended = _reference_rewards(rmlib.builtin("water_t10"), labels)
    n = len(want)
    assert ended and done[n - 1] == 1.0 and done[: n - 1].sum() == 0.0
    assert reward[:n].tolist() == want
    props = env.rm.props
    assert ["".join(p for i, p in enumerate(props) if lab >> i & 1) for lab in label[:n]] == \
        labels[:n]
    rr = rmjax.envs.make_task("water-m1", map=5)
    assert rr.rm.initial_states.shape == (10,) and rr.env.world is load_map(5)


def test_user_rm_files_round_robin_and_time_limit(tmp_path, map1_run):
    """RM files the project does not ship (both formats) in a round robin, on map 1."""
    _, _, actions, labels, _, _, _, _ = map1_run
    never = tmp_path / "never.txt"  # never ends: only the time limit does
    never.write_text("0\n[]\n(0,0,'True',ConstantRewardFunction(0))\n")
    first = tmp_path / "first_contact.rm"  # the first contact with any ball pays 1
    first.write_text("rm first\nprops a b c d e f\nstates s\ninitial s\nterminal done\n"
                     "s -> done : a | b | c | d | e | f reward 1\n"
                     "s -> s : !a & !b & !c & !d & !e & !f\n")
    env = rmjax.envs.make("water-m1", rm=[str(never), str(first)], episode_length=20)
    # Episode 1 (never): truncated at 20 steps; episode 2 (first contact) starts at step 20
    # from the map's state: replaying the same actions gives the reference's labels again.
    s0, (reward, done, task_index, trunc, _, obs) = _replay(env, actions[:20] + actions[:40])
    assert done[19] == 1.0 and trunc[19] == 1.0 and reward[:20].sum() == 0.0
    assert task_index[19] == 1 and task_index[18] == 0
    np.testing.assert_array_equal(obs[19][:52], s0.obs[:52])  # auto-reset to the map's state
    hit = next(t for t, lab in enumerate(labels) if lab)
    assert hit < 40  # (so the second episode ends inside the 60 steps)
    assert reward[20 + hit] == 1.0 and done[20 + hit] == 1.0 and trunc[20 + hit] == 0.0
    assert reward[20:20 + hit].sum() == 0.0 and task_index[20 + hit] == 0


def test_bad_input_is_one_line_user_error(tmp_path):
    def err(**options) -> str:
        with pytest.raises(UserError) as exc:
            rmjax.envs.make("water-single-m1", **options)
        msg = str(exc.value)
        assert "\n" not in msg
        return msg

    assert "unknown option 'rms'" in err(rms="x") and "valid options" in err(rms="x")
    missing = str(tmp_path / "nope.rm")
    assert missing in err(rm=missing) and "no such file" in err(rm=missing)
    bad = tmp_path / "bad.rm"
    bad.write_text("rm x\nprops a\nstates s\ninitial s\nterminal t\ns -> t : a & reward 1\n")
    assert err(rm=str(bad)).startswith(f"{bad}:")
    (tmp_path / "g.txt").write_text("0\n[1]\n(0,1,'g',ConstantRewardFunction(1))\n")
    assert "['g']" in err(rm=str(tmp_path / "g.txt"))
    assert "0..10" in err(map=-1)
    for text, what in [("{", "not valid JSON"), ("[1, 2]", "expected a water map"),
                       ('[{"pos": [1, 2], "vel": [0, 0]}, [{"pos": [1], "vel": [0, 0], '
                        '"color": "a"}]]', "ball 0: pos"),
                       ('[{"pos": [1, 2], "vel": [0, 0]}, [{"pos": [1, 1], "vel": [0, 0], '
                        '"color": "A"}]]', "color")]:
        (tmp_path / "m.json").write_text(text)
        msg = err(map=str(tmp_path / "m.json"))
        assert what in msg and str(tmp_path / "m.json") in msg, text
