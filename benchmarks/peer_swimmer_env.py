"""The swimmer circling task written by hand for a peer library: MuJoCo C + a Python RM.

What a Stable-Baselines3 user would write to train on rmjax's ``swimmer-circle`` task: a
Gymnasium environment on native MuJoCo (the ``mujoco`` package) that implements the reward
machine ``rmjax/rm/data/swimmer_circle.rm`` in plain Python. It imports only numpy, mujoco
and (for the ``gymnasium.Env`` base class and the spaces) gymnasium, so it runs in the peer's
own virtual environment, which has no JAX and no rmjax. ``bench_peer.py`` uses it through
``peer_sb3.py``; ``tests/test_benchmarks.py`` checks the RM against rmjax's compiled one.

Mirrors ``rmjax.envs.swimmer`` and the product wrapper ``rmjax.envs.product``:

- Model ``rmjax/envs/assets/swimmer.xml`` with rmjax's solver settings (``opt.iterations = 2``,
  ``opt.ls_iterations = 6``; rmjax's tests find them bit-identical to MuJoCo's defaults on
  this model), frame skip 4, actions clipped to ``[-1, 1]^2``.
- Start: ``qpos0`` + uniform noise in ``[-0.1, 0.1]`` on every ``qpos`` entry, head moved to
  ``(-0.5, 0.5)``, ``qvel`` uniform in ``[-0.1, 0.1]``.
- Observation (14): ``qpos[2:5], qvel[0:5], qpos[0:2]`` (as ``SwimmerEnv.get_obs``), then the
  one-hot of the RM state over its 4 non-terminal states (all zeros at the terminal).
- Labels from the head position after the step: quadrants A (x<0, y>=0), B (x<0, y<0),
  C (x>=0, y<0), D (x>=0, y>=0) and the kill zone ``|head| < 0.25``, which wins.
- RM (states in rmjax's order): ``wait_b`` (initial) -> ``wait_c`` -> ``wait_d`` -> ``wait_a``
  -> ``wait_b``, each on entering its quadrant; +1000 on completing a lap (``wait_a`` -> ``wait_b``),
  the control reward ``-1e-4 * sum(a^2)`` on every other step, -1000 and the end of the episode
  on the kill zone. Episodes are truncated after 1000 steps.
"""

from __future__ import annotations

import pathlib

import mujoco
import numpy as np

try:
    import gymnasium as gym
    from gymnasium import spaces

    _Base = gym.Env
except ImportError:  # the main venv has no gymnasium: the RM logic still imports (tests)
    gym, spaces, _Base = None, None, object

ASSET = pathlib.Path(__file__).resolve().parents[1] / "rmjax" / "envs" / "assets" / "swimmer.xml"
FRAME_SKIP = 4
START_XY = (-0.5, 0.5)
RESET_NOISE_SCALE = 0.1
CTRL_COST_WEIGHT = 1e-4
KILL_RADIUS = 0.25
EPISODE_LENGTH = 1000
SOLVER_ITERATIONS = 2
SOLVER_LS_ITERATIONS = 6

# RM states, numbered as rmjax numbers them (the order of the .rm file's `states` line).
WAIT_B, WAIT_C, WAIT_D, WAIT_A = 0, 1, 2, 3
DEAD = 4  # the terminal
NUM_RM_STATES = 4  # non-terminal: the size of the one-hot
STATE_NAMES = ("wait_b", "wait_c", "wait_d", "wait_a")
QUAD_A, QUAD_B, QUAD_C, QUAD_D = "quad_a", "quad_b", "quad_c", "quad_d"
# wait_X waits for quadrant X; on entering it the RM moves to the next state.
_TARGET = {WAIT_B: QUAD_B, WAIT_C: QUAD_C, WAIT_D: QUAD_D, WAIT_A: QUAD_A}
_NEXT = {WAIT_B: WAIT_C, WAIT_C: WAIT_D, WAIT_D: WAIT_A, WAIT_A: WAIT_B}
LAP_REWARD = 1000.0
KILL_REWARD = -1000.0


def labels(x: float, y: float) -> dict[str, bool]:
    """The propositions of the head position ``(x, y)``."""
    return {"kill_zone": x * x + y * y < KILL_RADIUS ** 2,
            QUAD_A: x < 0 and y >= 0, QUAD_B: x < 0 and y < 0,
            QUAD_C: x >= 0 and y < 0, QUAD_D: x >= 0 and y >= 0}


def rm_step(u: int, props: dict[str, bool], control: float) -> tuple[int, float, bool]:
    """``(next_state, reward, done)`` of the swimmer circling RM from state ``u``."""
    if u == DEAD:
        return DEAD, 0.0, True
    if props["kill_zone"]:
        return DEAD, KILL_REWARD, True
    if props[_TARGET[u]]:
        return _NEXT[u], (LAP_REWARD if u == WAIT_A else control), False
    return u, control, False


def load_model() -> mujoco.MjModel:
    m = mujoco.MjModel.from_xml_path(str(ASSET))
    m.opt.iterations = SOLVER_ITERATIONS
    m.opt.ls_iterations = SOLVER_LS_ITERATIONS
    return m


class SwimmerCircleEnv(_Base):
    """Gymnasium env: native MuJoCo swimmer x the circling RM (see the module docstring)."""

    metadata = {"render_modes": []}

    def __init__(self, episode_length: int = EPISODE_LENGTH):
        self.model = load_model()
        self.data = mujoco.MjData(self.model)
        self.episode_length = int(episode_length)
        self.rm_state = WAIT_B
        self.steps = 0
        self.laps = 0
        self._rng = np.random.default_rng()
        if spaces is not None:
            self.action_space = spaces.Box(-1.0, 1.0, (self.model.nu,), np.float32)
            self.observation_space = spaces.Box(-np.inf, np.inf, (10 + NUM_RM_STATES,),
                                                np.float32)

    def _obs(self) -> np.ndarray:
        q, v = self.data.qpos, self.data.qvel
        one_hot = np.zeros(NUM_RM_STATES)
        if self.rm_state < NUM_RM_STATES:
            one_hot[self.rm_state] = 1.0
        return np.concatenate([q[2:5], v[0:5], q[0:2], one_hot]).astype(np.float32)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        if gym is not None:
            super().reset(seed=seed)
            rng = self.np_random
        else:
            if seed is not None:
                self._rng = np.random.default_rng(seed)
            rng = self._rng
        m, d = self.model, self.data
        mujoco.mj_resetData(m, d)
        s = RESET_NOISE_SCALE
        qpos = m.qpos0 + rng.uniform(-s, s, m.nq)
        qpos[0:2] += START_XY
        d.qpos[:] = qpos
        d.qvel[:] = rng.uniform(-s, s, m.nv)
        self.rm_state, self.steps, self.laps = WAIT_B, 0, 0
        return self._obs(), {}

    def step(self, action):
        a = np.clip(np.asarray(action, dtype=np.float64), -1.0, 1.0)
        self.data.ctrl[:] = a
        mujoco.mj_step(self.model, self.data, nstep=FRAME_SKIP)
        control = -CTRL_COST_WEIGHT * float(np.sum(a * a))
        x, y = float(self.data.qpos[0]), float(self.data.qpos[1])
        u = self.rm_state
        self.rm_state, reward, terminated = rm_step(u, labels(x, y), control)
        self.laps += int(u == WAIT_A and self.rm_state == WAIT_B)
        self.steps += 1
        truncated = self.steps >= self.episode_length and not terminated
        info = {"laps": self.laps, "rm_state": self.rm_state}
        return self._obs(), float(reward), bool(terminated), bool(truncated), info
