"""Rendering: rgb_array frames, speed, failure marks, GIF/MP4 recording, human mode headless."""

from __future__ import annotations

import shutil
import time
import warnings
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from PIL import Image

import uav_env
from uav_env.envs.pettingzoo import parallel_env
from uav_env.envs.registration import register_envs
from uav_env.render import FleetRenderer, record_episode, write_video

register_envs()


def _zero(e):
    return {a: np.zeros(2, np.float32) for a in e.agents}


def test_rgb_array_frame() -> None:
    e = parallel_env("fixed_target", 3, seed=0, render_mode="rgb_array")
    e.reset()
    f = e.render()
    assert f.shape == (480, 480, 3) and f.dtype == np.uint8
    assert len(np.unique(f.reshape(-1, 3), axis=0)) > 5  # not blank
    e.step(_zero(e))
    assert not np.array_equal(e.render(), f)  # the clock, trails move


def test_render_speed_at_least_30_fps() -> None:
    e = parallel_env("moving_target", 3, seed=0, render_mode="rgb_array")
    e.reset()
    e.render()
    t0 = time.perf_counter()
    for _ in range(30):
        e.step(_zero(e))
        e.render()
    assert time.perf_counter() - t0 < 1.0


def test_failed_drone_is_marked() -> None:
    e = parallel_env("member_failure", 3, seed=0, render_mode="rgb_array")
    e.reset()
    orange = np.array([255, 127, 14])
    before = (e.render() == orange).all(axis=2).sum()
    for _ in range(31):  # uav_0 fails at step 30
        e.step(_zero(e))
    after = (e.render() == orange).all(axis=2).sum()
    assert before == 0 and after > 10


def test_renderer_draw_directly() -> None:
    b = uav_env.FleetBatch(2, "fixed_target", 4, seed=0)
    r = FleetRenderer(width=200, height=160)
    assert r.draw_batch(b, 1).shape == (160, 200, 3)


def test_record_gif(tmp_path: Path) -> None:
    e = parallel_env("switching_target", 3, seed=0, render_mode="rgb_array")
    out = record_episode(e, tmp_path / "ep.gif", steps=20, seed=1)
    with Image.open(out) as im:
        assert im.n_frames == 21 and im.size == (480, 480)
    g = gym.make("uav_env/FixedTarget-v0", render_mode="rgb_array", episode_time=0.5)
    # Seeded like the first recording: the episode is not a fresh draw of record_episode's.
    gif = record_episode(g, tmp_path / "g.gif", policy=lambda o: np.zeros(6), seed=0)
    with Image.open(gif) as im:
        assert im.n_frames == 6  # reset + 5 steps until truncation


def _gif_delays(path: Path) -> tuple[list[int], int]:
    """The frame delays (ms) of a GIF and the grey level of its last frame."""
    with Image.open(path) as im:
        delays = []
        for k in range(im.n_frames):
            im.seek(k)
            delays.append(im.info["duration"])
        return delays, int(np.asarray(im.convert("RGB"))[0, 0, 0])


@pytest.mark.parametrize(("fps", "count"), [(10, 30), (30, 30), (7, 21), (60, 60)])
def test_gif_plays_at_the_frame_rate_asked_for(tmp_path: Path, fps: int, count: int) -> None:
    # GIF delays are whole centiseconds (browsers show one under 2 cs as 10 cs): 30 fps was
    # written as 30 ms a frame and played 10 % fast, 60 fps as 10 ms and played 6× slow.
    frames = [np.full((16, 16, 3), 4 * k, np.uint8) for k in range(count)]
    delays, last = _gif_delays(write_video(frames, tmp_path / "x.gif", fps))
    assert abs(sum(delays) - 1000 * count / fps) <= 10  # the clip lasts count / fps
    assert min(delays) >= 20 and all(d % 10 == 0 for d in delays)
    assert max(delays) - min(delays) <= 10  # evenly spread
    assert last == 4 * (count - 1)  # the last frame is kept
    assert len(delays) == (count if fps <= 50 else 50)


def test_record_mp4(tmp_path: Path) -> None:
    frames = [np.zeros((48, 64, 3), np.uint8)] * 3
    if shutil.which("ffmpeg") is None:
        with pytest.raises(uav_env.StateError, match="ffmpeg"):
            write_video(frames, tmp_path / "x.mp4")
        pytest.skip("ffmpeg not on PATH")
    assert write_video(frames, tmp_path / "x.mp4").stat().st_size > 0


def test_record_needs_rgb_array(tmp_path: Path) -> None:
    with pytest.raises(uav_env.StateError, match="rgb_array"):
        record_episode(parallel_env(), tmp_path / "x.gif")
    with pytest.raises(uav_env.ConfigError, match=r"\.gif or \.mp4"):
        write_video([np.zeros((8, 8, 3), np.uint8)], tmp_path / "x.avi")


@pytest.mark.parametrize(
    ("path", "kwargs", "err", "match"),
    [
        ("/dev/null/x.gif", {}, uav_env.ConfigError, "/dev/null is not a directory"),
        ("{tmp}/missing/x.gif", {}, uav_env.ConfigError, "does not exist"),
        ("{tmp}/x.txt", {}, uav_env.ConfigError, r"expected a \.gif or \.mp4"),
        ("{tmp}/x.gif", {"fps": float("nan")}, uav_env.ConfigError, "finite number > 0"),
        ("{tmp}/x.gif", {"fps": 0}, uav_env.ConfigError, "finite number > 0"),
        ("{tmp}/x.gif", {"steps": 2.5}, uav_env.InputTypeError, "steps must be an int"),
        ("{tmp}/x.gif", {"replay": "/dev/null/r.npz"}, uav_env.ConfigError, "replay"),
    ],
)
def test_record_checks_its_outputs_before_it_flies(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, path: str, kwargs: dict, err: type, match: str
) -> None:
    # Writing is the last thing a recording does: a bad path or rate must not cost the episode.
    e = parallel_env("moving_target", 3, seed=0, render_mode="rgb_array")

    def no_flight(*_a: object, **_k: object) -> None:
        raise AssertionError("the episode flew before the outputs were checked")

    monkeypatch.setattr(e, "reset", no_flight)
    with pytest.raises(err, match=match):
        record_episode(e, path.format(tmp=tmp_path), **kwargs)
    assert list(tmp_path.iterdir()) == []


def _step_zero(e: object) -> None:
    if isinstance(e, uav_env.UavParallelEnv):
        e.step(_zero(e))
    else:
        e.step(np.zeros(e.action_space.shape, np.float32))  # type: ignore[attr-defined]


@pytest.mark.parametrize(
    "make",
    [
        lambda: parallel_env("fixed_target", 3, seed=0, render_mode="human"),
        lambda: gym.make("uav_env/FixedTarget-v0", seed=0, render_mode="human").unwrapped,
        lambda: gym.make_vec(
            "uav_env/FixedTarget-v0", 2, "vector_entry_point", seed=0, render_mode="human"
        ),
    ],
    ids=["pettingzoo", "gymnasium", "vector"],
)
def test_human_mode_draws_in_reset_and_step(make) -> None:
    """Gymnasium's and PettingZoo's "human" mode: reset() and step() show the frame
    themselves (a loop that never called render() showed nothing)."""
    import matplotlib

    if matplotlib.get_backend().lower() != "agg":
        pytest.skip("not the headless Agg backend")
    e = make()
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        e.reset(seed=0)
    assert any("interactive matplotlib backend" in str(x.message) for x in w)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for _ in range(3):
            _step_zero(e)
    # Env 0's renderer drew the reset and every step: one trail point each.
    renderer = e.unwrapped._renderers()[0]
    assert [len(t) for t in renderer._trails] == [4, 4, 4]
    e.close()


def test_human_mode_headless_and_no_mode() -> None:
    e = parallel_env(render_mode="human")
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        e.reset()  # "human": reset() and step() draw the frame themselves
        assert e.render() is None
    if not any("interactive" in str(x.message) for x in w):
        pytest.skip("an interactive matplotlib backend is available")
    e.close()
    e.close()
    plain = parallel_env()
    plain.reset()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        assert plain.render() is None
