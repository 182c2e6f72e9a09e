"""Stable-Baselines3 API: E fleets × n agents as one ``VecEnv`` with a slot per agent.

Parameter sharing without SuperSuit: slot k is agent ``k % n`` of fleet ``k // n``; every
slot sees its agent's local observation (O,) float32 (SI units) and acts with (A,) float32
in [-1, 1]. Importing this module imports stable-baselines3 (and torch).
"""

from __future__ import annotations

import warnings
from collections.abc import Iterable, Sequence
from typing import Any, NoReturn

import numpy as np
from gymnasium import spaces
from numpy.typing import ArrayLike, NDArray
from stable_baselines3.common.vec_env.base_vec_env import VecEnv, VecEnvIndices, tile_images

from uav_env.batch import (
    FleetBatch,
    PicklesMidEpisode,
    _new_seed,
    as_float32,
    check_config_keywords,
    check_count,
    check_seed,
)
from uav_env.errors import (
    ConfigError,
    InputTypeError,
    NonFiniteError,
    ShapeError,
    StateError,
)
from uav_env.render import FleetRenderMixin, check_render_mode, render_fps

__all__ = ["MixedVecEnv", "ReadOnlyInfo", "UavSB3VecEnv", "UavVecEnv", "mixed_vec_env", "vec_env"]


def slot_indices(indices: VecEnvIndices, num_envs: int) -> list[int]:
    """SB3's ``indices`` argument (None, an int or ints) as a list of slots, each checked to
    be in [0, num_envs)."""
    if indices is None:
        return list(range(num_envs))
    items = [indices] if isinstance(indices, (int, np.integer)) else indices
    if isinstance(items, (str, bytes)) or not isinstance(items, Iterable):
        raise InputTypeError(f"indices must be None, an int or ints, got {type(indices).__name__}")
    out = []
    for i in items:
        if isinstance(i, (bool, np.bool_)) or not isinstance(i, (int, np.integer)):
            raise InputTypeError(f"indices must be ints, got {i!r}")
        if not 0 <= int(i) < num_envs:
            raise ShapeError(f"slot index {int(i)} is out of range [0, {num_envs})")
        out.append(int(i))
    return out


def check_slot_actions(
    actions: ArrayLike, num_slots: int, action_dim: int, slots: str
) -> NDArray[np.float32]:
    """`actions` as a float32 (num_slots, action_dim) array, or the uav_env error naming what
    was wrong: not numeric (InputTypeError), another shape (ShapeError; `slots` says what the
    rows are), NaN or inf (NonFiniteError, with the first bad slot and column)."""
    a = as_float32(actions, "actions")
    if a.shape != (num_slots, action_dim):
        raise ShapeError(
            f"actions have shape {a.shape}, expected ({num_slots}, {action_dim}) ({slots})"
        )
    if not np.isfinite(a).all():
        bad = int(np.flatnonzero(~np.isfinite(a.ravel()))[0])
        row, col = divmod(bad, action_dim)
        raise NonFiniteError(
            f"actions hold NaN or inf (first at flat index {bad}: slot {row}, column {col}); "
            "expected finite values"
        )
    return a


class ReadOnlyInfo(dict):
    """The info of a slot whose step ended nothing: one shared, read-only dict per value of
    ``"active"``. Building thousands of fresh dicts a step (and the garbage collection they
    trigger) cost a third of a large batch step; SB3 only ever writes to the infos of done
    slots, which are fresh dicts. Copy it (``dict(info)``) to add keys."""

    __slots__ = ()

    def _readonly(self, *args: Any, **kwargs: Any) -> NoReturn:
        raise TypeError(
            "this info is shared between slots and read-only; copy it first (dict(info))"
        )

    __setitem__ = __delitem__ = update = pop = popitem = setdefault = clear = _readonly
    # Assigned rather than defined: a def would have to repeat the overloads of dict.__or__.
    __ior__ = _readonly

    def __reduce__(self) -> tuple:
        return (dict, (dict(self),))


# Index by the slot's active flag (False → 0, True → 1).
_SHARED_INFOS = np.array([ReadOnlyInfo(active=False), ReadOnlyInfo(active=True)], dtype=object)


class UavSB3VecEnv(PicklesMidEpisode, FleetRenderMixin, VecEnv):
    """E fleets of n drones as an SB3 ``VecEnv`` of E·n slots (one per agent).

    Args:
        num_fleets: number of fleets E.
        scenario: one of :data:`uav_env.SCENARIOS`.
        n_agents: drones per fleet n.
        seed: seed of every random stream (None: fresh); ``seed(s)`` takes effect at the
            next ``reset()``, which restarts the streams of fleet e from (s, e).
        num_threads: worker threads of the batch (None: one per core).
        render_mode: None, ``"rgb_array"`` or ``"human"``.
        **config: scenario overrides, see :func:`uav_env.resolved_config`.

    Episodes follow SB3's contract: the step that ends a slot's episode returns ``done=True``,
    the next episode's first observation, and ``info["terminal_observation"]`` with
    ``info["TimeLimit.truncated"]`` (true only when the time limit cut the episode short).

    **Slots whose agent is done mid-episode.** When agent i of fleet e fails, crashes or lands
    while the rest of its fleet flies on, its slot reports ``done=True`` once (with its
    ``terminal_observation`` and ``TimeLimit.truncated=False``). From then until the fleet's
    episode ends the slot is *inactive*: it sees its terminal observation frozen, gets
    reward 0 and ``done=False``, its actions are ignored, and its info is
    ``{"active": False}``. When the fleet's episode ends (time limit, or every agent done) the
    fleet resets at once (same-step autoreset): every slot still active gets ``done=True``
    with its terminal observation, and inactive slots simply start the new episode (no second
    ``done``). So an inactive stretch adds zero-reward steps to the next episode's length as
    counted by ``VecMonitor`` (returns are exact); drop transitions with
    ``info["active"] == False`` when you need exact per-agent episodes.

    Every info has ``"active"`` (whether the agent acted in this transition). Infos of slots
    that are not done are shared read-only dicts (:class:`ReadOnlyInfo`; building thousands of
    fresh dicts per step cost a third of a step), so copy one before adding keys; done slots
    get fresh, writable dicts, as SB3's wrappers expect. Infos at a
    fleet reset describe the new episode. ``get_attr``, ``set_attr`` and ``env_method``
    act on this object, which every slot shares: they return one (identical) entry per
    requested index, and ``env_method`` calls the method once. ``set_options`` is accepted and
    ignored. ``get_images`` draws each fleet once and gives each slot its fleet's frame.
    """

    def __init__(
        self,
        num_fleets: int = 1,
        scenario: str = "fixed_target",
        n_agents: int = 3,
        seed: int | None = None,
        num_threads: int | None = None,
        render_mode: str | None = None,
        **config: Any,
    ) -> None:
        check_config_keywords(config, type(self).__name__)
        self.render_mode = check_render_mode(render_mode)
        self._batch = FleetBatch(
            num_fleets,
            scenario,
            n_agents,
            seed=seed,
            num_threads=num_threads,
            autoreset="same_step",
            **config,
        )
        b = self._batch
        self._init_kwargs: dict[str, Any] = {
            "num_fleets": num_fleets,
            "scenario": scenario,
            "n_agents": n_agents,
            "seed": b.seed,
            "num_threads": num_threads,
            "render_mode": render_mode,
            **config,
        }
        self.num_fleets = b.num_fleets
        self.n_agents = b.n_agents
        obs_space = spaces.Box(-np.inf, np.inf, (b.obs_dim,), np.float32)
        act_space = spaces.Box(-1.0, 1.0, (b.action_dim,), np.float32)
        super().__init__(b.num_fleets * b.n_agents, obs_space, act_space)
        self.metadata = {
            **self.metadata,
            "render_fps": render_fps(b.config["sim"]["plan_dt"]),
        }
        self._seeds[0] = b.seed
        n_slots = self.num_envs
        self._active = np.ones(n_slots, np.bool_)
        self._frozen = np.zeros((n_slots, b.obs_dim), np.float32)
        self._actions: NDArray[np.float32] | None = None
        self._needs_reset = True

    # --- stepping -------------------------------------------------------------------------

    def reset(self) -> NDArray[np.float32]:
        """Reset every fleet (reseeding them if :meth:`seed` was called); obs (E·n, O)."""
        seed = check_seed(self._seeds[0])
        obs = self._batch.reset(seed)
        self._reset_seeds()
        self._reset_options()
        self._active[:] = True
        self._needs_reset = False
        self._actions = None
        self.reset_infos = [{"active": True} for _ in range(self.num_envs)]
        return obs.reshape(self.num_envs, -1).copy()

    def step_async(self, actions: ArrayLike) -> None:
        """Check and store actions (E·n, A) for :meth:`step_wait`."""
        if self._needs_reset:
            raise StateError("reset() was not called; call reset() before step()")
        b = self._batch
        a = check_slot_actions(
            actions,
            self.num_envs,
            b.action_dim,
            f"num_fleets={self.num_fleets} × n_agents={self.n_agents} slots",
        )
        self._take_checked(a)

    def _take_checked(self, a: NDArray[np.float32]) -> None:
        # Actions already checked by step_async here, or by a MixedVecEnv on its whole array.
        self._actions = a.reshape(self.num_fleets, self.n_agents, self._batch.action_dim)

    def step_wait(
        self,
    ) -> tuple[NDArray[np.float32], NDArray[np.float32], NDArray[np.bool_], list[dict[str, Any]]]:
        """Step every fleet once; returns obs (E·n, O), rewards, dones, infos (E·n,)."""
        if self._actions is None:
            raise StateError("step_wait() without step_async(actions); call step(actions)")
        b = self._batch
        obs_b, rew_b, term_b, trunc_b = b._step_buffers(self._actions)
        self._actions = None
        n_slots = self.num_envs
        obs_now = obs_b.reshape(n_slots, -1)
        term = term_b.reshape(n_slots)
        trunc = trunc_b.reshape(n_slots)
        fleet_done = np.repeat(b.done, self.n_agents)
        before = self._active
        died = before & term & ~fleet_done
        ended = before & fleet_done
        dones = died | ended
        phantom = ~before & ~fleet_done

        obs = obs_now.copy()
        self._frozen[died] = obs_now[died]
        obs[phantom] = self._frozen[phantom]
        rewards = rew_b.reshape(n_slots).copy()
        rewards[~before] = 0.0

        infos: list[dict[str, Any]] = _SHARED_INFOS[before.view(np.uint8)].tolist()
        idx = np.flatnonzero(dones)
        if idx.size:
            final = b.final_obs.reshape(n_slots, -1)
            ended_metrics = b.final_infos() if fleet_done.any() else None
            for k, is_end, tl in zip(
                idx.tolist(), fleet_done[idx].tolist(), trunc[idx].tolist(), strict=True
            ):
                src = final if is_end else obs_now
                # A done slot gets its own, writable info (VecMonitor and VecNormalize edit it).
                infos[k] = {
                    "active": True,
                    "terminal_observation": src[k].copy(),
                    "TimeLimit.truncated": bool(tl and is_end),
                }
                if is_end and ended_metrics is not None:
                    e = k // b.n_agents
                    infos[k]["episode_metrics"] = {
                        m: float(ended_metrics[m][e]) for m in ("d_t", "d_i", "d_min")
                    }
        self._active = fleet_done | (before & ~died)
        return obs, rewards, dones, infos

    # --- slot views -----------------------------------------------------------------------

    def _indices(self, indices: VecEnvIndices) -> list[int]:
        return slot_indices(indices, self.num_envs)

    def get_attr(self, attr_name: str, indices: VecEnvIndices = None) -> list[Any]:
        """``getattr(self, attr_name)`` once per requested slot (slots share this object)."""
        value = getattr(self, attr_name)
        return [value] * len(self._indices(indices))

    def set_attr(self, attr_name: str, value: Any, indices: VecEnvIndices = None) -> None:
        """Set an attribute shared by every slot."""
        self._indices(indices)
        setattr(self, attr_name, value)

    def env_method(
        self,
        method_name: str,
        *method_args: Any,
        indices: VecEnvIndices = None,
        **method_kwargs: Any,
    ) -> list[Any]:
        """Call a method of this object once; its result is repeated per requested slot."""
        idx = self._indices(indices)
        result = getattr(self, method_name)(*method_args, **method_kwargs)
        return [result] * len(idx)

    def env_is_wrapped(self, wrapper_class: type, indices: VecEnvIndices = None) -> list[bool]:
        """No slot is a wrapped gymnasium env: False for each requested slot."""
        return [False] * len(self._indices(indices))

    def seed(self, seed: int | None = None) -> Sequence[int | None]:
        """Seed used at the next ``reset()`` (fleet e's streams derive from (seed, e))."""
        if seed is not None:
            check_seed(seed)
        return super().seed(seed)

    # --- experts and rendering ------------------------------------------------------------

    def expert_actions(self, name: str = "pso") -> NDArray[np.float32]:
        """Actions (E·n, A) of the named expert (``"pso"``, ``"apf"``, ``"mpc"``) for now."""
        return self._batch.expert_actions(name).reshape(self.num_envs, -1).copy()

    @property
    def batch(self) -> FleetBatch:
        """The underlying :class:`~uav_env.FleetBatch` (same-step autoreset)."""
        return self._batch

    @property
    def active(self) -> NDArray[np.bool_]:
        """(E·n,): slots whose agent is flying in the current episode (a copy)."""
        return self._active.copy()

    def get_images(self) -> Sequence[NDArray[np.uint8] | None]:
        """One frame per slot (its fleet's; drawn once per fleet) in ``"rgb_array"`` mode."""
        if self.render_mode != "rgb_array":
            warnings.warn(
                f"get_images() needs render_mode='rgb_array', got {self.render_mode!r}",
                stacklevel=2,
            )
            return [None] * self.num_envs
        frames = self._fleet_frames()
        return [frames[k // self.n_agents] for k in range(self.num_envs)]

    def render(self, mode: str | None = None) -> NDArray[np.uint8] | None:
        """Tile of the fleets' frames (``"rgb_array"``) or fleet 0 in a window (``"human"``)."""
        mode = mode or self.render_mode
        if self.render_mode is None or mode not in ("human", "rgb_array"):
            warnings.warn(
                f"render(mode={mode!r}) needs the env built with render_mode='rgb_array' or "
                f"'human', got {self.render_mode!r}",
                stacklevel=2,
            )
            return None
        if self.render_mode == "human":
            self._show(self._fleet_frame(0))
            return None
        big = tile_images(self._fleet_frames())
        if mode == "human":
            self._show(big)
            return None
        return big


#: The 0.1 name of :class:`UavSB3VecEnv`.
UavVecEnv = UavSB3VecEnv


def vec_env(
    num_fleets: int = 1,
    scenario: str = "fixed_target",
    n_agents: int = 3,
    seed: int | None = None,
    num_threads: int | None = None,
    render_mode: str | None = None,
    **config: Any,
) -> UavSB3VecEnv:
    """An SB3 ``VecEnv`` with one slot per (fleet, agent); see :class:`UavSB3VecEnv`."""
    check_config_keywords(config, "vec_env")
    return UavSB3VecEnv(num_fleets, scenario, n_agents, seed, num_threads, render_mode, **config)


def _part_seed(seed: int, k: int) -> int:
    """Seed of part k of a mixture: distinct per part, fixed by (seed, k)."""
    return int(np.random.SeedSequence([seed, k]).generate_state(2, np.uint64)[0] >> np.uint64(1))


class MixedVecEnv(VecEnv):
    """Several :class:`UavSB3VecEnv` side by side as one SB3 ``VecEnv`` (slots concatenated in
    order), to train one shared policy on several scenarios at once.

    The parts must have the same observation and action spaces (same n_agents and neighbour
    slots). Each part keeps its own batch, autoreset and render; ``seed(s)`` reseeds part k
    with a seed derived from (s, k), so the same seed gives the same mixture."""

    def __init__(self, parts: Sequence[UavSB3VecEnv]) -> None:
        if not parts:
            raise ShapeError("MixedVecEnv needs at least one part")
        first = parts[0]
        for p in parts[1:]:
            if (p.observation_space, p.action_space) != (
                first.observation_space,
                first.action_space,
            ):
                raise ShapeError(
                    f"every part needs the same spaces: {p.observation_space}, "
                    f"{p.action_space} vs {first.observation_space}, {first.action_space}"
                )
        self.parts = list(parts)
        self._bounds = np.cumsum([0] + [p.num_envs for p in self.parts])
        super().__init__(int(self._bounds[-1]), first.observation_space, first.action_space)
        self.render_mode = first.render_mode

    def _split(self, x: NDArray[Any]) -> list[NDArray[Any]]:
        return [x[a:b] for a, b in zip(self._bounds[:-1], self._bounds[1:], strict=True)]

    def reset(self) -> NDArray[np.float32]:
        obs = np.concatenate([p.reset() for p in self.parts])
        self.reset_infos = [i for p in self.parts for i in p.reset_infos]
        self._reset_seeds()
        self._reset_options()
        return obs

    def step_async(self, actions: ArrayLike) -> None:
        """Check the actions of every slot of every part, then hand each part its rows.

        Everything a part would refuse (no reset yet, a shape, dtype or NaN/inf) is checked
        here first, on the whole array, so a refused step leaves every part as it was (no
        part keeps pending actions) and the error gives the slot in the whole array."""
        for k, p in enumerate(self.parts):
            if p._needs_reset:
                raise StateError(
                    f"reset() was not called (part {k} never was); call reset() before step()"
                )
        a = check_slot_actions(
            actions, self.num_envs, self.action_space.shape[0], "slots of all parts"
        )
        for p, part in zip(self.parts, self._split(a), strict=True):
            p._take_checked(part)

    def step_wait(
        self,
    ) -> tuple[NDArray[np.float32], NDArray[np.float32], NDArray[np.bool_], list[dict[str, Any]]]:
        out = [p.step_wait() for p in self.parts]
        infos = [i for o in out for i in o[3]]
        return (
            np.concatenate([o[0] for o in out]),
            np.concatenate([o[1] for o in out]),
            np.concatenate([o[2] for o in out]),
            infos,
        )

    def close(self) -> None:
        for p in self.parts:
            p.close()

    def _by_part(self, indices: VecEnvIndices) -> list[tuple[UavSB3VecEnv, list[int]]]:
        out: list[tuple[UavSB3VecEnv, list[int]]] = []
        for i in slot_indices(indices, self.num_envs):
            k = int(np.searchsorted(self._bounds, i, side="right")) - 1
            local = i - int(self._bounds[k])
            if out and out[-1][0] is self.parts[k]:
                out[-1][1].append(local)
            else:
                out.append((self.parts[k], [local]))
        return out

    def get_attr(self, attr_name: str, indices: VecEnvIndices = None) -> list[Any]:
        return [v for p, ix in self._by_part(indices) for v in p.get_attr(attr_name, ix)]

    def set_attr(self, attr_name: str, value: Any, indices: VecEnvIndices = None) -> None:
        for p, ix in self._by_part(indices):
            p.set_attr(attr_name, value, ix)

    def env_method(
        self,
        method_name: str,
        *method_args: Any,
        indices: VecEnvIndices = None,
        **method_kwargs: Any,
    ) -> list[Any]:
        return [
            v
            for p, ix in self._by_part(indices)
            for v in p.env_method(method_name, *method_args, indices=ix, **method_kwargs)
        ]

    def env_is_wrapped(self, wrapper_class: type, indices: VecEnvIndices = None) -> list[bool]:
        return [False] * sum(len(ix) for _, ix in self._by_part(indices))

    def seed(self, seed: int | None = None) -> Sequence[int | None]:
        """Seed part k with a seed derived from (`seed`, k) at the next ``reset()``."""
        if seed is None:
            return [s for p in self.parts for s in p.seed(None)]
        check_seed(seed)
        return [s for k, p in enumerate(self.parts) for s in p.seed(_part_seed(seed, k))]

    def expert_actions(self, name: str = "pso") -> NDArray[np.float32]:
        """Actions of the named expert for every slot of every part."""
        return np.concatenate([p.expert_actions(name) for p in self.parts])

    @property
    def active(self) -> NDArray[np.bool_]:
        """Per slot: whether its agent is still active in the current episode."""
        return np.concatenate([p.active for p in self.parts])

    def get_images(self) -> Sequence[NDArray[np.uint8] | None]:
        return [im for p in self.parts for im in p.get_images()]


def mixed_vec_env(
    scenarios: Sequence[str],
    num_fleets: int,
    n_agents: int = 3,
    seed: int | None = None,
    num_threads: int | None = None,
    **config: Any,
) -> MixedVecEnv:
    """`num_fleets` fleets split as evenly as possible over `scenarios` (the first ones get
    the remainder), as one :class:`MixedVecEnv`; part k is seeded from (seed, k). `config`
    overrides apply to every part."""
    check_config_keywords(config, "mixed_vec_env")
    if isinstance(scenarios, (str, bytes)) or not isinstance(scenarios, Iterable):
        raise InputTypeError(
            f"scenarios must be a list of scenario names, e.g. ['fixed_target', "
            f"'disturbance'], got {scenarios!r} ({type(scenarios).__name__})"
        )
    scenarios = list(scenarios)
    if not scenarios:
        raise ConfigError("mixed_vec_env needs at least one scenario")
    num_fleets = check_count(num_fleets, "num_fleets", 1, 1 << 20)
    if num_fleets < len(scenarios):
        raise ConfigError(
            f"num_fleets = {num_fleets} is fewer than the {len(scenarios)} scenarios; "
            "expected at least one fleet per scenario"
        )
    checked = check_seed(seed)
    base = _new_seed() if checked is None else checked
    q, r = divmod(num_fleets, len(scenarios))
    parts = [
        vec_env(q + (k < r), sc, n_agents, _part_seed(base, k), num_threads, **config)
        for k, sc in enumerate(scenarios)
    ]
    return MixedVecEnv(parts)
