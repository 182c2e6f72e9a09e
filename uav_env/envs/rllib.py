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
from collections.abc import Mapping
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

from uav_env.batch import FleetBatch, as_float32, check_count
from uav_env.envs.pettingzoo import fleet_spaces, parallel_env
from uav_env.errors import ConfigError, InputTypeError, ShapeError, UnknownAgentError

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


def _split_env_config(config: Mapping[str, Any] | None) -> tuple[dict[str, Any], dict[str, Any]]:
    cfg = dict(config or {})
    own = {k: cfg.pop(k) for k in _ENV_KEYS if k in cfg}
    return own, cfg


class FleetMultiAgentEnv(MultiAgentEnv):
    """E fleets of n drones as one RLlib ``MultiAgentEnv``: agent ``f{e}_uav_{i}`` is drone i
    of fleet e, stepped together in one :class:`~uav_env.FleetBatch` call.

    Args (the keys of `config`, RLlib's ``env_config``):
        scenario, n_agents: as for :func:`uav_env.parallel_env`.
        num_fleets: fleets E in this env (default 8).
        seed: seed of every stream (None: fresh); ``reset(seed=s)`` restarts them from s.
        num_threads: batch threads (default 1: one env runner, one core).
        any other key: a scenario override, see :func:`uav_env.resolved_config`.

    Observations, actions and rewards per agent are those of :func:`uav_env.parallel_env`.
    An agent that fails, crashes or lands is terminated on that step and leaves
    :attr:`agents`; at the time limit every live agent is truncated. A fleet whose drones are
    all done idles (no agent of it appears) until the env's episode ends, which is when every
    fleet is done: with the scenarios' fixed episode length, fleets end together unless all
    of a fleet's drones crash. The ending step's infos of a fleet's agents carry its final
    ``d_t``, ``d_i``, ``d_min`` and ``collisions``.
    """

    metadata: dict[str, Any] = {"render_modes": []}  # noqa: RUF012 - gymnasium's convention
    render_mode = None

    def __init__(self, config: Mapping[str, Any] | None = None) -> None:
        super().__init__()
        own, overrides = _split_env_config(config)
        self._batch = FleetBatch(
            check_count(own.get("num_fleets", 8), "num_fleets", 1, 1 << 20),
            own.get("scenario", "fixed_target"),
            check_count(own.get("n_agents", 3), "n_agents", 1, 1024),
            seed=own.get("seed"),
            num_threads=own.get("num_threads", 1),
            autoreset="disabled",
            **overrides,
        )
        b = self._batch
        e, n = b.num_fleets, b.n_agents
        self._e, self._n, self._a_dim, self._o_dim = e, n, b.action_dim, b.obs_dim
        self.possible_agents = [f"f{f}_uav_{i}" for f in range(e) for i in range(n)]
        self._index = {a: k for k, a in enumerate(self.possible_agents)}
        obs_space, act_space = fleet_spaces(b)
        self.observation_spaces = dict.fromkeys(self.possible_agents, obs_space)
        self.action_spaces = dict.fromkeys(self.possible_agents, act_space)
        self.agents = []
        self._live = np.zeros(0, np.int64)  # flat indices (f·n + i) of self.agents
        self._act = np.zeros((e * n, self._a_dim), np.float32)
        self._fleet_done = np.zeros(e, bool)
        self._finished: list[dict[str, float]] = []

    def reset(
        self, *, seed: int | None = None, options: dict | None = None
    ) -> tuple[dict[str, NDArray[np.float32]], dict[str, dict]]:
        obs = self._batch.reset(seed).reshape(-1, self._o_dim).copy()
        self.agents = list(self.possible_agents)
        self._live = np.arange(len(self.agents))
        self._fleet_done[:] = False
        return dict(zip(self.agents, obs, strict=True)), {}

    def step(self, action_dict: Mapping[str, ArrayLike]) -> tuple[dict, dict, dict, dict, dict]:
        ids, live = self.agents, self._live
        if not isinstance(action_dict, Mapping):
            raise InputTypeError(
                f"actions must be a dict {{agent: action}}, got {type(action_dict).__name__}"
            )
        try:
            rows = [action_dict[a] for a in ids]
        except KeyError as err:
            raise UnknownAgentError(f"no action for live agent {err.args[0]!r}") from None
        act = self._act
        act[:] = 0.0
        a = as_float32(rows, "actions")
        if a.shape != (len(ids), self._a_dim):
            raise ShapeError(f"actions have shape {a.shape}, expected ({len(ids)}, {self._a_dim})")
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

    def _fleet_infos(self, ids: list[str], live: NDArray, done: NDArray[np.bool_]) -> dict:
        m = self._batch.metrics
        infos = {}
        for f in np.flatnonzero(done).tolist():
            rec = {
                "d_t": float(m[f, 0]),
                "d_i": float(m[f, 1]),
                "d_min": float(m[f, 2]),
                "collisions": float(m[f, 3]),
            }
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
    ``n_agents``, ``seed`` and scenario overrides (``num_fleets`` must be 1 or absent)."""

    def __init__(self, config: Mapping[str, Any] | None = None) -> None:
        own, overrides = _split_env_config(config)
        if int(own.get("num_fleets", 1)) != 1:
            raise ConfigError(
                f"num_fleets = {own['num_fleets']}: the PettingZoo backend holds one fleet per "
                "env; use num_envs_per_env_runner for more, or backend='fleet'"
            )
        super().__init__(
            parallel_env(
                own.get("scenario", "fixed_target"),
                int(own.get("n_agents", 3)),
                seed=own.get("seed"),
                **overrides,
            )
        )
        self.observation_spaces = dict(self.observation_space)
        self.action_spaces = dict(self.action_space)

    def step(self, action_dict: Mapping[str, Any]) -> tuple[dict, dict, dict, dict, dict]:
        obs, rew, term, trunc, infos = self.par_env.step(action_dict)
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


def policy_mapping_fn(policies: str = "shared"):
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
    agent of the env), and each finished fleet's final D_T, D_I, d_min and collisions as
    ``fleet_d_t``, ``fleet_d_i``, ``fleet_d_min``, ``fleet_collisions``."""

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
        seed: RLlib's seed (runner k, sub-env j resets with seed + k + j); None: random.
        train_batch_size: agent steps per iteration (RLlib counts env steps: this is
            divided by the agents of one env step, E·n or n); minibatch_size (agent steps,
            converted alike), num_epochs, lr, gamma: PPO's. hidden: the MLP's layer widths.
        num_cpus_per_env_runner, num_cpus_for_main_process: Ray resource requests (lower
            them to fit several runners on a small local Ray).
    """
    from ray.rllib.algorithms.ppo import PPOConfig
    from ray.rllib.core.rl_module.default_model_config import DefaultModelConfig
    from ray.rllib.core.rl_module.multi_rl_module import MultiRLModuleSpec
    from ray.rllib.core.rl_module.rl_module import RLModuleSpec

    if backend not in BACKENDS:
        raise ConfigError(f"backend = {backend!r}; expected one of {', '.join(BACKENDS)}")
    env_config: dict[str, Any] = {"scenario": scenario, "n_agents": n_agents, **overrides}
    if backend == "fleet":
        env_config["num_fleets"] = num_fleets
    creator = FleetMultiAgentEnv if backend == "fleet" else PettingZooFleetEnv
    mids = module_ids(policies, n_agents)
    per_env_step = n_agents * (num_fleets if backend == "fleet" else 1)
    env_steps = max(1, -(-int(train_batch_size) // per_env_step))
    mb_env_steps = max(1, min(env_steps, -(-int(minibatch_size) // per_env_step)))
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
        return np.clip(act.numpy().astype(np.float32), -1.0, 1.0)

    def __call__(self, obs: ArrayLike) -> NDArray[np.float32]:
        """Actions (..., n, A) in [-1, 1] for raw observations (..., n, O)."""
        x = as_float32(obs, "observations")
        if x.ndim < 2 or x.shape[-1] != self.observation_dim:
            raise ShapeError(
                f"observations have shape {x.shape}, expected (..., n, {self.observation_dim})"
            )
        lead = x.shape[:-1]
        if self.shared:
            flat = x.reshape(-1, self.observation_dim)
            return self._act(self.modules[SHARED_POLICY], flat).reshape(*lead, self.action_dim)
        n = x.shape[-2]
        out = np.zeros((*lead, self.action_dim), np.float32)
        for i in range(n):
            mod = self.modules.get(f"uav_{i}")
            if mod is None:
                raise ConfigError(f"no module for member {i}; modules: {sorted(self.modules)}")
            xi = np.ascontiguousarray(x[..., i, :]).reshape(-1, self.observation_dim)
            out[..., i, :] = self._act(mod, xi).reshape(*lead[:-1], self.action_dim)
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
