"""PettingZoo ParallelEnv / AEC: API conformance, determinism, agent life cycle."""

from __future__ import annotations

import copy
import pickle
import warnings

import numpy as np
import pytest
from pettingzoo.test import (
    api_test,
    max_cycles_test,
    parallel_api_test,
    parallel_seed_test,
    performance_benchmark,
    render_test,
    seed_test,
)

import uav_env
from uav_env.envs.pettingzoo import UavParallelEnv, env, parallel_env


@pytest.fixture(autouse=True)
def _quiet() -> None:
    # PettingZoo warns that Box(-inf, inf) observation bounds are "probably too low/high";
    # unbounded SI-unit observations are the documented design.
    warnings.filterwarnings("ignore", message=".*observation space value is.*infinity")


@pytest.mark.parametrize("n", [1, 3, 7])
@pytest.mark.parametrize("scenario", uav_env.SCENARIOS)
def test_parallel_api(scenario: str, n: int) -> None:
    parallel_api_test(parallel_env(scenario, n, seed=n), num_cycles=1000)


# PettingZoo's own battery, on both envs, for every scenario.


@pytest.mark.parametrize("scenario", uav_env.SCENARIOS)
def test_aec_api(scenario: str) -> None:
    api_test(env(scenario, 3, seed=0), num_cycles=400)


@pytest.mark.parametrize("scenario", uav_env.SCENARIOS)
def test_pettingzoo_seed_tests(scenario: str) -> None:
    # Both only compare short stretches (parallel_seed_test the first step, see
    # test_multi_step_determinism for 400 steps with a reset).
    seed_test(lambda: env(scenario, 3), num_cycles=100)
    parallel_seed_test(lambda: parallel_env(scenario, 3), num_cycles=100)


class _Module:
    """A scenario's envs as the module PettingZoo's max_cycles_test expects."""

    def __init__(self, scenario: str) -> None:
        self.scenario = scenario

    def parallel_env(self, **kwargs: object) -> UavParallelEnv:
        return parallel_env(self.scenario, 3, seed=0, **kwargs)

    def env(self, **kwargs: object) -> object:
        return env(self.scenario, 3, seed=0, **kwargs)


@pytest.mark.parametrize("scenario", uav_env.SCENARIOS)
def test_pettingzoo_max_cycles_test(scenario: str) -> None:
    max_cycles_test(_Module(scenario))


@pytest.mark.parametrize("scenario", uav_env.SCENARIOS)
def test_pettingzoo_render_test(scenario: str) -> None:
    with warnings.catch_warnings():
        # "human" on a headless (Agg) backend draws nothing and says so.
        warnings.filterwarnings("ignore", message=".*interactive matplotlib backend.*")
        render_test(lambda render_mode=None: env(scenario, 3, seed=0, render_mode=render_mode))


@pytest.mark.parametrize("scenario", uav_env.SCENARIOS)
def test_pettingzoo_performance_benchmark(scenario: str, capsys: pytest.CaptureFixture) -> None:
    # Runs for 5 s (PettingZoo's fixed budget) and prints its rates.
    performance_benchmark(env(scenario, 3, seed=0))
    out = capsys.readouterr().out
    turns = float(out.split(" turns per second")[0].split()[-1])
    assert "Finished performance benchmark" in out and turns > 1000, out


def test_max_cycles_sets_the_episode_length() -> None:
    e = parallel_env("switching_target", 2, seed=0, max_cycles=7)
    assert e.max_cycles == e.batch.max_steps == 7
    assert e.batch.config["sim"]["episode_time"] == pytest.approx(
        7 * e.batch.config["sim"]["plan_dt"]
    )
    e.reset(seed=0)
    for k in range(1, 8):
        _, _, term, trunc, _ = e.step({a: np.zeros(2, np.float32) for a in e.agents})
        assert all(trunc.values()) == (k == 7) and not any(term.values())
    assert e.agents == []
    clone = pickle.loads(pickle.dumps(e))
    assert (
        clone.max_cycles == 7
        and clone.batch.config["sim"]["episode_time"] == e.batch.config["sim"]["episode_time"]
    )
    cfg = uav_env.resolved_config("fixed_target")
    assert parallel_env("fixed_target").max_cycles == round(
        cfg["sim"]["episode_time"] / cfg["sim"]["plan_dt"]
    )
    with pytest.raises(uav_env.ConfigError, match="max_cycles and episode_time"):
        parallel_env(max_cycles=5, episode_time=2.0)
    with pytest.raises(uav_env.ConfigError, match="max_cycles = 0"):
        env(max_cycles=0)
    with pytest.raises(uav_env.InputTypeError, match="max_cycles must be an int"):
        parallel_env(max_cycles=2.5)


def _assert_same(a: object, b: object) -> None:
    if isinstance(a, dict):
        assert isinstance(b, dict) and a.keys() == b.keys()
        for k in a:
            _assert_same(a[k], b[k])
    elif isinstance(a, (tuple, list)):
        assert isinstance(b, (tuple, list)) and len(a) == len(b)
        for x, y in zip(a, b, strict=True):
            _assert_same(x, y)
    elif isinstance(a, np.ndarray):
        np.testing.assert_array_equal(a, b)
    else:
        assert a == b or (a != a and b != b), (a, b)  # NaN == NaN here


def _rollout(e: UavParallelEnv, seed: int, steps: int) -> list[tuple]:
    rng = np.random.default_rng(seed)
    out: list[tuple] = [e.reset(seed=seed)]
    for _ in range(steps):
        if not e.agents:
            out.append(e.reset())
            continue
        acts = {a: rng.uniform(-1, 1, e.action_space(a).shape).astype(np.float32) for a in e.agents}
        out.append(e.step(acts))
    return out


@pytest.mark.parametrize("scenario", ["disturbance", "member_failure", "moving_target"])
def test_multi_step_determinism(scenario: str) -> None:
    """Same seed ⇒ identical obs, rewards, flags and infos over 400 steps (with a reset)."""
    a = _rollout(parallel_env(scenario, 3, seed=5, episode_time=20.0), 11, 400)
    b = _rollout(parallel_env(scenario, 3, episode_time=20.0), 11, 400)
    assert len(a) == len(b) == 401
    for x, y in zip(a, b, strict=True):
        _assert_same(x, y)
    c = _rollout(parallel_env(scenario, 3, episode_time=20.0), 12, 10)
    assert not np.array_equal(a[0][0]["uav_0"], c[0][0]["uav_0"])


def test_reset_without_seed_continues_streams() -> None:
    e = parallel_env("fixed_target", 3, seed=3)
    o1, _ = e.reset(seed=3)
    o2, _ = e.reset()
    o3, _ = e.reset(seed=3)
    np.testing.assert_array_equal(o1["uav_0"], o3["uav_0"])
    assert not np.array_equal(o1["uav_0"], o2["uav_0"])


def test_member_failure_agent_leaves() -> None:
    e = parallel_env("member_failure", 3, seed=0)  # uav_0 fails at t = 3 s (step 30)
    e.reset(seed=0)
    zero = np.zeros(2, np.float32)
    for k in range(1, 40):
        live = list(e.agents)
        obs, rew, term, trunc, infos = e.step({a: zero for a in live})
        assert set(obs) == set(rew) == set(term) == set(trunc) == set(infos) == set(live)
        if k < 30:
            assert e.agents == ["uav_0", "uav_1", "uav_2"]
        if k == 30:
            assert term == {"uav_0": True, "uav_1": False, "uav_2": False}
            assert (
                infos["uav_0"]["alive"] is False
                and uav_env.STATUS_NAMES[infos["uav_0"]["status"]] == "failing"
            )
            assert e.agents == ["uav_1", "uav_2"]
    # Actions for a done agent are ignored rather than rejected.
    e.step({"uav_0": zero, "uav_1": zero, "uav_2": zero})
    assert e.agents == ["uav_1", "uav_2"]


def test_time_limit_truncates_everyone() -> None:
    e = parallel_env("fixed_target", 2, seed=0, episode_time=1.0)
    e.reset()
    for _ in range(9):
        _, _, term, trunc, _ = e.step({a: np.zeros(2, np.float32) for a in e.agents})
        assert not any(trunc.values())
    _, _, term, trunc, infos = e.step({a: np.zeros(2, np.float32) for a in e.agents})
    assert trunc == {"uav_0": True, "uav_1": True} and not any(term.values())
    assert e.agents == [] and infos["uav_0"]["time"] == pytest.approx(1.0)


def test_infos_spaces_state_metadata() -> None:
    e = parallel_env("moving_target", 4, seed=1)
    obs, infos = e.reset()
    assert e.possible_agents == [f"uav_{i}" for i in range(4)]
    assert e.metadata["name"] and e.metadata["render_fps"] == 10
    assert set(e.metadata["render_modes"]) == {"human", "rgb_array"}
    for a in e.agents:
        assert obs[a].dtype == np.float32 and e.observation_space(a).contains(obs[a])
        assert e.observation_space(a) is e.observation_space(a)
        assert e.action_space(a).shape == (2,)
        info = infos[a]
        assert info["position"].shape == (3,) and info["target_position"].shape == (3,)
        assert isinstance(info["cost"], float) and info["alive"] is True
    s = e.state()
    assert s.shape == e.state_space.shape == (4 * 14 + 6,) and e.state_space.contains(s)
    m = e.fleet_metrics()
    assert set(m) == {"d_t", "d_i", "d_min", "collisions", "e_f"}
    # Returned observations are copies, not views of the batch buffers.
    o0 = obs["uav_0"].copy()
    e.step({a: np.ones(2, np.float32) for a in e.agents})
    np.testing.assert_array_equal(obs["uav_0"], o0)


@pytest.mark.parametrize(
    ("config", "dim"), [({}, 2), ({"planning_3d": True}, 3), ({"action_mode": "thrust_rates"}, 4)]
)
def test_action_dims(config: dict, dim: int) -> None:
    e = parallel_env("fixed_target", 2, seed=0, **config)
    e.reset()
    assert e.action_space("uav_1").shape == (dim,)
    e.step({a: e.action_space(a).sample() for a in e.agents})


def test_pickle_and_deepcopy_rebuild() -> None:
    e = parallel_env("member_failure", 3, seed=9, render_mode="rgb_array", episode_time=5.0)
    for clone in (pickle.loads(pickle.dumps(e)), copy.deepcopy(e)):
        assert isinstance(clone, UavParallelEnv) and clone.render_mode == "rgb_array"
        o1, _ = e.reset(seed=4)
        o2, _ = clone.reset(seed=4)
        np.testing.assert_array_equal(o1["uav_2"], o2["uav_2"])
        assert clone.batch.config["sim"]["episode_time"] == 5.0


def test_expert_actions_dict_or_not_implemented() -> None:
    e = parallel_env("fixed_target", 3, seed=0)
    e.reset()
    try:
        acts = e.expert_actions("apf")
    except uav_env.ConfigError as err:
        if "not implemented" in str(err):
            pytest.skip("experts not implemented yet")
        raise
    assert set(acts) == set(e.agents)
    e.step(acts)


def _is_numeric(v: object) -> bool:
    if isinstance(v, np.ndarray):
        return v.dtype.kind in "biuf"
    return isinstance(v, (bool, int, float, np.bool_, np.integer, np.floating))


@pytest.mark.parametrize("scenario", uav_env.SCENARIOS)
def test_every_info_is_numeric(scenario: str) -> None:
    # Libraries turn infos into tensors (TorchRL's PettingZooWrapper): no strings.
    e = parallel_env(scenario, 3, seed=0)
    _, infos = e.reset(seed=0)
    seen_status: set[int] = set()
    for _ in range(60):
        for info in infos.values():
            assert all(_is_numeric(v) for v in info.values()), info
            seen_status.add(info["status"])
        if not e.agents:
            break
        _, _, _, _, infos = e.step({a: e.action_space(a).sample() for a in e.agents})
    assert seen_status <= set(range(len(uav_env.STATUS_NAMES)))
    if scenario == "member_failure":
        assert uav_env.STATUS_NAMES.index("failing") in seen_status


def test_aec_observe_names_unknown_and_removed_agents() -> None:
    e = env("member_failure", 3, seed=0)  # uav_0 fails at t = 3 s (step 30)
    e.reset(seed=0)
    with pytest.raises(uav_env.UnknownAgentError, match=r"'uav_9'; expected one of \['uav_0'"):
        e.observe("uav_9")
    with pytest.raises(uav_env.UnknownAgentError, match="unknown agent"):
        e.observe(["uav_0"])  # type: ignore[arg-type]
    zero = np.zeros(2, np.float32)
    while "uav_0" in e.agents:
        _, _, term, trunc, _ = e.last()
        e.step(None if term or trunc else zero)
    for _ in range(2 * len(e.agents)):  # one more cycle: its observations leave uav_0 out
        e.step(zero)
    with pytest.raises(uav_env.StateError, match=r"'uav_0' has no observation now"):
        e.observe("uav_0")
    assert e.observe("uav_1").shape == e.observation_space("uav_1").shape


def test_render_fps_is_one_frame_per_step_for_slow_steps(tmp_path: object) -> None:
    # round(1 / plan_dt) gave render_fps 0 for plan_dt > 2 s: record_episode (and Gymnasium's
    # RecordVideo) then could not write the video; 1.5 s steps played at 1 fps, not 2/3.
    import gymnasium as gym

    assert parallel_env().metadata["render_fps"] == 10
    assert isinstance(parallel_env().metadata["render_fps"], int)
    for dt in (1.5, 2.5):
        cfg = {"plan_dt": dt, "episode_time": 3 * dt}
        for e in (
            parallel_env(**cfg),
            gym.make("uav_env/FixedTarget-v0", **cfg),
            gym.make_vec(
                "uav_env/FixedTarget-v0", 2, vectorization_mode="vector_entry_point", **cfg
            ),
        ):
            assert e.metadata["render_fps"] == pytest.approx(1 / dt)
    e = parallel_env(render_mode="rgb_array", plan_dt=2.5, episode_time=5.0)
    assert uav_env.record_episode(e, tmp_path / "slow.gif", seed=0).exists()  # type: ignore[operator]
