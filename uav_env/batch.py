"""`FleetBatch`: E fleets × n quadrotors stepped in Rust, one call per batch step."""

from __future__ import annotations

import difflib
import functools
import inspect
import json
import math
import secrets
from collections.abc import Callable, Mapping
from typing import Any, TypeVar

import numpy as np
from numpy.typing import ArrayLike, NDArray

from uav_env import _core
from uav_env.errors import (
    ConfigError,
    InputTypeError,
    ShapeError,
    StateError,
    UnknownArgumentError,
)

__all__ = [
    "EXPERTS",
    "SCENARIOS",
    "STATUS",
    "STATUS_NAMES",
    "FleetBatch",
    "PicklesByConstructor",
    "PicklesMidEpisode",
    "check_config_keywords",
    "check_count",
    "check_threads",
    "config_fields",
    "resolved_config",
]

SCENARIOS: tuple[str, ...] = tuple(_core.SCENARIOS)
EXPERTS: tuple[str, ...] = tuple(_core.EXPERTS)
#: Names of the agent status codes (:attr:`FleetBatch.status`, the envs' ``status`` infos):
#: ``STATUS_NAMES[code]``. 0 active (flying its mission), 1 failing (descending after a
#: failure), 2 landed, 3 crashed.
STATUS_NAMES: tuple[str, ...] = ("active", "failing", "landed", "crashed")
#: The same table as a dict code → name.
STATUS: dict[int, str] = dict(enumerate(STATUS_NAMES))
#: Names of the columns of :attr:`FleetBatch.metrics` (and the metric infos).
METRIC_NAMES: tuple[str, ...] = ("d_t", "d_i", "d_min", "collisions", "e_f")


def _json_default(o: Any) -> Any:
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, np.generic):
        return o.item()
    raise InputTypeError(f"config value {o!r} of type {type(o).__name__} is not JSON-like")


def _plain(value: Any, path: str) -> Any:
    """`value` as plain JSON data, or the uav_env error naming the field path.

    Python's JSON encoder writes NaN and infinity as ``NaN``/``Infinity``, which the core's
    parser rejects without naming the field; so non-finite numbers are caught here (the core
    checks every range again).
    """
    if isinstance(value, np.ndarray):
        value = value.tolist()
    elif isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, Mapping):
        out = {}
        for k, v in value.items():
            if not isinstance(k, str):
                raise InputTypeError(
                    f"config keys must be strings, got {k!r} in {path or 'config'}"
                )
            out[k] = _plain(v, f"{path}.{k}" if path else k)
        return out
    if isinstance(value, (list, tuple)):
        return [_plain(v, f"{path}[{i}]") for i, v in enumerate(value)]
    if isinstance(value, float) and not math.isfinite(value):
        raise ConfigError(f"invalid config: {path} = {value} must be a finite number")
    if isinstance(value, int) and not isinstance(value, bool) and abs(value) >= 2**64:
        # Beyond what the core's parser takes as an integer: it would report a JSON error
        # or a float without naming the field.
        shown = value if abs(value) < 10**30 else f"an integer of {len(str(abs(value)))} digits"
        raise ConfigError(
            f"invalid config: {path} = {shown} is out of range (expected a magnitude below 2**64; "
            "every field's range is in docs/LIMITS.md)"
        )
    if value is None or isinstance(value, (bool, int, float, str)):
        return value
    raise InputTypeError(
        f"config value {path} = {value!r} of type {type(value).__name__} is not JSON-like"
    )


def _config_json(config: Mapping[str, Any]) -> str:
    return json.dumps(_plain(dict(config), ""), allow_nan=False)


def check_count(value: Any, name: str, lo: int = 1, hi: int | None = None) -> int:
    """A count argument as an int in [lo, hi], or the uav_env error: a float such as 3.7 is
    rejected rather than truncated."""
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)):
        raise InputTypeError(f"{name} must be an int, got {value!r} ({type(value).__name__})")
    v = int(value)
    if v < lo or (hi is not None and v > hi):
        bound = f"in [{lo}, {hi}]" if hi is not None else f">= {lo}"
        raise ConfigError(f"{name} = {v} must be {bound}")
    return v


def check_threads(num_threads: Any) -> int | None:
    """None (one thread per core) or a thread count in [1, 256]."""
    if num_threads is None:
        return None
    return check_count(num_threads, "num_threads", 1, 256)


_Array = TypeVar("_Array", bound=np.ndarray)
_F = TypeVar("_F", bound=Callable[..., Any])
_C = TypeVar("_C", bound=type)


def _readonly(a: _Array) -> _Array:
    # A fresh read-only view: the caller can neither write into nor reshape, resize, retype
    # or freeze the batch's own buffer through it (those once broke every later step).
    v = a.view()
    v.flags.writeable = False
    return v


def _new_seed() -> int:
    return secrets.randbits(63)


def as_float32(x: ArrayLike, what: str) -> NDArray[np.float32]:
    """`x` as a C-contiguous float32 array, or a clear InputTypeError."""
    try:
        a = np.asarray(x)
    except (ValueError, TypeError) as e:  # ragged nested lists and the like
        raise ShapeError(f"{what} must be a rectangular numeric array: {e}") from e
    if a.dtype.kind not in "fiub":
        raise InputTypeError(f"{what} must be numeric, got dtype {a.dtype}")
    if a.dtype.kind != "f" or a.dtype.itemsize <= 4:
        return np.ascontiguousarray(a, dtype=np.float32)
    # A finite float64 beyond float32's range saturates at ±max (actions are clipped to the
    # box anyway) rather than turning into an inf that would be refused as non-finite.
    with np.errstate(over="ignore"):
        out = np.ascontiguousarray(a, dtype=np.float32)
    big = np.isinf(out) & np.isfinite(a)
    if big.any():
        np.copyto(out, np.copysign(np.finfo(np.float32).max, a), where=big, casting="unsafe")
    return out


def check_seed(seed: Any) -> int | None:
    """Validate a seed: None or an int in [0, 2**64)."""
    if seed is None:
        return None
    if isinstance(seed, (bool, np.bool_)) or not isinstance(seed, (int, np.integer)):
        raise InputTypeError(f"seed must be an int or None, got {type(seed).__name__}")
    seed = int(seed)
    if not 0 <= seed < 2**64:
        raise ConfigError(f"seed = {seed} must be in [0, 2**64)")
    return seed


def _as_bytes(state: Any) -> bytes:
    if not isinstance(state, (bytes, bytearray, memoryview)):
        raise InputTypeError(
            f"state must be bytes from get_state/get_fleet_state, got {type(state).__name__}"
        )
    return bytes(state)


def _fleet_index(i: Any, num_fleets: int) -> int:
    if isinstance(i, (bool, np.bool_)) or not isinstance(i, (int, np.integer)):
        raise InputTypeError(f"fleet index must be an int, got {type(i).__name__}")
    if not 0 <= int(i) < num_fleets:
        raise StateError(f"fleet index {int(i)} is out of range for {num_fleets} fleets")
    return int(i)


def resolved_config(scenario: str = "fixed_target", n_agents: int = 3, **config: Any) -> dict:
    """The full configuration a scenario resolves to with these overrides (a dict)."""
    check_config_keywords(config, "resolved_config")
    n = check_count(n_agents, "n_agents")
    if not isinstance(scenario, str):
        raise InputTypeError(f"scenario must be a str, got {type(scenario).__name__}")
    return json.loads(_core.resolved_config(scenario, n, _config_json(config)))


@functools.cache
def config_fields() -> frozenset[str]:
    """Names of the top-level configuration fields: the keyword arguments every constructor
    forwards to the core (the same for every scenario)."""
    fields = json.loads(_core.resolved_config("fixed_target", 3, "{}"))
    # n_agents is every constructor's own argument, never a forwarded keyword; the flat names
    # from before the configuration had sections (sim_dt, reward_scale, ...) still work.
    return (frozenset(fields) | frozenset(old for old, _, _ in _core.LEGACY_KEYS)) - {"n_agents"}


def check_config_keywords(config: Mapping[str, Any], owner: str) -> None:
    """Reject a keyword argument of `owner` (a callable's name) that is not a config field.

    Raises :class:`~uav_env.errors.UnknownArgumentError`, with Python's wording for an
    unknown keyword, before anything is built.
    """
    fields = config_fields()
    for key in config:
        if key in fields:
            continue
        close = difflib.get_close_matches(str(key), fields, n=1)
        hint = f"did you mean {close[0]!r}? " if close else ""
        raise UnknownArgumentError(
            f"{owner}() got an unexpected keyword argument {key!r}; {hint}expected one of its "
            f"own arguments or a configuration field: {', '.join(sorted(fields))}"
        )


# PyO3's refusal of a second borrow of a pyclass, by its whole message.
_BORROWED = frozenset({"Already borrowed", "Already mutably borrowed"})


def _refusing_concurrent_calls(fn: _F) -> _F:
    """`fn`, with PyO3's bare refusal of a call made while another thread's call is inside
    the core (which runs with the GIL released) raised as a :class:`StateError` that says
    what happened and what to do."""

    @functools.wraps(fn)
    def call(*args: Any, **kwargs: Any) -> Any:
        try:
            return fn(*args, **kwargs)
        except RuntimeError as e:
            if str(e) not in _BORROWED:
                raise
            owner = type(args[0]).__name__ if args else "object"
            raise StateError(
                f"this {owner} is busy with another thread's call (it releases the GIL while "
                "it works) and serves one call at a time: nothing was done; give each thread "
                "its own, or serialise the calls with a lock"
            ) from None

    return call  # type: ignore[return-value]


def one_call_at_a_time(cls: _C) -> _C:
    """Class decorator: every method and property getter of `cls` refuses a concurrent call
    with :func:`_refusing_concurrent_calls`' :class:`StateError` (a ``RuntimeError``, as
    PyO3's own was)."""
    for name, attr in list(vars(cls).items()):
        if isinstance(attr, property) and attr.fget is not None:
            setattr(cls, name, attr.getter(_refusing_concurrent_calls(attr.fget)))
        elif inspect.isfunction(attr) and name != "__init__":  # no call before it returns
            setattr(cls, name, _refusing_concurrent_calls(attr))
    return cls


@one_call_at_a_time
class FleetBatch:
    """E independent fleets of n quadrotors, simulated in Rust in parallel.

    Args:
        num_fleets: number of fleets E.
        scenario: one of :data:`SCENARIOS`.
        n_agents: drones per fleet n.
        seed: seed of every random stream (None: a fresh random seed).
        num_threads: worker threads (None: one per core; 1: no pool).
        autoreset: ``"next_step"`` (Gymnasium), ``"same_step"`` (SB3) or ``"disabled"``.
        **config: overrides of the scenario's configuration, by field name (see
            :func:`resolved_config` for the full list), e.g. ``sim_dt=0.01``,
            ``disturbance={"impulse_rate": 0.2}``, ``airframe="cf2x"``.

    Arrays returned by :meth:`reset` and :meth:`step`, and the info properties, are
    read-only views of the batch's own preallocated buffers, overwritten by the next call:
    copy what you keep (or pass ``copy=True``). A view cannot break the buffer behind it.

    A batch serves one call at a time. It releases the GIL while it steps (its own threads
    do the work), so a second Python thread calling into the same batch meanwhile is
    refused with a :class:`StateError` (a ``RuntimeError``) and changes nothing: give each
    thread its own batch, or serialise the calls.
    """

    def __init__(
        self,
        num_fleets: int = 1,
        scenario: str = "fixed_target",
        n_agents: int = 3,
        seed: int | None = None,
        num_threads: int | None = None,
        autoreset: str = "next_step",
        **config: Any,
    ) -> None:
        check_config_keywords(config, "FleetBatch")
        seed = check_seed(seed)
        if seed is None:
            seed = _new_seed()
        num_fleets = check_count(num_fleets, "num_fleets", 1, 1 << 20)
        n_agents = check_count(n_agents, "n_agents", 1, 1024)
        num_threads = check_threads(num_threads)
        for name, v in (("scenario", scenario), ("autoreset", autoreset)):
            if not isinstance(v, str):
                raise InputTypeError(f"{name} must be a str, got {type(v).__name__}")
        self._config = dict(config)
        self._core = _core.FleetBatch(
            num_fleets, scenario, n_agents, seed, num_threads, autoreset, _config_json(config)
        )

    # --- stepping -------------------------------------------------------------------------

    def reset(self, seed: int | None = None, *, copy: bool = False) -> NDArray[np.float32]:
        """Start new episodes in every fleet; with `seed`, restart every stream from it.

        Returns the observations (E, n, O): a read-only view overwritten by the next call, or
        a fresh array with ``copy=True``.
        """
        obs = self._core.reset(check_seed(seed))
        return obs.copy() if copy else _readonly(obs)

    def reset_fleets(self, mask: ArrayLike) -> NDArray[np.float32]:
        """Start new episodes in the fleets where `mask` (E,) is true; streams continue."""
        m = np.asarray(mask)
        if m.dtype != np.bool_:
            raise InputTypeError(f"reset mask must be booleans, got dtype {m.dtype}")
        if m.shape != (self.num_fleets,):
            raise ShapeError(f"reset mask has shape {m.shape}, expected ({self.num_fleets},)")
        return _readonly(self._core.reset_fleets(np.ascontiguousarray(m)))

    def step(
        self, actions: ArrayLike, *, copy: bool = False
    ) -> tuple[NDArray[np.float32], NDArray[np.float32], NDArray[np.bool_], NDArray[np.bool_]]:
        """Advance every fleet by one planning period τ.

        Args:
            actions: (E, n, A) in [-1, 1] (values outside are clipped; NaN/inf rejected).
            copy: return fresh arrays instead of read-only views of the batch's buffers
                (which the next call overwrites).

        Returns:
            obs (E, n, O), rewards (E, n), terminated (E, n), truncated (E, n).
        """
        a = as_float32(actions, "actions")
        obs, rew, term, trunc = self._core.step(a)
        if copy:
            return obs.copy(), rew.copy(), term.copy(), trunc.copy()
        return _readonly(obs), _readonly(rew), _readonly(term), _readonly(trunc)

    def _step_buffers(
        self,
        actions: ArrayLike,
        obs_into: NDArray[np.float32] | None = None,
        t: int = 0,
        only: NDArray[np.bool_] | None = None,
    ) -> tuple[NDArray[np.float32], NDArray[np.float32], NDArray[np.bool_], NDArray[np.bool_]]:
        # The env facades' step: the batch's own buffers, for callers that copy what they
        # hand out anyway (a view per output costs ~0.45 µs, docs/BENCHMARKS.md). A rollout
        # passes its (E, T, n, O) observation trajectory: the workers also write step t's
        # observations into obs_into[:, t]. `only`, a bool (E,) mask: only those fleets step,
        # the others keep their state and rows (TorchRL's partial steps).
        a = as_float32(actions, "actions")
        if only is not None:
            return self._core.step(a, obs_into, t, np.ascontiguousarray(only, np.bool_))
        if obs_into is None:
            return self._core.step(a)
        return self._core.step(a, obs_into, t)

    def expert_actions(self, name: str = "pso") -> NDArray[np.float32]:
        """Actions (E, n, A) of the named expert (``"pso"``, ``"apf"``, ``"mpc"``) for the
        current observations, computed in Rust from each agent's own observation."""
        if not isinstance(name, str):
            raise InputTypeError(
                f"expert name must be a str, one of {', '.join(EXPERTS)}; got {name!r}"
            )
        return self._core.expert_actions(name)

    def set_planner_config(self, **config: Any) -> None:
        """Override the configuration's planner sections ``pso``, ``apf``, ``mpc`` after
        construction, e.g. ``pso={"particles": 40}`` (the same as passing them to the
        constructor). The cost and everything else are fixed when the batch is built."""
        bad = [k for k, v in config.items() if not isinstance(v, Mapping)]
        if bad:
            raise InputTypeError(
                f"set_planner_config takes mappings per section, e.g. pso={{'particles': 40}}; "
                f"got {', '.join(f'{k}={config[k]!r}' for k in bad)}"
            )
        self._core.set_planner_config(_config_json(config))
        for k, v in config.items():
            merged = dict(self._config.get(k) or {})
            merged.update(v)
            self._config[k] = merged

    # --- state as a value -----------------------------------------------------------------

    def get_state(self) -> bytes:
        """Every fleet's state (drones, commands, scenario, clock, random streams) and last
        results, as versioned self-describing bytes (CBOR, followed by its CRC-32).
        :meth:`set_state` on a batch with the same configuration and number of fleets
        continues bit-identically, for any thread count."""
        return self._core.get_state()

    def set_state(self, state: bytes) -> None:
        """Restore every fleet from :meth:`get_state` bytes; the output buffers show the
        restored step. Raises :class:`StateError` for bytes of another configuration, number
        of fleets or version, or corrupted bytes (a checksum that does not match, or a value
        no step produces: non-finite, an attitude off the unit sphere, a clock out of step);
        the batch is then unchanged."""
        self._core.set_state(_as_bytes(state))

    def get_fleet_state(self, i: int) -> bytes:
        """Fleet `i`'s state and last results, as bytes."""
        return self._core.get_fleet_state(_fleet_index(i, self.num_fleets))

    def set_fleet_state(self, i: int, state: bytes) -> None:
        """Restore fleet `i` from :meth:`get_fleet_state` bytes of any fleet of a batch with
        the same configuration: the clone then replays its source step for step (until a
        reseeding ``reset(seed)``, which keys the streams by fleet index)."""
        self._core.set_fleet_state(_fleet_index(i, self.num_fleets), _as_bytes(state))

    def __getstate__(self) -> dict[str, Any]:
        # Pickle and deepcopy continue mid-episode: the constructor arguments plus the state.
        return {
            "init": {
                "num_fleets": self.num_fleets,
                "scenario": self.scenario,
                "n_agents": self.n_agents,
                "seed": self.seed,
                "num_threads": self.num_threads,
                "autoreset": self.autoreset,
                **self._config,
            },
            "state": self.get_state(),
        }

    def __setstate__(self, d: dict[str, Any]) -> None:
        # Unpickling rebuilds the batch in place; mypy refuses any call of __init__ on an instance.
        self.__init__(**d["init"])  # type: ignore[misc]
        self.set_state(d["state"])

    def global_state(self) -> NDArray[np.float32]:
        """Centralised state (E, n·14 + 6): per drone p, v, q, ω, alive; target p, v."""
        return self._core.global_state()

    def infos(self) -> dict[str, np.ndarray]:
        """Per-step information as arrays (copies)."""
        m = self._core.metrics
        out = {
            "position": self._core.position.copy(),
            "velocity": self._core.velocity.copy(),
            "target_position": self._core.target_position.copy(),
            "cost": self._core.cost.copy(),
            "alive": self._core.alive.copy(),
            "status": self._core.status.copy(),
            "time": self._core.time.copy(),
        }
        for k, name in enumerate(METRIC_NAMES):
            out[name] = m[:, k].copy()
        return out

    def final_infos(self) -> dict[str, np.ndarray]:
        """The ending step's infos (copies) of the fleets whose episode ended on the last step,
        in same-step autoreset mode, where the reset has already overwritten :meth:`infos`.
        Rows of fleets that did not end are stale. The keys are those of :meth:`infos`:
        ``position``, ``velocity`` (E, n, 3), ``target_position`` (E, 3), ``cost``,
        ``status``, ``alive`` (E, n), the metrics and ``time`` (E,)."""
        f = self._core.final_info
        e, n = self.num_fleets, self.n_agents
        status = f[:, 4 * n : 5 * n].astype(np.uint8)
        kin = 5 * n + len(METRIC_NAMES) + 1  # the velocities and the target come last
        out = {
            "position": f[:, : 3 * n].reshape(e, n, 3).copy(),
            "velocity": f[:, kin : kin + 3 * n].reshape(e, n, 3).copy(),
            "target_position": f[:, kin + 3 * n : kin + 3 * n + 3].copy(),
            "cost": f[:, 3 * n : 4 * n].copy(),
            "status": status,
            "alive": status == 0,
            "time": f[:, 5 * n + len(METRIC_NAMES)].copy(),
        }
        for k, name in enumerate(METRIC_NAMES):
            out[name] = f[:, 5 * n + k].copy()
        return out

    # --- introspection --------------------------------------------------------------------

    @property
    def num_fleets(self) -> int:
        """Number of fleets E in the batch."""
        return self._core.num_fleets

    @property
    def n_agents(self) -> int:
        """Drones per fleet n."""
        return self._core.n_agents

    @property
    def obs_dim(self) -> int:
        """Length O of one agent's observation row (see :attr:`obs_fields`)."""
        return self._core.obs_dim

    @property
    def action_dim(self) -> int:
        """Length A of one agent's action: 2 (planar), 3 with ``planning_3d``."""
        return self._core.action_dim

    @property
    def neighbour_slots(self) -> int:
        """Neighbour slots K in each observation row."""
        return self._core.neighbour_slots

    @property
    def state_dim(self) -> int:
        """Length of one fleet's :meth:`global_state` row (n·14 + 6)."""
        return self._core.state_dim

    @property
    def num_threads(self) -> int:
        """Worker threads stepping the fleets (the results do not depend on it)."""
        return self._core.num_threads

    @property
    def max_steps(self) -> int:
        """Steps per episode before truncation."""
        return self._core.max_steps

    @property
    def substeps(self) -> int:
        """Physics substeps per env step."""
        return self._core.substeps

    @property
    def scenario(self) -> str:
        """The scenario name, one of :data:`SCENARIOS`."""
        return self._core.scenario

    @property
    def seed(self) -> int:
        """The seed of the last :meth:`reset` (the constructor's until then)."""
        return self._core.seed

    @property
    def autoreset(self) -> str:
        """``"next_step"``, ``"same_step"`` or ``"disabled"``."""
        return self._core.autoreset

    @property
    def config(self) -> dict[str, Any]:
        """The resolved configuration (scenario defaults with the overrides applied)."""
        return json.loads(self._core.config_json)

    @property
    def overrides(self) -> dict[str, Any]:
        """The overrides this batch was built with."""
        return dict(self._config)

    @property
    def planner_config(self) -> dict[str, Any]:
        """The resolved settings the experts plan with (PSO, APF, MPC sections)."""
        return json.loads(self._core.planner_config_json)

    @property
    def pair_distances(self) -> NDArray[np.float64]:
        """Desired pairwise distances d_ij (n, n), m."""
        return self._core.pair_distances

    @property
    def warnings(self) -> list[str]:
        """Warnings about the configuration (geometry that cannot be satisfied, ...)."""
        return list(self._core.warnings)

    @property
    def obs_fields(self) -> dict[str, slice]:
        """Named slices of one observation row, e.g. ``obs[..., f["velocity"]]``."""
        return {name: slice(a, b) for name, a, b in self._core.obs_fields}

    # Info buffers (read-only views, overwritten by the next step).
    @property
    def obs(self) -> NDArray[np.float32]:
        """Observations of the last step (E, n, O)."""
        return _readonly(self._core.obs)

    @property
    def reward(self) -> NDArray[np.float32]:
        """Rewards of the last step (E, n)."""
        return _readonly(self._core.reward)

    @property
    def terminated(self) -> NDArray[np.bool_]:
        """(E, n): the agent is no longer active (failed, landed or crashed; see :attr:`status`)."""
        return _readonly(self._core.terminated)

    @property
    def truncated(self) -> NDArray[np.bool_]:
        """(E, n): the time limit ended the episode of this still-active agent on the last step."""
        return _readonly(self._core.truncated)

    @property
    def position(self) -> NDArray[np.float64]:
        """Drone positions (E, n, 3), world frame, m."""
        return _readonly(self._core.position)

    @property
    def velocity(self) -> NDArray[np.float64]:
        """Drone velocities (E, n, 3), world frame, m/s."""
        return _readonly(self._core.velocity)

    @property
    def target_position(self) -> NDArray[np.float64]:
        """Target positions (E, 3), m."""
        return _readonly(self._core.target_position)

    @property
    def cost(self) -> NDArray[np.float64]:
        """Local cost Λ_i(0) of each live agent (E, n)."""
        return _readonly(self._core.cost)

    @property
    def dead_band(self) -> NDArray[np.bool_]:
        """(E, n): Λ_i(0) < Λ_min, agent i is inside the dead-band of the paper's algorithm
        box: PSO (and APF/MPC with their ``dead_band``) hold its position. With
        ``pso.settle`` > 0 (the default for n > 3) the PSO holds once it has also settled
        there (no step gains ``settle``·Λ_min)."""
        return _readonly(self._core.dead_band)

    @property
    def alive(self) -> NDArray[np.bool_]:
        """(E, n): the agent is active (``status == 0``)."""
        return _readonly(self._core.alive)

    @property
    def status(self) -> NDArray[np.uint8]:
        """Agent status codes (E, n); see :data:`STATUS`."""
        return _readonly(self._core.status)

    @property
    def metrics(self) -> NDArray[np.float64]:
        """(E, 5): D_T, D_I, d_min, collisions and the formation error E_F (SPEC §10) of the
        live agents (NaN where undefined; D_I only up to 64 agents)."""
        return _readonly(self._core.metrics)

    @property
    def time(self) -> NDArray[np.float64]:
        """(E,): each fleet's episode time, s."""
        return _readonly(self._core.time)

    @property
    def done(self) -> NDArray[np.bool_]:
        """(E,): the fleet's episode ended on the last step."""
        return _readonly(self._core.done)

    @property
    def final_obs(self) -> NDArray[np.float32]:
        """Last observations of episodes that ended on this step (same-step autoreset)."""
        return _readonly(self._core.final_obs)

    def __repr__(self) -> str:
        return (
            f"FleetBatch(num_fleets={self.num_fleets}, scenario={self.scenario!r}, "
            f"n_agents={self.n_agents}, num_threads={self.num_threads})"
        )


class PicklesMidEpisode:
    """Pickles and deep-copies an env facade mid-episode: every attribute, the
    :class:`FleetBatch` with its state (see :meth:`FleetBatch.get_state`), the spaces with
    their random generators; only render windows and renderers are left out (rebuilt on the
    next ``render()``). A copy continues exactly as the original would. ``self._init_kwargs``
    keeps the constructor arguments for code that wants a fresh env of the same kind."""

    _init_kwargs: dict[str, Any]
    _TRANSIENT: tuple[str, ...] = ("_fleet_renderers", "_window")

    def _single_fleet(
        self,
        scenario: str,
        n_agents: int,
        seed: int | None,
        render_mode: str | None,
        config: dict[str, Any],
    ) -> FleetBatch:
        """The one-fleet batch behind a single-env facade (one thread, the facade resets it),
        recording the constructor arguments with the seed fixed."""
        check_config_keywords(config, type(self).__name__)
        b = FleetBatch(
            1, scenario, n_agents, seed=seed, num_threads=1, autoreset="disabled", **config
        )
        self._init_kwargs = {
            "scenario": scenario,
            "n_agents": n_agents,
            "seed": b.seed,
            "render_mode": render_mode,
            **config,
        }
        return b

    def __getstate__(self) -> dict[str, Any]:
        return {k: v for k, v in self.__dict__.items() if k not in self._TRANSIENT}

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)


#: The name this mixin had when copies were rebuilt from the constructor.
PicklesByConstructor = PicklesMidEpisode
