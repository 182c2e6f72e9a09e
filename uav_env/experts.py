"""Expert policies that act from each agent's own observation: the paper's distributed PSO
planner and its APF and MPC baselines (SPEC §4, §5, §8).

Every expert is computed in Rust, batched over threads, and returns the same normalised
displacement action a learned policy emits, so experts are interchangeable with each other and
with SB3 models::

    env = uav_env.parallel_env()
    obs, _ = env.reset(seed=0)
    pso = uav_env.experts.PSOExpert(env)
    obs, rew, term, trunc, info = env.step(pso.act(obs))

``predict`` follows SB3's policy signature, so ``evaluate_policy(pso, vec_env)`` works.
"""

from __future__ import annotations

import json
import re
from collections.abc import Mapping
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from uav_env import _core
from uav_env.batch import (
    FleetBatch,
    _config_json,
    as_float32,
    check_config_keywords,
    check_seed,
    check_threads,
    one_call_at_a_time,
)
from uav_env.errors import ConfigError, InputTypeError, ShapeError, UnknownAgentError

__all__ = ["APFExpert", "Expert", "MPCExpert", "PSOExpert", "make_expert"]


def _common_batch(envs: list[Any], what: str) -> FleetBatch | None:
    """The FleetBatch of the first of `envs` (the parts of a MixedVecEnv, the envs of a
    DummyVecEnv), or a ConfigError unless they all plan alike."""
    batches = [_find_batch(e) for e in envs]
    if not batches or any(b is None for b in batches):
        return None
    first = batches[0]
    assert first is not None

    def plans(b: FleetBatch) -> tuple[Any, ...]:
        pc = json.loads(_core.planner_config(b._core.config_json, "{}"))
        return pc, b.n_agents, b.neighbour_slots, b.action_dim

    for k, b in enumerate(batches[1:], 1):
        assert b is not None
        if plans(b) != plans(first):
            raise ConfigError(
                f"{what} {k} differs from {what} 0 in its agents, neighbour slots, action "
                "dimension or planner/cost configuration; an expert adopts one configuration "
                "(build one expert per part)"
            )
    return first


def _find_batch(env: Any) -> FleetBatch | None:
    """The FleetBatch behind a uav_env env, wrapper or vector env, if there is one."""
    for _ in range(16):
        if isinstance(env, FleetBatch):
            return env
        b = getattr(env, "batch", None)
        if isinstance(b, FleetBatch):
            return b
        # Several uav_env envs side by side: a MixedVecEnv's parts, the envs of SB3's
        # DummyVecEnv or Gymnasium's SyncVectorEnv.
        for attr, what in (("parts", "part"), ("envs", "env")):
            many = getattr(env, attr, None)
            if isinstance(many, (list, tuple)) and many:
                return _common_batch(list(many), what)
        # RLlib's ParallelPettingZooEnv keeps the PettingZoo env as par_env.
        nxt = getattr(env, "env", None) or getattr(env, "venv", None)
        nxt = nxt or getattr(env, "par_env", None)
        if nxt is None:
            u = getattr(env, "unwrapped", None)
            nxt = u if u is not env else None
        if nxt is None:
            return None
        env = nxt
    return None


def stack_agent_obs(
    obs: Mapping[str, ArrayLike], agents: list[str], width: int
) -> NDArray[np.float32]:
    """The observations of a PettingZoo dict ``{agent: (O,)}`` as rows (len(agents), O), or a
    ShapeError naming the first agent whose observation is not (`width`,)."""
    rows = [as_float32(obs[a], f"observation of {a!r}") for a in agents]
    try:
        out = np.stack(rows)
    except ValueError:  # observations of different shapes: name one that is off
        out = None
    if out is None or out.shape[1:] != (width,):
        bad = next(k for k, r in enumerate(rows) if r.shape != (width,))
        raise ShapeError(
            f"observation of {agents[bad]!r} has shape {rows[bad].shape}, expected "
            f"({width},) (every agent's observation is one row of O = {width} values)"
        )
    return out


def _mask(alive: ArrayLike | None, shape: tuple[int, ...]) -> NDArray[np.bool_] | None:
    """`alive` as a flat bool mask over the rows of an observation array whose rows have the
    leading `shape`, or the uav_env error; None stays None."""
    if alive is None:
        return None
    m = np.asarray(alive)
    if m.dtype != np.bool_:
        raise InputTypeError(f"alive must be booleans, got dtype {m.dtype}")
    if m.shape != shape:
        raise ShapeError(f"alive has shape {m.shape}, expected {shape} (one per observation row)")
    return m.reshape(-1)


_AGENT_ID = re.compile(r"(?:f(\d+)_)?uav_(\d+)")


def _stream_indices(agents: list[Any], n_agents: int) -> list[int] | None:
    """The planner stream of each agent id: ``uav_{i}`` (PettingZoo) → i, ``f{e}_uav_{i}``
    (RLlib) → e·n + i, as the env's own ``expert_actions`` draws; None unless every id is one
    of those (then rows take streams 0, 1, ... in order)."""
    out = []
    for a in agents:
        m = _AGENT_ID.fullmatch(a) if isinstance(a, str) else None
        if m is None or int(m[2]) >= n_agents:
            return None
        out.append(int(m[1] or 0) * n_agents + int(m[2]))
    return out if len(set(out)) == len(out) else None


def _check_env_overrides(
    cls: str, batch: FleetBatch, scenario: str, n_agents: int, config: Mapping[str, Any]
) -> None:
    """ConfigError for construction arguments that an expert built from an env would ignore:
    a scenario or agent count other than the env's, or configuration keywords."""
    if config:
        keys = ", ".join(f"{k}=..." for k in sorted(config))
        sections = [k for k in config if k in ("pso", "apf", "mpc")]
        hint = (
            f"; planner sections go in planner={{{', '.join(repr(k) + ': ...' for k in sections)}}}"
            if sections
            else "; the cost and the rest of the configuration are the env's (build the env "
            "with them, or pass env=None)"
        )
        raise ConfigError(
            f"{cls}(env, {keys}): configuration keywords apply only with env=None{hint}"
        )
    if scenario != "fixed_target" and scenario != batch.scenario:
        raise ConfigError(
            f"{cls}(env, scenario={scenario!r}): the env flies {batch.scenario!r}; the expert "
            "adopts the env's configuration (pass env=None to build from a scenario)"
        )
    if n_agents != 3 and n_agents != batch.n_agents:
        raise ConfigError(
            f"{cls}(env, n_agents={n_agents!r}): the env has {batch.n_agents} agents; the "
            "expert adopts the env's (pass env=None to build for another count)"
        )


@one_call_at_a_time
class Expert:
    """A planner acting from local observations.

    Args:
        env: a uav_env env (PettingZoo, Gymnasium, vector env, SB3 VecEnv, MixedVecEnv, RLlib
            env, or a wrapper of one) or a FleetBatch, whose
            configuration (cost, planning dimension, observation layout) the expert adopts; or
            ``None`` to build from `scenario`, `n_agents` and `config`.
        seed: seed of the planner streams (PSO's particles); row b of a batch draws from the
            stream of (fleet b // n_agents, agent b % n_agents), as the env's own
            ``expert_actions`` does. None: the env's seed, so that from the env's first
            episode the expert acts as ``expert_actions`` does, bit for bit (0 without an
            env). ``expert_actions`` plans for active agents only; an array holds a row for
            every agent, and a row plans (and draws) whether its agent is active or not, so
            after an agent drops out its stream moves on and from its fleet's next episode
            its plans differ from ``expert_actions``'. Pass :meth:`act` the active mask
            (``alive=``) to plan as ``expert_actions`` does throughout; PettingZoo dicts,
            which leave finished agents out, need none.
        num_threads: threads for batched planning (None: one per core).
        planner: overrides of the env's planner sections ``pso``, ``apf``, ``mpc``, e.g.
            ``{"pso": {"particles": 40}}``; the cost is the env's own (it is also the reward's).
        scenario, n_agents, config: used when `env` is None (with an env they must be left
            out: the env's own configuration is the one its rewards and observations follow,
            so a ConfigError says so rather than ignoring them).

    An expert reads observations in SI units, as the envs return them. Behind SB3's
    ``VecNormalize`` it needs the raw ones (``venv.get_original_obs()``): normalised
    observations look like valid ones and would be planned on as metres.
    """

    name: str = ""

    def __init__(
        self,
        env: Any = None,
        *,
        seed: int | None = None,
        num_threads: int | None = None,
        planner: Mapping[str, Any] | None = None,
        scenario: str = "fixed_target",
        n_agents: int = 3,
        **config: Any,
    ) -> None:
        check_config_keywords(config, type(self).__name__)
        batch = _find_batch(env) if env is not None else None
        if env is not None and batch is None:
            raise InputTypeError(
                f"cannot find a uav_env FleetBatch behind {type(env).__name__}; pass a uav_env "
                "env, vector env or FleetBatch, or None with scenario/n_agents/config"
            )
        if batch is not None:
            _check_env_overrides(type(self).__name__, batch, scenario, n_agents, config)
        if batch is None:
            batch = FleetBatch(
                1, scenario=scenario, n_agents=n_agents, seed=0, num_threads=1, **config
            )
        if batch.action_dim not in (2, 3):
            raise ConfigError(
                "experts output displacement actions; this env uses action_mode='thrust_rates'"
            )
        # The env's own configuration (one cost, its planner sections, its loop gains) with
        # `planner`'s sections overlaid, validated in the core so fields are named on error.
        if planner is not None and not isinstance(planner, Mapping):
            raise InputTypeError(
                f"planner must be a mapping of sections, e.g. {{'pso': {{'particles': 40}}}}, "
                f"got {type(planner).__name__}"
            )
        num_threads = check_threads(num_threads)
        pc = json.loads(
            _core.planner_config(batch._core.config_json, _config_json(dict(planner or {})))
        )
        self.n_agents = batch.n_agents
        seed = check_seed(seed)
        # With an env, its own planner streams' seed: the expert's draws are then the env's.
        self._seed = batch.seed if seed is None else seed
        self._num_threads = num_threads
        self._slots = batch.neighbour_slots
        self._core = _core.Expert(
            self.name,
            json.dumps(pc),
            batch.neighbour_slots,
            batch.action_dim,
            batch.n_agents,
            self._seed,
            num_threads,
        )
        self.observation_dim = batch.obs_dim
        self.action_dim = batch.action_dim

    @property
    def planner_config(self) -> dict[str, Any]:
        """The planner parameters in use."""
        return json.loads(self._core.config_json)

    def reset(self, seed: int | None = None) -> None:
        """Restart the planner streams (from `seed`, or the construction seed)."""
        s = check_seed(seed)
        self._core.reset(self._seed if s is None else s)

    def act(
        self,
        obs: Mapping[str, ArrayLike] | ArrayLike,
        agent: str | None = None,
        *,
        alive: ArrayLike | None = None,
    ) -> Any:
        """Actions for observations.

        Args:
            obs: a PettingZoo observation dict ``{agent: (O,)}`` (→ action dict; agent
                ``uav_{i}`` / ``f{e}_uav_{i}`` plans from its own stream whichever agents are
                present), an array
                (B, O) (→ (B, A)), (E, n, O) (→ (E, n, A)) or (O,) (→ (A,)), or a Gymnasium
                env's (n·O,) (→ (n·A,)) or (E, n·O) (→ (E, n·A)).
            agent: with one agent's (O,) observation, e.g. PettingZoo AEC's
                ``env.observe(agent)``, that agent's id: it plans from the agent's own stream,
                as the env's ``expert_actions`` does (without it, from stream 0).
            alive: with an array, which of its agents are active (booleans, the shape of
                its rows: (B,), (E, n), or (n,) / (E, n) for Gymnasium observations), e.g.
                ``FleetBatch.alive`` or an SB3 VecEnv's ``active``. The others get zero
                actions and draw nothing, as in the env's ``expert_actions``.
        """
        if alive is not None and (agent is not None or isinstance(obs, Mapping)):
            raise InputTypeError(
                "alive=... goes with an array of observations (a dict leaves finished agents "
                "out, and agent=... plans one active agent)"
            )
        if agent is not None:
            if isinstance(obs, Mapping):
                raise InputTypeError(
                    "with agent=..., pass that agent's (O,) observation, not a dict"
                )
            x = as_float32(obs, "observations")
            streams = _stream_indices([agent], self.n_agents)
            if streams is None:
                raise UnknownAgentError(
                    f"agent {agent!r} is not uav_i or f<e>_uav_i with i < {self.n_agents}"
                )
            if x.shape != (self.observation_dim,):
                raise ShapeError(
                    f"with agent=..., the observation is that agent's (O,) = "
                    f"({self.observation_dim},), got shape {x.shape}"
                )
            return self._act_rows(x[None], streams)[0]
        if isinstance(obs, Mapping):
            agents = list(obs)
            if not agents:
                return {}
            rows = stack_agent_obs(obs, agents, self.observation_dim)
            # Each agent plans from its own stream: after an agent is done (PettingZoo drops
            # it from the dict) the others keep theirs rather than shifting up a row.
            acts = self._act_rows(rows, _stream_indices(agents, self.n_agents))
            return {a: acts[k] for k, a in enumerate(agents)}
        x = as_float32(obs, "observations")
        n, o = self.n_agents, self.observation_dim
        if x.ndim in (1, 2) and n > 1 and x.shape[-1] == n * o:
            # A Gymnasium observation: the fleet's n rows side by side, (n·O,) or (E, n·O);
            # the actions side by side as the Gymnasium env takes them, (n·A,) or (E, n·A).
            lead = (*x.shape[:-1], n)
            acts = self._act_rows(x.reshape(-1, o), mask=_mask(alive, lead))
            return acts.reshape(*x.shape[:-1], n * self.action_dim)
        if x.ndim == 1:
            return self._act_rows(x[None], mask=_mask(alive, ()))[0]
        if x.ndim == 2:
            return self._act_rows(x, mask=_mask(alive, x.shape[:1]))
        if x.ndim == 3:
            e, n, o = x.shape
            acts = self._act_rows(x.reshape(e * n, o), mask=_mask(alive, (e, n)))
            return acts.reshape(e, n, self.action_dim)
        raise ShapeError(
            f"observations have shape {x.shape}, expected (O,), (B, O) or (E, n, O) with "
            f"O = {self.observation_dim}"
        )

    def _act_rows(
        self,
        rows: NDArray[np.float32],
        streams: list[int] | None = None,
        mask: NDArray[np.bool_] | None = None,
    ) -> NDArray[np.float32]:
        if rows.ndim != 2 or rows.shape[1] != self.observation_dim:
            raise ShapeError(
                f"observations have shape {rows.shape}, expected (B, {self.observation_dim})"
            )
        if mask is not None:
            # Only the active rows plan, each from its own stream (row b's is stream b): the
            # inactive ones keep theirs where they are, as expert_actions leaves them.
            out = np.zeros((len(rows), self.action_dim), np.float32)
            live = np.flatnonzero(mask)
            if live.size:
                out[live] = self._core.act(np.ascontiguousarray(rows[live]), live.tolist())
            return out
        if streams is None:
            return self._core.act(np.ascontiguousarray(rows))
        return self._core.act(np.ascontiguousarray(rows), streams)

    def predict(
        self,
        observation: ArrayLike | Mapping[str, ArrayLike],
        state: Any = None,
        episode_start: Any = None,
        deterministic: bool = True,
    ) -> tuple[Any, None]:
        """SB3's policy interface: ``(actions, None)``. The state is unused (experts are
        memoryless: the warm start comes from the observation's ``last_h``)."""
        return self.act(observation), None

    def __call__(self, obs: Any) -> Any:
        """The same as :meth:`act`: an expert is a callable policy."""
        return self.act(obs)

    def __getstate__(self) -> dict[str, Any]:
        """Pickles (and deep-copies) with its planner streams where they are: a copy acts
        exactly as the original would from here."""
        state = self.__dict__.copy()
        core = state.pop("_core")
        state["_core_state"] = (core.config_json, core.streams_json())
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        config, streams = state.pop("_core_state")
        self.__dict__.update(state)
        self._core = _core.Expert(
            self.name,
            config,
            self._slots,
            self.action_dim,
            self.n_agents,
            self._seed,
            self._num_threads,
        )
        self._core.set_streams_json(streams)

    def __repr__(self) -> str:
        return f"{type(self).__name__}(n_agents={self.n_agents}, action_dim={self.action_dim})"


class PSOExpert(Expert):
    """The paper's distributed PSO planner (eqs. 1–18): 80 particles × 30 iterations by default,
    dead-band Λ_i < Λ_min ⇒ stay."""

    name = "pso"


class APFExpert(Expert):
    """Artificial potential fields baseline (SPEC §8)."""

    name = "apf"


class MPCExpert(Expert):
    """Distributed MPC baseline (SPEC §8): a double-integrator horizon solved by sequential
    convex programming with the Clarabel QP solver."""

    name = "mpc"


_EXPERTS: dict[str, type[Expert]] = {"pso": PSOExpert, "apf": APFExpert, "mpc": MPCExpert}


def make_expert(name: str, env: Any = None, **kwargs: Any) -> Expert:
    """Build the expert called `name` (``"pso"``, ``"apf"`` or ``"mpc"``)."""
    if not isinstance(name, str):
        raise InputTypeError(
            f"expert name must be a str, one of {', '.join(map(repr, _EXPERTS))}; got "
            f"{name!r} ({type(name).__name__})"
        )
    try:
        cls = _EXPERTS[name]
    except KeyError:
        raise ConfigError(
            f"unknown expert {name!r}; valid experts are: {', '.join(_EXPERTS)}"
        ) from None
    return cls(env, **kwargs)
