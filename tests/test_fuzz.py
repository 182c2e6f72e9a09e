"""Property tests over the whole configuration schema and the step inputs of every facade.

Config examples: a few fields, each set to a valid or an invalid value → construct → reset →
20 steps → expert actions. Either a :class:`uav_env.UavEnvError` is raised (within the
example's deadline), or every output is finite and inside its declared space.

Step examples: one hostile input to a facade's ``step``. Either it raises a UavEnvError and
the env is exactly as before (a twin that never saw the input steps identically), or it is
accepted and gives finite outputs in the spaces.

The strategies are a table keyed by field path: the numeric ones come from the core's own
limits table (``_core.LIMITS``), the others are listed in :data:`OTHER_FIELDS`. A test checks
that every field of ``resolved_config()`` has one, so a new field without a strategy fails.
Seeds and example counts are fixed (``derandomize``) so CI time stays bounded.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest

hypothesis = pytest.importorskip("hypothesis")
from hypothesis import HealthCheck, event, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

import uav_env  # noqa: E402
from uav_env import FleetBatch, UavEnvError, _core  # noqa: E402

CONFIG_EXAMPLES = 2000
STEP_EXAMPLES = 2000
FUZZ = settings(
    derandomize=True,
    deadline=3000,  # ms per example, on a shared 2-core machine
    database=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)

# --- the strategies table ---------------------------------------------------------------

LIMITS = {path: (lo, hi, open_lo, integer) for path, lo, hi, open_lo, integer, _ in _core.LIMITS}

#: Fields whose time or memory cost grows with the value: valid values are drawn from the
#: start of the range so that an example stays within its deadline (the top of each range is
#: checked by tests/test_hardening.py).
PRACTICAL_MAX = {
    "n_agents": 6,
    "pso.particles": 120,
    "pso.iterations": 40,
    "mpc.horizon": 15,
    "mpc.scp_iterations": 3,
    "mpc.solver_max_iter": 60,
    "mpc.reference_step": 15,
    "geometry.neighbour_slots": 8,
    "target.waypoints": 20,
    "failures": 6,
    "failures[].agent": 5,
}


def _valid_number(path: str) -> st.SearchStrategy:
    lo, hi, open_lo, integer = LIMITS[path]
    hi = min(hi, PRACTICAL_MAX.get(path, hi))
    if integer:
        return st.integers(int(lo) + int(open_lo), int(hi))
    edges = [hi] + ([] if open_lo else [lo])
    return st.one_of(
        st.sampled_from(edges),
        st.floats(lo, hi, exclude_min=open_lo, allow_nan=False, allow_infinity=False),
    )


def _invalid_number(path: str) -> st.SearchStrategy:
    lo, hi, open_lo, integer = LIMITS[path]
    bad = [math.nan, math.inf, -math.inf, hi * 1.5 + 1.0, 1e300, -1e300, "x", None, [1.0]]
    if lo > -1e300:
        bad += [lo - 1.0] + ([lo] if open_lo else [])
    if integer:
        bad += [2**40, 2**62, -1, 2.5, 3.7]
    return st.sampled_from(bad)


def _number(path: str) -> st.SearchStrategy:
    # Mostly valid, so that most examples with several fields still build and run.
    return _mostly(_valid_number(path), _invalid_number(path), 4)


def _mostly(good: st.SearchStrategy, bad: st.SearchStrategy, k: int) -> st.SearchStrategy:
    """`good` k − 1 times in k, else `bad` (a flat one_of would pick either half the time)."""
    return st.integers(0, k - 1).flatmap(lambda i: bad if i == k - 1 else good)


def _pair(path: str) -> st.SearchStrategy:
    return st.lists(_number(path), min_size=2, max_size=2)


_BAD_ANY = st.sampled_from([None, "nope", 1.5, -1, [], {}, {"kind": "nope"}, math.nan])

#: Strategies of the fields that are not plain numbers (strings, switches, lists, the tagged
#: target), keyed by field path; `[]` stands for any index.
OTHER_FIELDS: dict[str, st.SearchStrategy] = {
    "sim.airframe": st.sampled_from([*_core.AIRFRAMES, "dji", ""]),
    "sim.planning_3d": st.one_of(st.booleans(), _BAD_ANY),
    "sim.action_mode": st.sampled_from(["displacement", "thrust_rates", "rpm"]),
    "sim.precision": st.sampled_from(["f32", "f64", "f16", "double"]),
    "gains.att_bandwidth": st.lists(_number("gains.att_bandwidth[]"), min_size=2, max_size=4),
    "cost.phi": st.sampled_from(["square", "abs", "cube"]),
    "cost.failed_as_obstacle": st.booleans(),
    "geometry.pair_distances": st.one_of(
        st.just([]), st.lists(_number("geometry.pair_distances[]"), min_size=1, max_size=10)
    ),
    "geometry.neighbour_slots": st.one_of(st.none(), _number("geometry.neighbour_slots"), _BAD_ANY),
    "start.random_yaw": st.booleans(),
    "target": st.one_of(
        st.fixed_dictionaries({"kind": st.just("fixed"), "position": _pair("target.position[]")}),
        st.fixed_dictionaries(
            {
                "kind": st.just("switching"),
                "waypoints": st.lists(_pair("target.waypoints[][]"), min_size=0, max_size=5),
                "interval": _number("target.interval"),
            }
        ),
        st.fixed_dictionaries(
            {
                "kind": st.just("circle"),
                "center": _pair("target.center[]"),
                "radius": _number("target.radius"),
                "angular_speed": _number("target.angular_speed"),
            }
        ),
        st.fixed_dictionaries(
            {
                "kind": st.just("line"),
                "start": _pair("target.start[]"),
                "end": _pair("target.end[]"),
                "speed": _number("target.speed"),
            }
        ),
        st.fixed_dictionaries(
            {
                "kind": st.just("random_walk"),
                "speed": _number("target.speed"),
                "tau": _number("target.tau"),
                "radius": _number("target.radius"),
            }
        ),
        _BAD_ANY,
    ),
    "target.kind": st.sampled_from(["fixed", "switching", "circle", "line", "random_walk"]),
    "disturbance.wind": st.lists(_number("disturbance.wind[]"), min_size=2, max_size=4),
    "failures": st.lists(
        st.fixed_dictionaries(
            {"agent": _number("failures[].agent"), "time": _number("failures[].time")}
        ),
        max_size=3,
    ),
    "pso.deterministic": st.booleans(),
    "pso.keep_order": st.booleans(),
    "pso.allow_divergent": st.booleans(),
    "apf.dead_band": st.booleans(),
    "mpc.model": st.sampled_from(["position_loop", "acceleration", "quadratic"]),
    "mpc.dead_band": st.booleans(),
}

#: Fields set through a parent's strategy (the target's variants, list elements).
VIA_PARENT = {
    "target.position",
    "target.center",
    "target.start",
    "target.end",
    "target.waypoints[]",
    "target.position[]",
    "target.waypoints",
    "target.waypoints[][]",
    "target.interval",
    "target.center[]",
    "target.radius",
    "target.angular_speed",
    "target.start[]",
    "target.end[]",
    "target.speed",
    "target.tau",
    "gains.att_bandwidth[]",
    "geometry.pair_distances[]",
    "disturbance.wind[]",
    "failures[].agent",
    "failures[].time",
}


def strategy_for(path: str) -> st.SearchStrategy:
    if path in OTHER_FIELDS:
        return OTHER_FIELDS[path]
    return _number(path)


#: Every field a config example may set directly (sections' fields, by path).
SETTABLE = sorted((set(LIMITS) | set(OTHER_FIELDS)) - VIA_PARENT - {"n_agents", "target.kind"})


def _leaf_paths(value: Any, path: str = "") -> set[str]:
    """Generic paths (indices as `[]`) of every field and list in a resolved config."""
    if isinstance(value, dict):
        out: set[str] = set()
        for k, v in value.items():
            out |= _leaf_paths(v, f"{path}.{k}" if path else k)
        return out
    if isinstance(value, list):
        out = {path}
        for v in value:
            out |= _leaf_paths(v, f"{path}[]")
        return out
    return {path}


def _every_resolved_config() -> list[dict]:
    """The resolved configs of every scenario, and one per target kind and option."""
    cfgs = [uav_env.resolved_config(s, 3) for s in uav_env.SCENARIOS]
    for target in (
        {"kind": "line", "start": [0, 0], "end": [1, 1], "speed": 1.0},
        {"kind": "random_walk", "speed": 1.0, "tau": 1.0, "radius": 2.0},
    ):
        cfgs.append(uav_env.resolved_config(target=target))
    cfgs.append(uav_env.resolved_config(n_agents=2, pair_distances=[0, 3, 3, 0], neighbour_slots=1))
    return cfgs


def test_every_config_field_has_a_fuzz_strategy() -> None:
    fields: set[str] = set()
    for cfg in _every_resolved_config():
        fields |= _leaf_paths(cfg)
    covered = set(LIMITS) | set(OTHER_FIELDS) | VIA_PARENT
    missing = sorted(fields - covered)
    assert not missing, (
        f"config fields without a fuzz strategy (add them to rust/limits.rs or OTHER_FIELDS): "
        f"{missing}"
    )
    # And no strategy for a field that does not exist (a renamed field).
    sections = {f.split(".")[0] for f in fields}
    stale = sorted((set(LIMITS) | set(OTHER_FIELDS)) - fields - sections)
    assert not stale, f"strategies for fields that are not in resolved_config(): {stale}"


def _nest(flat: dict[str, Any]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for path, v in flat.items():
        section, _, field = path.partition(".")
        if field:
            sec = out.setdefault(section, {})
            if isinstance(sec, dict):
                sec[field] = v
        else:
            out[section] = v
    return out


# --- the checks -------------------------------------------------------------------------


def _check_outputs(b: FleetBatch, obs: np.ndarray, rew: np.ndarray) -> None:
    assert obs.shape == (b.num_fleets, b.n_agents, b.obs_dim) and obs.dtype == np.float32
    assert np.isfinite(obs).all(), "non-finite observation"
    assert np.isfinite(rew).all(), "non-finite reward"
    assert np.isfinite(b.position).all() and np.isfinite(b.velocity).all()
    assert np.isfinite(b.global_state()).all()
    assert np.isfinite(b.cost).all()
    assert set(np.unique(b.status).tolist()) <= {0, 1, 2, 3}
    m = b.metrics
    assert not np.isinf(m).any()  # NaN where undefined (fewer than two live agents)


@st.composite
def config_examples(draw: st.DrawFn) -> tuple[int, int, dict[str, Any], str]:
    n = draw(_mostly(st.integers(1, 6), st.sampled_from([0, -1, 1025, 2.5]), 10))
    k = draw(st.integers(1, 4))
    fields = sorted({draw(st.sampled_from(SETTABLE)) for _ in range(k)})
    flat = {f: draw(strategy_for(f)) for f in fields}
    seed = draw(st.integers(0, 2**32))
    expert = draw(st.sampled_from(["pso", "apf", "mpc", "pso", "apf"]))
    return n, seed, _nest(flat), expert


@settings(FUZZ, max_examples=CONFIG_EXAMPLES)
@given(config_examples())
def test_any_config_raises_a_uav_env_error_or_runs_finite(example: tuple) -> None:
    n, seed, config, expert = example
    try:
        b = FleetBatch(2, n_agents=n, seed=seed, num_threads=1, autoreset="same_step", **config)
    except UavEnvError as e:
        event(f"rejected: {type(e).__name__}")
        return
    event("built and stepped")
    obs = b.reset(seed=seed)
    _check_outputs(b, obs, b.reward)
    rng = np.random.default_rng(seed)
    for _ in range(20):
        a = rng.uniform(-1.2, 1.2, (2, b.n_agents, b.action_dim)).astype(np.float32)
        obs, rew, _, _ = b.step(a)
        _check_outputs(b, obs, rew)
    if b.action_dim == 4:
        with pytest.raises(UavEnvError):
            b.expert_actions(expert)
        return
    try:
        act = b.expert_actions(expert)
    except UavEnvError:
        return
    assert act.shape == (2, b.n_agents, b.action_dim)
    assert np.isfinite(act).all() and (np.abs(act) <= 1.0).all()


# --- step inputs of every facade --------------------------------------------------------

_ACTION_VALUES = st.one_of(
    st.floats(-2.0, 2.0, width=32),
    st.sampled_from([math.nan, math.inf, -math.inf, 1e30, -1e30, 0.0]),
)


@st.composite
def array_inputs(draw: st.DrawFn, shape: tuple[int, ...], odds: int = 2) -> Any:
    """An action input for a facade expecting `shape`: right `odds` − 1 times in `odds`,
    else hostile values, shape, dtype or type."""
    kind = draw(
        _mostly(st.just("good"), st.sampled_from(["values", "shape", "dtype", "odd"]), odds)
    )
    if kind == "good":
        return draw(
            st.lists(
                st.floats(-1.5, 1.5, width=32), min_size=math.prod(shape), max_size=math.prod(shape)
            ).map(lambda v: np.array(v, np.float32).reshape(shape))
        )
    if kind == "values":
        v = draw(st.lists(_ACTION_VALUES, min_size=math.prod(shape), max_size=math.prod(shape)))
        return np.array(v, np.float32).reshape(shape)
    if kind == "shape":
        dims = draw(st.lists(st.integers(0, 4), min_size=0, max_size=4))
        return np.zeros(dims, np.float32)
    if kind == "dtype":
        return draw(
            st.sampled_from(
                [
                    np.zeros(shape, np.int64),
                    np.zeros(shape, bool),
                    np.full(shape, "a"),
                    np.zeros(shape, np.float64),
                    np.zeros(shape, np.complex64),
                ]
            )
        )
    return draw(st.sampled_from([None, "x", [[0.0], [0.0, 1.0]], {"a": 1}, object(), 3.0]))


class Facade:
    """One facade under test with its twin; `step` applies an input to both when accepted."""

    def __init__(self, make: Any, name: str) -> None:
        self.name = name
        self.env, self.twin = make(), make()
        self.reset()

    def reset(self) -> None:
        for e in (self.env, self.twin):
            _reset(e)


def _reset(e: Any) -> Any:
    return e.reset(seed=0) if not hasattr(e, "step_async") else (e.seed(0), e.reset())


def _finite(x: Any) -> None:
    if isinstance(x, dict):
        for v in x.values():
            _finite(v)
    elif isinstance(x, (np.ndarray, float, int, np.floating)):
        assert np.isfinite(np.asarray(x, dtype=np.float64)).all()


def _obs_of(e: Any) -> Any:
    if isinstance(e, FleetBatch):
        return e.obs.copy()
    if hasattr(e, "batch"):
        return e.batch.obs.copy()
    return e.unwrapped.batch.obs.copy() if hasattr(e, "unwrapped") else None


def _make_facades() -> dict[str, Any]:
    import gymnasium as gym  # noqa: F401

    makers: dict[str, Any] = {
        "FleetBatch": lambda: FleetBatch(2, seed=0, num_threads=1, autoreset="same_step"),
        "parallel_env": lambda: uav_env.parallel_env(seed=0),
        "aec_env": lambda: uav_env.env(seed=0),
        "gym": lambda: uav_env.UavGymEnv(seed=0),
        "gym_vector": lambda: uav_env.UavGymVectorEnv(num_envs=2, seed=0),
    }
    try:
        import stable_baselines3  # noqa: F401

        makers["sb3"] = lambda: uav_env.vec_env(2, seed=0)
    except ImportError:
        pass
    try:
        from uav_env.envs.rllib import FleetMultiAgentEnv

        makers["rllib"] = lambda: FleetMultiAgentEnv({"num_fleets": 2, "seed": 0})
    except ImportError:
        pass
    return makers


_FACADES: dict[str, Facade] = {}


def _facade(name: str) -> Facade:
    if name not in _FACADES:
        _FACADES[name] = Facade(_make_facades()[name], name)
    return _FACADES[name]


def _input_for(name: str, f: Facade, data: st.DataObject) -> tuple[Any, Any]:
    """(input, a function applying it to an env) for facade `name`."""
    e = f.env
    if name == "FleetBatch":
        x = data.draw(array_inputs((2, 3, 2)))
        return x, lambda env: env.step(x)
    if name == "gym":
        x = data.draw(array_inputs((6,)))
        return x, lambda env: env.step(x)
    if name == "gym_vector":
        x = data.draw(array_inputs((2, 6)))
        return x, lambda env: env.step(x)
    if name == "sb3":
        x = data.draw(array_inputs((6, 2)))
        return x, lambda env: env.step(x)
    if name == "aec_env":
        x = data.draw(array_inputs((2,), 4))
        return x, lambda env: env.step(
            None
            if env.terminations[env.agent_selection] or env.truncations[env.agent_selection]
            else x
        )
    # dict-of-agents facades
    agents = list(e.agents)
    odd_keys = st.lists(
        st.sampled_from([*agents, "uav_9", "f9_uav_0", 0, None] if agents else ["x"]),
        unique=True,
        max_size=len(agents) + 1,
    )
    keys = data.draw(_mostly(st.just(agents), odd_keys, 4))
    # Each agent's action hostile once in 4 · len(agents): about one example in four.
    x = {k: data.draw(array_inputs((2,), 4 * max(1, len(agents)))) for k in keys}
    x = data.draw(_mostly(st.just(x), st.sampled_from([[1, 2], None, "x"]), 8))
    return x, lambda env: env.step(x)


def _episode_over(name: str, e: Any, out: Any) -> bool:
    if name in ("parallel_env", "rllib"):
        return not e.agents or bool(out and out[2].get("__all__", False))
    if name == "aec_env":
        return not e.agents
    if name == "gym":
        return bool(out[2] or out[3])
    return False


FACADE_NAMES = ["FleetBatch", "parallel_env", "aec_env", "gym", "gym_vector", "sb3", "rllib"]


@pytest.mark.parametrize("name", FACADE_NAMES)
def test_any_step_input_raises_a_uav_env_error_or_steps_finite(name: str) -> None:
    if name not in _make_facades():
        pytest.skip(f"{name}: its extra is not installed")
    f = _facade(name)

    counts = {"accepted": 0, "rejected": 0}

    @settings(FUZZ, max_examples=-(-STEP_EXAMPLES // len(FACADE_NAMES)))
    @given(st.data())
    def one(data: st.DataObject) -> None:
        x, apply = _input_for(name, f, data)
        try:
            out = apply(f.env)
        except UavEnvError:
            event("rejected")
            counts["rejected"] += 1
            # Rejected: unchanged, so the twin (which never saw the input) matches.
            a, b = _obs_of(f.env), _obs_of(f.twin)
            if a is not None:
                np.testing.assert_array_equal(a, b)
            return
        counts["accepted"] += 1
        out_twin = apply(f.twin)
        if out is not None:
            _finite(out[0] if isinstance(out, tuple) else out)
            _finite(out[1] if isinstance(out, tuple) else 0.0)
        a, b = _obs_of(f.env), _obs_of(f.twin)
        if a is not None:
            np.testing.assert_array_equal(a, b)
            assert np.isfinite(a).all()
        if _episode_over(name, f.env, out) or _episode_over(name, f.twin, out_twin):
            f.reset()

    one()
    # The inputs reach both outcomes (hypothesis replays examples, so counts can exceed).
    assert counts["accepted"] > 20 and counts["rejected"] > 20, counts
