"""Frames of a greedy episode (:func:`rmjax.train.greedy.greedy_episode` with ``frames=True``)
and the GIF that ``rmjax eval --video`` writes.

- Grid worlds (office, craft: inner envs whose state is a cell index) are drawn with PIL: walls,
  objects with their letters, the agent as a red disc.
- MuJoCo tasks (swimmer, cheetah: inner envs with an ``mj_model``) replay each step's
  ``qpos`` into the MuJoCo C model and render it with ``mujoco.Renderer``, headless through
  ``MUJOCO_GL`` (``egl`` by default, set before mujoco is imported; ``osmesa`` also works where
  Mesa's OSMesa is installed). Where no GL context can be made, the frames fall back to a 2-D
  drawing of the bodies' positions (``xpos``, projected on x-y) with PIL.

Every frame carries an overlay: the step, the reward of that step and the return so far, and
the RM state's name (``u0``, ``wait_a`` ...). The swimmer's frames also show its task's floor,
as the seed's Figure 3 does: the quadrant boundaries (the axes x = 0 and y = 0, quadrants
A..D) and the kill zone (a red disc of radius 0.25 at the origin), drawn into the MuJoCo scene
or onto the 2-D drawing (:class:`FloorMarks`), and the caption names the head's quadrant.

The path's suffix picks the format (:func:`write_video`): ``.gif`` is written with PIL,
``.mp4`` (H.264, ``yuv420p``, so that browsers and ordinary players show it) with the ffmpeg
binary that the ``imageio-ffmpeg`` wheel ships; any other suffix is a one-line
:class:`~rmjax.errors.UserError` (:func:`check_video_path`), as is MP4 where imageio-ffmpeg is
missing.
"""

from __future__ import annotations

import os
import pathlib
from dataclasses import dataclass
from typing import Any

import numpy as np

from rmjax.errors import UserError

VIDEO_SUFFIXES = (".gif", ".mp4")
DEFAULT_MAX_FRAMES = 300


def _ffmpeg():
    """The imageio_ffmpeg module with its ffmpeg binary; UserError naming what is missing."""
    try:
        import imageio_ffmpeg
    except ImportError:
        raise UserError("MP4 needs the imageio-ffmpeg package (pinned in requirements.lock; "
                        "`make venv` installs it), which is not installed; write a .gif "
                        "instead") from None
    try:
        imageio_ffmpeg.get_ffmpeg_exe()
    except RuntimeError as exc:  # no bundled binary for this platform, none on PATH
        raise UserError(f"MP4 needs an ffmpeg binary: {exc}; write a .gif instead") from None
    return imageio_ffmpeg


def check_video_path(path: str | os.PathLike) -> pathlib.Path:
    """The output path of ``--video``; UserError for a suffix that cannot be written."""
    path = pathlib.Path(path)
    suffix = path.suffix.lower()
    if suffix not in VIDEO_SUFFIXES:
        raise UserError(f"{path}: unknown video format '{suffix or '(no suffix)'}'; "
                        "expected .gif or .mp4")
    if suffix == ".mp4":
        try:
            _ffmpeg()
        except UserError as exc:
            raise UserError(f"{path}: {exc}") from None
    return path


def _font(size: int = 12):
    from PIL import ImageFont

    try:
        return ImageFont.load_default(size=size)
    except TypeError:  # older PIL
        return ImageFont.load_default()


def _overlay(img, lines: list[str]):
    """``img`` under a header band holding ``lines`` (so the overlay hides nothing)."""
    from PIL import Image, ImageDraw

    h = 15 * len(lines) + 6
    out = Image.new("RGB", (max(img.width, 320), img.height + h), "white")
    out.paste(img, (0, h))
    draw = ImageDraw.Draw(out)
    font = _font(12)
    for i, line in enumerate(lines):
        draw.text((4, 3 + 15 * i), line, fill=(0, 0, 0), font=font)
    return out


# -- grid worlds ---------------------------------------------------------------------------------

class _GridDrawer:
    """Office or craft: a background image of the grid and the agent's pixel position."""

    def __init__(self, inner, cell_px: int | None = None):
        from PIL import Image, ImageDraw

        if hasattr(inner, "grid"):  # craft
            grid = inner.grid
            # At most about 520 px across (41 x 41 built-in maps: 12 px cells).
            cell_px = cell_px or max(8, min(28, 520 // max(grid.height, grid.width)))
            self.cell = cell_px
            self.rows, self.cols = grid.height, grid.width
            img = Image.new("RGB", (self.cols * cell_px, self.rows * cell_px), "white")
            draw = ImageDraw.Draw(img)
            font = _font(max(8, cell_px - 8))
            for r, line in enumerate(grid.lines):
                for c, ch in enumerate(line):
                    box = [c * cell_px, r * cell_px, (c + 1) * cell_px - 1, (r + 1) * cell_px - 1]
                    if ch == "X":
                        draw.rectangle(box, fill=(60, 60, 60))
                    elif ch.islower():
                        draw.rectangle(box, fill=(230, 240, 255))
                        draw.text((box[0] + cell_px // 4, box[1] + 2), ch, fill=(0, 0, 160),
                                  font=font)
            self.xy = lambda cell: (lambda rc: (rc[1], rc[0]))(grid.rowcol_of(int(cell)))
        else:  # office: 12 x 9, y up
            from rmjax.envs import office

            cell_px = cell_px or 28
            self.cell = cell_px
            self.rows, self.cols = office.HEIGHT, office.WIDTH
            img = Image.new("RGB", (self.cols * cell_px, self.rows * cell_px), "white")
            draw = ImageDraw.Draw(img)
            font = _font(max(8, cell_px - 8))
            top = lambda y: (office.HEIGHT - 1 - y) * cell_px  # noqa: E731
            for name, cells in office.OBJECTS.items():
                for x, y in cells:
                    color = (200, 240, 200) if name == "n" else (230, 240, 255)
                    draw.rectangle([x * cell_px, top(y), (x + 1) * cell_px - 1,
                                    top(y) + cell_px - 1], fill=color)
                    draw.text((x * cell_px + cell_px // 4, top(y) + 2),
                              "*" if name == "n" else name, fill=(0, 0, 160), font=font)
            wall = (40, 40, 40)
            for x in range(office.WIDTH):
                for y in range(office.HEIGHT):
                    x0, y0 = x * cell_px, top(y)
                    if not office._open(x, y, office.UP):
                        draw.line([x0, y0, x0 + cell_px, y0], fill=wall, width=3)
                    if not office._open(x, y, office.DOWN):
                        draw.line([x0, y0 + cell_px, x0 + cell_px, y0 + cell_px], fill=wall,
                                  width=3)
                    if not office._open(x, y, office.LEFT):
                        draw.line([x0, y0, x0, y0 + cell_px], fill=wall, width=3)
                    if not office._open(x, y, office.RIGHT):
                        draw.line([x0 + cell_px, y0, x0 + cell_px, y0 + cell_px], fill=wall,
                                  width=3)
            self.xy = lambda cell: (int(cell) % office.WIDTH,
                                    office.HEIGHT - 1 - int(cell) // office.WIDTH)
        self.background = img

    def frame(self, cell) -> Any:
        from PIL import ImageDraw

        img = self.background.copy()
        col, row = self.xy(cell)
        c = self.cell
        ImageDraw.Draw(img).ellipse([col * c + 3, row * c + 3, (col + 1) * c - 4,
                                     (row + 1) * c - 4], fill=(220, 30, 30))
        return img


# -- MuJoCo ---------------------------------------------------------------------------------------

def mujoco_backend() -> str:
    """The GL backend ``mujoco.Renderer`` will use (``MUJOCO_GL``, default ``egl``). Only
    effective before mujoco (and PyOpenGL) are imported: ``rmjax eval`` calls it first."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    return os.environ["MUJOCO_GL"]


@dataclass(frozen=True)
class FloorMarks:
    """What a task marks on the floor (x-y plane): a disc of ``kill_radius`` at the origin and
    the quadrants, ``name -> (sign of x, sign of y)``, split by the axes."""

    kill_radius: float
    quadrants: dict

    def quadrant_of(self, x: float, y: float) -> str:
        """The name of the quadrant holding (x, y) (x >= 0 and y >= 0 count as positive),
        with ``, kill zone`` inside the disc."""
        sx, sy = (1 if x >= 0 else -1), (1 if y >= 0 else -1)
        name = next((n for n, s in self.quadrants.items() if s == (sx, sy)), "?")
        return name + (", kill zone" if x * x + y * y < self.kill_radius ** 2 else "")


KILL_RGBA = (0.95, 0.15, 0.15, 0.7)  # the MuJoCo scene's kill disc
AXIS_RGBA = (0.15, 0.15, 0.15, 1.0)
KILL_FILL = (245, 175, 175)  # the 2-D drawing's kill disc, and its outline
KILL_EDGE = (200, 30, 30)
AXIS_COLOR = (110, 110, 110)
FLOOR_HALF = 3.0  # the axes are drawn from -3 to 3 m


def swimmer_marks() -> FloorMarks:
    from rmjax.envs import swimmer

    return FloorMarks(swimmer.KILL_RADIUS, dict(swimmer.QUADRANTS))


def add_floor_marks(scene, marks: FloorMarks) -> int:
    """Append the kill disc, the two axes and the quadrants' letters (labels of small dots)
    to a ``mujoco.MjvScene`` after ``update_scene``, just above the floor; returns how many
    geoms were added (fewer where the scene is full)."""
    import mujoco

    eye = np.eye(3).flatten()
    shapes = [
        (mujoco.mjtGeom.mjGEOM_CYLINDER, [marks.kill_radius, 0.002, 0.0],  # radius, half height
         [0.0, 0.0, 0.004], KILL_RGBA, ""),
        (mujoco.mjtGeom.mjGEOM_BOX, [FLOOR_HALF, 0.008, 0.002], [0.0, 0.0, 0.006], AXIS_RGBA, ""),
        (mujoco.mjtGeom.mjGEOM_BOX, [0.008, FLOOR_HALF, 0.002], [0.0, 0.0, 0.006], AXIS_RGBA, ""),
    ] + [(mujoco.mjtGeom.mjGEOM_SPHERE, [0.02, 0.0, 0.0], [1.2 * sx, 1.2 * sy, 0.01], AXIS_RGBA,
          name) for name, (sx, sy) in marks.quadrants.items()]
    added = 0
    for kind, size, pos, rgba, label in shapes:
        if scene.ngeom >= scene.maxgeom:
            break
        geom = scene.geoms[scene.ngeom]
        mujoco.mjv_initGeom(geom, kind, np.asarray(size, float), np.asarray(pos, float), eye,
                            np.asarray(rgba, np.float32))
        geom.label = label
        if rgba == KILL_RGBA:
            geom.emission = 0.6  # lit from above, a translucent red reads as near black
        scene.ngeom += 1
        added += 1
    return added


class _MujocoDrawer:
    def __init__(self, mj_model, width: int = 480, height: int = 360, side_view: bool = False,
                 marks: FloorMarks | None = None):
        mujoco_backend()
        import mujoco

        self.mujoco = mujoco
        self.model = mj_model
        self.data = mujoco.MjData(mj_model)
        self.renderer = None
        self.backend = "2-D fallback"
        self.size = (width, height)
        self.side_view = side_view
        self.marks = marks
        import warnings

        try:
            with warnings.catch_warnings():  # GLFW's "DISPLAY is missing" when it falls back
                warnings.simplefilter("ignore")
                self.renderer = mujoco.Renderer(mj_model, height, width)
            self.backend = f"mujoco.Renderer ({os.environ['MUJOCO_GL']})"
        except Exception as exc:  # noqa: BLE001 - no GL context: draw the bodies instead
            self.renderer = None
            self.backend = f"2-D fallback (mujoco.Renderer: {type(exc).__name__}: {exc})"[:200]
        # A camera that follows the bodies from above (swimmer) or the side (cheetah).
        self.camera = mujoco.MjvCamera()
        self.camera.type = mujoco.mjtCamera.mjCAMERA_FREE
        self.camera.distance = 4.0
        self.camera.elevation = -10.0 if side_view else -60.0  # cheetah: side; swimmer: above
        self.camera.azimuth = 90.0
        self._lim = None

    def frame(self, qpos) -> Any:
        from PIL import Image

        mujoco = self.mujoco
        self.data.qpos[:] = np.asarray(qpos, dtype=np.float64)
        mujoco.mj_forward(self.model, self.data)
        if self.renderer is not None:
            self.camera.lookat[:] = self.data.subtree_com[0] if self.model.nbody > 1 else 0
            self.renderer.update_scene(self.data, camera=self.camera)
            if self.marks is not None:
                add_floor_marks(self.renderer.scene, self.marks)
            return Image.fromarray(self.renderer.render())
        return self._fallback()

    def caption(self, qpos) -> str:
        """Where the body is: the root's x, y (the camera follows it)."""
        q = np.asarray(qpos)
        second = "z" if self.side_view else "y"  # the cheetah's root joints: x, z, angle
        if len(q) <= 1:
            return ""
        where = f" (quadrant {self.marks.quadrant_of(q[0], q[1])})" if self.marks else ""
        return f"root x {q[0]:+.2f}  {second} {q[1]:+.2f}{where}"

    def _fallback(self):
        from PIL import Image, ImageDraw

        w, h = self.size
        img = Image.new("RGB", (w, h), "white")
        draw = ImageDraw.Draw(img)
        pos = np.asarray(self.data.xpos[1:, :2])  # bodies (world body 0 left out), x-y
        centre = pos.mean(axis=0)
        scale = min(w, h) / 4.0  # 4 m across, centred on the bodies
        px = lambda p: (w / 2 + (p[0] - centre[0]) * scale,  # noqa: E731
                        h / 2 - (p[1] - centre[1]) * scale)
        if self.marks is not None:
            self._draw_marks(draw, px, scale)
        pts = [px(p) for p in pos]
        if len(pts) > 1:
            draw.line(pts, fill=(30, 90, 200), width=6)
        for p in pts:
            draw.ellipse([p[0] - 5, p[1] - 5, p[0] + 5, p[1] + 5], fill=(200, 30, 30))
        draw.text((4, h - 16), f"centre ({centre[0]:.2f}, {centre[1]:.2f})", fill=(0, 0, 0),
                  font=_font(12))
        return img

    def _draw_marks(self, draw, px, scale: float) -> None:
        """The axes (quadrant boundaries), the quadrant letters and the kill disc."""
        (x0, y0), (x1, y1) = px((-FLOOR_HALF, 0.0)), px((FLOOR_HALF, 0.0))
        draw.line([x0, y0, x1, y1], fill=AXIS_COLOR, width=1)
        (x0, y0), (x1, y1) = px((0.0, -FLOOR_HALF)), px((0.0, FLOOR_HALF))
        draw.line([x0, y0, x1, y1], fill=AXIS_COLOR, width=1)
        font = _font(18)
        for name, (sx, sy) in self.marks.quadrants.items():
            cx, cy = px((1.2 * sx, 1.2 * sy))
            draw.text((cx - 6, cy - 10), name, fill=AXIS_COLOR, font=font)
        (cx, cy), r = px((0.0, 0.0)), self.marks.kill_radius * scale
        draw.ellipse([cx - r, cy - r, cx + r, cy + r], fill=KILL_FILL, outline=KILL_EDGE, width=2)

    def close(self) -> None:
        if self.renderer is not None:
            self.renderer.close()
            self.renderer = None


class _HostFrameDrawer:
    """A host task's observation frames (ViZDoom: the latest of the stacked grey frames, the
    last channel), scaled up ``scale`` times."""

    backend = "observation frames"

    def __init__(self, frame_shape, scale: int = 4):
        self.shape, self.scale = tuple(frame_shape), int(scale)

    def frame(self, obs) -> Any:
        from PIL import Image

        H, W, C = self.shape
        latest = np.asarray(obs)[:H * W * C].reshape(H, W, C)[..., -1].astype(np.uint8)
        return Image.fromarray(latest, "L").resize((W * self.scale, H * self.scale),
                                                   Image.NEAREST)


def drawer_for(env):
    """A frame drawer for the product env ``env``'s inner environment; UserError if none."""
    from rmjax.envs.grid import GridEnv

    inner = env.unwrapped
    frame_shape = getattr(getattr(env, "task", None), "frame_shape", None)
    if frame_shape is not None:  # a host task that sees frames (ViZDoom)
        return _HostFrameDrawer(frame_shape)
    if hasattr(inner, "mj_model"):
        from rmjax.envs.swimmer import SwimmerEnv

        return _MujocoDrawer(inner.mj_model,
                             side_view=getattr(inner, "camera_view", "top") == "side",
                             marks=swimmer_marks() if isinstance(inner, SwimmerEnv) else None)
    if isinstance(inner, GridEnv) or hasattr(inner, "grid"):  # office, craft, a user grid
        return _GridDrawer(inner)
    raise UserError(f"no renderer for task '{env.task.name}' ({type(inner).__name__}); "
                    "--video supports grid worlds (office, craft), MuJoCo tasks and host "
                    "tasks with frame observations (ViZDoom)")


def episode_frames(env, episode: dict, max_frames: int = DEFAULT_MAX_FRAMES,
                   drawer=None, rm_name: str | None = None) -> tuple[list, str]:
    """PIL images of ``episode`` (at most ``max_frames``, every k-th step) with the overlay
    (task, ``rm_name`` when given, step, RM state, reward), and the backend that drew them."""
    own = drawer is None
    drawer = drawer_for(env) if own else drawer
    names = list(env.rm.state_names) + ["(terminal)"]
    states = episode["frame"]
    T = len(states)
    every = max(1, -(-T // max_frames))
    ret = np.concatenate([[0.0], np.cumsum(episode["reward"])])
    frames = []
    try:
        for t in list(range(0, T, every)) + ([T - 1] if (T - 1) % every else []):
            u = int(episode["rm_state"][t])
            img = drawer.frame(states[t]).convert("RGB")
            rm = f"  RM {rm_name}" if rm_name else ""
            lines = [f"{env.task.name}{rm}  step {t}/{T}  RM state: "
                     f"{names[min(u, len(names) - 1)]}",
                     f"reward {float(episode['reward'][t]):+.3g}  return {ret[t + 1]:.4g}  "
                     + (drawer.caption(states[t]) if hasattr(drawer, "caption") else "")]
            frames.append(_overlay(img, lines))
    finally:
        if own and hasattr(drawer, "close"):
            drawer.close()
    return frames, getattr(drawer, "backend", "PIL grid")


def write_video(frames: list, path: str | os.PathLike, fps: float = 10.0) -> pathlib.Path:
    """``frames`` (PIL images) as a GIF or an MP4, by ``path``'s suffix."""
    path = check_video_path(path)
    if path.suffix.lower() == ".mp4":
        return write_mp4(frames, path, fps=fps)
    return write_gif(frames, path, fps=fps)


def write_gif(frames: list, path: str | os.PathLike, fps: float = 10.0) -> pathlib.Path:
    path = pathlib.Path(path)
    if not frames:
        raise UserError(f"{path}: no frames to write")
    path.parent.mkdir(parents=True, exist_ok=True)
    pal = [f.quantize(colors=255) for f in frames]
    pal[0].save(path, save_all=True, append_images=pal[1:], duration=int(1000 / fps), loop=0)
    return path


MP4_BLOCK = 16  # H.264 works on 16 x 16 macroblocks: frames are padded to a multiple of it


def write_mp4(frames: list, path: str | os.PathLike, fps: float = 10.0) -> pathlib.Path:
    """``frames`` as an H.264 MP4 (``yuv420p``) through imageio-ffmpeg's ffmpeg binary.

    Every frame is padded with white on the right and bottom to the largest frame's size
    rounded up to a multiple of 16 (H.264's macroblock; yuv420p needs even sizes), so ffmpeg
    never rescales. Written to a temporary file and moved into place, so a failed encode
    leaves no half-written video."""
    from PIL import Image

    path = pathlib.Path(path)
    if not frames:
        raise UserError(f"{path}: no frames to write")
    ffmpeg = _ffmpeg()
    up = lambda n: -(-n // MP4_BLOCK) * MP4_BLOCK  # noqa: E731
    width = up(max(f.width for f in frames))
    height = up(max(f.height for f in frames))
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.tmp{path.suffix}")
    writer = ffmpeg.write_frames(str(tmp), (width, height), fps=float(fps), codec="libx264",
                                 pix_fmt_in="rgb24", pix_fmt_out="yuv420p", quality=7,
                                 macro_block_size=MP4_BLOCK, ffmpeg_log_level="error")
    try:
        import warnings

        with warnings.catch_warnings():  # JAX warns of any fork; ffmpeg's is a fork + exec
            warnings.filterwarnings("ignore", message=r"os\.fork\(\) was called",
                                    category=RuntimeWarning)
            writer.send(None)  # start ffmpeg
        for f in frames:
            canvas = Image.new("RGB", (width, height), "white")
            canvas.paste(f.convert("RGB"), (0, 0))
            writer.send(np.ascontiguousarray(np.asarray(canvas, dtype=np.uint8)))
        writer.close()
        os.replace(tmp, path)
    except Exception as exc:  # noqa: BLE001 - ffmpeg failed: one line
        raise UserError(f"{path}: ffmpeg could not write the video "
                        f"({type(exc).__name__}: {str(exc).strip()[:200]})") from None
    finally:  # no half-written video, whatever stopped the encode
        writer.close()
        if tmp.exists():
            tmp.unlink()
    return path
