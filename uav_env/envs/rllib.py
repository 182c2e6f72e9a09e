"""Ray RLlib: multi-agent PPO on uav_env (RLlib's new API stack), locally or on a cluster.

Two ways to hand the fleets to RLlib, registered by :func:`register_envs`:

* ``"uav_env"`` (:data:`ENV_NAME`, the default): :class:`FleetMultiAgentEnv`, a native
  ``MultiAgentEnv`` over one :class:`~uav_env.FleetBatch` of E fleets, agent ids
  ``f{e}_uav_{i}``: one Rust call steps every fleet of the env;
* ``"uav_env_pettingzoo"`` (:data:`PETTINGZOO_ENV_NAME`): one fleet through RLlib's
  ``ParallelPettingZooEnv`` over :func:`uav_env.parallel_env`, agent ids ``uav_{i}``.

Both end an agent the RLlib way: a drone that fails, crashes or lands is ``terminated`` on that
step (with its last observation) and is absent from every later dict; ``"__all__"`` is set
once no agent is left. Policies: one shared module ``"shared"`` (parameter sharing, the
default) or one per fleet member ``"uav_{i}"`` (``policies="per_agent"``; member i of every
fleet maps to the same module)::

    import ray
    from uav_env.envs.rllib import ppo_config
    ray.init(num_cpus=2)
    algo = ppo_config("fixed_target", n_agents=3, num_fleets=16).build_algo()
    algo.train()
    algo.save_to_path("/tmp/ckpt")
    pol = load_policy("/tmp/ckpt")          # obs (E, n, O) -> actions (E, n, A)

A loaded :class:`RLlibPolicy` is a batch policy like the experts' names and SB3 policies, so
``uav_env.eval.experiments.simulate(pol, ...)`` and ``uav_env.eval.evaluate.evaluate`` fly it on the
same seeded runs as PSO, APF and MPC. Needs ``pip install 'uav_env[rllib]'``.
"""

from __future__ import annotations

import json
import math
import secrets
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

try:
    import ray  # noqa: F401 - checked here so the error names the extra
    from ray.rllib.callbacks.callbacks import RLlibCallback
    from ray.rllib.env.multi_agent_env import MultiAgentEnv
    from ray.rllib.env.wrappers.pettingzoo_env import ParallelPettingZooEnv
except ImportError as e:  # pragma: no cover - depends on the install
    raise ImportError(
        "uav_env.envs.rllib needs Ray RLlib: pip install 'uav_env[rllib]' "
        "(or pip install -e '.[rllib]' from a checkout)"
    ) from e

from uav_env.batch import (
    METRIC_NAMES,
    FleetBatch,
    as_float32,
    check_config_keywords,
    check_count,
    check_seed,
    check_threads,
    resolved_config,
)
from uav_env.envs.pettingzoo import check_agent_actions, fleet_spaces, parallel_env
from uav_env.errors import (
    ConfigError,
    InputTypeError,
    NonFiniteError,
    ShapeError,
    StateError,
    UnknownAgentError,
)
from uav_env.learn.policies import check_observations

__all__ = [
    "BACKENDS",
    "ENV_NAME",
    "METADATA_FILE",
    "PETTINGZOO_ENV_NAME",
    "POLICY_MODES",
    "SHARED_POLICY",
    "FleetMultiAgentEnv",
    "PettingZooFleetEnv",
    "RLlibPolicy",
    "UavCallbacks",
    "is_checkpoint",
    "load_policy",
    "make_env",
    "module_ids",
    "policy_mapping_fn",
    "ppo_config",
    "register_envs",
    "save_checkpoint",
]

#: Registered RLlib env names: the native fleet env and the PettingZoo wrapper.
ENV_NAME = "uav_env"
PETTINGZOO_ENV_NAME = "uav_env_pettingzoo"
#: ``backend=`` values → registered env name.
BACKENDS: dict[str, str] = {"fleet": ENV_NAME, "pettingzoo": PETTINGZOO_ENV_NAME}
#: ``policies=`` values.
POLICY_MODES = ("shared", "per_agent")
#: Module id of the shared policy.
SHARED_POLICY = "shared"
#: What :func:`save_checkpoint` writes beside RLlib's files (scenario, n, policy mode).
METADATA_FILE = "uav_env_rllib.json"

# env_config keys that are not scenario overrides.
_ENV_KEYS = ("scenario", "n_agents", "num_fleets", "seed", "num_threads")


@dataclass(frozen=True)
class _EnvSettings:
    """An ``env_config`` checked: the env's own keys, and the scenario overrides."""

    scenario: str
    n_agents: int
    num_fleets: int
    seed: int | None
    num_threads: int | None
    overrides: dict[str, Any]


def _env_settings(
    config: Mapping[str, Any] | None, owner: str, *, one_fleet: bool, default_fleets: int = 8
) -> _EnvSettings:
    """`config` (RLlib's ``env_config``) checked the same way for both backends and for
    :func:`ppo_config`, or the uav_env error naming the key: counts are ints (2.7 is refused,
    not truncated; "3" is refused, not parsed), unknown keys are refused with the list of
    config fields. `one_fleet`: the PettingZoo backend, one fleet on one thread."""
    if config is None:
        config = {}
    if not isinstance(config, Mapping):
        raise InputTypeError(
            f"{owner} env_config must be a dict of {', '.join(_ENV_KEYS)} and scenario "
            f"overrides, got {type(config).__name__}"
        )
    cfg = dict(config)
    own = {k: cfg.pop(k) for k in _ENV_KEYS if k in cfg}
    check_config_keywords(cfg, owner)
    scenario = own.get("scenario", "fixed_target")
    if not isinstance(scenario, str):
        raise InputTypeError(
            f"scenario must be a str, got {scenario!r} ({type(scenario).__name__})"
        )
    n_agents = check_count(own.get("n_agents", 3), "n_agents", 1, 1024)
    num_fleets = check_count(
        own.get("num_fleets", 1 if one_fleet else default_fleets), "num_fleets", 1, 1 << 20
    )
    seed = check_seed(own.get("seed"))
    num_threads = check_threads(own.get("num_threads", 1))
    if one_fleet and num_fleets != 1:
        raise ConfigError(
            f"num_fleets = {num_fleets}: the PettingZoo backend holds one fleet per env; use "
            "num_envs_per_env_runner for more, or backend='fleet'"
        )
    if one_fleet and num_threads not in (None, 1):
        # A batch only splits fleets across threads (from 4 fleets on): a one-fleet env's
        # pool would never run, so a larger count would be dropped in effect.
        raise ConfigError(
            f"num_threads = {num_threads}: the PettingZoo backend steps its one fleet on one "
            "thread (threads split fleets); give 1 or None, or use backend='fleet'"
        )
    return _EnvSettings(scenario, n_agents, num_fleets, seed, num_threads, cfg)


def _worker_index(config: Any) -> int:
    """The env runner an env is built in: RLlib's ``EnvContext.worker_index`` (0 for the local
    runner, and for an env built outside RLlib from a plain dict)."""
    w = getattr(config, "worker_index", 0)
    return int(w) if isinstance(w, (int, np.integer)) and not isinstance(w, bool) else 0


def _runner_seed(seed: int | None, worker: int) -> int | None:
    """The seed an env of env runner `worker` resets with when RLlib asks for `seed`.

    RLlib resets sub-env j of runner w with ``config.seed + w + j``, so with several runners
    and several envs per runner, runner w's sub-env j + 1 would fly the very fleets (starts,
    targets, disturbances, every later episode) of runner w + 1's sub-env j. A remote
    runner's (w >= 1) seed is therefore mixed with w, distinct for every (w, j); the local
    runner's (w = 0: ``num_env_runners=0``, or an env built by hand) is used as it is."""
    if seed is None or worker == 0:
        return seed
    mixed = np.random.SeedSequence([seed, worker]).generate_state(2, np.uint64)[0]
    return int(mixed >> np.uint64(1))


def _names(ids: list[str], limit: int = 12) -> str:
    """A list of agent names for a message, shortened beyond `limit`."""
    if len(ids) <= limit:
        return str(ids)
    return f"{ids[:limit]} ... ({len(ids)} in all)"


class FleetMultiAgentEnv(MultiAgentEnv):
    """E fleets of n drones as one RLlib ``MultiAgentEnv``: agent ``f{e}_uav_{i}`` is drone i
    of fleet e, stepped together in one :class:`~uav_env.FleetBatch` call.

    Args (the keys of `config`, RLlib's ``env_config``):
        scenario, n_agents: as for :func:`uav_env.parallel_env`.
        num_fleets: fleets E in this env (default 8).
        seed: seed of every stream (None: fresh); the first ``reset()`` starts from it, as
            ``reset(seed=seed)`` would; ``reset(seed=s)`` restarts them from s, or, in a
            remote env runner w >= 1 (RLlib's ``EnvContext.worker_index``), from a seed mixed
            from (s, w): RLlib gives runner w's sub-env j the seed ``seed + w + j``, which
            would repeat runner w + 1's sub-env j - 1.
        num_threads: batch threads (default 1: one env runner, one core).
        any other key: a scenario override, see :func:`uav_env.resolved_config`.

    Observations, actions and rewards per agent are those of :func:`uav_env.parallel_env`.
    An agent that fails, crashes or lands is terminated on that step and leaves
    :attr:`agents`; at the time limit every live agent is truncated. A fleet whose drones are
    all done idles (no agent of it appears) until the env's episode ends, which is when every
    fleet is done: with the scenarios' fixed episode length, fleets end together unless all
    of a fleet's drones crash. The ending step's infos of a fleet's agents carry its final
    ``d_t``, ``d_i``, ``d_min``, ``collisions`` and ``e_f``.
    """

    metadata: dict[str, Any] = {"render_modes": []}  # noqa: RUF012 - gymnasium's convention
    render_mode = None

    def __init__(self, config: Mapping[str, Any] | None = None) -> None:
        super().__init__()
        s = _env_settings(config, type(self).__name__, one_fleet=False)
        self._worker = _worker_index(config)
        self._batch = FleetBatch(
            s.num_fleets,
            s.scenario,
            s.n_agents,
            seed=s.seed,
            num_threads=s.num_threads,
            autoreset="disabled",
            **s.overrides,
        )
        b = self._batch
        self._next_seed: int | None = b.seed  # the first reset() starts from it
        e, n = b.num_fleets, b.n_agents
        self._e, self._n, self._a_dim, self._o_dim = e, n, b.action_dim, b.obs_dim
        self.possible_agents = [f"f{f}_uav_{i}" for f in range(e) for i in range(n)]
        self._index = {a: k for k, a in enumerate(self.possible_agents)}
        obs_space, act_space = fleet_spaces(b)
        self.observation_spaces = dict.fromkeys(self.possible_agents, obs_space)
        self.action_spaces = dict.fromkeys(self.possible_agents, act_space)
        self.agents: list[str] = []
        self._live = np.zeros(0, np.int64)  # flat indices (f·n + i) of self.agents
        self._act = np.zeros((e * n, self._a_dim), np.float32)
        self._fleet_done = np.zeros(e, bool)
        self._finished: list[dict[str, float]] = []

    def reset(
        self, *, seed: int | None = None, options: dict | None = None
    ) -> tuple[dict[str, NDArray[np.float32]], dict[str, dict]]:
        seed = _runner_seed(check_seed(seed), self._worker)
        if seed is None:
            seed = self._next_seed
        self._next_seed = None
        obs = self._batch.reset(seed).reshape(-1, self._o_dim).copy()
        self.agents = list(self.possible_agents)
        self._live = np.arange(len(self.agents))
        self._fleet_done[:] = False
        # Fleets that ended in an episode RLlib cut short (no on_episode_end read them) are
        # not this episode's: they would be logged with its end.
        self._finished.clear()
        return dict(zip(self.agents, obs, strict=True)), {}

    def step(self, action_dict: Mapping[str, ArrayLike]) -> tuple[dict, dict, dict, dict, dict]:
        """One step of every fleet with one action per live agent (:attr:`agents`).

        Raises (and leaves the env unchanged) :class:`~uav_env.StateError` before
        ``reset()`` or once the episode is over, :class:`~uav_env.UnknownAgentError` for a
        missing live agent or a key that is not a live agent (an agent that finished earlier
        in the episode, or not an agent at all)."""
        ids, live = self.agents, self._live
        if not ids:
            raise StateError(
                "no live agents: the episode is over or reset() was not called; call reset()"
            )
        if not isinstance(action_dict, Mapping):
            raise InputTypeError(
                f"actions must be a dict {{agent: action}}, got {type(action_dict).__name__}"
            )
        try:
            rows = [action_dict[a] for a in ids]
        except KeyError as err:
            raise UnknownAgentError(
                f"no action for live agent {err.args[0]!r}; expected one for each of {_names(ids)}"
            ) from None
        if len(action_dict) != len(ids):
            # Only keys beyond the live agents get here (every live one has an action). RLlib
            # (>= 2.61, which [rllib] requires) never sends those: its env-to-module
            # AgentToModuleMapping keeps only MultiAgentEpisode.get_agents_to_act(), the
            # agents that got an observation and are not done, random actions are drawn for
            # the same set, and UnbatchToIndividualItems raises if a done agent reaches the
            # module-to-env pipeline (GH #61602). So an action for a finished agent is a
            # caller's bug like a name that is not an agent, and is refused, not ignored.
            self._refuse_extra_keys(action_dict)
        a = check_agent_actions(rows, ids, self._a_dim)
        act = self._act
        act[:] = 0.0
        act[live] = a
        obs, rew, term, trunc = self._batch._step_buffers(
            act.reshape(self._e, self._n, self._a_dim)
        )
        o = obs.reshape(-1, self._o_dim)[live]  # fancy indexing copies: safe to hand out
        t = term.reshape(-1)[live]
        u = trunc.reshape(-1)[live]
        observations = dict(zip(ids, o, strict=True))
        rewards = dict(zip(ids, rew.reshape(-1)[live].tolist(), strict=True))
        terminateds = dict(zip(ids, t.tolist(), strict=True))
        truncateds = dict(zip(ids, u.tolist(), strict=True))
        infos: dict[str, dict] = {}
        ended = t | u
        done = self._batch.done & ~self._fleet_done
        if done.any():
            infos = self._fleet_infos(ids, live, done)
            self._fleet_done |= done
        keep = ~ended
        self._live = live[keep]
        self.agents = [a for a, k in zip(ids, keep.tolist(), strict=True) if k]
        over = not self.agents
        terminateds["__all__"] = over and not u.any()
        truncateds["__all__"] = over and bool(u.any())
        return observations, rewards, terminateds, truncateds, infos

    def _refuse_extra_keys(self, action_dict: Mapping[str, Any]) -> None:
        live = set(self.agents)
        extra = [k for k in action_dict if k not in live]
        finished = [k for k in extra if isinstance(k, str) and k in self._index]
        unknown = [k for k in extra if k not in finished]
        parts = []
        if unknown:
            parts.append(
                f"unknown agent(s) {unknown} (agents are f{{e}}_uav_{{i}}, e < "
                f"{self._e}, i < {self._n})"
            )
        if finished:
            parts.append(f"agent(s) {finished} that already finished this episode")
        raise UnknownAgentError(
            f"actions name {' and '.join(parts)}; give actions for the live agents only: "
            f"{_names(self.agents)}"
        )

    def _fleet_infos(self, ids: list[str], live: NDArray, done: NDArray[np.bool_]) -> dict:
        m = self._batch.metrics
        infos = {}
        for f in np.flatnonzero(done).tolist():
            # Every metric, E_F (the formation condition for n > 3) included.
            rec = {name: float(m[f, k]) for k, name in enumerate(METRIC_NAMES)}
            self._finished.append(rec)
            for a, k in zip(ids, live.tolist(), strict=True):
                if k // self._n == f:
                    infos[a] = rec
        return infos

    def pop_finished_fleets(self) -> list[dict[str, float]]:
        """Final metrics of the fleets that ended since the last call (and forget them)."""
        out, self._finished = self._finished, []
        return out

    @property
    def batch(self) -> FleetBatch:
        """The underlying :class:`~uav_env.FleetBatch`."""
        return self._batch


class PettingZooFleetEnv(ParallelPettingZooEnv):
    """One fleet through RLlib's ``ParallelPettingZooEnv``, with ``"__all__"`` set when the
    fleet has no agent left (the wrapper alone misses an episode that ends with one agent
    terminated and the others truncated on the same step). `config` keys: ``scenario``,
    ``n_agents``, ``seed`` and scenario overrides, checked as for :class:`FleetMultiAgentEnv`
    (``num_fleets`` and ``num_threads`` must be 1 or absent: one fleet on one thread).
    ``possible_agents`` is in the PettingZoo env's order and ``agents`` is its live agents
    (the wrapper alone gives both in a set's order and never updates ``agents``); a reset seed
    in a remote env runner is mixed with the runner's index, as in :class:`FleetMultiAgentEnv`."""

    def __init__(self, config: Mapping[str, Any] | None = None) -> None:
        s = _env_settings(config, type(self).__name__, one_fleet=True)
        self._worker = _worker_index(config)
        super().__init__(parallel_env(s.scenario, s.n_agents, seed=s.seed, **s.overrides))
        self.observation_spaces = dict(self.observation_space)
        self.action_spaces = dict(self.action_space)
        # RLlib's wrapper takes both lists from a set of the agents (an order that changes
        # with PYTHONHASHSEED, so from one process to the next) and never updates `agents`:
        # keep the PettingZoo env's order, and its live agents.
        self.possible_agents = list(self.par_env.possible_agents)
        self.agents = list(self.par_env.agents)

    def reset(
        self, *, seed: int | None = None, options: dict | None = None
    ) -> tuple[dict[str, NDArray[np.float32]], dict[str, dict]]:
        obs, infos = self.par_env.reset(
            seed=_runner_seed(check_seed(seed), self._worker), options=options
        )
        self.agents = list(self.par_env.agents)
        return obs, infos or {}

    def step(self, action_dict: Mapping[str, Any]) -> tuple[dict, dict, dict, dict, dict]:
        obs, rew, term, trunc, infos = self.par_env.step(action_dict)
        self.agents = list(self.par_env.agents)
        over = not self.par_env.agents
        term["__all__"] = over and not any(trunc.values())
        trunc["__all__"] = over and any(trunc.values())
        return obs, rew, term, trunc, infos


def make_env(config: Mapping[str, Any] | None = None, backend: str = "fleet") -> MultiAgentEnv:
    """The RLlib env of `backend` (``"fleet"`` or ``"pettingzoo"``) for an ``env_config``."""
    if backend == "fleet":
        return FleetMultiAgentEnv(config)
    if backend == "pettingzoo":
        return PettingZooFleetEnv(config)
    raise ConfigError(f"backend = {backend!r}; expected one of {', '.join(BACKENDS)}")


def register_envs() -> None:
    """Register :data:`ENV_NAME` and :data:`PETTINGZOO_ENV_NAME` with Ray Tune's registry
    (in this process; :func:`ppo_config` passes the env creator itself to the runners)."""
    from ray.tune.registry import register_env

    register_env(ENV_NAME, FleetMultiAgentEnv)
    register_env(PETTINGZOO_ENV_NAME, PettingZooFleetEnv)


def policy_mapping_fn(policies: str = "shared") -> Callable[..., str]:
    """RLlib's ``policy_mapping_fn`` for a policy mode: every agent → ``"shared"``, or
    ``f{e}_uav_{i}`` / ``uav_{i}`` → ``"uav_{i}"``."""
    if policies == "shared":
        return _map_shared
    if policies == "per_agent":
        return _map_per_agent
    raise ConfigError(f"policies = {policies!r}; expected one of {', '.join(POLICY_MODES)}")


def _map_shared(agent_id: str, episode: Any = None, **kwargs: Any) -> str:
    return SHARED_POLICY


def _map_per_agent(agent_id: str, episode: Any = None, **kwargs: Any) -> str:
    return "uav_" + agent_id.rsplit("_", 1)[1]


def module_ids(policies: str, n_agents: int) -> list[str]:
    """The RLModule ids of a policy mode."""
    policy_mapping_fn(policies)
    return [SHARED_POLICY] if policies == "shared" else [f"uav_{i}" for i in range(n_agents)]


class UavCallbacks(RLlibCallback):
    """One torch thread per env runner; logs (means, under ``env_runners`` in the results)
    ``agent_return_mean``, the return per agent (RLlib's ``episode_return_mean`` sums every
    agent of the env), and each finished fleet's final D_T, D_I, d_min, collisions and E_F
    as ``fleet_d_t``, ``fleet_d_i``, ``fleet_d_min``, ``fleet_collisions``, ``fleet_e_f``."""

    def on_environment_created(self, *, env_runner: Any, env: Any, **kwargs: Any) -> None:
        import torch

        torch.set_num_threads(1)

    def on_episode_end(
        self,
        *,
        episode: Any = None,
        env: Any = None,
        env_index: int = 0,
        metrics_logger: Any = None,
        **kwargs: Any,
    ) -> None:
        if metrics_logger is None:
            return
        if episode is not None and getattr(episode, "agent_episodes", None):
            per_agent = episode.get_return() / len(episode.agent_episodes)
            metrics_logger.log_value("agent_return_mean", per_agent, reduce="mean")
        sub = getattr(getattr(env, "envs", [None] * (env_index + 1))[env_index], "unwrapped", None)
        if isinstance(sub, FleetMultiAgentEnv):
            for rec in sub.pop_finished_fleets():
                for k, v in rec.items():
                    if np.isfinite(v):
                        metrics_logger.log_value(f"fleet_{k}", v, reduce="mean")


def ppo_config(
    scenario: str = "fixed_target",
    n_agents: int = 3,
    num_fleets: int = 16,
    backend: str = "fleet",
    policies: str = "shared",
    num_env_runners: int = 0,
    num_envs_per_env_runner: int = 1,
    seed: int | None = 0,
    train_batch_size: int = 8192,
    minibatch_size: int = 2048,
    num_epochs: int = 5,
    lr: float = 3e-4,
    gamma: float = 0.99,
    hidden: tuple[int, ...] = (64, 64),
    rollout_fragment_length: int | str = "auto",
    num_cpus_per_env_runner: float = 1,
    num_cpus_for_main_process: float = 1,
    **overrides: Any,
) -> Any:
    """A multi-agent ``PPOConfig`` (new API stack) for uav_env.

    Args:
        scenario, n_agents: the task; `overrides` are scenario overrides (env_config).
        num_fleets: fleets per env (``backend="fleet"``; the PettingZoo backend has one).
        backend: ``"fleet"`` (native, one Rust call per env step for all its fleets) or
            ``"pettingzoo"``.
        policies: ``"shared"`` (one module for every agent) or ``"per_agent"``.
        num_env_runners: remote sampling actors (0: sample in the driver).
        num_envs_per_env_runner: envs each runner steps (RLlib's sync vectorisation).
        seed: RLlib's seed (runner k, sub-env j resets with seed + k + j, which a remote
            runner's env mixes with k so that no two envs fly the same fleets); None: a fresh
            random seed, drawn here (RLlib's own None would leave every env of every runner
            on the streams of its env checker's ``reset(seed=42)``: the same fleets).
        train_batch_size: agent steps per iteration (RLlib counts env steps: this is
            divided by the agents of one env step, E·n or n); minibatch_size (agent steps,
            converted alike), num_epochs, lr, gamma: PPO's. hidden: the MLP's layer widths.
        num_cpus_per_env_runner, num_cpus_for_main_process: Ray resource requests (lower
            them to fit several runners on a small local Ray).

    Every argument is checked before the config is built, the env config as the envs check
    it (types, counts, unknown override keys, the scenario and its values): a bad one raises
    the uav_env error naming it (counts must be ints: 2.5 fleets is refused, not truncated).
    """
    from ray.rllib.algorithms.ppo import PPOConfig
    from ray.rllib.core.rl_module.default_model_config import DefaultModelConfig
    from ray.rllib.core.rl_module.multi_rl_module import MultiRLModuleSpec
    from ray.rllib.core.rl_module.rl_module import RLModuleSpec

    if not isinstance(backend, str) or backend not in BACKENDS:
        raise ConfigError(f"backend = {backend!r}; expected one of {', '.join(BACKENDS)}")
    policy_mapping_fn(policies)
    env_config: dict[str, Any] = {"scenario": scenario, "n_agents": n_agents, **overrides}
    num_fleets = check_count(num_fleets, "num_fleets", 1, 1 << 20)
    if backend == "fleet":
        env_config["num_fleets"] = num_fleets
    # The env's own check (types, counts, unknown keys), then the scenario's values, before
    # anything is built: a bad scenario or override would otherwise fail in every runner.
    env = _env_settings(env_config, "ppo_config", one_fleet=backend == "pettingzoo")
    resolved_config(env.scenario, env.n_agents, **env.overrides)
    n_agents = env.n_agents
    mids = module_ids(policies, n_agents)
    creator = FleetMultiAgentEnv if backend == "fleet" else PettingZooFleetEnv
    train_batch_size = check_count(train_batch_size, "train_batch_size", 1)
    minibatch_size = check_count(minibatch_size, "minibatch_size", 1)
    if minibatch_size > train_batch_size:
        raise ConfigError(
            f"minibatch_size = {minibatch_size} must be <= train_batch_size = {train_batch_size}"
        )
    check_count(num_epochs, "num_epochs", 1)
    check_count(num_env_runners, "num_env_runners", 0)
    check_count(num_envs_per_env_runner, "num_envs_per_env_runner", 1)
    if check_seed(seed) is None:
        # RLlib checks each env it builds with reset(seed=42) and then resets it with the
        # runner's seed, or with None (streams continued) when there is none: every env of
        # every runner would start from seed 42's streams. Below 2**31: RLlib adds the runner
        # index (and 1e6 for evaluation) and seeds numpy's legacy generator (< 2**32) with it.
        seed = secrets.randbelow(2**31)
    _check_number(lr, "lr", lo=0.0, open_lo=True)
    _check_number(gamma, "gamma", lo=0.0, hi=1.0)
    _check_number(num_cpus_per_env_runner, "num_cpus_per_env_runner", lo=0.0)
    _check_number(num_cpus_for_main_process, "num_cpus_for_main_process", lo=0.0)
    if not (isinstance(rollout_fragment_length, str) and rollout_fragment_length == "auto"):
        if isinstance(rollout_fragment_length, str):
            raise ConfigError(
                f"rollout_fragment_length = {rollout_fragment_length!r}; expected 'auto' or an "
                "int >= 1"
            )
        check_count(rollout_fragment_length, "rollout_fragment_length", 1)
    if isinstance(hidden, (str, bytes)) or not isinstance(hidden, (tuple, list)):
        raise InputTypeError(
            f"hidden must be a tuple of layer widths, got {hidden!r} ({type(hidden).__name__})"
        )
    hidden = tuple(check_count(h, f"hidden[{k}]", 1) for k, h in enumerate(hidden))
    per_env_step = n_agents * (num_fleets if backend == "fleet" else 1)
    env_steps = max(1, -(-train_batch_size // per_env_step))
    mb_env_steps = max(1, min(env_steps, -(-minibatch_size // per_env_step)))
    model = DefaultModelConfig(fcnet_hiddens=list(hidden), fcnet_activation="tanh")
    return (
        PPOConfig()
        .environment(creator, env_config=env_config)
        .env_runners(
            num_env_runners=num_env_runners,
            num_envs_per_env_runner=num_envs_per_env_runner,
            num_cpus_per_env_runner=num_cpus_per_env_runner,
            rollout_fragment_length=rollout_fragment_length,
        )
        .resources(num_cpus_for_main_process=num_cpus_for_main_process)
        .learners(num_learners=0)
        .multi_agent(policies=set(mids), policy_mapping_fn=policy_mapping_fn(policies))
        .rl_module(
            rl_module_spec=MultiRLModuleSpec(
                rl_module_specs={m: RLModuleSpec(model_config=model) for m in mids}
            )
        )
        .training(
            train_batch_size_per_learner=env_steps,
            minibatch_size=mb_env_steps,
            num_epochs=num_epochs,
            lr=lr,
            gamma=gamma,
        )
        .callbacks(UavCallbacks)
        .debugging(seed=seed)
    )


def _check_number(
    value: Any,
    name: str,
    lo: float | None = None,
    hi: float | None = None,
    open_lo: bool = False,
) -> float:
    """`value` as a finite float in its range, or the uav_env error naming it."""
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, float, np.number)):
        raise InputTypeError(f"{name} must be a number, got {value!r} ({type(value).__name__})")
    v = float(value)
    low_ok = lo is None or (v > lo if open_lo else v >= lo)
    if not (math.isfinite(v) and low_ok and (hi is None or v <= hi)):
        lo_s = "" if lo is None else f"{'>' if open_lo else '>='} {lo:g}"
        hi_s = "" if hi is None else f"<= {hi:g}"
        bound = " and ".join(x for x in (lo_s, hi_s) if x)
        raise ConfigError(f"{name} = {v!r} must be a finite number {bound}".rstrip())
    return v


# --- checkpoints as batch policies ---------------------------------------------------------


def save_checkpoint(algo: Any, path: str | Path, **metadata: Any) -> Path:
    """``algo.save_to_path(path)`` plus :data:`METADATA_FILE` (the env config, policy mode
    and `metadata`), which :func:`load_policy` reads. Returns the checkpoint directory."""
    path = Path(path).resolve()
    algo.save_to_path(str(path))
    cfg = algo.config
    env_config = dict(cfg.env_config)
    meta = {
        "env_config": env_config,
        "backend": "fleet" if cfg.env is FleetMultiAgentEnv else "pettingzoo",
        "modules": sorted(cfg.policies),
        **metadata,
    }
    (path / METADATA_FILE).write_text(json.dumps(meta, indent=1, default=str) + "\n")
    return path


def is_checkpoint(path: str | Path) -> bool:
    """Whether `path` is an RLlib algorithm checkpoint directory (with its RL modules)."""
    return (Path(path) / "learner_group" / "learner" / "rl_module").is_dir()


class RLlibPolicy:
    """RLlib RL modules acting on batches of raw observations (..., n, O) → (..., n, A).

    With one module ``"shared"`` every agent uses it; with modules ``uav_{i}`` member i of
    each fleet uses its own. Actions are the deterministic ones (the Gaussian's mean) or
    samples (``deterministic=False``), clipped to [-1, 1].
    """

    def __init__(
        self, modules: Mapping[str, Any], name: str = "rllib", deterministic: bool = True
    ) -> None:
        if not modules:
            raise ConfigError("an RLlibPolicy needs at least one RL module")
        self.modules = dict(modules)
        self.name = name
        self.deterministic = deterministic
        self.shared = SHARED_POLICY in self.modules
        m = next(iter(self.modules.values()))
        self.observation_dim = int(m.observation_space.shape[0])
        self.action_dim = int(m.action_space.shape[0])

    def _act(self, module: Any, x: NDArray[np.float32]) -> NDArray[np.float32]:
        import torch
        from ray.rllib.core.columns import Columns

        with torch.no_grad():
            out = module.forward_inference({Columns.OBS: torch.from_numpy(x)})
            dist_in = out[Columns.ACTION_DIST_INPUTS]
            if self.deterministic:
                act = dist_in[..., : self.action_dim]
            else:
                cls = module.get_inference_action_dist_cls()
                act = cls.from_logits(dist_in).sample()
        act = act.numpy().astype(np.float32)
        if not np.isfinite(act).all():
            # Observations were checked: only the module itself (e.g. weights gone NaN in
            # training) can get here. Raise rather than hand NaN actions on (np.clip keeps
            # NaN), as SB3Policy does.
            row = int(np.flatnonzero(~np.isfinite(act).reshape(len(act), -1).all(axis=1))[0])
            raise NonFiniteError(
                f"the RL module {type(module).__name__} returned NaN or inf actions for finite "
                f"observations (first in flat row {row}); check its weights"
            )
        return np.clip(act, -1.0, 1.0)

    def __call__(self, obs: ArrayLike) -> NDArray[np.float32]:
        """Actions (..., n, A) in [-1, 1] for raw observations (..., n, O).

        Raises :class:`~uav_env.NonFiniteError` for NaN, inf or values beyond
        ±:data:`uav_env.learn.policies.OBS_LIMIT` (naming the row), and for non-finite
        actions of the module itself."""
        x = as_float32(obs, "observations")
        if x.ndim < 2 or x.shape[-1] != self.observation_dim:
            raise ShapeError(
                f"observations have shape {x.shape}, expected (..., n, {self.observation_dim})"
            )
        check_observations(x)
        lead = x.shape[:-1]
        if self.shared:
            flat = x.reshape(-1, self.observation_dim)
            return self._act(self.modules[SHARED_POLICY], flat).reshape(*lead, self.action_dim)
        n = x.shape[-2]
        missing = [i for i in range(n) if f"uav_{i}" not in self.modules]
        if missing:
            raise ConfigError(
                f"no module for member(s) {missing} of {n}; modules: {sorted(self.modules)}"
            )
        out = np.zeros((*lead, self.action_dim), np.float32)
        for i in range(n):
            xi = np.ascontiguousarray(x[..., i, :]).reshape(-1, self.observation_dim)
            out[..., i, :] = self._act(self.modules[f"uav_{i}"], xi).reshape(
                *lead[:-1], self.action_dim
            )
        return out

    def __repr__(self) -> str:
        return f"RLlibPolicy(modules={sorted(self.modules)}, name={self.name!r})"


def load_policy(
    checkpoint: str | Path, name: str = "rllib", deterministic: bool = True
) -> RLlibPolicy:
    """The RL modules of an RLlib PPO checkpoint (``algo.save_to_path``) as a batch policy,
    without starting Ray or building the algorithm."""
    from ray.rllib.core.rl_module.multi_rl_module import MultiRLModule

    path = Path(checkpoint).resolve()
    if not is_checkpoint(path):
        raise ConfigError(
            f"{path} is not an RLlib algorithm checkpoint (no learner_group/learner/rl_module)"
        )
    multi = MultiRLModule.from_checkpoint(str(path / "learner_group" / "learner" / "rl_module"))
    modules = {mid: multi[mid] for mid in multi.keys()}
    for m in modules.values():
        m.eval()
    return RLlibPolicy(modules, name=name, deterministic=deterministic)
