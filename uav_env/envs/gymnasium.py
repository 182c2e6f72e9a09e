"""Gymnasium API: a centralised single-agent view of one fleet, and a native VectorEnv.

Both see a fleet as one agent: the observation is the n agents' local observations
concatenated, (n·O,) float32 in SI units (layout of ``rust/observe.rs`` per agent), and the
action is the n agents' actions concatenated, (n·A,) float32 in [-1, 1].

Reward aggregation: the reward is the **sum** of the n agents' rewards (the team return of the
PettingZoo env). Agents that are no longer active contribute 0, except for the one-off crash
penalty on the step an agent crashes. ``terminated`` is true once every agent is terminated
(failed, crashed or landed); ``truncated`` when the episode's time runs out first.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space
from numpy.typing import ArrayLike, NDArray

from uav_env.batch import (
    METRIC_NAMES,
    FleetBatch,
    PicklesMidEpisode,
    as_float32,
    check_config_keywords,
    check_count,
    check_seed,
    resolved_config,
)
from uav_env.errors import ConfigError, InputTypeError, NonFiniteError, ShapeError, StateError
from uav_env.render import RENDER_MODES, FleetRenderMixin, check_render_mode, render_fps

__all__ = ["UavGymEnv", "UavGymVectorEnv", "UavVectorEnv"]


def _flat_actions(actions: ArrayLike, lead: tuple[int, ...], n: int, a: int) -> NDArray[np.float32]:
    """Actions shaped lead + (n·A,) or lead + (n, A) as float32 lead + (n, A); checked."""
    x = as_float32(actions, "actions")
    if x.shape == (*lead, n * a):
        return x.reshape(*lead, n, a)
    if x.shape == (*lead, n, a):
        return x
    raise ShapeError(
        f"actions have shape {x.shape}, expected {(*lead, n * a)} (n_agents={n} × "
        f"action_dim={a}) or {(*lead, n, a)}"
    )


def _check_finite(x: NDArray[np.float32]) -> None:
    if not np.isfinite(x).all():
        bad = int(np.flatnonzero(~np.isfinite(x.ravel()))[0])
        raise NonFiniteError(
            f"actions hold NaN or inf (first at flat index {bad}); expected finite values"
        )


def _infos(b: FleetBatch, rewards: NDArray[np.float32], terminated: NDArray[np.bool_]) -> dict:
    """Per-fleet info arrays (copies), leading axis E."""
    m = b.metrics
    out: dict[str, Any] = {
        "position": b.position.copy(),
        "velocity": b.velocity.copy(),
        "target_position": b.target_position.copy(),
        "cost": b.cost.copy(),
        "alive": b.alive.copy(),
        "status": b.status.copy(),
        "time": b.time.copy(),
        "agent_reward": rewards.copy(),
        "agent_terminated": terminated.copy(),
    }
    for k, name in enumerate(METRIC_NAMES):
        out[name] = m[:, k].copy()
    return out


class UavGymEnv(
    PicklesMidEpisode, FleetRenderMixin, gym.Env[NDArray[np.float32], NDArray[np.float32]]
):
    """One fleet as a centralised Gymnasium env (see the module docstring for the view).

    Args:
        scenario: one of :data:`uav_env.SCENARIOS`.
        n_agents: number of drones n.
        seed: seed of every random stream (None: fresh). The first ``reset()`` starts from
            it (``make(id, seed=s).reset()`` is ``make(id).reset(seed=s)``);
            ``reset(seed=s)`` restarts the streams from `s`, the action space's sampler
            included (``action_space.sample()`` then repeats, as the PettingZoo env's does);
            later ``reset()`` calls continue them.
        render_mode: None, ``"rgb_array"`` or ``"human"`` (a window that ``reset()`` and
            ``step()`` draw, as Gymnasium specifies; the vector env shows env 0).
        **config: scenario overrides, see :func:`uav_env.resolved_config`.

    Info (arrays over agents): ``position`` (n, 3), ``velocity`` (n, 3), ``target_position``
    (3,), ``cost`` (n,), ``alive`` (n,), ``status`` (n,) codes of :data:`uav_env.STATUS`,
    ``agent_reward`` (n,), ``agent_terminated`` (n,); scalars ``time``, ``d_t``, ``d_i``,
    ``d_min``, ``collisions``, ``e_f`` (the formation error E_F, SPEC §10).

    Stepping before ``reset()`` or after the episode ended raises
    :class:`~uav_env.StateError`; a bad action raises the matching error of the exception
    tree and leaves the env unchanged.
    """

    # The class default; each instance sets its own, with its render_fps.
    metadata: dict[str, Any] = {  # noqa: RUF012
        "render_modes": list(RENDER_MODES),
        "render_fps": 10,
    }

    def __init__(
        self,
        scenario: str = "fixed_target",
        n_agents: int = 3,
        seed: int | None = None,
        render_mode: str | None = None,
        **config: Any,
    ) -> None:
        self.render_mode = check_render_mode(render_mode)
        self._batch = b = self._single_fleet(scenario, n_agents, seed, render_mode, config)
        self._next_seed: int | None = b.seed  # the first reset() starts from it
        self.n_agents = b.n_agents
        self.observation_space = spaces.Box(-np.inf, np.inf, (b.n_agents * b.obs_dim,), np.float32)
        self.action_space = spaces.Box(-1.0, 1.0, (b.n_agents * b.action_dim,), np.float32)
        self.metadata = {
            **type(self).metadata,
            "render_fps": render_fps(b.config["sim"]["plan_dt"]),
        }
        self._needs_reset = True

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[NDArray[np.float32], dict[str, Any]]:
        """Start an episode. `seed` restarts every stream; `options` is accepted and ignored."""
        seed = check_seed(seed)
        if options is not None and not isinstance(options, Mapping):
            raise InputTypeError(f"options must be a dict or None, got {type(options).__name__}")
        if seed is None:
            seed = self._next_seed
        self._next_seed = None
        super().reset(seed=seed)
        if seed is not None:
            # Random actions are a stream of the env too: unseeded, replay.record(env,
            # "random", seed=s) and record_episode(env, seed=s) flew another episode each run.
            self.action_space.seed(seed)
        obs = self._batch.reset(seed).reshape(-1).copy()
        self._needs_reset = False
        b = self._batch
        info = self._info(np.zeros(b.n_agents, np.float32), np.zeros(b.n_agents, np.bool_))
        self._render_if_human()
        return obs, info

    def step(
        self, action: ArrayLike
    ) -> tuple[NDArray[np.float32], float, bool, bool, dict[str, Any]]:
        """Advance the fleet by one planning period with all agents' actions (n·A,)."""
        if self._needs_reset:
            raise StateError("the episode is over or reset() was not called; call reset()")
        b = self._batch
        a = _flat_actions(action, (), b.n_agents, b.action_dim)
        _check_finite(a)
        obs, rew, term, trunc = b._step_buffers(a[None])
        terminated = bool(term[0].all())
        truncated = bool(b.done[0]) and not terminated
        if terminated or truncated:
            self._needs_reset = True
        reward = float(rew[0].sum(dtype=np.float64))
        info = self._info(rew[0], term[0])
        self._render_if_human()
        return obs.reshape(-1).copy(), reward, terminated, truncated, info

    def _info(self, rew: NDArray[np.float32], term: NDArray[np.bool_]) -> dict[str, Any]:
        d = _infos(self._batch, rew[None], term[None])
        return {k: (v[0].item() if v.ndim == 1 else v[0]) for k, v in d.items()}

    def state(self) -> NDArray[np.float32]:
        """Centralised state (n·14 + 6,): per drone p, v, q, ω, alive; target p, v."""
        return self._batch.global_state()[0]

    def expert_actions(self, name: str = "pso") -> NDArray[np.float32]:
        """Actions (n·A,) of the named expert (``"pso"``, ``"apf"``, ``"mpc"``) for now."""
        return self._batch.expert_actions(name).reshape(-1).copy()

    @property
    def batch(self) -> FleetBatch:
        """The underlying one-fleet :class:`~uav_env.FleetBatch`."""
        return self._batch


def _autoreset_mode(mode: AutoresetMode | str) -> AutoresetMode:
    if isinstance(mode, AutoresetMode):
        return mode
    if isinstance(mode, str):
        key = mode.replace("-", "_").lower()
        for m in AutoresetMode:
            if key in (m.name.lower(), m.value.lower()):
                return m
    names = ", ".join(f"AutoresetMode.{m.name}" for m in AutoresetMode)
    raise ConfigError(f"autoreset_mode = {mode!r} is not one of {names} (or their names)")


def _with_max_episode_steps(
    scenario: str, n_agents: int, max_episode_steps: int | None, config: dict[str, Any]
) -> dict[str, Any]:
    """`config` with the episode cut to `max_episode_steps` steps where the scenario's
    ``episode_time`` is longer (what Gymnasium's ``TimeLimit`` does to each env of a
    ``"sync"`` vector env), or unchanged."""
    if max_episode_steps is None:
        return config
    k = check_count(max_episode_steps, "max_episode_steps")
    sim = resolved_config(scenario, n_agents, **config)["sim"]
    plan_dt = float(sim["plan_dt"])
    if k * plan_dt >= float(sim["episode_time"]):
        return config  # the scenario's own limit comes first: TimeLimit never lengthens
    if "episode_time" in config or "episode_time" not in (config.get("sim") or {}):
        return {**config, "episode_time": k * plan_dt}
    return {**config, "sim": {**config["sim"], "episode_time": k * plan_dt}}


_CORE_MODE = {
    AutoresetMode.NEXT_STEP: "next_step",
    AutoresetMode.SAME_STEP: "same_step",
    AutoresetMode.DISABLED: "disabled",
}


class UavGymVectorEnv(PicklesMidEpisode, FleetRenderMixin, VectorEnv):
    """E fleets as a native Gymnasium ``VectorEnv`` backed by one :class:`~uav_env.FleetBatch`.

    Each sub-env is the centralised view of :class:`UavGymEnv`; one batch step is one Rust
    call. Built by ``gymnasium.make_vec(id, num_envs=E, vectorization_mode=
    "vector_entry_point")``.

    Args:
        num_envs: number of fleets E.
        scenario, n_agents, seed, render_mode, **config: as for :class:`UavGymEnv`.
        num_threads: worker threads of the batch (None: one per core).
        max_episode_steps: truncate every episode after this many steps (None: the
            scenario's ``episode_time``), as ``gymnasium.make_vec(id, ...,
            max_episode_steps=k)`` passes it; like the ``TimeLimit`` that ``gym.make``
            and the ``"sync"`` mode add, it only shortens episodes.
        autoreset_mode: ``AutoresetMode.NEXT_STEP`` (default; the step after an episode ends
            returns the reset observation with reward 0 and both flags false),
            ``SAME_STEP`` (the ending step returns the reset observation; the last one is in
            ``info["final_obs"]``, an object array, masked by ``info["_final_obs"]``, and its info
            in ``info["final_info"]``, each key with its ``_key`` mask) or
            ``DISABLED`` (reset done envs with ``options={"reset_mask": mask}``).

    Infos are a dict of arrays with leading axis E, each key ``k`` with its mask ``_k``
    (keys as in :class:`UavGymEnv`). In SAME_STEP mode the info arrays of an env that just
    reset describe its new episode (the ending step's per-agent ``agent_reward`` and
    ``agent_terminated`` excepted).

    ``reset(seed=s)`` reseeds every fleet (fleet k's streams derive from (s, k)) and the
    action space's sampler; a list of per-env seeds is not supported. The first full
    ``reset()`` without a seed starts from the constructor's `seed`, as ``reset(seed=seed)``
    would. ``reset(options={"reset_mask": mask})`` resets only the envs where the bool (E,)
    `mask` is true; their random streams continue.
    """

    # The class default; each instance sets its own, with its render_fps.
    metadata: dict[str, Any] = {  # noqa: RUF012
        "render_modes": list(RENDER_MODES),
        "render_fps": 10,
        "autoreset_mode": AutoresetMode.NEXT_STEP,
    }

    def __init__(
        self,
        num_envs: int = 1,
        scenario: str = "fixed_target",
        n_agents: int = 3,
        seed: int | None = None,
        num_threads: int | None = None,
        autoreset_mode: AutoresetMode | str = AutoresetMode.NEXT_STEP,
        render_mode: str | None = None,
        max_episode_steps: int | None = None,
        **config: Any,
    ) -> None:
        check_config_keywords(config, type(self).__name__)
        self.render_mode = check_render_mode(render_mode)
        mode = _autoreset_mode(autoreset_mode)
        self._batch = FleetBatch(
            num_envs,
            scenario,
            n_agents,
            seed=seed,
            num_threads=num_threads,
            autoreset=_CORE_MODE[mode],
            **_with_max_episode_steps(scenario, n_agents, max_episode_steps, config),
        )
        b = self._batch
        self._next_seed: int | None = b.seed  # the first full reset() starts from it
        self._init_kwargs: dict[str, Any] = {
            "num_envs": num_envs,
            "scenario": scenario,
            "n_agents": n_agents,
            "seed": b.seed,
            "num_threads": num_threads,
            "autoreset_mode": mode,
            "render_mode": render_mode,
            "max_episode_steps": max_episode_steps,
            **config,
        }
        self.num_envs = b.num_fleets
        self.n_agents = b.n_agents
        self.autoreset_mode = mode
        self.single_observation_space = spaces.Box(
            -np.inf, np.inf, (b.n_agents * b.obs_dim,), np.float32
        )
        self.single_action_space = spaces.Box(-1.0, 1.0, (b.n_agents * b.action_dim,), np.float32)
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self.metadata = {
            **type(self).metadata,
            "autoreset_mode": mode,
            "render_fps": render_fps(b.config["sim"]["plan_dt"]),
        }
        self._needs_reset = True
        # DISABLED mode: envs whose episode ended and that were not reset yet.
        self._ended = np.zeros(self.num_envs, np.bool_)

    def reset(
        self, *, seed: int | list[int] | None = None, options: dict[str, Any] | None = None
    ) -> tuple[NDArray[np.float32], dict[str, Any]]:
        """Reset every env (or those in ``options["reset_mask"]``); see the class docstring."""
        if isinstance(seed, (list, tuple)):
            raise ConfigError(
                "per-env seed lists are not supported; pass one int seed (fleet k's streams "
                "derive from (seed, k)) or None"
            )
        seed = check_seed(seed)
        if options is not None and not isinstance(options, Mapping):
            raise InputTypeError(f"options must be a dict or None, got {type(options).__name__}")
        opts = dict(options or {})
        mask = opts.pop("reset_mask", None)
        if opts:
            raise ConfigError(f"unknown reset option(s) {sorted(opts)}; expected 'reset_mask'")
        b = self._batch
        if mask is not None:
            if seed is not None:
                raise ConfigError(
                    "reset(seed=..., options={'reset_mask': ...}) is ambiguous: a seed "
                    "restarts every fleet's streams; reset the masked envs without a seed"
                )
            if self._needs_reset:
                raise StateError("call reset() on every env before a partial reset")
            if not isinstance(mask, np.ndarray):
                raise InputTypeError(
                    f"options['reset_mask'] must be a numpy bool array of shape "
                    f"({self.num_envs},), got {type(mask).__name__}"
                )
            obs = b.reset_fleets(mask)
            reset = mask.copy()
        else:
            if seed is None:
                seed = self._next_seed
            self._next_seed = None
            super().reset(seed=seed)
            if seed is not None:  # as the single env: the sampler restarts with the streams
                self.action_space.seed(seed)
            obs = b.reset(seed)
            reset = np.ones(self.num_envs, np.bool_)
            self._needs_reset = False
        self._ended &= ~reset
        n = b.n_agents
        infos = _infos(
            b, np.zeros((self.num_envs, n), np.float32), np.zeros((self.num_envs, n), bool)
        )
        for k in list(infos):
            infos[f"_{k}"] = reset.copy()
        out = obs.reshape(self.num_envs, -1).copy()
        self._render_if_human()
        return out, infos

    def step(
        self, actions: ArrayLike
    ) -> tuple[
        NDArray[np.float32],
        NDArray[np.float64],
        NDArray[np.bool_],
        NDArray[np.bool_],
        dict[str, Any],
    ]:
        """Step every env with actions (E, n·A) (or (E, n, A)) in [-1, 1]."""
        if self._needs_reset:
            raise StateError("reset() was not called; call reset() before step()")
        b = self._batch
        a = _flat_actions(actions, (self.num_envs,), b.n_agents, b.action_dim)
        _check_finite(a)
        if self.autoreset_mode == AutoresetMode.DISABLED and self._ended.any():
            raise StateError(
                f"envs {np.flatnonzero(self._ended).tolist()} ended and autoreset is disabled; "
                "reset them with reset(options={'reset_mask': mask}) before stepping"
            )
        obs, rew, term, _ = b._step_buffers(a)
        done = b.done
        terminated = term.all(axis=1)
        truncated = done & ~terminated
        reward = rew.sum(axis=1, dtype=np.float64)
        infos = _infos(b, rew, term)
        ones = np.ones(self.num_envs, np.bool_)
        for k in list(infos):
            infos[f"_{k}"] = ones.copy()
        if self.autoreset_mode == AutoresetMode.SAME_STEP and done.any():
            idx = np.flatnonzero(done)
            final = np.full(self.num_envs, None, dtype=object)
            fo = b.final_obs.reshape(self.num_envs, -1)
            for e in idx:
                final[e] = fo[e].copy()
            infos["final_obs"] = final
            infos["_final_obs"] = done.copy()
            # The ending step's infos: the reset has overwritten this step's for those envs.
            final_info = b.final_infos()
            # The step's own rewards and terminations stand (only the observation is reset's).
            final_info["agent_reward"] = infos["agent_reward"].copy()
            final_info["agent_terminated"] = infos["agent_terminated"].copy()
            # Each key with its ``_key`` mask, as SyncVectorEnv's final_info: code reading
            # ``final_info[k][final_info["_k"]]`` raised KeyError (the rows of envs that did not
            # end are stale).
            for k in list(final_info):
                final_info[f"_{k}"] = done.copy()
            infos["final_info"] = final_info
            infos["_final_info"] = done.copy()
        elif self.autoreset_mode == AutoresetMode.DISABLED:
            self._ended |= done
        self._render_if_human()
        return (
            obs.reshape(self.num_envs, -1).copy(),
            reward,
            terminated,
            truncated,
            infos,
        )

    def expert_actions(self, name: str = "pso") -> NDArray[np.float32]:
        """Actions (E, n·A) of the named expert for the current observations."""
        return self._batch.expert_actions(name).reshape(self.num_envs, -1).copy()

    @property
    def batch(self) -> FleetBatch:
        """The underlying :class:`~uav_env.FleetBatch`."""
        return self._batch

    # Gymnasium's VectorEnv.render returns a frame per env, not the mixin's single frame.
    def render(self) -> tuple[NDArray[np.uint8], ...] | None:  # type: ignore[override]
        """One frame per env (``"rgb_array"``), or env 0 in a window (``"human"``)."""
        if not self._check_can_render():
            return None
        if self.render_mode == "human":
            self._show(self._fleet_frame(0))
            return None
        return tuple(self._fleet_frames())

    # Gymnasium's close() (it sets ``closed``, then calls close_extras), not the mixin's.
    close = VectorEnv.close

    def close_extras(self, **kwargs: Any) -> None:
        """Close the render window, if any."""
        self._close_window()


#: The 0.1 name of :class:`UavGymVectorEnv`.
UavVectorEnv = UavGymVectorEnv
