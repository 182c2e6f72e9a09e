"""Logging to Rerun (the [viz] extra): live from a batch and from a replay, read back."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

import uav_env
from uav_env.replay import Replay

if os.environ.get("CI", "").lower() == "true":
    import rerun as rr  # CI installs the [viz] extra: a missing rerun-sdk is a failure there
else:
    rr = pytest.importorskip("rerun", reason="rerun-sdk not installed (pip install -e .[viz])")


def _rows(path: Path) -> dict[str, int]:
    """Rows logged per entity path in a .rrd file (temporal data only)."""
    from rerun.chunk import RrdReader

    rows: dict[str, int] = {}
    for chunk in RrdReader(path).stream().to_chunks():
        if not chunk.is_static and "sim_time" in chunk.timeline_names:
            rows[chunk.entity_path] = rows.get(chunk.entity_path, 0) + chunk.num_rows
    return rows


def test_log_replay(tmp_path: Path) -> None:
    from uav_env.viz import log_replay

    r = Replay.record(uav_env.parallel_env("member_failure"), "pso", 60, seed=0)
    rec = rr.RecordingStream("uav_env_test")
    rec.save(tmp_path / "mf.rrd")
    assert log_replay(r, rec) is rec
    rec.disconnect()  # closes the file (with its footer)
    rows = _rows(tmp_path / "mf.rrd")
    for entity in ("drones", "target", "ring", "metrics/d_t", "metrics/d_i", "metrics/d_min"):
        assert rows.get(f"/member_failure/pso/{entity}") == 61, (entity, rows)
    # The boxes sit where the drones are, turned by their attitudes ((x, y, z, w) in Rerun).
    from rerun.chunk import RrdReader

    frames = []
    for chunk in RrdReader(tmp_path / "mf.rrd").stream().to_chunks():
        if chunk.entity_path == "/member_failure/pso/drones" and not chunk.is_static:
            rb = chunk.to_record_batch()
            times = rb.column("sim_time").to_pylist()
            centres = rb.column("Boxes3D:centers").to_pylist()
            quats = rb.column("Boxes3D:quaternions").to_pylist()
            frames += list(zip(times, centres, quats, strict=True))
    frames.sort(key=lambda f: f[0])
    _, centres, quats = frames[40]
    np.testing.assert_allclose(centres, r.positions[40], atol=1e-6)
    np.testing.assert_allclose(quats, r.attitudes[40][:, [1, 2, 3, 0]], atol=1e-7)


def test_live_logger(tmp_path: Path) -> None:
    from uav_env.viz import RerunLogger

    rec = rr.RecordingStream("uav_env_test")
    rec.save(tmp_path / "live.rrd")
    b = uav_env.FleetBatch(2, "disturbance", 3, seed=0)
    log = RerunLogger(rec, prefix="runs/a")
    b.reset(seed=0)
    log.log(b, fleet=1)
    for _ in range(10):
        b.step(b.expert_actions("pso"))
        log.log(b, fleet=1)
    rec.disconnect()  # closes the file (with its footer)
    assert _rows(tmp_path / "live.rrd")["/runs/a/drones"] == 11
    with pytest.raises(uav_env.ConfigError, match="fleet = 2"):
        log.log(b, fleet=2)
    with pytest.raises(uav_env.InputTypeError, match="cannot log"):
        log.log(object())
