"""ViZDoom scenarios as host environments, with labelling from game variables.

Needs the ``doom`` extra (``make venv-doom``); ``vizdoom`` is imported only when a game starts,
so the tasks can be listed and their RMs compiled without it. :class:`DoomEnv` plays one of
the wheel's scenarios (:data:`SCENARIOS`: basic, defend_the_center, health_gathering,
deathmatch, my_way_home) with seed 001's preprocessing (grey 80 x 60 frames, 4-tic action
repeat, 4 stacked frames, optional game variables) behind Gymnasium's ``reset``/``step``.
:class:`DoomLabeller` turns the game variables before and after a step into propositions,
reward features and events; :class:`WayhomeLabeller` adds my_way_home's rooms and its vest.
The pool that runs them is :mod:`rmjax.hostenv.pool`, their tasks :mod:`rmjax.hostenv.tasks`.
The preprocessing, every proposition, feature and event: docs/host_envs.md, "ViZDoom" and
"Module notes: doom".
"""

from __future__ import annotations

import math
import os
import shutil
import tempfile

import numpy as np

# name -> (cfg file, buttons (None: the cfg's), actions as tuples of button indices)
SCENARIOS: dict[str, dict] = {
    "basic": {"cfg": "basic.cfg", "buttons": None, "actions": ((0,), (1,), (2,))},
    "defend_the_center": {"cfg": "defend_the_center.cfg", "buttons": None,
                          "actions": ((0,), (1,), (2,))},
    "health_gathering": {"cfg": "health_gathering.cfg", "buttons": None,
                         "actions": ((0,), (1,), (2,))},
    "my_way_home": {"cfg": "my_way_home.cfg",
                    "buttons": ("TURN_LEFT", "TURN_RIGHT", "MOVE_FORWARD"),
                    "actions": ((0,), (1,), (2,))},
    "deathmatch": {
        "cfg": "deathmatch.cfg",
        "buttons": ("ATTACK", "MOVE_FORWARD", "MOVE_BACKWARD", "TURN_LEFT", "TURN_RIGHT",
                    "MOVE_LEFT", "MOVE_RIGHT", "SELECT_NEXT_WEAPON"),
        # fire, forward, back, turn l/r, strafe l/r, forward+turn l/r, fire+forward,
        # next weapon
        "actions": ((0,), (1,), (2,), (3,), (4,), (5,), (6,), (1, 3), (1, 4), (0, 1), (7,)),
    },
}
SCENARIO_TIMEOUTS = {"basic": 300, "defend_the_center": 2100, "health_gathering": 2100,
                     "deathmatch": 4200, "my_way_home": 2100}  # the cfg files' episode_timeout
SCENARIO_START_TICS = {"basic": 14, "defend_the_center": 10, "health_gathering": 1,
                       "deathmatch": 1, "my_way_home": 10}

# Game variables read after every step (info["vars"], in this order).
VARIABLES = ("HEALTH", "KILLCOUNT", "DAMAGE_TAKEN", "ITEMCOUNT", "POSITION_X", "POSITION_Y",
             "DEATHCOUNT", "FRAGCOUNT", "DEAD", "SELECTED_WEAPON_AMMO",
             *(f"AMMO{i}" for i in range(10)), "ARMOR")
_V = {name: i for i, name in enumerate(VARIABLES)}
# Short names usable in ``obs_variables`` -> how to read them from info["vars"].
OBS_VARIABLES = ("health", "ammo", "weapon_ammo", "kills", "items")


def _ammo(v: np.ndarray) -> float:
    return float(sum(v[_V[f"AMMO{i}"]] for i in range(10)))


def obs_variable(v: np.ndarray, name: str) -> float:
    if name == "health":
        return float(v[_V["HEALTH"]])
    if name == "ammo":
        return _ammo(v)
    if name == "weapon_ammo":
        return float(v[_V["SELECTED_WEAPON_AMMO"]])
    if name == "kills":
        return float(v[_V["KILLCOUNT"]])
    if name == "items":
        return float(v[_V["ITEMCOUNT"]])
    raise ValueError(f"unknown game variable {name!r} (valid: {', '.join(OBS_VARIABLES)})")


class DoomEnv:
    """One ViZDoom game of ``scenario`` as a host environment (see the module doc)."""

    def __init__(self, scenario: str = "basic", *, frame_skip: int = 4, width: int = 80,
                 height: int = 60, stack: int = 4, obs_variables: tuple[str, ...] = (),
                 episode_timeout: int | None = None, doom_skill: int | None = None):
        if scenario not in SCENARIOS:
            raise ValueError(f"unknown ViZDoom scenario {scenario!r} (valid: "
                             f"{', '.join(SCENARIOS)})")
        for name in obs_variables:
            if name not in OBS_VARIABLES:
                raise ValueError(f"unknown game variable {name!r} (valid: "
                                 f"{', '.join(OBS_VARIABLES)})")
        self.scenario, self.frame_skip, self.stack = scenario, int(frame_skip), int(stack)
        self.width, self.height = int(width), int(height)
        self.obs_variables = tuple(obs_variables)
        self.episode_timeout = int(episode_timeout or SCENARIO_TIMEOUTS[scenario])
        self.doom_skill = doom_skill
        self.actions = SCENARIOS[scenario]["actions"]
        self.num_actions = len(self.actions)
        self.frame_shape = (self.height, self.width, self.stack)
        self.obs_shape = (math.prod(self.frame_shape) + len(self.obs_variables),)
        self._game = None
        self._tmp = None
        self._frames = np.zeros(self.frame_shape, np.uint8)
        self._tics = 0

    # -- the engine ------------------------------------------------------------------------
    def _start(self):
        import vizdoom as vzd

        spec = SCENARIOS[self.scenario]
        game = vzd.DoomGame()
        game.load_config(os.path.join(vzd.scenarios_path, spec["cfg"]))
        self._tmp = tempfile.mkdtemp(prefix="rmjax-vizdoom-")
        game.set_doom_config_path(os.path.join(self._tmp, "_vizdoom.ini"))  # not in the cwd
        game.set_window_visible(False)
        game.set_sound_enabled(False)
        game.set_mode(vzd.Mode.PLAYER)
        game.set_screen_resolution(vzd.ScreenResolution.RES_160X120)
        game.set_screen_format(vzd.ScreenFormat.GRAY8)
        game.set_render_hud(False)
        game.set_episode_timeout(self.episode_timeout)
        if self.doom_skill is not None:
            game.set_doom_skill(int(self.doom_skill))
        if spec["buttons"] is not None:
            game.set_available_buttons([getattr(vzd.Button, b) for b in spec["buttons"]])
        game.set_available_game_variables([getattr(vzd.GameVariable, v) for v in VARIABLES])
        game.init()
        self._vars_enum = [getattr(vzd.GameVariable, v) for v in VARIABLES]
        n_buttons = len(game.get_available_buttons())
        self._buttons = []
        for combo in self.actions:
            b = [0.0] * n_buttons
            for i in combo:
                b[i] = 1.0
            self._buttons.append(b)
        self._start_tics = game.get_episode_start_time()
        self._game = game

    def _vars(self, state=None) -> np.ndarray:
        if state is not None:  # the state carries them (one copy instead of 20 calls)
            return np.asarray(state.game_variables, np.float64)
        g = self._game
        return np.array([g.get_game_variable(v) for v in self._vars_enum], np.float64)

    def _frame(self, state) -> np.ndarray | None:
        if state is None:
            return None
        screen = state.screen_buffer  # uint8 [120, 160]
        h, w = screen.shape
        if (h, w) == (2 * self.height, 2 * self.width):
            s = screen.reshape(self.height, 2, self.width, 2).astype(np.uint16).sum((1, 3))
            return ((s + 2) >> 2).astype(np.uint8)
        rows = (np.arange(self.height) * h) // self.height
        cols = (np.arange(self.width) * w) // self.width
        return screen[rows][:, cols]

    def _obs(self, v: np.ndarray) -> np.ndarray:
        frames = self._frames.reshape(-1)
        if not self.obs_variables:
            return frames.copy()
        extra = np.array([np.clip(obs_variable(v, n), 0, 255) for n in self.obs_variables],
                         np.uint8)
        return np.concatenate([frames, extra])

    def _info(self, v: np.ndarray) -> dict:
        return {"vars": v, "tics": self._tics}

    # -- Gymnasium API ---------------------------------------------------------------------
    def reset(self, seed: int | None = None):
        if self._game is None:
            self._start()
        if seed is not None:
            self._game.set_seed(int(seed) & 0x7FFFFFFF)
        self._game.new_episode()
        self._tics = self._start_tics
        state = self._game.get_state()
        self._frames[...] = self._frame(state)[..., None]
        v = self._vars(state)
        return self._obs(v), self._info(v)

    def step(self, action):
        game = self._game
        reward = float(game.make_action(self._buttons[int(action)], self.frame_skip))
        self._tics += self.frame_skip
        finished = game.is_episode_finished()
        state = None if finished else game.get_state()
        frame = self._frame(state)
        if frame is not None:
            self._frames[..., :-1] = self._frames[..., 1:]
            self._frames[..., -1] = frame
        v = self._vars(state)
        dead = bool(game.is_player_dead())
        timed_out = finished and not dead and self._tics >= self.episode_timeout
        terminated = finished and not timed_out
        return self._obs(v), reward, terminated, bool(timed_out), self._info(v)

    def close(self) -> None:
        if self._game is not None:
            self._game.close()
            self._game = None
        if self._tmp is not None:
            shutil.rmtree(self._tmp, ignore_errors=True)
            self._tmp = None


class DoomLabeller:
    """Props, features and events of a ViZDoom step from its game variables (module doc)."""

    prop_names = ("hurt", "kill", "picked_health", "picked_ammo", "picked_item", "low_health",
                  "low_ammo", "shoot", "dead", "moved")
    feature_names = ("game_reward", "kills", "health_gain", "damage")
    event_names = ("kills", "deaths", "suicides", "frags", "items", "damage_taken", "shots",
                   "game_reward", "health_pickups")

    def __init__(self, low_health: float = 40.0, low_ammo: float = 5.0, move_eps: float = 1.0):
        self.low_health, self.low_ammo, self.move_eps = low_health, low_ammo, move_eps

    def __call__(self, before: dict, action, reward: float, after: dict):
        b, a = before["vars"], after["vars"]
        d = a - b
        health, dead = a[_V["HEALTH"]], a[_V["DEAD"]] > 0
        d_ammo = _ammo(a) - _ammo(b)
        kills = max(d[_V["KILLCOUNT"]], 0.0)
        moved = math.hypot(d[_V["POSITION_X"]], d[_V["POSITION_Y"]]) > self.move_eps
        hurt = d[_V["HEALTH"]] < 0 or d[_V["DAMAGE_TAKEN"]] > 0
        picked_health = d[_V["HEALTH"]] > 0 and not dead
        props = np.array([
            hurt, kills > 0, picked_health, d_ammo > 0,
            d[_V["ITEMCOUNT"]] > 0, health < self.low_health and not dead,
            a[_V["SELECTED_WEAPON_AMMO"]] < self.low_ammo, d_ammo < 0, dead, moved], bool)
        features = np.array([reward, kills, max(d[_V["HEALTH"]], 0.0),
                             max(-d[_V["HEALTH"]], 0.0)], np.float32)
        deaths = float(dead and b[_V["DEAD"]] <= 0)
        suicides = max(-d[_V["FRAGCOUNT"]], 0.0)
        events = np.array([kills, deaths, suicides, kills - suicides,
                           max(d[_V["ITEMCOUNT"]], 0.0), max(d[_V["DAMAGE_TAKEN"]], 0.0),
                           float(d_ammo < 0), reward,
                           float(picked_health and b[_V["DEAD"]] <= 0)], np.float32)
        return props, features, events


# my_way_home's rooms: name -> (x0, x1, y0, y1), the bounding boxes of the map's room sectors
# in map units (read with ``DoomGame.set_sectors_info_enabled``; docs/host_envs.md has the
# sketch). Half-open (x0 <= x < x1) so rooms that share a wall never both fire. The vest
# (the green armour) lies in room_j at (1040, -352); the only way in is room_h -> room_i.
WAYHOME_ROOMS: dict[str, tuple[float, float, float, float]] = {
    "room_a": (160.0, 320.0, -256.0, -96.0),
    "room_b": (384.0, 544.0, -256.0, -96.0),
    "room_c": (384.0, 544.0, -32.0, 128.0),
    "room_d": (384.0, 544.0, -544.0, -384.0),
    "room_e": (432.0, 576.0, -704.0, -544.0),
    "room_f": (608.0, 768.0, -256.0, -96.0),
    "room_g": (608.0, 768.0, -32.0, 128.0),
    "room_h": (960.0, 1120.0, -32.0, 128.0),
    "room_i": (960.0, 1120.0, -256.0, -96.0),
    "room_j": (992.0, 1088.0, -416.0, -256.0),
}


def wayhome_room(x: float, y: float) -> str | None:
    """The my_way_home room holding the point (x, y), or None (a corridor)."""
    for name, (x0, x1, y0, y1) in WAYHOME_ROOMS.items():
        if x0 <= x < x1 and y0 <= y < y1:
            return name
    return None


class WayhomeLabeller(DoomLabeller):
    """:class:`DoomLabeller` and my_way_home's rooms and vest (module doc)."""

    prop_names = (*DoomLabeller.prop_names, "picked_armor", *WAYHOME_ROOMS)
    event_names = (*DoomLabeller.event_names, "vests")

    def __call__(self, before: dict, action, reward: float, after: dict):
        props, features, events = super().__call__(before, action, reward, after)
        a = after["vars"]
        armor = a[_V["ARMOR"]] > before["vars"][_V["ARMOR"]]
        room = wayhome_room(a[_V["POSITION_X"]], a[_V["POSITION_Y"]])
        rooms = np.array([name == room for name in WAYHOME_ROOMS], bool)
        return (np.concatenate([props, [armor], rooms]), features,
                np.concatenate([events, np.array([armor], np.float32)]))
