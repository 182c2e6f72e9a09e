"""Hostile inputs: every call either raises a :class:`uav_env.UavEnvError` within a second or
works correctly; none aborts, hangs or wedges the env.

Each reproduction runs in its own interpreter (:func:`run`): an abort (SIGABRT) or a hang
there fails the test instead of taking pytest down or stalling it.
"""

from __future__ import annotations

import copy
import os
import resource
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

import uav_env
from uav_env import FleetBatch, UavEnvError

ROOT = Path(__file__).resolve().parents[1]
# Where the uav_env under test lives (the checkout, or an unpacked wheel): child interpreters
# import the same one.
PKG_PATH = str(Path(uav_env.__file__).resolve().parents[1])

# Run inside each subprocess: `raises(fn, Error, "text")` checks that fn raises Error (a
# UavEnvError) mentioning `text` within a second.
PRELUDE = """
import time
import numpy as np
import uav_env
import uav_env.experts
from uav_env import FleetBatch

def raises(fn, exc, text="", limit=1.0):
    t0 = time.perf_counter()
    try:
        fn()
    except exc as e:
        took = time.perf_counter() - t0
        assert isinstance(e, uav_env.UavEnvError), type(e).__mro__
        assert text in str(e), f"{text!r} not in {e}"
        assert took < limit, f"took {took:.2f} s"
        return str(e)
    raise AssertionError(f"{fn} did not raise {exc.__name__}")
"""


def run(code: str, timeout: float = 60.0, limit_as: int | None = None) -> str:
    """Run `code` after :data:`PRELUDE` in a fresh interpreter; fail on a crash or a hang."""
    env = {**os.environ, "PYTHONPATH": PKG_PATH}

    def limits() -> None:
        if limit_as is not None:
            resource.setrlimit(resource.RLIMIT_AS, (limit_as, limit_as))

    try:
        p = subprocess.run(
            [sys.executable, "-c", PRELUDE + textwrap.dedent(code) + "\nprint('DONE')"],
            capture_output=True,
            text=True,
            timeout=timeout,
            env=env,
            preexec_fn=limits,
        )
    except subprocess.TimeoutExpired as e:
        pytest.fail(f"hung for {timeout} s: {e.stdout}{e.stderr}")
    assert p.returncode == 0, f"exit {p.returncode}\n{p.stdout}\n{p.stderr}"
    assert p.stdout.rstrip().endswith("DONE"), p.stdout
    return p.stdout


# --- process aborts ---------------------------------------------------------------------


def test_huge_planner_sizes_are_config_errors_not_aborts_or_panics() -> None:
    run("""
        b = FleetBatch(1, seed=0)
        for p in (2**40, 2**62):
            raises(lambda: b.set_planner_config(pso={"particles": p}), uav_env.ConfigError,
                   f"pso.particles = {p} must be a whole number in [1, 10000]")
            # The batch is unchanged and its experts still work.
            assert np.isfinite(b.expert_actions("pso")).all()
        env = uav_env.parallel_env(seed=0)
        raises(lambda: uav_env.experts.PSOExpert(env, planner={"pso": {"particles": 2**40}}),
               uav_env.ConfigError, "pso.particles")
        raises(lambda: b.set_planner_config(pso={"particles": 1000, "iterations": 1001}),
               uav_env.ConfigError, "pso.particles · pso.iterations = 1000 · 1001")
    """)


def test_a_batch_beyond_the_memory_limit_is_refused_with_its_estimate() -> None:
    out = run("""
        msg = raises(lambda: FleetBatch(2**20, n_agents=64, start_min_separation=0.5,
                                        start_half_width=20), uav_env.MemoryLimitError, "GB")
        assert isinstance(uav_env.MemoryLimitError("x"), MemoryError)
        print(msg)
    """)
    assert "1048576 fleets × 64 agents" in out and "the limit is" in out


def test_a_batch_the_system_cannot_hold_is_refused_under_ulimit() -> None:
    # `ulimit -v 4000000` (KiB): FleetBatch(2**20) needs ~7 GB and used to abort.
    out = run(
        """
        print(raises(lambda: FleetBatch(2**20), uav_env.MemoryLimitError,
                     "the system cannot provide it"))
        """,
        limit_as=4_000_000 * 1024,
    )
    assert "1048576 fleets × 3 agents" in out


def test_the_memory_estimate_matches_the_resident_memory() -> None:
    # The estimate the limit is applied to is within a factor of two of what a large batch
    # really takes, as built and once it has stepped (the buffers a step grows, such as the
    # integrate stage's kept parameter packs, count too).
    out = run("""
        def rss():
            return int(open("/proc/self/statm").read().split()[1]) * 4096
        before = rss()
        b = FleetBatch(2**15, seed=0, num_threads=1)
        print("USED", rss() - before)
        a = np.zeros((2**15, 3, b.action_dim), np.float32)
        b.step(a)
        b.step(a)
        print("STEPPED", rss() - before)
        print("EST", uav_env._core.memory_estimate(2**15, "fixed_target", 3, "{}"))
    """)
    used = int(out.split("USED")[1].split()[0])
    stepped = int(out.split("STEPPED")[1].split()[0])
    est = int(out.split("EST")[1].split()[0])
    assert 0.5 * est <= used <= 2.0 * est, (used, est)
    assert 0.5 * est <= stepped <= 2.0 * est, (stepped, est)


# --- hangs ------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("config", "field"),
    [
        ({"sim_dt": 1e-300}, "sim.sim_dt = 1e-300"),
        ({"plan_dt": 1e300}, "sim.plan_dt = 1e300"),
        ({"sim_dt": 1e-12}, "sim.sim_dt = 1e-12"),
        ({"plan_dt": 1e6}, "sim.plan_dt = 1000000"),
        ({"sim_dt": 1e-5 * 1.5, "ctrl_dt": 1e-5 * 1.5, "plan_dt": 0.3}, "substeps per step"),
        ({"start_min_separation": 1e155}, "start.min_separation = 1e155"),
        ({"pso": {"iterations": 10**12}}, "pso.iterations = 1000000000000"),
        ({"mpc": {"scp_iterations": 10**9}}, "mpc.scp_iterations = 1000000000"),
        ({"disturbance": {"impulse_std": 1e10}}, "disturbance.impulse_std = 1e10"),
        ({"episode_time": 1e300}, "sim.episode_time = 1e300"),
    ],
)
def test_configs_that_used_to_hang_are_rejected(config: dict, field: str) -> None:
    run(f"raises(lambda: FleetBatch(1, **{config!r}), uav_env.ConfigError, {field!r})")


def test_expert_thread_counts_follow_the_batch_policy() -> None:
    run("""
        b = FleetBatch(1, seed=0)
        for t in (100_000, 0, -1):
            raises(lambda: uav_env.experts.PSOExpert(b, num_threads=t), uav_env.ConfigError,
                   f"num_threads = {t} must be in [1, 256]")
        raises(lambda: uav_env.experts.PSOExpert(b, num_threads=2.5), uav_env.InputTypeError)
        assert uav_env.experts.PSOExpert(b, num_threads=2).act(b.obs[0]).shape == (3, 2)
    """)


def test_render_of_a_drone_far_away_is_quick() -> None:
    run("""
        from uav_env.render import FleetRenderer
        r = FleetRenderer(target_distance=1.9)
        b = FleetBatch(1, seed=0)
        state = b.global_state()[0].copy()
        state[0] = 9_999.0  # drone 0 at the arena's edge
        t0 = time.perf_counter()
        frame = r.draw(state, b.status[0], 0.0)
        assert time.perf_counter() - t0 < 1.0 and frame.shape == (480, 480, 3)
    """)


def test_a_long_step_and_expert_call_stop_on_ctrl_c() -> None:
    out = run("""
        import os, signal, threading
        # Python raises KeyboardInterrupt only if SIGINT was at its default when it started; a
        # background job of a non-interactive shell (`cmd &` in a script) inherits it ignored.
        signal.signal(signal.SIGINT, signal.default_int_handler)
        # ~6·10⁷ drone-substeps per step: over a second even at 50 M drone-substeps/s.
        b = FleetBatch(4096, seed=0, num_threads=1, sim_dt=1e-5, ctrl_dt=1e-5, plan_dt=0.05)
        a = np.zeros((4096, 3, 2), np.float32)

        def interrupted(fn):
            threading.Timer(0.3, os.kill, (os.getpid(), signal.SIGINT)).start()
            t0 = time.perf_counter()
            try:
                fn()
            except KeyboardInterrupt:
                return time.perf_counter() - t0
            raise AssertionError("not interrupted")

        took = interrupted(lambda: b.step(a))
        assert took < 1.5, took
        # Part of the fleets stepped: the batch says so instead of stepping on.
        raises(lambda: b.step(a), uav_env.StateError, "interrupted part-way")
        b.reset(seed=0)
        e = FleetBatch(64, seed=0, num_threads=1, pso={"particles": 1000, "iterations": 1000})
        took = interrupted(lambda: e.expert_actions("pso"))
        assert took < 1.5, took
        assert np.isfinite(e.expert_actions("apf")).all()
        print("OK")
    """)
    assert "OK" in out


# --- wedged or corrupted state ----------------------------------------------------------


def test_an_aec_action_is_checked_when_given_and_the_cycle_survives() -> None:
    e = uav_env.env(seed=0)
    e.reset(seed=0)
    with pytest.raises(uav_env.NonFiniteError, match="'uav_0'"):
        e.step(np.array([np.nan, 0], np.float32))
    assert e.agent_selection == "uav_0"
    with pytest.raises(uav_env.ShapeError, match=r"'uav_0' has shape \(3,\)"):
        e.step(np.zeros(3, np.float32))
    ref = uav_env.env(seed=0)
    ref.reset(seed=0)
    for _ in range(9):  # three full cycles, identical to an env that never saw a bad action
        for env in (e, ref):
            env.step(np.full(2, 0.5, np.float32))
    np.testing.assert_array_equal(e.observe("uav_1"), ref.observe("uav_1"))
    # A deep copy continues exactly as the original.
    c = copy.deepcopy(e)
    for _ in range(6):
        for env in (e, c):
            env.step(np.full(2, -0.25, np.float32))
    for a in e.agents:
        np.testing.assert_array_equal(e.observe(a), c.observe(a))


def test_returned_arrays_cannot_break_the_batch() -> None:
    b = FleetBatch(2, seed=0)
    ref = FleetBatch(2, seed=0)
    a = np.zeros((2, 3, 2), np.float32)
    o = b.reset(seed=0)
    ref.reset(seed=0)
    assert not o.flags.writeable
    with pytest.raises(ValueError):
        o[0, 0, 0] = 1.0
    o.flags.writeable = False
    with pytest.raises(ValueError):
        b.obs.resize((1,))
    v = b.obs
    v.dtype = np.int32  # retypes the caller's view only
    b.step(a)
    obs, rew, term, trunc = b.step(a)
    r_obs, r_rew, *_ = ref.step(a)
    r_obs, r_rew, *_ = ref.step(a)
    assert obs.dtype == np.float32
    np.testing.assert_array_equal(obs, r_obs)
    np.testing.assert_array_equal(rew, r_rew)
    # copy=True: fresh arrays, kept across steps.
    kept, *_ = b.step(a, copy=True)
    assert kept.flags.writeable and kept.flags.owndata
    before = kept.copy()
    b.step(np.ones((2, 3, 2), np.float32))
    np.testing.assert_array_equal(kept, before)


def test_a_second_thread_is_refused_while_the_batch_works() -> None:
    # The batch releases the GIL while it plans: another thread's call meanwhile must be
    # refused (PyO3's borrow check, documented on FleetBatch), never run alongside it.
    import threading

    b, twin = (FleetBatch(32, seed=0, num_threads=1) for _ in range(2))
    before = b.get_state()
    out: list[np.ndarray] = []
    worker = threading.Thread(target=lambda: out.append(b.expert_actions("mpc")))
    worker.start()
    refused = []
    while worker.is_alive():
        # A reading call, a buffer, and a writing call that changes nothing when it runs.
        for call in (b.get_state, lambda: b.obs, lambda: b.set_state(before)):
            try:
                call()
            except uav_env.StateError as e:
                refused.append(str(e))
    worker.join()
    # Refused with a message that says what happened and what to do, not PyO3's bare
    # "Already borrowed".
    assert refused and all("busy with another thread's call" in m for m in refused), refused[:3]
    assert all("its own" in m for m in refused)
    np.testing.assert_array_equal(out[0], twin.expert_actions("mpc"))
    assert b.get_state() == before
    # An expert object too.
    expert, twin_expert = (uav_env.experts.MPCExpert(b, num_threads=1) for _ in range(2))
    obs = b.obs.reshape(-1, b.obs_dim).copy()
    worker = threading.Thread(target=lambda: out.append(expert.act(obs)))
    worker.start()
    refused = []
    while worker.is_alive():
        try:
            expert.act(obs)
        except uav_env.StateError as e:
            refused.append(str(e))
    worker.join()
    assert refused and all("MPCExpert is busy" in m for m in refused), refused[:3]
    np.testing.assert_array_equal(out[1], twin_expert.act(obs))


def test_every_output_buffer_is_handed_out_read_only() -> None:
    # Each is the batch's own buffer: a writable one would let a caller's write show up in
    # every later reader (the env facades included) until the next step.
    b = FleetBatch(1, seed=0)
    b.step(np.zeros((1, 3, 2), np.float32))
    names = [row[0] for row in uav_env._core.OUTPUTS if hasattr(b, row[0])]
    assert "dead_band" in names and len(names) >= 14
    for name in names:
        v = getattr(b, name)
        assert isinstance(v, np.ndarray) and not v.flags.writeable, name


# --- silent wrong results ---------------------------------------------------------------


@pytest.mark.parametrize(
    ("config", "field"),
    [
        ({"target": {"kind": "fixed", "position": [1e39, 0.0]}}, "target.position[0]"),
        (
            {"target": {"kind": "circle", "center": [0, 0], "radius": 1e300, "angular_speed": 1}},
            "target.radius",
        ),
        (
            {"target": {"kind": "circle", "center": [0, 0], "radius": 1, "angular_speed": 1e300}},
            "target.angular_speed",
        ),
        ({"target_distance": 1e300}, "geometry.target_distance"),
        ({"start_half_width": 1e300}, "start.half_width"),
        ({"pair_distances": [0, 1e300, 1e300, 0]}, "geometry.pair_distances[1]"),
        ({"disturbance": {"wind": [1e300, 0, 0]}}, "disturbance.wind[0]"),
        ({"cost": {"rho": 1e300}}, "cost.rho"),
        ({"cost": {"c": 1e300}}, "cost.c"),
        ({"cost": {"c": 50.0, "sigma": 0.5}}, "cost.c / cost.sigma"),
        ({"reward_scale": 1e300}, "reward.scale"),
        ({"collision_penalty": 1e300}, "reward.collision_penalty"),
        ({"disturbance": {"gust_accel": 1e308}}, "disturbance.gust_accel"),
    ],
)
def test_configs_with_non_finite_outputs_are_rejected(config: dict, field: str) -> None:
    n = 2 if "pair_distances" in config else 3
    with pytest.raises(uav_env.ConfigError, match=f"{_re(field)} = "):
        FleetBatch(1, n_agents=n, **config)


def _re(s: str) -> str:
    import re

    return re.escape(s)


def test_the_strongest_disturbances_allowed_give_finite_outputs() -> None:
    b = FleetBatch(
        4,
        seed=1,
        autoreset="same_step",
        disturbance={
            "gust_accel": 1e3,
            "gust_rate": 1e3,
            "gust_duration": 1.0,
            "impulse_rate": 1e3,
            "impulse_std": 100.0,
            "wind": [100.0, -100.0, 100.0],
            "wind_std": 50.0,
        },
    )
    for _ in range(50):
        obs, rew, _, _ = b.step(b.expert_actions("pso"))
        assert np.isfinite(obs).all() and np.isfinite(rew).all()
        assert np.isfinite(b.position).all() and np.isfinite(b.global_state()).all()
    assert (b.status == 3).any()  # they crashed, cleanly


# --- unclear errors ---------------------------------------------------------------------


@pytest.mark.parametrize(
    ("config", "path"),
    [
        ({"sim_dt": float("nan")}, "sim_dt = nan"),
        ({"sim": {"plan_dt": float("inf")}}, "sim.plan_dt = inf"),
        ({"disturbance": {"wind": [0.0, float("-inf"), 0.0]}}, "disturbance.wind[1] = -inf"),
        ({"pair_distances": np.array([0.0, np.nan, np.nan, 0.0])}, "pair_distances[1] = nan"),
        ({"failures": [{"agent": 0, "time": np.float64("nan")}]}, "failures[0].time = nan"),
    ],
)
def test_a_non_finite_config_value_is_named_by_its_path(config: dict, path: str) -> None:
    with pytest.raises(uav_env.ConfigError, match=_re(path)) as info:
        FleetBatch(1, n_agents=2, **config)
    assert "JSON" not in str(info.value)
    with pytest.raises(uav_env.ConfigError, match=_re(path)):
        uav_env.resolved_config(n_agents=2, **config)


def test_numbers_in_messages_are_short_and_inputs_are_checked() -> None:
    with pytest.raises(uav_env.ConfigError) as info:
        FleetBatch(1, arena_half_width=1e300)
    assert "termination.arena_half_width = 1e300 must be" in str(info.value)
    assert len(str(info.value)) < 300
    b = FleetBatch(2, seed=0)
    with pytest.raises(uav_env.ShapeError, match="rectangular"):
        b.step([[[0, 0], [0]], [[0, 0]]])
    with pytest.raises(uav_env.InputTypeError, match="expert name must be a str"):
        b.expert_actions(None)  # type: ignore[arg-type]
    with pytest.raises(uav_env.ConfigError, match="n_agents = -1"):
        uav_env.resolved_config(n_agents=-1)
    for bad in (3.7, 3.0, "3", True):
        with pytest.raises(uav_env.InputTypeError, match="n_agents must be an int"):
            FleetBatch(1, n_agents=bad)  # type: ignore[arg-type]
    with pytest.raises(uav_env.InputTypeError, match="mappings per section"):
        b.set_planner_config(pso=5)


def test_sb3_seed_survives_copies_and_indices_are_checked() -> None:
    pytest.importorskip("stable_baselines3")
    v = uav_env.vec_env(2, seed=0)
    v.seed(123)
    c = copy.deepcopy(v)
    np.testing.assert_array_equal(c.reset(), v.reset())
    assert v.batch.seed == c.batch.seed == 123
    with pytest.raises(uav_env.ShapeError, match="slot index 99 is out of range"):
        v.get_attr("render_mode", indices=99)
    with pytest.raises(uav_env.ShapeError, match="out of range"):
        v.env_method("expert_actions", indices=[0, -1])
    with pytest.raises(uav_env.InputTypeError):
        v.get_attr("render_mode", indices="0")
    assert v.get_attr("render_mode", indices=[0, 5]) == [None, None]


def _first_obs(make, seed_in_reset: bool) -> np.ndarray:
    env = make(None if seed_in_reset else 7)
    out = env.reset(seed=7) if seed_in_reset else env.reset()
    obs = out[0] if isinstance(out, tuple) else out
    if isinstance(obs, dict):
        return np.stack([obs[k] for k in sorted(obs)])
    return np.asarray(obs)


def test_the_constructor_seed_is_the_first_resets_seed_in_every_facade() -> None:
    # env(seed=s).reset() is env().reset(seed=s) in every facade: PettingZoo, Gymnasium
    # (single and vector) and RLlib started the second episode of s there, while SB3 and
    # TorchRL started the first.
    import gymnasium as gym

    from uav_env.envs.rllib import FleetMultiAgentEnv
    from uav_env.torchrl import FleetEnv

    gid = "uav_env/FixedTarget-v0"
    makers = {
        "pettingzoo": lambda s: uav_env.parallel_env(seed=s),
        "gymnasium": lambda s: gym.make(gid, seed=s),
        "vector": lambda s: gym.make_vec(gid, 3, "vector_entry_point", seed=s),
        "rllib": lambda s: FleetMultiAgentEnv({"num_fleets": 2, "seed": s}),
    }
    for name, make in makers.items():
        np.testing.assert_array_equal(_first_obs(make, False), _first_obs(make, True), err_msg=name)
    # AEC: the first agent's observation after either reset.
    a, b = uav_env.env(seed=7), uav_env.env()
    a.reset()
    b.reset(seed=7)
    np.testing.assert_array_equal(a.observe("uav_1"), b.observe("uav_1"))
    # ... the same first episode as the facades that already did so.
    ref = uav_env.parallel_env(seed=7).reset()[0]["uav_0"]
    np.testing.assert_array_equal(uav_env.vec_env(1, seed=7).reset()[0], ref)
    np.testing.assert_array_equal(
        FleetEnv(1, seed=7).reset()["uav", "observation"][0, 0].numpy(), ref
    )
    # Later resets without a seed still continue the streams.
    e = uav_env.parallel_env(seed=7)
    e.reset()
    assert not np.array_equal(e.reset()[0]["uav_0"], ref)


def test_every_error_class_is_a_uav_env_error() -> None:
    for name in uav_env.errors.__all__:
        assert issubclass(getattr(uav_env.errors, name), UavEnvError)
    assert issubclass(uav_env.InternalError, RuntimeError)


# --- the README -------------------------------------------------------------------------


def _readme_blocks() -> list[str]:
    text = (ROOT / "README.md").read_text()
    blocks, inside, cur = [], False, []
    for line in text.splitlines():
        if line.strip().startswith("```"):
            if inside:
                blocks.append("\n".join(cur))
                inside, cur = False, []
            elif line.strip() == "```python":
                inside = True
            continue
        if inside:
            cur.append(line)
    return blocks


@pytest.mark.parametrize("k", range(len(_readme_blocks())))
def test_the_readme_python_blocks_run(k: int, tmp_path: Path) -> None:
    block = _readme_blocks()[k]
    if "stable_baselines3" in block or "PPO" in block:
        pytest.importorskip("stable_baselines3")
    if "torchrl" in block:
        pytest.importorskip("torchrl")
    if "ray" in block.split():
        pytest.importorskip("ray")
    # Each block alone, in a fresh interpreter, in a scratch directory (they write files).
    env = {**os.environ, "PYTHONPATH": PKG_PATH, "MPLBACKEND": "Agg"}
    p = subprocess.run(
        [sys.executable, "-c", block],
        capture_output=True,
        text=True,
        # Only a hang guard: block 3 (1024 fleets × 300 PSO steps) takes ~80 s on a shared
        # 2-core machine, where 300 s was less than 4× that.
        timeout=900,
        env=env,
        cwd=tmp_path,
    )
    assert p.returncode == 0, f"README block {k} failed:\n{block}\n{p.stderr[-3000:]}"


def test_every_limit_is_documented() -> None:
    text = (ROOT / "docs" / "LIMITS.md").read_text()
    for path, _lo, _hi, open_lo, _integer, why in uav_env._core.LIMITS:
        row = next((line for line in text.splitlines() if line.startswith(f"| `{path}` |")), None)
        assert row is not None, f"docs/LIMITS.md lacks {path}"
        assert why in row, f"docs/LIMITS.md: the reason for {path} differs from rust/limits.rs"
        assert row.split("|")[2].strip()[0] == ("(" if open_lo else "["), path
