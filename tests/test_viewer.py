"""The 3-D viewer page: self-contained and small, and, in headless Chromium, loads from disk
without console errors, draws the drones where they are, and its timeline seeks and plays."""

from __future__ import annotations

import io
import os
import re
import time
from collections.abc import Iterator
from importlib import resources
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

import uav_env
from uav_env import viewer
from uav_env.replay import Replay
from uav_env.viewer.browser import Browser, find_chromium

BACKGROUND = (247, 247, 244)  # scene.background in viewer.js


@pytest.fixture(scope="module")
def fixed_target() -> Replay:
    return Replay.record(uav_env.parallel_env("fixed_target", 3), "pso", 300, seed=0)


@pytest.fixture(scope="module")
def page(fixed_target: Replay, tmp_path_factory: pytest.TempPathFactory) -> Path:
    return fixed_target.to_html(tmp_path_factory.mktemp("viewer") / "fixed_target.html")


def test_page_is_small_and_self_contained(page: Path) -> None:
    text = page.read_text(encoding="utf-8")
    assert page.stat().st_size <= 2_000_000  # a 30 s, 3-drone episode
    # Nothing is fetched: no external scripts, styles or images.
    assert re.search(r"<(script|link|img)\b[^>]*\b(src|href)\s*=", text) is None
    assert "three.js authors" in text  # the vendored library's licence notice travels along
    assert "{{" not in text


def test_vendored_three_and_its_licence() -> None:
    vendor = resources.files("uav_env") / "viewer" / "vendor" / "three"
    licence = (vendor / "LICENSE").read_text()
    assert "MIT License" in licence and "three.js authors" in licence
    core = (vendor / "three.core.js").read_text()
    assert f"const REVISION = '{viewer.THREE_VERSION.split('.')[1]}'" in core


def test_page_needs_replays(tmp_path: Path) -> None:
    with pytest.raises(uav_env.ConfigError, match="no replays"):
        viewer.page([])
    with pytest.raises(uav_env.InputTypeError, match="Replay"):
        viewer.page(["x.npz"])  # type: ignore[list-item]


# --- in the browser ---------------------------------------------------------------------------


@pytest.fixture(scope="module")
def browser() -> Iterator[Browser]:
    if find_chromium() is None:
        if os.environ.get("CI", "").lower() == "true":
            pytest.fail(
                "CI=true but no Chromium on PATH: .ci/run installs it (apt-get install "
                "chromium), and the browser tests must run in CI"
            )
        pytest.skip("no Chromium on PATH (apt-get install chromium): browser tests not run")
    with Browser(1000, 800) as b:
        yield b


def _png(data: bytes) -> np.ndarray:
    return np.asarray(Image.open(io.BytesIO(data)).convert("RGB")).astype(np.int16)


def _rect(b: Browser, selector: str) -> dict[str, float]:
    return b.evaluate(
        f"(() => {{ const r = document.querySelector({selector!r}).getBoundingClientRect();"
        " return {x: r.x, y: r.y, w: r.width, h: r.height}; })()"
    )


def _open(b: Browser, path: Path, fragment: str = "") -> None:
    b.errors.clear()
    b.open(path.resolve().as_uri() + fragment, ready=viewer.READY)
    assert b.errors == [] and b.evaluate("uavViewer.errors") == []


def test_page_in_chromium(browser: Browser, page: Path, fixed_target: Replay) -> None:
    t0 = time.perf_counter()
    _open(browser, page)
    wall = time.perf_counter() - t0
    # Opened and drawn at all (the page's own clock, from navigation to the first frame). The
    # bound only catches a page that stalls: it takes 1-2.6 s on this shared machine under
    # load, and a timed test is no benchmark.
    assert 0 < browser.evaluate("uavViewer.readyMs") < 20000, wall
    assert browser.evaluate("uavViewer.duration") == pytest.approx(30.0)
    label = "document.getElementById('time-label').textContent"
    assert browser.evaluate(label).startswith("t = 0.00 s")

    view = _rect(browser, "#scene")
    hud = _rect(browser, "#hud")
    mask = np.zeros((800, 1000), bool)
    mask[int(view["y"]) : int(view["y"] + view["h"]), : int(view["w"])] = True
    mask[: int(hud["y"] + hud["h"]) + 2, : int(hud["x"] + hud["w"]) + 2] = False  # the HUD text

    shot0 = _png(browser.screenshot())
    at0 = browser.evaluate("uavViewer.project()")
    assert browser.evaluate("uavViewer.seek(10)") == pytest.approx(10.0)
    assert browser.evaluate(label).startswith("t = 10.00 s")
    shot10 = _png(browser.screenshot())
    at10 = browser.evaluate("uavViewer.project()")
    changed = (shot0 != shot10).any(axis=2) & mask
    assert changed.sum() > 500  # the 3-D view itself changed, not only the labels
    assert len(at10) == 3 and at10 != at0

    # The HUD reads the replay's own metrics at the frame shown (the file holds more metric
    # columns than the page plots, so a wrong stride shows other frames' or columns' values).
    t = 12.34
    browser.evaluate(f"uavViewer.seek({t})")
    k = int(np.searchsorted(fixed_target.time.astype(np.float32), t, "right")) - 1
    m = fixed_target.metrics[k].astype(np.float32)
    hud_text = browser.evaluate("document.getElementById('hud').textContent")
    assert f"D_T {m[0]:.3f}  D_I {m[1]:.3f}  d_min {m[2]:.3f} m" in hud_text, (k, hud_text)
    browser.evaluate("uavViewer.seek(10)")

    # The drones are drawn where they are: hiding them changes the pixels at each projected
    # position, and those pixels are not the background.
    browser.evaluate("uavViewer.setDronesVisible(false)")
    bare = _png(browser.screenshot())
    browser.evaluate("uavViewer.setDronesVisible(true)")
    for d in at10:
        x, y = round(d["x"]), round(d["y"])
        assert mask[y, x], d
        win = (slice(y - 4, y + 5), slice(x - 4, x + 5))
        drawn = (shot10[win] != bare[win]).any(axis=2)
        assert drawn.sum() >= 10, d
        assert (np.abs(shot10[win] - BACKGROUND).sum(axis=2) > 30).sum() >= 10, d

    # The timeline control: a click at 3/4 of the slider seeks there.
    bar = _rect(browser, "#timeline")
    browser.click(bar["x"] + 0.75 * bar["w"], bar["y"] + bar["h"] / 2)
    t = browser.evaluate("uavViewer.time()")
    assert t == pytest.approx(22.5, abs=1.5)
    assert browser.evaluate(label).startswith(f"t = {t:.2f} s")
    assert browser.evaluate("location.hash") == f"#t={t:.2f}"  # a link to this moment
    # Playback at any speed.
    browser.evaluate("uavViewer.seek(0); uavViewer.setSpeed(16); uavViewer.play()")
    time.sleep(0.5)
    browser.evaluate("uavViewer.pause()")
    assert 1.0 < browser.evaluate("uavViewer.time()") <= 30.0
    assert browser.errors == [] and browser.evaluate("uavViewer.errors") == []

    # A link with #t=12.5 opens at that time.
    _open(browser, page, "#t=12.5")
    assert browser.evaluate("uavViewer.time()") == pytest.approx(12.5)


def test_hud_shows_the_frame_of_the_time_asked_for(browser: Browser, tmp_path: Path) -> None:
    # Seeking a frame's own time (t = k·dt, as typed or in #t=) shows that frame's metrics and
    # status. The float times are a hair above k·dt for about 40 % of the frames, and the HUD
    # showed the frame before for those (frame 2's D_T at t = 0.3 s).
    r = Replay.record(uav_env.parallel_env("member_failure", 3), "pso", 40, seed=0)
    path = r.to_html(tmp_path / "hud.html")
    _open(browser, path)
    ahead = [k for k in range(1, 41) if float(np.float32(r.time[k])) > round(0.1 * k, 1)]
    assert len(ahead) >= 5  # the case the test is about occurs
    for k in range(1, 41):
        browser.evaluate(f"uavViewer.seek({round(0.1 * k, 1)})")
        hud = browser.evaluate("document.getElementById('hud').textContent")
        m = r.metrics[k].astype(np.float32)
        assert f"D_T {m[0]:.3f}  D_I {m[1]:.3f}  d_min {m[2]:.3f} m" in hud, (k, hud)
        assert ("uav_0 failing" in hud) == (r.status[k, 0] == 1), (k, hud)


def test_side_by_side_in_chromium(browser: Browser, tmp_path: Path) -> None:
    env = uav_env.parallel_env("member_failure", 3)
    pso = Replay.record(env, "pso", 300, seed=1)
    apf = Replay.record(env, "apf", 300, seed=1)
    path = pso.to_html(tmp_path / "both.html", apf)
    _open(browser, path, "#t=30")
    drones = browser.evaluate("uavViewer.project()")
    assert [(d["replay"], d["drone"]) for d in drones] == [(r, j) for r in (0, 1) for j in range(3)]
    left = max(d["x"] for d in drones if d["replay"] == 0)
    right = min(d["x"] for d in drones if d["replay"] == 1)
    assert left < right  # side by side, in order
    hud = browser.evaluate("document.getElementById('hud').textContent")
    assert hud.count("uav_0 landed") == 2 and "pso" in hud and "apf" in hud


def test_side_by_side_plot_draws_each_replays_desired_distance(
    browser: Browser, tmp_path: Path
) -> None:
    # n = 3 and n = 10 have different desired radii d_p (SPEC §10): the D_T plot draws each
    # replay's, dashed in its colour. It drew the first replay's only, so the 10 drones seemed
    # to settle 1.2 m off their ring.
    # Seeded: on some seeds the 10 drones come within 0.06 m of their line in 40 steps.
    small = Replay.record(
        uav_env.FleetBatch(1, "fixed_target", 3, num_threads=1), "pso", 40, seed=3
    )
    big = Replay.record(uav_env.FleetBatch(1, "fixed_target", 10, num_threads=1), "pso", 40, seed=3)
    d_p = big.config["geometry"]["target_distance"]
    assert d_p > 3.0 and np.all(big.metrics[:, 0] > d_p + 0.05)  # its curve is off its line
    _open(browser, small.to_html(tmp_path / "sizes.html", big))
    # Two animation frames: any resize after the first frame has been drawn.
    browser.evaluate("new Promise((r) => requestAnimationFrame(() => requestAnimationFrame(r)))")
    panel = browser.evaluate("uavViewer.plotPanels()")[0]
    assert panel["name"] == "D_T"
    plot = _rect(browser, "#plot")
    shot = _png(browser.screenshot())
    x0, x1 = int(plot["x"] + panel["x0"]) + 2, int(plot["x"] + panel["x1"]) - 2

    def row(value: float) -> np.ndarray:
        frac = (value - panel["lo"]) / (panel["hi"] - panel["lo"])
        y = int(plot["y"] + panel["y1"] - (panel["y1"] - panel["y0"]) * frac)
        return shot[y - 1 : y + 2, x0:x1]

    def red(px: np.ndarray) -> float:  # replay 1's colour, #d62728
        return float(((px[..., 0] - px[..., 1]) > 60).any(axis=0).mean())

    def blue(px: np.ndarray) -> float:  # replay 0's colour, #1f77b4
        return float(((px[..., 2] - px[..., 0]) > 60).any(axis=0).mean())

    assert red(row(d_p)) > 0.4, panel  # a dashed line across the panel (4 px on, 3 off)
    assert blue(row(1.9)) > 0.4 and red(row(1.9)) < 0.05, panel


def test_side_by_side_of_different_lengths(browser: Browser, tmp_path: Path) -> None:
    # The shorter replay holds its last frame; the HUD says it ended rather than passing its
    # last values off as those of the time shown.
    long = Replay.record(uav_env.FleetBatch(1, "fixed_target", 3, num_threads=1), "pso", 40, seed=0)
    short = Replay.record(
        uav_env.FleetBatch(1, "fixed_target", 3, num_threads=1), "apf", 20, seed=0
    )
    _open(browser, short.to_html(tmp_path / "lengths.html", long))
    assert browser.evaluate("uavViewer.duration") == pytest.approx(4.0)
    hud = "document.getElementById('hud').textContent"
    browser.evaluate("uavViewer.seek(2)")
    assert "ended" not in browser.evaluate(hud)
    browser.evaluate("uavViewer.seek(3)")
    text = browser.evaluate(hud)
    m = short.metrics[-1].astype(np.float32)
    assert f"apf  ·  D_T {m[0]:.3f}  D_I {m[1]:.3f}  d_min {m[2]:.3f} m  (ended at 2.0 s)" in text
    assert text.count("ended") == 1


def test_browser_reports_page_errors(browser: Browser, tmp_path: Path) -> None:
    # The console-error checks above are only worth something if errors are seen.
    page = tmp_path / "broken.html"
    page.write_text(
        "<!doctype html><script>console.error('boom'); window.ok = true;</script>"
        "<script>undefinedFunction();</script>"
    )
    browser.errors.clear()
    browser.open(page.as_uri(), ready="window.ok")
    assert any("boom" in e for e in browser.errors)
    assert any("undefinedFunction" in e for e in browser.errors)
    with pytest.raises(uav_env.StateError, match="JavaScript error"):
        browser.evaluate("null.x")


def test_view_screenshot_command(
    browser: Browser, fixed_target: Replay, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # `browser` only for its Chromium check: the command starts a browser of its own.
    from uav_env.cli import main

    rp = fixed_target.save(tmp_path / "ft.npz")
    png = tmp_path / "shot.png"
    args = ["view", str(rp), "--screenshot", str(png), "--at", "10", "--size", "400x300"]
    assert main(args) == 0
    with Image.open(png) as im:
        assert im.size == (400, 300)
    capsys.readouterr()
    assert main([*args[:-1], "big"]) == 2
    assert "expected WxH" in capsys.readouterr().err
