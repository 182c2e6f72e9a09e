"""PettingZoo API: one fleet as a ``ParallelEnv`` (and its AEC version).

Agents are ``uav_0 … uav_{n-1}``. Each sees its own local observation (the layout of
``rust/observe.rs``: own block then the nearest neighbours, every value in SI units, world
frame) and acts with a float32 vector in [-1, 1] (values outside are clipped):

* 2 values (default): planar displacement h = a·h_box of the position reference (eq. 6);
* 3 values with ``planning_3d=True``: the same in 3-D, with h_z = a_z·h_max, h scaled down to
  ‖h‖ ≤ h_max and the reference held at least ``sim.min_altitude`` high (SPEC §4);
* 4 values with ``action_mode="thrust_rates"``: collective thrust and body rates.

A drone that fails (``member_failure``), crashes or lands is *terminated* on that step and
leaves :attr:`UavParallelEnv.agents`; the others fly on (the paper's §4.5). When the episode's
time runs out every live agent is *truncated*.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
from gymnasium import spaces
from numpy.typing import NDArray
from pettingzoo import AECEnv, ParallelEnv
from pettingzoo.utils.conversions import parallel_to_aec_wrapper
from pettingzoo.utils.wrappers import OrderEnforcingWrapper

from uav_env.batch import (
    METRIC_NAMES,
    FleetBatch,
    PicklesMidEpisode,
    as_float32,
    check_config_keywords,
    check_seed,
    resolved_config,
)
from uav_env.errors import (
    ConfigError,
    InputTypeError,
    NonFiniteError,
    ShapeError,
    StateError,
    UnknownAgentError,
)
from uav_env.render import RENDER_MODES, FleetRenderMixin, check_render_mode, render_fps

__all__ = ["UavAECEnv", "UavParallelEnv", "env", "parallel_env"]

AgentID = str
ObsType = NDArray[np.float32]
ActionType = NDArray[np.float32]


def check_agent_action(value: Any, agent: str, action_dim: int) -> NDArray[np.float32]:
    """One agent's action as a float32 (A,) array, or the uav_env error saying what is wrong."""
    try:
        a = np.asarray(value)
    except Exception as e:  # ragged sequences and the like
        raise InputTypeError(
            f"action for {agent!r} must be a numeric array of shape ({action_dim},): {e}"
        ) from e
    if a.dtype.kind not in "fiub":
        raise InputTypeError(
            f"action for {agent!r} must be numeric (float32 in [-1, 1]), got dtype {a.dtype}"
        )
    if a.shape != (action_dim,):
        raise ShapeError(f"action for {agent!r} has shape {a.shape}, expected ({action_dim},)")
    a = as_float32(a, f"action for {agent!r}")
    if not np.isfinite(a).all():
        raise NonFiniteError(f"action for {agent!r} holds NaN or inf: {a}; expected finite values")
    return a


def check_agent_actions(rows: list[Any], agents: list[str], action_dim: int) -> NDArray[np.float32]:
    """The agents' actions (one row each, in `agents` order) as one (k, A) float32 array: one
    vectorised check when every action is good, otherwise the error of
    :func:`check_agent_action` for the first bad one, naming its agent."""
    try:
        arr = np.asarray(rows)
    except (ValueError, TypeError):
        arr = None
    if (
        arr is None
        or arr.dtype.kind not in "fiub"
        or arr.shape != (len(agents), action_dim)
        or not np.isfinite(arr).all()
    ):
        # Slow path, only for a bad call: find the first bad action and say what is wrong.
        return np.stack(
            [check_agent_action(r, a, action_dim) for a, r in zip(agents, rows, strict=True)]
        )
    return as_float32(arr, "actions")


def fleet_spaces(batch: FleetBatch) -> tuple[spaces.Box, spaces.Box]:
    """Per-agent observation and action spaces of a batch."""
    obs = spaces.Box(-np.inf, np.inf, (batch.obs_dim,), np.float32)
    act = spaces.Box(-1.0, 1.0, (batch.action_dim,), np.float32)
    return obs, act


class UavParallelEnv(
    PicklesMidEpisode, FleetRenderMixin, ParallelEnv[AgentID, ObsType, ActionType]
):
    """One fleet of n quadrotors as a PettingZoo ``ParallelEnv``.

    Args:
        scenario: one of :data:`uav_env.SCENARIOS`.
        n_agents: number of drones n.
        seed: seed of every random stream (None: a fresh random seed). The first
            ``reset()`` starts from it (``env(seed=s).reset()`` is ``env().reset(seed=s)``);
            ``reset(seed=s)`` restarts the streams from `s`; later ``reset()`` calls continue
            them.
        render_mode: None, ``"rgb_array"`` (``render()`` returns an (480, 480, 3) uint8 frame)
            or ``"human"`` (a matplotlib window that ``reset()`` and ``step()`` draw).
        max_cycles: episode length in steps (planning periods), after which every live agent
            is truncated, as in PettingZoo's MPE; None keeps the scenario's ``episode_time``.
            It sets ``episode_time = max_cycles · plan_dt``, so the two cannot both be given.
        **config: scenario overrides, see :func:`uav_env.resolved_config`.

    ``step(actions)`` needs one action for every agent in :attr:`agents`. A name that is not
    one of :attr:`possible_agents` or a missing live agent raises
    :class:`~uav_env.UnknownAgentError`; actions given for agents that are already done are
    ignored. Stepping with no agents left (or before ``reset``) raises
    :class:`~uav_env.StateError`. A rejected call leaves the env unchanged.

    Infos per agent: ``position`` (3,) and ``velocity`` (3,) world frame m, m/s;
    ``target_position`` (3,) m; ``cost`` Λ_i(0) (0 once not active); ``alive`` (bool);
    ``status`` (an int code, named by :data:`uav_env.STATUS_NAMES`); ``time`` s.

    The env pickles (and deep-copies) mid-episode: a copy has the batch's state, the agents
    and the spaces' generators, and continues exactly as the original would.
    """

    # The class default; each instance sets its own, with its render_fps.
    metadata: dict[str, Any] = {  # noqa: RUF012
        "name": "uav_env_v0",
        "render_modes": list(RENDER_MODES),
        "render_fps": 10,
        "is_parallelizable": True,
    }

    def __init__(
        self,
        scenario: str = "fixed_target",
        n_agents: int = 3,
        seed: int | None = None,
        render_mode: str | None = None,
        max_cycles: int | None = None,
        **config: Any,
    ) -> None:
        self.render_mode = check_render_mode(render_mode)
        check_config_keywords(config, type(self).__name__)
        fleet_config = _with_max_cycles(scenario, n_agents, max_cycles, config)
        self._batch = b = self._single_fleet(scenario, n_agents, seed, render_mode, fleet_config)
        self._next_seed: int | None = b.seed  # the first reset() starts from it
        # Rebuilt (pickling) from max_cycles, not from the episode_time it resolved to.
        self._init_kwargs = {**self._init_kwargs, "max_cycles": max_cycles}
        if max_cycles is not None:
            del self._init_kwargs["episode_time"]
        #: Episode length in steps (``max_cycles`` if given, else the scenario's).
        self.max_cycles: int = b.max_steps
        n = b.n_agents
        self._n, self._a_dim = n, b.action_dim
        self.possible_agents: list[AgentID] = [f"uav_{i}" for i in range(n)]
        self.agent_name_mapping: dict[AgentID, int] = {
            a: i for i, a in enumerate(self.possible_agents)
        }
        self.agents: list[AgentID] = []
        self.observation_spaces: dict[AgentID, spaces.Box] = {}
        self.action_spaces: dict[AgentID, spaces.Box] = {}
        for a in self.possible_agents:
            self.observation_spaces[a], self.action_spaces[a] = fleet_spaces(b)
        self.state_space = spaces.Box(-np.inf, np.inf, (b.state_dim,), np.float32)
        cfg = b.config
        self._plan_dt = float(cfg["sim"]["plan_dt"])
        self.metadata = {**type(self).metadata, "render_fps": render_fps(self._plan_dt)}

    # --- spaces ---------------------------------------------------------------------------

    def _index(self, agent: AgentID) -> int:
        try:
            return self.agent_name_mapping[agent]
        except (KeyError, TypeError):
            raise UnknownAgentError(
                f"unknown agent {agent!r}; expected one of {self.possible_agents}"
            ) from None

    def observation_space(self, agent: AgentID) -> spaces.Box:
        """Box(-inf, inf, (O,), float32) of local observations, SI units (cached per agent)."""
        self._index(agent)
        return self.observation_spaces[agent]

    def action_space(self, agent: AgentID) -> spaces.Box:
        """Box(-1, 1, (A,), float32) (cached per agent)."""
        self._index(agent)
        return self.action_spaces[agent]

    # --- episode --------------------------------------------------------------------------

    def reset(
        self, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[AgentID, ObsType], dict[AgentID, dict[str, Any]]]:
        """Start an episode. `seed` restarts every stream; `options` is accepted and ignored."""
        seed = check_seed(seed)
        if options is not None and not isinstance(options, Mapping):
            raise InputTypeError(f"options must be a dict or None, got {type(options).__name__}")
        if seed is None:
            seed = self._next_seed
        self._next_seed = None
        obs = self._batch.reset(seed)[0].copy()
        if seed is not None:
            for i, a in enumerate(self.possible_agents):
                self.action_spaces[a].seed(seed + i)
        self.agents = self.possible_agents[:]
        self._render_if_human()
        return {a: obs[i] for i, a in enumerate(self.agents)}, self._infos(self.agents)

    def step(
        self, actions: Mapping[AgentID, ActionType]
    ) -> tuple[
        dict[AgentID, ObsType],
        dict[AgentID, float],
        dict[AgentID, bool],
        dict[AgentID, bool],
        dict[AgentID, dict[str, Any]],
    ]:
        """Advance the fleet by one planning period with one action per live agent."""
        if not self.agents:
            raise StateError(
                "no live agents: the episode is over or reset() was not called; call reset()"
            )
        if not isinstance(actions, Mapping):
            raise InputTypeError(
                f"actions must be a dict {{agent: action}} for the agents {self.agents}, "
                f"got {type(actions).__name__}"
            )
        unknown = [k for k in actions if k not in self.agent_name_mapping]
        if unknown:
            raise UnknownAgentError(
                f"actions name unknown agent(s) {unknown}; the live agents are {self.agents}"
            )
        missing = [a for a in self.agents if a not in actions]
        if missing:
            raise UnknownAgentError(
                f"no action for live agent(s) {missing}; expected one for each of {self.agents}"
            )
        b = self._batch
        live = self.agents
        idx = [self.agent_name_mapping[a] for a in live]
        act = np.zeros((1, self._n, self._a_dim), np.float32)
        act[0, idx] = check_agent_actions([actions[a] for a in live], live, self._a_dim)
        obs_b, rew_b, term_b, trunc_b = b._step_buffers(act)
        obs = obs_b[0].copy()
        rew = rew_b[0].tolist()
        term = term_b[0].tolist()
        trunc = trunc_b[0].tolist()
        pairs = list(zip(live, idx, strict=True))
        observations = {a: obs[i] for a, i in pairs}
        rewards = {a: rew[i] for a, i in pairs}
        terminations = {a: term[i] for a, i in pairs}
        truncations = {a: trunc[i] for a, i in pairs}
        infos = self._infos(live)
        if bool(b.done[0]):
            self.agents = []
        else:
            self.agents = [a for a, i in pairs if not (term[i] or trunc[i])]
        self._render_if_human()
        return observations, rewards, terminations, truncations, infos

    def _infos(self, agents: list[AgentID]) -> dict[AgentID, dict[str, Any]]:
        b = self._batch
        pos = b.position[0].copy()
        vel = b.velocity[0].copy()
        tgt = b.target_position[0]
        cost = b.cost[0].tolist()
        alive = b.alive[0].tolist()
        status = b.status[0].tolist()
        t = float(b.time[0])
        out = {}
        for a in agents:
            i = self.agent_name_mapping[a]
            out[a] = {
                "position": pos[i],
                "velocity": vel[i],
                "target_position": tgt.copy(),
                "cost": cost[i],
                "alive": alive[i],
                "status": status[i],
                "time": t,
            }
        return out

    def state(self) -> NDArray[np.float32]:
        """Centralised state (n·14 + 6,): per drone p, v, q (w, x, y, z), ω, alive; target p, v."""
        return self._batch.global_state()[0]

    def fleet_metrics(self) -> dict[str, float]:
        """The fleet's current D_T, D_I, d_min (m; NaN where undefined), collision count and
        formation error E_F (m)."""
        m = self._batch.metrics[0]
        return {name: float(m[k]) for k, name in enumerate(METRIC_NAMES)}

    def expert_actions(self, name: str = "pso") -> dict[AgentID, ActionType]:
        """Actions of the named expert (``"pso"``, ``"apf"``, ``"mpc"``) for the live agents."""
        a = self._batch.expert_actions(name)[0].copy()
        return {ag: a[self.agent_name_mapping[ag]] for ag in self.agents}

    @property
    def batch(self) -> FleetBatch:
        """The underlying one-fleet :class:`~uav_env.FleetBatch` (its buffers are views)."""
        return self._batch

    def __repr__(self) -> str:
        return f"UavParallelEnv(scenario={self._batch.scenario!r}, n_agents={self._batch.n_agents})"


def _with_max_cycles(
    scenario: str, n_agents: int, max_cycles: int | None, config: dict[str, Any]
) -> dict[str, Any]:
    """`config` with ``episode_time`` set from `max_cycles` (checked), or unchanged."""
    if max_cycles is None:
        return config
    if isinstance(max_cycles, bool) or not isinstance(max_cycles, (int, np.integer)):
        raise InputTypeError(f"max_cycles must be an int or None, got {type(max_cycles).__name__}")
    if max_cycles < 1:
        raise ConfigError(f"max_cycles = {max_cycles} must be >= 1 (or None)")
    if "episode_time" in config or "episode_time" in (config.get("sim") or {}):
        raise ConfigError(
            "max_cycles and episode_time both set the episode length; give one of them"
        )
    plan_dt = float(resolved_config(scenario, n_agents, **config)["sim"]["plan_dt"])
    return {**config, "episode_time": int(max_cycles) * plan_dt}


def parallel_env(
    scenario: str = "fixed_target",
    n_agents: int = 3,
    seed: int | None = None,
    render_mode: str | None = None,
    max_cycles: int | None = None,
    **config: Any,
) -> UavParallelEnv:
    """A PettingZoo ``ParallelEnv`` over one fleet; see :class:`UavParallelEnv`."""
    check_config_keywords(config, "parallel_env")
    return UavParallelEnv(scenario, n_agents, seed, render_mode, max_cycles, **config)


def env(
    scenario: str = "fixed_target",
    n_agents: int = 3,
    seed: int | None = None,
    render_mode: str | None = None,
    max_cycles: int | None = None,
    **config: Any,
) -> AECEnv:
    """The AEC version of :func:`parallel_env` (PettingZoo's ``parallel_to_aec``)."""
    check_config_keywords(config, "env")
    par = UavParallelEnv(scenario, n_agents, seed, render_mode, max_cycles, **config)
    return OrderEnforcingWrapper(UavAECEnv(par))


class UavAECEnv(parallel_to_aec_wrapper):
    """PettingZoo's ``parallel_to_aec`` over :class:`UavParallelEnv`, checking each action
    when it is given: a bad action raises for the agent that gave it and is not stored, so
    the cycle stays intact (the agent can act again). PettingZoo's own wrapper only checks
    when the cycle completes, blames the agent acting last and keeps the bad action, which
    made every later ``step`` raise until ``reset()``."""

    def observe(self, agent: AgentID) -> ObsType:
        """The agent's latest observation; UnknownAgentError for a name that is not one of
        the env's agents, StateError for one without an observation now (done earlier)."""
        try:
            return self._observations[agent]
        except (KeyError, TypeError):
            pass
        possible = self.env.possible_agents
        if agent not in possible:
            raise UnknownAgentError(
                f"unknown agent {agent!r}; expected one of {possible}"
            ) from None
        raise StateError(
            f"agent {agent!r} has no observation now: it is done and was removed; agents "
            f"with one are {list(self._observations)}"
        ) from None

    def step(self, action: ActionType | None) -> None:
        agent = self.agent_selection
        if not (self.terminations[agent] or self.truncations[agent]):
            action = check_agent_action(action, agent, self.env._a_dim)
        super().step(action)
