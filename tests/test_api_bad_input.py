"""Bad input through every facade raises the exception tree's errors, says what was expected,
and leaves the env as it was: a following valid step equals that of a twin env that never saw
the bad call."""

from __future__ import annotations

import warnings
from collections.abc import Callable
from typing import Any

import gymnasium as gym
import numpy as np
import pytest

import uav_env
from uav_env import (
    ConfigError,
    FleetBatch,
    InputTypeError,
    NonFiniteError,
    ShapeError,
    StateError,
    UavEnvError,
    UnknownAgentError,
    UnknownScenarioError,
)
from uav_env.envs.gymnasium import UavGymEnv, UavGymVectorEnv
from uav_env.envs.pettingzoo import env as aec_env
from uav_env.envs.pettingzoo import parallel_env
from uav_env.envs.registration import register_envs
from uav_env.experts import make_expert

register_envs()

NAN = float("nan")


@pytest.fixture(autouse=True)
def _quiet() -> None:
    warnings.filterwarnings("ignore", message=".*infinity.*")
    warnings.filterwarnings("ignore", message=".*not in the possible render_modes.*")


def _same(a: Any, b: Any) -> None:
    if isinstance(a, dict):
        assert a.keys() == b.keys()
        for k in a:
            _same(a[k], b[k])
    elif isinstance(a, (tuple, list)):
        assert len(a) == len(b)
        for x, y in zip(a, b, strict=True):
            _same(x, y)
    elif isinstance(a, np.ndarray):
        np.testing.assert_array_equal(a, b)
    else:
        assert a == b or (a != a and b != b)


# --- PettingZoo -----------------------------------------------------------------------------

ZERO2 = np.zeros(2, np.float32)
OK = {"uav_0": ZERO2, "uav_1": ZERO2, "uav_2": ZERO2}
PZ_BAD: list[tuple[str, Any, type[Exception], str]] = [
    ("unknown agent", {**OK, "uav_9": ZERO2}, UnknownAgentError, r"'uav_9'.*live agents are"),
    ("typo", {"uav0": ZERO2, "uav_1": ZERO2, "uav_2": ZERO2}, UnknownAgentError, "uav0"),
    ("missing", {"uav_0": ZERO2, "uav_1": ZERO2}, UnknownAgentError, r"'uav_2'.*expected one"),
    ("shape", {**OK, "uav_1": np.zeros(3)}, ShapeError, r"'uav_1'.*\(3,\), expected \(2,\)"),
    ("scalar", {**OK, "uav_1": 0.5}, ShapeError, r"expected \(2,\)"),
    ("dtype", {**OK, "uav_2": np.array(["a", "b"])}, InputTypeError, "must be numeric"),
    ("ragged", {**OK, "uav_2": [[0.0], [1.0, 2.0]]}, InputTypeError, "numeric array"),
    ("nan", {**OK, "uav_0": np.array([NAN, 0.0])}, NonFiniteError, "expected finite"),
    ("inf", {**OK, "uav_0": np.array([np.inf, 0.0])}, NonFiniteError, "expected finite"),
    ("not a dict", [ZERO2] * 3, InputTypeError, r"dict \{agent: action\}"),
]


@pytest.mark.parametrize(("case", "actions", "err", "match"), PZ_BAD, ids=[c[0] for c in PZ_BAD])
def test_pettingzoo_bad_actions(case: str, actions: Any, err: type, match: str) -> None:
    e, twin = parallel_env("disturbance", 3, seed=1), parallel_env("disturbance", 3, seed=1)
    e.reset(seed=2)
    twin.reset(seed=2)
    e.step(OK)
    twin.step(OK)
    with pytest.raises(err, match=match) as info:
        e.step(actions)
    assert isinstance(info.value, UavEnvError)
    good = {a: np.full(2, 0.4, np.float32) for a in OK}
    _same(e.step(good), twin.step(good))
    assert e.agents == twin.agents


def test_float64_actions_beyond_float32_are_clipped_not_called_non_finite() -> None:
    # 1e300 is finite: like 1e30 it is clipped to the action box; only NaN and inf are refused.
    b, ref = FleetBatch(1, seed=0), FleetBatch(1, seed=0)
    huge = np.full((1, 3, 2), 1e300)
    huge[0, 1] = -1e300
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no cast-overflow warning either
        obs, *_ = b.step(huge)
    ref_obs, *_ = ref.step(np.clip(huge, -1, 1).astype(np.float32))
    np.testing.assert_array_equal(obs, ref_obs)
    e = parallel_env(seed=0)
    e.reset(seed=0)
    e.step({a: np.full(2, 1e300) for a in e.agents})
    huge[0, 0, 0] = np.inf
    with pytest.raises(NonFiniteError, match="non-finite"):
        b.step(huge)


def test_pettingzoo_step_when_done_or_before_reset() -> None:
    e = parallel_env("fixed_target", 2, seed=0, episode_time=0.2)
    with pytest.raises(StateError, match="call reset"):
        e.step({"uav_0": ZERO2, "uav_1": ZERO2})
    e.reset()
    e.step({"uav_0": ZERO2, "uav_1": ZERO2})
    e.step({"uav_0": ZERO2, "uav_1": ZERO2})
    assert e.agents == []
    with pytest.raises(StateError, match="no live agents"):
        e.step({})
    with pytest.raises(UnknownAgentError, match="expected one of"):
        e.observation_space("uav_7")
    with pytest.raises(ConfigError, match=r"seed .* must be in"):
        e.reset(seed=-1)
    with pytest.raises(InputTypeError, match="seed must be an int"):
        e.reset(seed="1")  # type: ignore[arg-type]
    with pytest.raises(InputTypeError, match="options must be a dict"):
        e.reset(options=3)  # type: ignore[arg-type]


def test_aec_bad_action() -> None:
    e = aec_env("fixed_target", 2, seed=0)
    e.reset(seed=0)
    e.step(ZERO2)
    with pytest.raises(ShapeError, match="expected"):
        e.step(np.zeros(5))  # the last agent's turn steps the parallel env


BAD_CONFIGS: list[tuple[dict[str, Any], type[Exception], str]] = [
    ({"scenario": "nope"}, UnknownScenarioError, "valid scenarios are"),
    ({"n_agents": 0}, ConfigError, r"must be in \[1, 1024\]"),
    ({"n_agents": 2.5}, InputTypeError, "must be an int"),
    ({"seed": -3}, ConfigError, "must be in"),
    ({"render_mode": "ascii"}, ConfigError, "expected None or one of"),
    ({"sim_dt": -1.0}, ConfigError, r"must be a finite number in \[1e-5, 0.02\]"),
    ({"no_such_field": 1}, ConfigError, "unexpected keyword argument 'no_such_field'"),
    ({"gains": {"zeta": "x"}}, ConfigError, "expected f64"),
    ({"gains": {"zetta": 1.0}}, ConfigError, "expected one of"),
    ({"sim_dt": 10**400}, ConfigError, "sim_dt = an integer of 401 digits is out of range"),
    ({"pso": {"particles": 2**70}}, ConfigError, r"pso.particles = 1180591620717411303424 is out"),
]


@pytest.mark.parametrize(("kwargs", "err", "match"), BAD_CONFIGS)
@pytest.mark.parametrize(
    "factory",
    [
        parallel_env,
        UavGymEnv,
        lambda **k: UavGymVectorEnv(num_envs=2, **k),
        lambda **k: gym.make("uav_env/FixedTarget-v0", **k),
    ],
    ids=["parallel_env", "gym", "vector", "gym.make"],
)
def test_bad_config(factory: Callable[..., Any], kwargs: dict, err: type, match: str) -> None:
    with pytest.raises(err, match=match):
        factory(**kwargs)


def _constructors() -> list[tuple[str, Callable[..., Any]]]:
    """Every public constructor that forwards keyword arguments to the configuration."""
    out: list[tuple[str, Callable[..., Any]]] = [
        ("FleetBatch", uav_env.FleetBatch),
        ("resolved_config", uav_env.resolved_config),
        ("parallel_env", parallel_env),
        ("env", aec_env),
        ("UavParallelEnv", uav_env.UavParallelEnv),
        ("UavGymEnv", UavGymEnv),
        ("UavGymVectorEnv", lambda **k: UavGymVectorEnv(2, **k)),
        ("UavGymEnv", lambda **k: gym.make("uav_env/FixedTarget-v0", **k)),
        (
            "UavGymVectorEnv",
            lambda **k: gym.make_vec(
                "uav_env/FixedTarget-v0", 2, vectorization_mode="vector_entry_point", **k
            ),
        ),
        ("PSOExpert", lambda **k: make_expert("pso", **k)),
        ("MPCExpert", lambda **k: make_expert("mpc", **k)),
    ]
    # The extras' constructors are checked where the extra is installed.
    try:
        from uav_env.envs import sb3
    except ImportError:
        pass
    else:
        out += [
            ("vec_env", sb3.vec_env),
            ("UavSB3VecEnv", sb3.UavSB3VecEnv),
            ("mixed_vec_env", lambda **k: sb3.mixed_vec_env(["fixed_target"], 1, **k)),
        ]
    try:
        from uav_env.envs.torchrl import FleetEnv
    except ImportError:
        pass
    else:
        out.append(("FleetEnv", FleetEnv))
    return out


@pytest.mark.parametrize(("owner", "factory"), _constructors(), ids=lambda x: str(x)[:20])
def test_unknown_keyword_is_a_type_error(owner: str, factory: Callable[..., Any]) -> None:
    # TorchRL's GymEnv probes `frameskip` and retries without it on exactly this wording.
    with pytest.raises(
        TypeError, match=rf"^{owner}\(\) got an unexpected keyword argument 'frameskip'"
    ):
        factory(frameskip=4)
    with pytest.raises(uav_env.UnknownArgumentError, match="did you mean 'sim_dt'") as e:
        factory(sim_dtt=0.01)
    assert isinstance(e.value, ConfigError) and isinstance(e.value, TypeError)
    assert "plan_dt" in str(e.value)  # the valid fields are listed


def test_torchrl_frameskip_probe_wording() -> None:
    # The substring TorchRL's GymEnv looks for (torchrl/envs/libs/gym.py).
    with pytest.raises(TypeError) as e:
        gym.make("uav_env/MemberFailure-v0", frameskip=1)
    assert "unexpected keyword argument 'frameskip'" in str(e.value)


# --- Gymnasium single env -------------------------------------------------------------------

GYM_BAD: list[tuple[str, Any, type[Exception], str]] = [
    ("shape", np.zeros(5), ShapeError, r"expected \(6,\) .* or \(3, 2\)"),
    ("batched", np.zeros((1, 6)), ShapeError, r"expected \(6,\)"),
    ("dtype", np.array(["a"] * 6), InputTypeError, "must be numeric"),
    ("nan", np.array([0, 0, NAN, 0, 0, 0]), NonFiniteError, r"flat index 2\); expected finite"),
]


@pytest.mark.parametrize(("case", "action", "err", "match"), GYM_BAD, ids=[c[0] for c in GYM_BAD])
def test_gym_bad_actions(case: str, action: Any, err: type, match: str) -> None:
    e, twin = UavGymEnv("moving_target", 3, seed=0), UavGymEnv("moving_target", 3, seed=0)
    e.reset(seed=4)
    twin.reset(seed=4)
    with pytest.raises(err, match=match):
        e.step(action)
    good = np.full(6, -0.2, np.float32)
    _same(e.step(good), twin.step(good))


def test_gym_step_order() -> None:
    e = UavGymEnv("fixed_target", 1, seed=0, episode_time=0.1)
    with pytest.raises(StateError, match="call reset"):
        e.step(np.zeros(2))
    e.reset()
    assert e.step(np.zeros(2))[3]
    with pytest.raises(StateError, match="episode is over"):
        e.step(np.zeros(2))


# --- Gymnasium VectorEnv --------------------------------------------------------------------

VEC_BAD_STEP: list[tuple[str, Any, type[Exception], str]] = [
    ("shape", np.zeros((3, 6)), ShapeError, r"expected \(2, 6\)"),
    ("flat", np.zeros(12), ShapeError, r"expected \(2, 6\)"),
    ("dtype", np.full((2, 6), "x"), InputTypeError, "must be numeric"),
    ("nan", np.full((2, 6), NAN), NonFiniteError, "expected finite"),
]


@pytest.mark.parametrize(
    ("case", "action", "err", "match"), VEC_BAD_STEP, ids=[c[0] for c in VEC_BAD_STEP]
)
def test_vector_bad_actions(case: str, action: Any, err: type, match: str) -> None:
    e, twin = UavGymVectorEnv(2, seed=0, num_threads=1), UavGymVectorEnv(2, seed=0, num_threads=1)
    e.reset(seed=1)
    twin.reset(seed=1)
    with pytest.raises(err, match=match):
        e.step(action)
    good = np.full((2, 6), 0.1, np.float32)
    _same(e.step(good), twin.step(good))


VEC_BAD_RESET: list[tuple[str, dict, type[Exception], str]] = [
    ("mask list", {"options": {"reset_mask": [True, False]}}, InputTypeError, "numpy bool"),
    ("mask dtype", {"options": {"reset_mask": np.array([1, 0])}}, InputTypeError, "booleans"),
    ("mask shape", {"options": {"reset_mask": np.ones(3, bool)}}, ShapeError, r"expected \(2,\)"),
    (
        "seed+mask",
        {"seed": 1, "options": {"reset_mask": np.ones(2, bool)}},
        ConfigError,
        "ambiguous",
    ),
    ("seed list", {"seed": [1, 2]}, ConfigError, "one int seed"),
    ("option", {"options": {"reset_msk": 1}}, ConfigError, "expected 'reset_mask'"),
]


@pytest.mark.parametrize(
    ("case", "kwargs", "err", "match"), VEC_BAD_RESET, ids=[c[0] for c in VEC_BAD_RESET]
)
def test_vector_bad_reset(case: str, kwargs: dict, err: type, match: str) -> None:
    e, twin = UavGymVectorEnv(2, seed=0, num_threads=1), UavGymVectorEnv(2, seed=0, num_threads=1)
    for x in (e, twin):
        x.reset(seed=1)
        x.step(np.zeros((2, 6), np.float32))
    with pytest.raises(err, match=match):
        e.reset(**kwargs)
    good = np.full((2, 6), 0.1, np.float32)
    _same(e.step(good), twin.step(good))


def test_vector_bad_mode_and_order() -> None:
    with pytest.raises(ConfigError, match=r"AutoresetMode\.NEXT_STEP"):
        UavGymVectorEnv(2, autoreset_mode="sometimes")
    e = UavGymVectorEnv(2, seed=0)
    with pytest.raises(StateError, match="call reset"):
        e.step(np.zeros((2, 6)))
    with pytest.raises(StateError, match="partial reset"):
        e.reset(options={"reset_mask": np.ones(2, bool)})
    with pytest.raises(ConfigError, match="num_threads"):
        UavGymVectorEnv(2, num_threads=0)


# --- SB3 VecEnv -----------------------------------------------------------------------------


def test_sb3_bad_input() -> None:
    pytest.importorskip("stable_baselines3")
    from uav_env.envs.sb3 import vec_env

    e, twin = vec_env(2, n_agents=2, seed=0), vec_env(2, n_agents=2, seed=0)
    with pytest.raises(StateError, match="call reset"):
        e.step(np.zeros((4, 2)))
    e.reset()
    twin.reset()
    for bad, err, match in [
        (np.zeros((2, 2)), ShapeError, r"expected \(4, 2\)"),
        (np.zeros((4, 2, 1)), ShapeError, r"expected \(4, 2\)"),
        (np.full((4, 2), "a"), InputTypeError, "must be numeric"),
        (np.full((4, 2), NAN), NonFiniteError, "expected finite"),
    ]:
        with pytest.raises(err, match=match):
            e.step(bad)
    with pytest.raises(StateError, match="step_async"):
        e.step_wait()
    good = np.full((4, 2), 0.3, np.float32)
    _same(e.step(good), twin.step(good))
    with pytest.raises(ConfigError, match="must be in"):
        e.seed(-5)
    with pytest.raises(UnknownScenarioError, match="valid scenarios"):
        vec_env(2, scenario="fixed")
    with pytest.raises(ConfigError, match="expected None or one of"):
        vec_env(2, render_mode="video")


def test_expert_bad_names_and_observation_dicts() -> None:
    with pytest.raises(InputTypeError, match=r"expert name must be a str, one of 'pso'"):
        make_expert(["pso"])  # type: ignore[arg-type]
    b = uav_env.FleetBatch(1, "fixed_target", 2, seed=0)
    width = b.obs_dim
    pso = uav_env.experts.PSOExpert(b)
    for obs, match in [
        ({"a": np.zeros(width), "b": np.zeros(width - 1)}, rf"'b' has shape \({width - 1},\)"),
        ({"a": np.zeros(width - 1), "b": np.zeros(width - 1)}, rf"'a'.*expected \({width},\)"),
        ({"a": np.zeros(width), "b": np.zeros((2, width))}, rf"'b' has shape \(2, {width}\)"),
    ]:
        with pytest.raises(ShapeError, match=match):
            pso.act(obs)
    acts = pso.act({"a": np.zeros(width), "b": np.zeros(width)})
    assert set(acts) == {"a", "b"} and acts["a"].shape == (2,)


def test_expert_from_an_env_refuses_the_arguments_it_would_ignore() -> None:
    env = parallel_env("disturbance", 4, seed=0)
    for kwargs, match in [
        ({"pso": {"particles": 40}}, r"planner=\{'pso': \.\.\.\}"),
        ({"cost": {"rho": 9.0}}, r"cost=\.\.\.\): configuration keywords apply only with env=None"),
        ({"scenario": "member_failure"}, "the env flies 'disturbance'"),
        ({"n_agents": 6}, "the env has 4 agents"),
    ]:
        with pytest.raises(ConfigError, match=match):
            make_expert("pso", env, **kwargs)
    # Arguments that agree with the env are fine.
    e = make_expert(
        "pso", env, scenario="disturbance", n_agents=4, planner={"pso": {"particles": 40}}
    )
    assert e.planner_config["pso"]["particles"] == 40 and e.n_agents == 4


def test_errors_are_builtin_subclasses() -> None:
    assert issubclass(uav_env.ShapeError, ValueError)
    assert issubclass(uav_env.InputTypeError, TypeError)
    with pytest.raises(ValueError):
        parallel_env("fixed_target", 3, seed=0).reset(seed=2**64)
