"""A 3-D viewer of replays in the browser: one self-contained HTML page per file.

:func:`write_html` turns one or more :class:`~uav_env.replay.Replay` objects into a single
HTML file that works offline (from ``file://``, no server, no network): drones as oriented
bodies with rotor discs, their trails, the target and its desired ring, failed and crashed
members marked, a timeline to scrub and play at any speed, and D_T, D_I and d_min plotted
under the view with a cursor at the current time. Several replays (fleets or planners) are
placed side by side on a shared timeline. ``#t=12.5`` at the end of the page's address opens
it at that time (the address follows the time whenever playback stops).

Rendering uses three.js, vendored unmodified from its npm package in ``vendor/three/``
(with its MIT licence); the page embeds it gzip-compressed and the browser decompresses it
(``DecompressionStream``, in every current browser), which keeps a 30 s page under 1 MB.
"""

from __future__ import annotations

import base64
import gzip
import html
import json
import re
from collections.abc import Sequence
from functools import cache
from importlib import resources
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from uav_env import _core
from uav_env.errors import ConfigError, InputTypeError

if TYPE_CHECKING:
    from uav_env.replay import Replay

__all__ = ["READY", "THREE_VERSION", "page", "screenshot", "write_html"]

#: The vendored three.js release (``vendor/three/``, from the npm package ``three``).
THREE_VERSION = "0.187.0"

_VENDOR = ("three.core.js", "three.module.js", "OrbitControls.js")

# Drawing sizes of the airframes, m: arm length and collision body radius (as in
# rust/params.rs). Small airframes are drawn at least _MIN_ARM so they stay visible next to a
# 2 m ring.
_AIRFRAMES = {"ardrone2": (0.1785, 0.2), "cf2x": (0.0397, 0.06)}
_MIN_ARM = 0.15


def _asset(name: str) -> str:
    return (resources.files("uav_env") / "viewer" / name).read_text(encoding="utf-8")


@cache
def _vendor_blocks() -> tuple[str, ...]:
    """The vendored modules as base64 of gzip (deterministic: no timestamp in the header)."""
    out = []
    for name in _VENDOR:
        raw = (resources.files("uav_env") / "viewer" / "vendor" / "three" / name).read_bytes()
        out.append(base64.b64encode(gzip.compress(raw, compresslevel=9, mtime=0)).decode())
    return tuple(out)


def _b64(a: np.ndarray, dtype: str) -> str:
    return base64.b64encode(
        np.ascontiguousarray(a, dtype=np.dtype(dtype).newbyteorder("<")).tobytes()
    ).decode()


def _desired_d_i(pairs: np.ndarray, status: np.ndarray) -> np.ndarray:
    """Mean desired distance of the active pairs at each frame, (F,) (NaN with fewer than two
    active drones), the reference line of the D_I plot."""
    n = pairs.shape[0]
    iu = np.triu_indices(n, 1)
    if len(iu[0]) == 0:
        return np.full(status.shape[0], np.nan)
    live = status == 0
    both = live[:, iu[0]] & live[:, iu[1]]
    with np.errstate(invalid="ignore", divide="ignore"):
        return (both * pairs[iu]).sum(1) / both.sum(1)


# The metric columns the page plots, in the order of METRICS in viewer.js.
_PLOTTED = ("d_t", "d_i", "d_min")


def _plotted(r: Replay) -> np.ndarray:
    """The plotted columns of `r.metrics`, (F, 3), picked by name: the file's metrics have
    more columns (collisions, E_F), and a fixed stride in the page once read them wrongly."""
    from uav_env.replay import METRIC_NAMES

    return r.metrics[:, [METRIC_NAMES.index(m) for m in _PLOTTED]]


def _payload(r: Replay, label: str) -> dict[str, Any]:
    cfg = r.config
    arm, body = _AIRFRAMES.get(str(cfg["sim"]["airframe"]), (0.18, 0.2))
    pairs = np.asarray(r.meta.get("pair_distances") or np.zeros((r.n_agents, r.n_agents)))
    return {
        "label": label,
        "scenario": r.scenario,
        "policy": r.policy,
        "seed": r.seed,
        "n": r.n_agents,
        "frames": len(r.time),
        "target_distance": float(cfg["geometry"]["target_distance"]),
        "arm": max(arm, _MIN_ARM),
        "collision_distance": 2 * body,
        "time": _b64(r.time, "float32"),
        "positions": _b64(r.positions, "float32"),
        "attitudes": _b64(r.attitudes, "float32"),
        "targets": _b64(r.targets, "float32"),
        "status": _b64(r.status, "uint8"),
        "metrics": _b64(_plotted(r), "float32"),
        "desired_d_i": _b64(_desired_d_i(pairs, r.status), "float32"),
    }


def page(replays: Sequence[Replay] | Replay, title: str | None = None) -> str:
    """The viewer page of `replays` (side by side, shared timeline) as an HTML string."""
    from uav_env.replay import Replay

    if isinstance(replays, Replay):
        replays = [replays]
    replays = list(replays)
    if not replays:
        raise ConfigError("no replays to show; expected at least one Replay")
    for r in replays:
        if not isinstance(r, Replay):
            raise InputTypeError(f"expected Replay objects, got {type(r).__name__}")
    labels = [r.policy if len(replays) > 1 else f"{r.policy} · {r.scenario}" for r in replays]
    if len(set(labels)) < len(labels):
        labels = [f"{r.policy} · {r.scenario} · seed {r.seed}" for r in replays]
    if title is None:
        r = replays[0]
        title = (
            f"{r.scenario} · {r.policy} · seed {r.seed} · {r.n_agents} drones"
            if len(replays) == 1
            else " | ".join(labels)
        )
    data = {
        "title": title,
        "version": _core.__version__,
        "replays": [_payload(r, lab) for r, lab in zip(replays, labels, strict=True)],
    }
    # "</" cannot appear inside a <script> block; "\/" is the same string to JSON.
    data_json = json.dumps(data, allow_nan=False, separators=(",", ":")).replace("</", "<\\/")
    core, module, orbit = _vendor_blocks()
    script = _asset("viewer.js")
    if "</script" in script.lower():
        raise AssertionError("viewer.js must not contain '</script'")  # would end the block
    fields = {
        "VERSION": html.escape(_core.__version__),
        "TITLE": html.escape(title),
        "STYLE": _asset("viewer.css"),
        "DATA": data_json,
        "THREE_VERSION": THREE_VERSION,
        "THREE_LICENSE": html.escape(_asset("vendor/three/LICENSE")).replace("--", "- -"),
        "THREE_CORE": core,
        "THREE_MODULE": module,
        "THREE_ORBIT": orbit,
        "SCRIPT": script,
    }
    # One pass, so text substituted in never gets substituted again.
    return re.sub(r"\{\{([A-Z_]+)\}\}", lambda m: fields[m.group(1)], _asset("viewer.html"))


def write_html(
    replays: Sequence[Replay] | Replay, path: str | Path, title: str | None = None
) -> Path:
    """Write the viewer page of `replays` to `path` and return it (see :func:`page`)."""
    path = Path(path)
    path.write_text(page(replays, title), encoding="utf-8")
    return path


#: JavaScript expression that is true once the viewer has drawn its first frame (or failed).
READY = "window.uavViewer && (window.uavViewer.ready || window.uavViewer.errors.length > 0)"


def screenshot(
    page_path: str | Path,
    png_path: str | Path,
    at: float = 0.0,
    width: int = 1000,
    height: int = 800,
) -> Path:
    """Open a viewer page in headless Chromium, seek to time `at` (s) and save a PNG.

    Needs Chromium (see :func:`uav_env.viewer.browser.find_chromium`); raises
    :class:`~uav_env.StateError` when the page reports an error.
    """
    from uav_env.errors import StateError
    from uav_env.viewer.browser import Browser

    page_path, png_path = Path(page_path).resolve(), Path(png_path)
    with Browser(width, height) as b:
        b.open(page_path.as_uri(), ready=READY)
        b.evaluate(f"uavViewer.seek({float(at)!r})")
        errors = b.errors + (b.evaluate("uavViewer.errors") or [])
        if errors:
            raise StateError(f"the viewer page {page_path} reported errors: {errors}")
        png_path.write_bytes(b.screenshot())
    return png_path
