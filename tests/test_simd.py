"""Run-time SIMD dispatch: every kernel level gives bit-identical trajectories.

Each level runs in a fresh interpreter forced by UAV_ENV_SIMD (the level is fixed once per
process). Baseline and the default level always run; a level the CPU lacks is skipped.
"""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

import uav_env

# Where the uav_env under test lives (the checkout, or an unpacked wheel): the children import
# the same one, from a directory that holds nothing else.
PKG_PATH = Path(uav_env.__file__).resolve().parents[1]
LEVELS = ("baseline", "avx2", "avx512")

# Hashes what a level could change: observations and rewards (f32), positions and
# velocities (f64) every step, and the whole f64 state (get_state) every 25 steps. Random
# actions beyond [-1, 1]; disturbance gusts; 7 fleets of 3 agents (21 drones: packs shared
# between fleets and a partial last pack at every width) and 8 fleets of 6; both action modes,
# so the rate controller runs too; episodes end and restart (crashes, time limit). One digest
# per kernel precision (sim.precision): f32 lanes (the default) and f64 lanes.
DIGEST = """
import hashlib, sys
import numpy as np
import uav_env
print(uav_env.simd_level())
for precision in ("f32", "f64"):
    h = hashlib.sha256()
    for e, n, mode in ((7, 3, "displacement"), (8, 6, "thrust_rates")):
        b = uav_env.FleetBatch(e, "disturbance", n_agents=n, seed=11, num_threads=1,
                               sim={"action_mode": mode, "episode_time": 10.0,
                                    "precision": precision})
        rng = np.random.default_rng(5)
        h.update(b.reset(seed=11).tobytes())
        for t in range(300):
            a = rng.uniform(-1.2, 1.2, (b.num_fleets, n, b.action_dim)).astype(np.float32)
            obs, rew, term, trunc = b.step(a)
            for x in (obs, rew, term, trunc, b.position, b.velocity):
                h.update(np.ascontiguousarray(x).tobytes())
            if t % 25 == 0:
                h.update(b.get_state())
    print(precision, h.hexdigest())
"""


def run(level: str | None, code: str = DIGEST) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "PYTHONPATH": str(PKG_PATH)}
    env.pop("UAV_ENV_SIMD", None)
    if level is not None:
        env["UAV_ENV_SIMD"] = level
    return subprocess.run(
        [sys.executable, "-c", textwrap.dedent(code)],
        capture_output=True,
        text=True,
        timeout=300,
        env=env,
        cwd=PKG_PATH,
    )


def digest(level: str | None) -> tuple[str, dict[str, str]]:
    """(level reported by the child, {precision: digest})."""
    p = run(level)
    assert p.returncode == 0, f"level {level}: exit {p.returncode}\n{p.stdout}\n{p.stderr}"
    reported, *rows = p.stdout.splitlines()
    return reported, dict(row.split() for row in rows)


@pytest.fixture(scope="module")
def baseline() -> dict[str, str]:
    reported, h = digest("baseline")
    assert reported == "baseline"
    # The precision is really applied: the two kernels' trajectories differ.
    assert set(h) == {"f32", "f64"} and h["f32"] != h["f64"]
    return h


def test_levels_are_reported_and_the_default_is_the_widest() -> None:
    levels = uav_env.simd_levels()
    assert levels[0] == "baseline"
    assert set(levels) <= set(LEVELS)
    assert list(levels) == [lv for lv in LEVELS if lv in levels], "narrowest first"
    reported, _ = digest(None)
    assert reported == levels[-1]


@pytest.mark.parametrize("level", LEVELS[1:])
def test_every_level_matches_the_baseline_bit_for_bit(baseline: dict[str, str], level: str) -> None:
    if level not in uav_env.simd_levels():
        pytest.skip(f"this CPU cannot run the {level} kernel")
    reported, h = digest(level)
    assert reported == level
    assert h == baseline, f"{level} trajectory differs from baseline"


def test_the_default_level_matches_the_baseline(baseline: dict[str, str]) -> None:
    # The default level runs even where the parametrised cases above skip.
    _, h = digest(None)
    assert h == baseline


# An unknown name everywhere; a level this CPU lacks only where there is one (none on an
# AVX-512 machine: asking for a level it has is the digest test above).
@pytest.mark.parametrize(
    ("value", "message"),
    [
        ("avx9", "not a SIMD level"),
        *[(lv, "cannot run") for lv in LEVELS[1:] if lv not in uav_env.simd_levels()],
    ],
)
def test_a_bad_or_unavailable_level_fails_the_import(value: str, message: str) -> None:
    p = run(value, "import uav_env")
    assert p.returncode != 0
    assert "ValueError" in p.stderr and message in p.stderr, p.stderr
