"""`rmjax eval RUN_DIR`: greedy episodes of a stored policy, --json, --video GIF and MP4,
errors."""

from __future__ import annotations

import json
import math

import pytest

from golden_runs import CASES

from rmjax.cli import main
from rmjax.train.runner import run_to_dir
from rmjax.train.config import merge, resolve_config
from rmjax.train.defaults import task_defaults


def _config(env: str, **values):
    return resolve_config(merge(task_defaults(env), {"env": env, **values}))


def _eval(capsys, *args: str) -> tuple[int, str, str]:
    with pytest.raises(SystemExit) as exc:
        main(["eval", *args])
    out = capsys.readouterr()
    return exc.value.code, out.out, out.err


@pytest.fixture(scope="module")
def office_run(tmp_path_factory):
    run_dir = tmp_path_factory.mktemp("office_t3")
    # the golden office-t3/crm run (default tier): its programs come from the persistent cache
    run_to_dir(resolve_config(merge(task_defaults("office-t3"), CASES["office-t3/crm"])), run_dir)
    return run_dir


def test_eval_json_episodes(office_run, capsys):
    code, out, err = _eval(capsys, str(office_run), "--episodes", "2", "--json")
    assert code == 0, err
    res = json.loads(out)
    assert res["env"] == "office-t3" and res["seed"] == 0
    assert res["rm"] == "office_t3"  # the task's built-in RM, named in the table and frames
    assert len(res["episodes"]) == 2
    for ep in res["episodes"]:
        assert math.isfinite(ep["return"]) and math.isfinite(ep["reward_per_step"])
        assert 1 <= ep["steps"] <= 1000
        assert ep["end"] in ("goal", "failure", "fall-off", "env", "time limit")
    assert math.isfinite(res["mean"]["return"])


def test_eval_table(office_run, capsys):
    code, out, err = _eval(capsys, str(office_run))
    assert code == 0, err
    assert "reward/step" in out and "mean" in out
    assert "office-t3 (RM office_t3)" in out


def test_eval_video_gif(office_run, tmp_path, capsys):
    from PIL import Image

    gif = tmp_path / "x.gif"
    code, out, err = _eval(capsys, str(office_run), "--video", str(gif), "--max-frames", "12",
                           "--json")
    assert code == 0, err
    res = json.loads(out)
    with Image.open(gif) as im:
        assert 2 <= im.n_frames <= 13
        assert im.n_frames == res["video"]["frames"]
        assert im.size[0] >= 300 and im.size[1] > 250


def mp4_frames(path) -> tuple[int, tuple[int, int], float]:
    """Decode an MP4 with ffmpeg: (frames, (width, height), fps)."""
    import imageio_ffmpeg

    reader = imageio_ffmpeg.read_frames(str(path))
    meta = next(reader)
    w, h = meta["size"]
    n = 0
    for frame in reader:
        assert len(frame) == w * h * 3  # rgb24
        n += 1
    return n, (w, h), float(meta["fps"])


def test_eval_video_mp4(office_run, tmp_path, capsys):
    mp4 = tmp_path / "sub" / "x.mp4"
    code, out, err = _eval(capsys, str(office_run), "--video", str(mp4), "--max-frames", "12",
                           "--fps", "5", "--json")
    assert code == 0, err
    res = json.loads(out)
    n, (w, h), fps = mp4_frames(mp4)
    assert 2 <= n <= 13 and n == res["video"]["frames"]
    assert w % 16 == 0 and h % 16 == 0 and w >= 320 and h > 250  # padded, never rescaled
    assert fps == pytest.approx(5.0)
    assert [p.name for p in mp4.parent.iterdir()] == ["x.mp4"]  # no temporary left behind


def test_eval_mp4_without_ffmpeg_is_one_line(office_run, tmp_path, capsys, monkeypatch):
    import sys

    monkeypatch.setitem(sys.modules, "imageio_ffmpeg", None)  # as if not installed
    code, out, err = _eval(capsys, str(office_run), "--video", str(tmp_path / "x.mp4"))
    assert code == 2 and "imageio-ffmpeg" in err and "Traceback" not in err
    assert len(err.strip().splitlines()) == 1
    assert not (tmp_path / "x.mp4").exists()


@pytest.mark.parametrize("args, message", [
    (["{missing}"], "no such run directory"),
    (["{empty}"], "no config.json"),
    (["{run}", "--seed", "3"], "out of range"),
    (["{run}", "--video", "out.avi"], "unknown video format"),
    (["{run}", "--video", "out"], "unknown video format"),
])
def test_eval_errors(office_run, tmp_path, capsys, args, message):
    empty = tmp_path / "empty"
    empty.mkdir()
    subs = {"missing": str(tmp_path / "nope"), "empty": str(empty), "run": str(office_run)}
    code, out, err = _eval(capsys, *[a.format(**subs) for a in args])
    assert code == 2
    assert err.startswith("rmjax: error:") and message in err
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err


def test_eval_no_checkpoint(office_run, tmp_path, capsys):
    run = tmp_path / "run"
    run.mkdir()
    (run / "config.json").write_text((office_run / "config.json").read_text())
    code, _, err = _eval(capsys, str(run))
    assert code == 2 and "no checkpoint" in err and len(err.strip().splitlines()) == 1


def test_eval_round_robin_covers_every_task(tmp_path, capsys):
    # one chunk, one evaluation point: what is checked is `rmjax eval`'s round robin
    run_to_dir(_config("office", seeds=2, steps=2000, eval_points=1), tmp_path)
    code, out, err = _eval(capsys, str(tmp_path), "--seed", "1", "--episodes", "5", "--json")
    assert code == 0, err
    assert [ep["task"] for ep in json.loads(out)["episodes"]] == [0, 1, 2, 3, 0]


@pytest.mark.slow
def test_eval_swimmer_video(tmp_path):
    """A tiny swimmer run, rendered by `rmjax eval --video` in its own process (MUJOCO_GL
    must be set before mujoco is imported): mujoco.Renderer through EGL where libEGL is
    installed, else the 2-D fallback."""
    import ctypes.util
    import os
    import subprocess
    import sys

    from PIL import Image

    run_dir = tmp_path / "swim"
    run_to_dir(_config("swimmer-circle", seeds=1, steps=2000), run_dir)
    gif = tmp_path / "swim.gif"
    env = {k: v for k, v in os.environ.items() if k != "MUJOCO_GL"}
    proc = subprocess.run([sys.executable, "-m", "rmjax", "eval", str(run_dir), "--video",
                           str(gif), "--max-frames", "8", "--json"], capture_output=True,
                          text=True, env=env, timeout=600)
    assert proc.returncode == 0, proc.stderr[-2000:]
    res = json.loads(proc.stdout)
    assert "laps" in res["episodes"][0]["events"]
    backend = res["video"]["backend"]
    if ctypes.util.find_library("EGL"):
        assert backend == "mujoco.Renderer (egl)", backend
    with Image.open(gif) as im:
        assert 2 <= im.n_frames <= 9
        assert im.size == (480, 396)
    # The same episode as MP4 (the Done-when of issue 13: a watchable swimmer video).
    mp4 = tmp_path / "swim.mp4"
    proc = subprocess.run([sys.executable, "-m", "rmjax", "eval", str(run_dir), "--video",
                           str(mp4), "--max-frames", "8", "--json"], capture_output=True,
                          text=True, env=env, timeout=600)
    assert proc.returncode == 0, proc.stderr[-2000:]
    n, size, _ = mp4_frames(mp4)
    assert n == json.loads(proc.stdout)["video"]["frames"] and 2 <= n <= 9
    assert size == (480, 400)  # 396 padded to the macroblock


def _has_colour(img, rgb) -> bool:
    import numpy as np

    return bool((np.asarray(img.convert("RGB")) == np.asarray(rgb, np.uint8)).all(-1).any())


def test_swimmer_frames_show_the_quadrants_and_the_kill_zone():
    """The swimmer's frames mark its floor (the seed's Figure 3): the kill disc and the axes,
    on the 2-D drawing and as geoms in the MuJoCo scene; the office's frames do not."""
    import mujoco
    import numpy as np

    import rmjax.envs
    from rmjax import render

    env = rmjax.envs.make("swimmer-circle")
    drawer = render.drawer_for(env)
    try:
        drawer.renderer, gl = None, drawer.renderer  # the 2-D drawing, with or without GL
        qpos = np.zeros(env.unwrapped.mj_model.nq)
        qpos[:2] = (0.3, -0.4)
        img = drawer.frame(qpos)
        assert _has_colour(img, render.KILL_FILL) and _has_colour(img, render.KILL_EDGE)
        assert _has_colour(img, render.AXIS_COLOR)
        assert "quadrant C" in drawer.caption(qpos)
        qpos[:2] = (-0.1, 0.1)
        assert "quadrant A, kill zone" in drawer.caption(qpos)
        drawer.renderer = gl
    finally:
        drawer.close()
    # The MuJoCo scene (what mujoco.Renderer draws): a disc of the kill radius at the origin,
    # and the two axes.
    model = env.unwrapped.mj_model
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    scene = mujoco.MjvScene(model, maxgeom=100)
    mujoco.mjv_updateScene(model, data, mujoco.MjvOption(), None, mujoco.MjvCamera(),
                           mujoco.mjtCatBit.mjCAT_ALL, scene)
    n0 = scene.ngeom
    assert render.add_floor_marks(scene, render.swimmer_marks()) == 7 and scene.ngeom == n0 + 7
    disc, ax1, ax2, *letters = [scene.geoms[i] for i in range(n0, n0 + 7)]
    assert disc.type == mujoco.mjtGeom.mjGEOM_CYLINDER
    np.testing.assert_allclose(disc.size[:2], [0.25, 0.25])
    np.testing.assert_allclose(disc.pos[:2], [0, 0])
    assert sorted(int(np.argmax(g.size)) for g in (ax1, ax2)) == [0, 1]  # along x and along y
    assert {g.label: tuple(np.sign(g.pos[:2])) for g in letters} == {
        "A": (-1, 1), "B": (-1, -1), "C": (1, -1), "D": (1, 1)}

    office = rmjax.envs.make("office-t3")
    grid = render.drawer_for(office)
    frame = grid.frame(0)  # the agent in cell 0
    assert not _has_colour(frame, render.KILL_FILL) and not _has_colour(frame, render.KILL_EDGE)


_RENDER_SWIMMER = """
import numpy as np
from rmjax import render
import rmjax.envs
env = rmjax.envs.make("swimmer-circle")
for marks in (render.swimmer_marks(), None):
    d = render._MujocoDrawer(env.unwrapped.mj_model, marks=marks)
    qpos = np.zeros(env.unwrapped.mj_model.nq)
    qpos[:2] = (0.5, 0.5)
    a = np.asarray(d.frame(qpos).convert("RGB")).astype(int)
    print(d.backend, int(((a[..., 0] > 2 * a[..., 1]) & (a[..., 0] > 2 * a[..., 2])).sum()))
    d.close()
"""


@pytest.mark.slow
def test_swimmer_render_shows_the_kill_zone_through_egl():
    """Through mujoco.Renderer (EGL, set before mujoco is imported): the kill disc's red is
    in the frame with the floor marks and not without them."""
    import ctypes.util
    import os
    import subprocess
    import sys

    if not ctypes.util.find_library("EGL"):
        pytest.skip("no libEGL: the frames are the 2-D drawing (tested above)")
    proc = subprocess.run([sys.executable, "-c", _RENDER_SWIMMER], capture_output=True,
                          text=True, timeout=600, env=dict(os.environ, MUJOCO_GL="egl"))
    assert proc.returncode == 0, proc.stderr[-2000:]
    (b1, red_with), (b2, red_without) = [line.rsplit(" ", 1)
                                         for line in proc.stdout.strip().splitlines()]
    assert b1 == b2 == "mujoco.Renderer (egl)"
    assert int(red_with) > 500 and int(red_without) == 0
