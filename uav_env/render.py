"""Top-down rendering of one fleet, a matplotlib window, and GIF/MP4 episode recording.

:class:`FleetRenderer` draws a frame with Pillow's ImageDraw (≈1 ms at 480×480): the target,
the desired ring of radius d_p around it, each drone as a coloured disc with a heading tick
(yaw from its attitude quaternion) and a short trail, and failed drones marked with a cross
(orange while failing, grey once landed, red when crashed). The view is centred on the target
and grows (never shrinks within an episode) so that every drone stays in the frame.

:func:`record_episode` runs one episode of a PettingZoo or Gymnasium env built with
``render_mode="rgb_array"`` and writes it to a GIF (Pillow) or an MP4 (``ffmpeg`` on PATH).
"""

from __future__ import annotations

import math
import shutil
import subprocess
import warnings
from collections import deque
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray
from PIL import Image, ImageDraw

from uav_env.errors import ConfigError, StateError

__all__ = ["FleetRenderMixin", "FleetRenderer", "HumanWindow", "record_episode", "write_video"]

#: Render modes every uav_env env supports.
RENDER_MODES: tuple[str, ...] = ("human", "rgb_array")

# Tableau-10: distinct and readable on a light background.
_PALETTE: tuple[tuple[int, int, int], ...] = (
    (31, 119, 180),
    (44, 160, 44),
    (148, 103, 189),
    (23, 190, 207),
    (188, 189, 34),
    (140, 86, 75),
    (227, 119, 194),
    (127, 127, 127),
    (255, 127, 14),
    (214, 39, 40),
)
_BACKGROUND = (250, 250, 247)
_GRID = (228, 228, 222)
_TARGET = (214, 39, 40)
_RING = (240, 150, 150)
_MARK = {1: (255, 127, 14), 2: (150, 150, 150), 3: (214, 39, 40)}  # failing, landed, crashed
# Per-drone row of FleetBatch.global_state(): p(3) v(3) q(4: w x y z) ω(3) alive(1).
_ROW = 14


def check_render_mode(render_mode: str | None) -> str | None:
    """Validate a ``render_mode`` argument (None, ``"human"`` or ``"rgb_array"``)."""
    if render_mode is not None and render_mode not in RENDER_MODES:
        raise ConfigError(
            f"render_mode = {render_mode!r} is not supported; expected None or one of "
            f"{', '.join(map(repr, RENDER_MODES))}"
        )
    return render_mode


class FleetRenderer:
    """Draws top-down RGB frames (H, W, 3) uint8 of one fleet.

    Args:
        width, height: frame size in pixels.
        min_half_width: smallest half-width of the view, m (the view grows to fit the drones).
        trail_length: number of past positions drawn behind each drone.
        target_distance: radius of the desired ring around the target, d_p, m.
        body_radius: drawn drone radius, m (at least 5 px).
    """

    def __init__(
        self,
        width: int = 480,
        height: int = 480,
        min_half_width: float = 6.0,
        trail_length: int = 15,
        target_distance: float = 1.9,
        body_radius: float = 0.25,
    ) -> None:
        if width < 16 or height < 16:
            raise ConfigError(f"frame size {width}×{height} too small; expected >= 16×16 px")
        self.width = int(width)
        self.height = int(height)
        self.min_half_width = float(min_half_width)
        self.trail_length = int(trail_length)
        self.target_distance = float(target_distance)
        self.body_radius = float(body_radius)
        self._trails: list[deque[tuple[float, float]]] = []
        self._last_time = -math.inf
        self._half_width = self.min_half_width

    def reset(self) -> None:
        """Forget trails and zoom (called automatically when the episode time goes back)."""
        self._trails = []
        self._last_time = -math.inf
        self._half_width = self.min_half_width

    def draw(
        self,
        state: NDArray[np.floating],
        status: NDArray[np.integer],
        time: float | None = None,
    ) -> NDArray[np.uint8]:
        """One frame from a fleet's global state row and status codes.

        Args:
            state: one row (n·14 + 6,) of :meth:`FleetBatch.global_state`.
            status: (n,) codes of :data:`uav_env.STATUS`.
            time: episode time, s (drawn in the corner; also drives trails and zoom reset).
        """
        n = len(status)
        st = np.asarray(state, dtype=np.float64)
        drones = st[: n * _ROW].reshape(n, _ROW)
        pos = drones[:, 0:2]
        q = drones[:, 6:10]
        target = st[n * _ROW : n * _ROW + 2]
        t = math.nan if time is None else float(time)
        if (time is not None and t < self._last_time) or len(self._trails) != n:
            self.reset()
            self._trails = [deque(maxlen=self.trail_length) for _ in range(n)]
        new_time = time is None or t != self._last_time
        if new_time:
            for i in range(n):
                self._trails[i].append((pos[i, 0], pos[i, 1]))
            self._last_time = t
        # Grow the view so every drone (and the ring) fits with a margin.
        need = max(
            float(np.max(np.abs(pos - target))) if n else 0.0,
            self.target_distance,
        )
        self._half_width = max(self._half_width, 1.15 * need + 1.0)
        hw = self._half_width
        cx, cy = float(target[0]), float(target[1])
        sx = self.width / (2.0 * hw)
        sy = self.height / (2.0 * hw)
        w2, h2 = self.width / 2.0, self.height / 2.0

        def px(x: float, y: float) -> tuple[float, float]:
            return (w2 + (x - cx) * sx, h2 - (y - cy) * sy)

        img = Image.new("RGB", (self.width, self.height), _BACKGROUND)
        d = ImageDraw.Draw(img)
        # Grid every 1 m (5 m when zoomed out, then the 1-2-5 step that keeps it under ~50
        # lines: a drone blown 10⁴ m away must not cost 10⁴ lines), aligned to world
        # coordinates.
        step = 1.0 if hw <= 12 else 5.0
        while 2.0 * hw / step > 50.0:
            step *= 2.0 if str(step)[0] in "15" else 2.5
        gx = math.floor((cx - hw) / step) * step
        while gx <= cx + hw:
            x = px(gx, 0.0)[0]
            d.line([(x, 0), (x, self.height)], fill=_GRID)
            gx += step
        gy = math.floor((cy - hw) / step) * step
        while gy <= cy + hw:
            y = px(0.0, gy)[1]
            d.line([(0, y), (self.width, y)], fill=_GRID)
            gy += step
        # Target and the desired ring.
        tx, ty = px(cx, cy)
        r = self.target_distance * sx
        d.ellipse([tx - r, ty - r, tx + r, ty + r], outline=_RING, width=2)
        d.line([(tx - 7, ty), (tx + 7, ty)], fill=_TARGET, width=2)
        d.line([(tx, ty - 7), (tx, ty + 7)], fill=_TARGET, width=2)
        # Drones: trail, body, heading, failure mark.
        br = max(5.0, self.body_radius * sx)
        for i in range(n):
            colour = _PALETTE[i % len(_PALETTE)]
            trail = [px(x, y) for x, y in self._trails[i]]
            if len(trail) > 1:
                d.line(trail, fill=tuple(int(0.45 * c + 0.55 * 255) for c in colour), width=2)
            x, y = px(pos[i, 0], pos[i, 1])
            code = int(status[i])
            fill = colour if code == 0 else (205, 205, 205)
            d.ellipse([x - br, y - br, x + br, y + br], fill=fill, outline=(40, 40, 40))
            w, qx, qy, qz = q[i]
            yaw = math.atan2(2.0 * (w * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz))
            hx, hy = x + 1.8 * br * math.cos(yaw), y - 1.8 * br * math.sin(yaw)
            d.line([(x, y), (hx, hy)], fill=(40, 40, 40), width=2)
            if code != 0:
                m = _MARK.get(code, _TARGET)
                k = 1.3 * br
                d.line([(x - k, y - k), (x + k, y + k)], fill=m, width=3)
                d.line([(x - k, y + k), (x + k, y - k)], fill=m, width=3)
        if time is not None:
            d.text((6, 4), f"t = {t:5.1f} s", fill=(60, 60, 60))
        return np.asarray(img)

    def draw_batch(self, batch: Any, fleet: int = 0) -> NDArray[np.uint8]:
        """One frame of fleet `fleet` of a :class:`uav_env.FleetBatch`."""
        return self.draw(batch.global_state()[fleet], batch.status[fleet], float(batch.time[fleet]))


def render_fps(plan_dt: float) -> float:
    """``metadata["render_fps"]`` of an env stepping every `plan_dt` s: one frame per step in
    real time, an int where 1/plan_dt is one (10 for the default 0.1 s). ``round(1/plan_dt)``
    gave 0 for plan_dt > 2 s (``record_episode`` and Gymnasium's ``RecordVideo`` then
    refused or failed to write at 0 fps) and played slower steps too fast (1 fps for 1.5 s)."""
    fps = 1.0 / float(plan_dt)
    return round(fps) if abs(fps - round(fps)) <= 1e-9 * fps else fps


def renderer_for(batch: Any) -> FleetRenderer:
    """A renderer sized for a batch's geometry (its ring radius d_p and start square)."""
    cfg = batch.config
    return FleetRenderer(
        target_distance=float(cfg["geometry"]["target_distance"]),
        min_half_width=float(cfg["start"]["half_width"]) + 1.0,
    )


class FleetRenderMixin:
    """Rendering and closing for every env facade over a :class:`~uav_env.FleetBatch`.

    The host sets ``render_mode`` (checked by :func:`check_render_mode`), ``_batch`` and
    ``metadata["render_fps"]``. The mixin gives single-fleet envs their ``render()`` (fleet
    0's frame, or shown in a window) and ``close()``; vector envs override ``render`` and use
    the helpers. Gymnasium's and PettingZoo's envs call ``_render_if_human()`` at the end of
    ``reset()`` and ``step()``: in ``"human"`` mode those show the frame themselves.
    Renderers (one per fleet, each keeps its fleet's trails) and the window are created on
    first use, so an env that never renders pays nothing.
    """

    render_mode: str | None
    metadata: dict[str, Any]
    _batch: Any

    def render(self) -> NDArray[np.uint8] | None:
        """A top-down frame (``"rgb_array"``), or draw it in a window (``"human"``)."""
        if not self._check_can_render():
            return None
        return self._present(self._fleet_frame(0))

    def close(self) -> None:
        """Close the render window, if any (safe to call twice)."""
        self._close_window()

    def _render_if_human(self) -> None:
        # Gymnasium's and PettingZoo's "human" mode: reset() and step() draw the window
        # themselves, render() need not be called.
        if self.render_mode == "human":
            self.render()

    def _check_can_render(self) -> bool:
        if self.render_mode is None:
            warnings.warn(
                f"{type(self).__name__}.render() called without a render_mode; build the env "
                "with render_mode='rgb_array' or 'human'",
                stacklevel=3,
            )
            return False
        return True

    def _renderers(self) -> list[FleetRenderer]:
        rs: list[FleetRenderer] | None = self.__dict__.get("_fleet_renderers")
        if rs is None:
            rs = [renderer_for(self._batch) for _ in range(self._batch.num_fleets)]
            self.__dict__["_fleet_renderers"] = rs
        return rs

    def _fleet_frame(self, fleet: int) -> NDArray[np.uint8]:
        return self._renderers()[fleet].draw_batch(self._batch, fleet)

    def _fleet_frames(self) -> list[NDArray[np.uint8]]:
        """One frame per fleet (the state is read from Rust once for all of them)."""
        b = self._batch
        state, status, time = b.global_state(), b.status, b.time
        return [
            r.draw(state[e], status[e], float(time[e])) for e, r in enumerate(self._renderers())
        ]

    def _present(self, frame: NDArray[np.uint8]) -> NDArray[np.uint8] | None:
        """`frame` in ``"rgb_array"`` mode; shown in the window (and None) in ``"human"``."""
        if self.render_mode != "human":
            return frame
        self._show(frame)
        return None

    def _show(self, frame: NDArray[np.uint8]) -> None:
        window: HumanWindow | None = self.__dict__.get("_window")
        if window is None:
            window = self.__dict__["_window"] = HumanWindow(fps=self.metadata["render_fps"])
        window.show(frame)

    def _close_window(self) -> None:
        # __dict__: close() also runs when __init__ raised before anything was set.
        window: HumanWindow | None = self.__dict__.pop("_window", None)
        if window is not None:
            window.close()


_NON_INTERACTIVE = ("agg", "pdf", "ps", "svg", "cairo", "template", "pgf")


class HumanWindow:
    """A non-blocking matplotlib window that shows frames (``render_mode="human"``).

    On a non-interactive backend (headless machines) it warns once and shows nothing.
    """

    def __init__(self, title: str = "uav_env", fps: float = 10.0) -> None:
        self.title = title
        self.fps = float(fps)
        self._fig: Any = None
        self._im: Any = None
        self._warned = False

    def show(self, frame: NDArray[np.uint8]) -> None:
        """Display `frame`, creating the window on first use."""
        import matplotlib
        import matplotlib.pyplot as plt

        if matplotlib.get_backend().lower() in _NON_INTERACTIVE:
            if not self._warned:
                warnings.warn(
                    "render_mode='human' needs an interactive matplotlib backend; "
                    f"the current one ({matplotlib.get_backend()}) cannot open a window",
                    stacklevel=3,
                )
                self._warned = True
            return
        if self._fig is None or not plt.fignum_exists(self._fig.number):
            plt.ion()
            self._fig, ax = plt.subplots(num=self.title)
            ax.set_axis_off()
            self._im = ax.imshow(frame)
            self._fig.tight_layout()
        else:
            self._im.set_data(frame)
        self._fig.canvas.draw_idle()
        plt.pause(1.0 / max(self.fps, 1.0))

    def close(self) -> None:
        """Close the window (safe to call twice)."""
        if self._fig is not None:
            import matplotlib.pyplot as plt

            plt.close(self._fig)
            self._fig = None
            self._im = None


def _video_target(path: str | Path, fps: Any) -> tuple[Path, float]:
    """`path` and `fps` checked before any frame is made: a .gif or .mp4 path (ffmpeg on PATH
    for .mp4) in an existing, writable directory, and a finite frame rate > 0."""
    from uav_env.eval._checks import check_out_file

    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in (".gif", ".mp4"):
        raise ConfigError(f"cannot write {path.name!r}: expected a .gif or .mp4 path")
    if suffix == ".mp4" and shutil.which("ffmpeg") is None:
        raise StateError("writing .mp4 needs ffmpeg on PATH; install it or write a .gif")
    check_out_file(path, "path")
    if isinstance(fps, (bool, np.bool_)) or not isinstance(fps, (int, float, np.number)):
        raise ConfigError(f"fps must be a number, got {fps!r} ({type(fps).__name__})")
    fps = float(fps)
    if not (math.isfinite(fps) and fps > 0):
        raise ConfigError(f"fps = {fps} must be a finite number > 0")
    return path, fps


def _gif_timing(count: int, fps: float) -> tuple[list[int], list[int]]:
    """Frame delays (ms) and the frames kept for a GIF of `count` frames at `fps`.

    A GIF's delays are whole centiseconds, and browsers show a delay under 2 cs as 10 cs. So
    each frame gets the delay that keeps its start on the clock (30 fps: 30, 40, 30, 30, 40,
    … ms, not 30 ms each, which played 10 % fast), and above 50 fps one frame per 20 ms is
    kept (a 60 fps GIF of 10 ms delays played 6× slow). The last frame is always kept."""
    grid = 10.0 if fps <= 50.0 else 20.0
    starts = np.round(np.arange(count + 1) * (1000.0 / fps) / grid) * grid
    delays = np.diff(starts)
    if delays[-1] <= 0:
        delays[-1] = grid
    keep = [k for k in range(count) if delays[k] > 0]
    return [int(delays[k]) for k in keep], keep


def write_video(frames: Sequence[NDArray[np.uint8]], path: str | Path, fps: float = 10.0) -> Path:
    """Write RGB frames (H, W, 3) uint8 to ``.gif`` (Pillow) or ``.mp4`` (ffmpeg on PATH).

    A GIF plays at `fps` to within its 10 ms clock; above 50 fps (faster than browsers play
    GIFs) it keeps one frame per 20 ms."""
    path, fps = _video_target(path, fps)
    if not frames:
        raise StateError("no frames to write; expected at least one (H, W, 3) uint8 frame")
    suffix = path.suffix.lower()
    if suffix == ".gif":
        durations, keep = _gif_timing(len(frames), fps)
        images = [Image.fromarray(np.asarray(frames[k], dtype=np.uint8)) for k in keep]
        images[0].save(
            path,
            save_all=True,
            append_images=images[1:],
            duration=durations if len(durations) > 1 else durations[0],
            loop=0,
        )
        return path
    if suffix == ".mp4":
        ffmpeg = shutil.which("ffmpeg")
        if ffmpeg is None:
            raise StateError("writing .mp4 needs ffmpeg on PATH; install it or write a .gif")
        h, w = np.asarray(frames[0]).shape[:2]
        cmd = [
            ffmpeg,
            "-y",
            "-loglevel",
            "error",
            "-f",
            "rawvideo",
            "-pix_fmt",
            "rgb24",
            "-s",
            f"{w}x{h}",
            "-r",
            f"{fps}",
            "-i",
            "-",
            "-pix_fmt",
            "yuv420p",
            "-vf",
            "pad=ceil(iw/2)*2:ceil(ih/2)*2",
            str(path),
        ]
        data = b"".join(np.ascontiguousarray(f, dtype=np.uint8).tobytes() for f in frames)
        done = subprocess.run(cmd, input=data, capture_output=True)
        if done.returncode != 0:
            raise StateError(
                f"ffmpeg could not write {path} (exit {done.returncode}): "
                f"{done.stderr.decode(errors='replace').strip()[-500:]}"
            )
    return path


def record_episode(
    env: Any,
    path: str | Path,
    policy: Callable[[Any], Any] | None = None,
    steps: int | None = None,
    seed: int | None = None,
    fps: float | None = None,
    replay: str | Path | None = None,
) -> Path:
    """Run one episode and write its frames to `path` (``.gif``, or ``.mp4`` with ffmpeg).

    Args:
        env: a uav_env PettingZoo ``ParallelEnv`` or Gymnasium env with
            ``render_mode="rgb_array"``.
        policy: observation → action (a dict of per-agent actions for PettingZoo); None
            samples random actions.
        steps: stop after this many steps (None: at the end of the episode).
        seed: passed to ``reset``.
        fps: frame rate of the file (default: the env's ``metadata["render_fps"]``).
        replay: also save the episode as a replay file (:mod:`uav_env.replay`) there; a seed
            is drawn when `seed` is None, so that the replay has one.

    Returns:
        The path written.
    """
    if getattr(env, "render_mode", None) != "rgb_array":
        raise StateError(
            "record_episode needs an env built with render_mode='rgb_array', got "
            f"render_mode={getattr(env, 'render_mode', None)!r}"
        )
    if steps is not None:
        from uav_env.batch import check_count

        steps = check_count(steps, "steps", 0)
    # Every output is checked before the episode flies: writing them is the last thing done.
    path, fps = _video_target(path, fps if fps is not None else env.metadata.get("render_fps", 10))
    parallel = hasattr(env, "possible_agents")
    if replay is not None:
        from uav_env.batch import _new_seed
        from uav_env.eval._checks import check_out_file
        from uav_env.replay import Recorder, _policy_label

        check_out_file(replay, "replay")

        seed = _new_seed() if seed is None else seed
        obs, _ = env.reset(seed=seed)
        rec: Recorder | None = Recorder(env, seed, _policy_label(policy))
    else:
        obs, _ = env.reset(seed=seed)
        rec = None
    step = env.step if rec is None else rec.step
    frames = [env.render()]
    k = 0
    while steps is None or k < steps:
        if parallel:
            if not env.agents:
                break
            if policy is None:
                action = {a: env.action_space(a).sample() for a in env.agents}
            else:
                action = policy(obs)
            obs, _, _, _, _ = step(action)
        else:
            action = env.action_space.sample() if policy is None else policy(obs)
            obs, _, terminated, truncated, _ = step(action)
        frames.append(env.render())
        k += 1
        if not parallel and (terminated or truncated):
            break
    if rec is not None and replay is not None:  # rec is None exactly when replay is
        rec.replay().save(replay)
    return write_video(frames, path, fps)
