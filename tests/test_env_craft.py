"""The craft world (SPEC 2.4): maps, moves, labels, tasks and RM files, the oracle, training."""

from __future__ import annotations

from collections import Counter, deque

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import rmjax.envs
import rmjax.rm as rmlib
from rmjax.envs import craft
from rmjax.envs.craft import DOWN, LEFT, RIGHT, UP, CraftEnv, load_map, make_craft_task
from rmjax.envs.grid_oracle import greedy_steps, grid_oracle, product_mdp
from rmjax.envs.grid import cell_label_fn
from rmjax.envs.product import RMProductEnv
from rmjax.errors import UserError

from conftest import SHARED

TINY_MAP = """\
XXXXXX
XA  aX
X XX X
X b  X
XXXXXX
"""
# Reach a (1, 4), then b (3, 2): +1.
TINY_RM = """0 # initial state
[2] # terminal state
(0,0,'!a',ConstantRewardFunction(0))
(0,1,'a',ConstantRewardFunction(0))
(1,1,'!b',ConstantRewardFunction(0))
(1,2,'b',ConstantRewardFunction(1))
"""
# In the native format: reach b, +1.
TINY_RM_NATIVE = """rm just_b
props b
states wait
initial wait
terminal done
wait -> done : b reward 1
wait -> wait : !b
"""


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    d = tmp_path_factory.mktemp("craft")
    (d / "tiny.txt").write_text(TINY_MAP)
    (d / "a_then_b.txt").write_text(TINY_RM)
    (d / "just_b.rm").write_text(TINY_RM_NATIVE)
    (d / "wood.txt").write_text("0\n[1]\n(0,0,'!a',ConstantRewardFunction(0))\n"
                                "(0,1,'a',ConstantRewardFunction(1))\n")
    return d


def _replay(env: RMProductEnv, actions):
    """Actions through the product env in one scan: per-step reward, done, task, label."""
    def body(state, a):
        nxt = env.step(state, a)
        return nxt, (nxt.reward, nxt.done, nxt.info["task_index"], nxt.info["label"],
                     nxt.info["truncation"])

    _, out = jax.jit(lambda acts: jax.lax.scan(body, env.reset(jax.random.key(0)), acts))(
        jnp.asarray(actions, jnp.int32))
    return [np.asarray(x) for x in out]


# -- maps ---------------------------------------------------------------------------------
def test_builtin_maps_as_spec_says():
    for i in range(11):
        grid = load_map(i)
        assert (grid.height, grid.width, grid.num_cells) == (41, 41, 39 * 39)
        assert grid.start == (20, 20)
        assert grid.prop_names == tuple("abcdefgh")
        counts = Counter(ch for line in grid.lines for ch in line if ch.islower())
        assert counts == {"a": 5, "b": 2, "c": 2, "d": 5, "e": 2, "f": 5, "g": 2, "h": 2}
        shared = SHARED / "data" / "maps" / "craft" / f"map_{i}.txt"
        if shared.is_file():  # the packaged copy is the project's data file
            assert [ln for ln in shared.read_text().splitlines() if ln.strip()] == \
                list(grid.lines)
    assert load_map(None) is load_map(1) and load_map("3") is load_map(3)


def test_moves_walls_and_labels(files):
    grid = load_map(str(files / "tiny.txt"))
    env = CraftEnv(grid)
    assert (env.num_cells, env.observation_size, env.num_actions, env.action_size) == \
        (4 * 3, 12, 4, 1)
    assert grid.prop_names == ("a", "b") and grid.start == (1, 1)
    s = env.reset(jax.random.key(0))
    assert s.obs.dtype == jnp.float32 and float(s.obs.sum()) == 1.0
    step = jax.jit(env.step)
    label = jax.jit(cell_label_fn(grid.label_table()))
    at = lambda st: grid.rowcol_of(int(st.pipeline_state))  # noqa: E731
    assert at(step(s, jnp.int32(UP))) == (1, 1)  # border
    assert at(step(s, jnp.int32(LEFT))) == (1, 1)
    s1 = step(step(step(s, RIGHT), RIGHT), jnp.array([RIGHT], jnp.int32))
    assert at(s1) == (1, 4) and label(s, 1, s1).tolist() == [True, False]  # on a
    assert at(step(s1, RIGHT)) == (1, 4)  # bumping into the border: still on a
    assert label(s1, 1, step(s1, RIGHT)).tolist() == [True, False]
    s2 = step(step(s1, DOWN), DOWN)
    assert at(s2) == (3, 4) and label(s1, 2, s2).tolist() == [False, False]
    s3 = step(step(s2, LEFT), LEFT)
    assert at(s3) == (3, 2) and label(s2, 3, s3).tolist() == [False, True]  # on b
    assert at(step(s3, UP)) == (3, 2)  # X above
    assert at(step(step(s3, LEFT), UP)) == (2, 1)
    assert int(jnp.argmax(s3.obs)) == grid.cell_of(3, 2)


def test_builtin_transitions_and_labels():
    grid = load_map(1)
    table, labels = grid.transition_table(), grid.label_table()
    deltas = {UP: (-1, 0), RIGHT: (0, 1), DOWN: (1, 0), LEFT: (0, -1)}
    for cell in range(grid.num_cells):
        r, c = grid.rowcol_of(cell)
        ch = grid.lines[r][c]
        assert labels[cell].tolist() == [ch == p for p in grid.prop_names]
        for a, (dr, dc) in deltas.items():
            blocked = grid.lines[r + dr][c + dc] == "X"
            assert grid.rowcol_of(int(table[cell, a])) == ((r, c) if blocked else (r + dr, c + dc))


# -- tasks --------------------------------------------------------------------------------
def test_registered_tasks():
    assert {"craft-m1", "craft-single-m1"} <= set(rmjax.envs.names())
    single = rmjax.envs.make_task("craft-single-m1")
    assert single.episode_length == 1000 and single.rm.initial_states.shape == (1,)
    assert single.prop_names == tuple("abcdefgh") and single.env.grid.name == "map_1"
    assert single.rm.num_states == rmlib.compile_rm(rmlib.builtin("craft_t10")).num_states
    rr = rmjax.envs.make_task("craft-m1", map=4)
    assert rr.rm.initial_states.shape == (10,) and rr.env.grid is load_map(4)
    env = rmjax.envs.make("craft-single-m1")
    assert env.env_observation_size == 1521 and env.unwrapped.num_actions == 4


def _bfs_steps(task) -> int:
    """Shortest successful episode, from the RM's reference semantics (no compiled tables)."""
    grid = task.env.grid
    machine = rmlib.builtin("craft_t10")
    table = grid.transition_table()
    start = (grid.start_cell, machine.initial)
    seen, queue = {start}, deque([(start, 0)])
    while queue:
        (cell, u), n = queue.popleft()
        for a in range(4):
            nxt = int(table[cell, a])
            ch = grid.char_at(nxt)
            tr = machine.transition(u, {ch} if ch.islower() else set())
            if tr.target is None:
                continue
            if machine.is_terminal(tr.target):
                if tr.reward.constant > 0:
                    return n + 1
                continue
            if (nxt, tr.target) not in seen:
                seen.add((nxt, tr.target))
                queue.append(((nxt, tr.target), n + 1))
    raise AssertionError("no path")


def test_single_task_oracle_path_completes_task():
    env = rmjax.envs.make("craft-single-m1")
    o = grid_oracle(env.task)
    assert o.optimal_steps == _bfs_steps(env.task) == 55
    assert o.optimal_reward_per_step == pytest.approx(1 / 55)
    assert 0 < o.epsilon_reward_per_step < o.optimal_reward_per_step
    assert grid_oracle(rmjax.envs.make_task("craft-single-m1")) is o  # cached by content
    (path,) = o.optimal_paths
    reward, done, _, _, trunc = _replay(env, path)
    assert reward[-1] == 1.0 and reward[:-1].sum() == 0.0
    assert done[-1] == 1.0 and done[:-1].sum() == 0.0 and not trunc.any()
    mdp = product_mdp(env.task)
    assert greedy_steps(mdp, o.policy, int(mdp.initial_states[0])) == (55, 1.0)


def test_round_robin_cycles_the_ten_tasks():
    env = rmjax.envs.make("craft-m1")
    o = grid_oracle(env.task)
    assert o.task_optimal_steps == (30, 11, 24, 22, 37, 53, 46, 33, 61, 55)
    assert o.optimal_reward_per_step == pytest.approx(10 / 372)
    assert o.epsilon_reward_per_step == pytest.approx(np.mean(o.task_epsilon_reward_per_step))
    actions = [a for path in o.optimal_paths for a in path]
    reward, done, task_index, _, _ = _replay(env, actions)
    ends = np.cumsum(o.task_optimal_steps) - 1
    assert np.flatnonzero(done).tolist() == ends.tolist()
    assert np.flatnonzero(reward).tolist() == ends.tolist() and reward.sum() == 10.0
    assert task_index[ends].tolist() == [1, 2, 3, 4, 5, 6, 7, 8, 9, 0]


def test_user_map_and_rm_files(files):
    """RM files the project does not ship, both formats, a round robin, on a user's map."""
    task = rmjax.envs.make_task("craft-m1", map=str(files / "tiny.txt"),
                                rm=[str(files / "a_then_b.txt"), str(files / "just_b.rm")])
    assert task.rm.initial_states.shape == (2,) and "round robin of 2" in task.description
    env = RMProductEnv(task)
    o = grid_oracle(task)
    assert o.task_optimal_steps == (3 + 4, 3)  # a at (1,4) then b at (3,2); b alone
    # Task 1 (a then b: 7 steps), then task 2 (b: 3 steps) from the start again.
    reward, done, task_index, _, _ = _replay(env, [a for p in o.optimal_paths for a in p])
    assert reward.tolist() == [0] * 6 + [1] + [0, 0, 1]
    assert done.tolist() == [0] * 6 + [1] + [0, 0, 1]
    assert task_index[[6, 9]].tolist() == [1, 0]
    single = rmjax.envs.make_task("craft-single-m1", rm=str(files / "just_b.rm"), map=0)
    assert single.rm.initial_states.shape == (1,) and single.env.grid.name == "map_0"
    builtin = rmjax.envs.make_task("craft-single-m1", rm="craft_t3")  # a built-in by name
    assert builtin.rm.props == ("d", "e")


def test_bad_input_is_one_line_user_error(files, tmp_path):
    def err(**options) -> str:
        with pytest.raises(UserError) as exc:
            rmjax.envs.make("craft-m1", **options)
        msg = str(exc.value)
        assert "\n" not in msg
        return msg

    assert "unknown option 'mapp'" in err(mapp=2) and "map, rm" in err(mapp=2)
    missing = str(tmp_path / "nope.txt")
    assert missing in err(rm=missing) and "no such file" in err(rm=missing)
    bad = tmp_path / "bad.txt"
    bad.write_text("0\n[1]\n(0,1,'a'&,ConstantRewardFunction(1))\n")
    assert err(rm=[str(files / "a_then_b.txt"), str(bad)]).startswith(f"{bad}:3:")
    (tmp_path / "z.txt").write_text("0\n[1]\n(0,1,'z',ConstantRewardFunction(1))\n")
    msg = err(rm=str(tmp_path / "z.txt"))
    assert str(tmp_path / "z.txt") in msg and "['z']" in msg
    (tmp_path / "ctl.txt").write_text("0\n[1]\n(0,1,'a',RewardControl())\n")
    assert "reward terms" in err(rm=str(tmp_path / "ctl.txt"))
    assert "rm" in err(rm=[]) and "got 3" in err(rm=3)
    assert "0..10" in err(map=11) and "0..10" in err(map=True)
    assert "no such map file" in err(map=str(tmp_path / "nomap.txt"))
    for text, what in [("XXX\nXAQX\nXXXX\n", "unknown map character 'Q'"),
                       ("XXXX\nX  X\nXXXX\n", "exactly one 'A'"),
                       ("XXXX\nXA X\nXXX\n", "same length"),
                       ("XXXX\nXA  \nXXXX\n", "border")]:
        (tmp_path / "m.txt").write_text(text)
        assert what in err(map=str(tmp_path / "m.txt")), text
    assert "episode_length" in err(episode_length=0) and "gamma_rs" in err(gamma_rs=1.5)
    with pytest.raises(UserError, match="unknown craft task"):
        make_craft_task("craft-m2")


# -- training with the existing tabular Q-learning ---------------------------------------
def test_tabular_qlearning_trains_on_a_craft_task(files):
    """A short CRM run through the training loop on a small user map and RM (the 1521-cell
    built-in maps need far more than a test's steps: optimistic Q-learning explores them all).
    Both normalisations come from the task's exact oracle."""
    from rmjax.train.config import merge, resolve_config
    from rmjax.train.defaults import task_defaults
    from rmjax.train.run import train

    env, options = "craft-single-m1", {"map": str(files / "tiny.txt"),
                                       "rm": str(files / "a_then_b.txt")}
    cfg = resolve_config(merge(task_defaults(env), {
        "env": env, "algo": "crm", "seeds": 1, "steps": 3000, "eval_points": 3,
        "env_options": options}))
    result = train(cfg)
    assert result.summary["complete"]
    oracle = grid_oracle(rmjax.envs.make_task(env, **options))
    assert oracle.optimal_steps == 7
    last = result.rows[-1]
    assert last["normalized_eval_reward_per_step"] == pytest.approx(
        last["eval_reward_per_step"] / oracle.optimal_reward_per_step)
    assert last["normalized_reward_per_step"] == pytest.approx(
        last["reward_per_step"] / oracle.epsilon_reward_per_step)
    assert last["normalized_eval_reward_per_step"] == pytest.approx(1.0)  # greedy optimum
    # The epsilon-greedy training curve reaches the epsilon-greedy optimum (normalisation b).
    assert last["normalized_reward_per_step"] == pytest.approx(1.0, abs=0.15)
