"""TorchRL API: E fleets × n drones as one batched ``torchrl.envs.EnvBase``, and the experts as
TensorDict policies.

:class:`FleetEnv` steps one :class:`~uav_env.FleetBatch` (one Rust call per batch step) with
``batch_size=[E]`` and one agent group, ``"uav"``, holding the n drones (TorchRL's multi-agent
layout, as in its VMAS env)::

    from uav_env.torchrl import FleetEnv, ExpertPolicy
    env = FleetEnv(64, scenario="member_failure", n_agents=5, seed=0)
    data = env.rollout(300, policy=ExpertPolicy(env, "pso"), break_when_any_done=False)
    data["next", "metrics", "d_t"]        # (64, 300, 1): the paper's D_T per fleet and step

Keys of a step (shapes with E fleets, n drones, O observation values, A action values):

====================================  ===========  =========================================
key                                   shape        meaning
====================================  ===========  =========================================
``("uav", "observation")``            (E, n, O)    float32, SI units (``rust/observe.rs``)
``("uav", "action")``                 (E, n, A)    float32 in [-1, 1] (input)
``("uav", "reward")``                 (E, n, 1)    float32, the agent's reward
``("uav", "done" | "terminated" |     (E, n, 1)    bool, per agent: a failed, crashed or
"truncated")``                                     landed drone is terminated (and stays so)
``("uav", "mask")``                   (E, n)       bool, the drone is active (flying)
``"done" | "terminated" |             (E, 1)       bool, per fleet: terminated once every
"truncated"``                                      drone is, truncated at the time limit
``("metrics", "d_t" | "d_i" |         (E, 1)       float64: D_T, D_I, d_min (m; NaN where
"d_min" | "collisions" | "e_f")``                  undefined), collisions (SPEC §7) and the
                                                   formation error E_F (m, SPEC §10)
``("uav", "info", ...)``              (E, n, ...)  with ``info=True``: ``position``,
                                                   ``velocity`` (float64), ``status``
                                                   (uint8, :data:`uav_env.STATUS_NAMES`),
                                                   ``cost`` (float64)
``"state"``                           (E, S)       with ``state=True``: the centralised state
====================================  ===========  =========================================

Fleets reset as TorchRL asks: a ``"_reset"`` mask (E, 1) resets those fleets only (their
streams continue); a reset without one restarts every fleet. Dead drones of a fleet that flies
on are not reset (they keep ``done`` until their fleet resets), so only the fleet-level
``"done"`` drives TorchRL's autoreset.

Importing this module imports torch, tensordict and torchrl (the ``[torchrl]`` extra).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

try:
    import torch
    from tensordict import TensorDict, TensorDictBase
    from tensordict.nn import TensorDictModuleBase
    from torchrl.data import Bounded, Categorical, Composite, Unbounded
    from torchrl.envs import EnvBase
    from torchrl.envs.transforms import Transform
except ImportError as e:  # pragma: no cover - depends on the install
    raise ImportError(
        "uav_env.torchrl needs TorchRL: pip install 'uav_env[torchrl]' "
        "(or pip install -e '.[torchrl]' from a checkout)"
    ) from e

from uav_env.batch import METRIC_NAMES, FleetBatch, check_config_keywords, check_seed
from uav_env.errors import InputTypeError, ShapeError, StateError
from uav_env.experts import Expert, make_expert

__all__ = [
    "FORMATION_FEATURES",
    "GROUP",
    "METRICS",
    "ExpertPolicy",
    "FleetEnv",
    "FormationObservation",
    "formation_features",
]

#: Name of the agent group (TorchRL's ``group_map``): every drone of a fleet.
GROUP = "uav"
#: Keys under ``"metrics"``, in the column order of :attr:`FleetBatch.metrics`.
METRICS: tuple[str, ...] = METRIC_NAMES


def _bool_spec(shape: tuple[int, ...], device: torch.device) -> Categorical:
    return Categorical(n=2, shape=torch.Size(shape), dtype=torch.bool, device=device)


class FleetEnv(EnvBase):
    """E fleets of n quadrotors as one TorchRL env with ``batch_size=[E]`` (see the module
    docstring for the keys).

    Args:
        num_fleets: number of fleets E.
        scenario: one of :data:`uav_env.SCENARIOS`.
        n_agents: drones per fleet n.
        device: where the tensordicts live (the simulation runs on the CPU; arrays cross to
            the device once per step).
        seed: seed of every random stream (None: fresh). The first reset restarts every
            fleet's streams from it; :meth:`set_seed` sets the seed of the next full reset.
        num_threads: worker threads of the batch (None: one per core).
        info: also return per-agent ``("uav", "info", ...)`` entries.
        state: also return the centralised ``"state"`` (per drone p, v, q, ω, alive; target
            p, v), e.g. for a centralised critic.
        **config: scenario overrides, see :func:`uav_env.resolved_config`.

    Each step copies the batch's output buffers once into fresh tensors (the batch reuses its
    buffers, and rollouts keep every step); actions are read without a copy when they are a
    float32 CPU tensor. Stepping a fleet whose episode ended before it was reset raises
    :class:`~uav_env.StateError` (TorchRL's rollouts and collectors reset it first).
    """

    batch_locked = True

    def __init__(
        self,
        num_fleets: int = 1,
        scenario: str = "fixed_target",
        n_agents: int = 3,
        *,
        device: str | torch.device = "cpu",
        seed: int | None = None,
        num_threads: int | None = None,
        info: bool = False,
        state: bool = False,
        **config: Any,
    ) -> None:
        check_config_keywords(config, type(self).__name__)
        batch = FleetBatch(
            num_fleets,
            scenario,
            n_agents,
            seed=seed,
            num_threads=num_threads,
            autoreset="disabled",
            **config,
        )
        super().__init__(device=device, batch_size=torch.Size([batch.num_fleets]))
        self._batch = batch
        self._info = bool(info)
        self._state = bool(state)
        self._n = batch.n_agents
        self._init_kwargs: dict[str, Any] = {
            "num_fleets": batch.num_fleets,
            "scenario": scenario,
            "n_agents": batch.n_agents,
            "seed": batch.seed,
            "num_threads": num_threads,
            "info": self._info,
            "state": self._state,
            **config,
        }
        #: Agent names per group, as TorchRL's multi-agent envs expose them.
        self.group_map: dict[str, list[str]] = {GROUP: [f"uav_{i}" for i in range(self._n)]}
        self._next_seed: int | None = batch.seed
        self._needs_reset = True
        # Fleets whose episode ended and that were not reset since.
        self._ended = np.zeros(batch.num_fleets, np.bool_)
        self._make_specs()

    # --- specs ----------------------------------------------------------------------------

    def _make_specs(self) -> None:
        b, dev = self._batch, self.device
        e, n = b.num_fleets, b.n_agents
        group_obs: dict[str, Any] = {
            "observation": Unbounded((e, n, b.obs_dim), dtype=torch.float32, device=dev),
            "mask": _bool_spec((e, n), dev),
        }
        if self._info:
            group_obs["info"] = Composite(
                position=Unbounded((e, n, 3), dtype=torch.float64, device=dev),
                velocity=Unbounded((e, n, 3), dtype=torch.float64, device=dev),
                status=Bounded(0, 3, (e, n), dtype=torch.uint8, device=dev),
                cost=Unbounded((e, n), dtype=torch.float64, device=dev),
                shape=(e, n),
                device=dev,
            )
        obs: dict[str, Any] = {
            GROUP: Composite(group_obs, shape=(e, n), device=dev),
            "metrics": Composite(
                {m: Unbounded((e, 1), dtype=torch.float64, device=dev) for m in METRICS},
                shape=(e,),
                device=dev,
            ),
        }
        if self._state:
            obs["state"] = Unbounded((e, b.state_dim), dtype=torch.float32, device=dev)
        self.full_observation_spec = Composite(obs, shape=(e,), device=dev)
        self.full_action_spec = Composite(
            {
                GROUP: Composite(
                    action=Bounded(
                        -1.0, 1.0, (e, n, b.action_dim), dtype=torch.float32, device=dev
                    ),
                    shape=(e, n),
                    device=dev,
                )
            },
            shape=(e,),
            device=dev,
        )
        self.full_reward_spec = Composite(
            {
                GROUP: Composite(
                    reward=Unbounded((e, n, 1), dtype=torch.float32, device=dev),
                    shape=(e, n),
                    device=dev,
                )
            },
            shape=(e,),
            device=dev,
        )
        flags = ("done", "terminated", "truncated")
        self.full_done_spec = Composite(
            {
                **{k: _bool_spec((e, 1), dev) for k in flags},
                GROUP: Composite(
                    {k: _bool_spec((e, n, 1), dev) for k in flags}, shape=(e, n), device=dev
                ),
            },
            shape=(e,),
            device=dev,
        )

    # --- stepping -------------------------------------------------------------------------

    def _set_seed(self, seed: int | None) -> None:
        # Applied by the next full reset, which restarts every fleet's streams from it.
        if seed is not None:
            self._next_seed = check_seed(seed)

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs: Any) -> TensorDictBase:
        b = self._batch
        mask = None if tensordict is None else tensordict.get("_reset", None)
        if mask is not None:
            mask = mask.reshape(b.num_fleets).cpu().numpy()
        if self._needs_reset or mask is None or mask.all():
            b.reset(self._next_seed)
            self._next_seed = None
            self._needs_reset = False
            self._ended[:] = False
        elif mask.any():
            b.reset_fleets(mask)
            self._ended &= ~mask
        # Non-reset fleets' rows are discarded by TorchRL (it keeps their current values).
        no = np.zeros((b.num_fleets, b.n_agents), np.bool_)
        return self._output(None, no, no, np.zeros(b.num_fleets, np.bool_))

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        if self._needs_reset:
            raise StateError("reset() was not called; call reset() before step()")
        if self._ended.any():
            raise StateError(
                f"fleets {np.flatnonzero(self._ended).tolist()} ended and were not reset; reset "
                "them (a '_reset' mask) before stepping, as TorchRL's rollouts and collectors do"
            )
        action = tensordict.get((GROUP, "action"), None)
        if action is None:
            raise InputTypeError(f"the tensordict has no {(GROUP, 'action')!r} entry")
        if not isinstance(action, torch.Tensor):
            raise InputTypeError(
                f"{(GROUP, 'action')!r} must be a tensor, got {type(action).__name__}"
            )
        b = self._batch
        expected = (b.num_fleets, b.n_agents, b.action_dim)
        if tuple(action.shape) != expected:
            raise ShapeError(f"actions have shape {tuple(action.shape)}, expected {expected}")
        _, rew, term, trunc = b._step_buffers(action.detach().cpu().numpy())
        done = b._core.done
        self._ended |= done
        return self._output(rew, term, trunc, done)

    def _output(
        self,
        reward: np.ndarray | None,
        terminated: np.ndarray,
        truncated: np.ndarray,
        fleet_done: np.ndarray,
    ) -> TensorDictBase:
        """The step's tensordict from the batch buffers (E, n) / (E,): one copy of each.

        The copies and flag arithmetic run in numpy, and torch only wraps the fresh arrays:
        torch's intra-op threads would otherwise wake for these small copies and compete with
        the batch's worker threads for the cores.
        """
        b = self._batch
        e, n = b.num_fleets, b.n_agents
        # Built on the CPU, labelled with it: TorchRL moves a tensordict whose device is not
        # the env's (an extra pass over every leaf).
        dev = torch.device("cpu")
        term = terminated[..., None].copy()
        trunc = truncated[..., None].copy()
        group: dict[str, torch.Tensor | TensorDictBase] = {
            "observation": torch.from_numpy(b.obs.copy()),
            "mask": torch.from_numpy(b.alive.copy()),
            "done": torch.from_numpy(term | trunc),
            "terminated": torch.from_numpy(term),
            "truncated": torch.from_numpy(trunc),
        }
        if reward is not None:
            group["reward"] = torch.from_numpy(reward[..., None].copy())
        if self._info:
            group["info"] = TensorDict(
                {
                    "position": torch.from_numpy(b.position.copy()),
                    "velocity": torch.from_numpy(b.velocity.copy()),
                    "status": torch.from_numpy(b.status.copy()),
                    "cost": torch.from_numpy(b.cost.copy()),
                },
                batch_size=(e, n),
                device=dev,
            )
        # (M, E, 1): one contiguous copy whose rows are the metrics.
        m = torch.from_numpy(np.ascontiguousarray(b.metrics.T)[..., None])
        fleet_term = terminated.all(axis=1)[:, None]
        done = fleet_done[:, None].copy()
        root: dict[str, torch.Tensor | TensorDictBase] = {
            GROUP: TensorDict(group, batch_size=(e, n), device=dev),
            "metrics": TensorDict(dict(zip(METRICS, m, strict=True)), batch_size=(e,), device=dev),
            "done": torch.from_numpy(done),
            "terminated": torch.from_numpy(fleet_term),
            "truncated": torch.from_numpy(done & ~fleet_term),
        }
        if self._state:
            root["state"] = torch.from_numpy(np.array(b.global_state(), copy=True))
        out = TensorDict(root, batch_size=(e,), device=dev)
        if self.device != dev:
            out = out.to(self.device, non_blocking=True)
        return out

    # --- introspection --------------------------------------------------------------------

    @property
    def batch(self) -> FleetBatch:
        """The underlying :class:`~uav_env.FleetBatch` (autoreset disabled: TorchRL resets)."""
        return self._batch

    @property
    def num_fleets(self) -> int:
        return self._batch.num_fleets

    @property
    def n_agents(self) -> int:
        return self._n

    @property
    def max_steps(self) -> int:
        """Steps per episode before truncation."""
        return self._batch.max_steps

    def __reduce__(self) -> tuple:
        # Rebuilt from its constructor arguments (the Rust batch cannot be pickled), e.g. for
        # TorchRL's ParallelEnv workers: a copy starts fresh and needs reset().
        kwargs = dict(self._init_kwargs)
        kwargs["device"] = str(self.device)
        return (_rebuild, (kwargs,))

    def __repr__(self) -> str:
        b = self._batch
        return (
            f"FleetEnv(num_fleets={b.num_fleets}, scenario={b.scenario!r}, "
            f"n_agents={b.n_agents}, device={self.device})"
        )


def _rebuild(kwargs: Mapping[str, Any]) -> FleetEnv:
    return FleetEnv(**kwargs)


class ExpertPolicy(TensorDictModuleBase):
    """A uav_env expert (PSO, APF, MPC) as a TorchRL policy: reads ``("uav", "observation")``
    and writes ``("uav", "action")``, for any leading batch shape.

    It plans from each drone's own observation (in Rust, one call per batch), so it works in
    rollouts, collectors and replay buffers like any ``TensorDictModule``.

    Args:
        env: the :class:`FleetEnv` (or a TorchRL wrapper of it, or a :class:`~uav_env.FleetBatch`)
            whose configuration the expert adopts.
        name: ``"pso"``, ``"apf"`` or ``"mpc"``.
        seed, num_threads, planner: as for :class:`uav_env.experts.Expert`.
    """

    def __init__(
        self,
        env: Any,
        name: str = "pso",
        *,
        seed: int = 0,
        num_threads: int | None = None,
        planner: Mapping[str, Any] | None = None,
    ) -> None:
        super().__init__()
        base = env
        # TorchRL's TransformedEnv keeps the env it wraps as base_env.
        while not isinstance(base, FleetBatch) and hasattr(base, "base_env"):
            base = base.base_env
        batch = base.batch if isinstance(base, FleetEnv) else base
        self.expert: Expert = make_expert(
            name, batch, seed=seed, num_threads=num_threads, planner=planner
        )
        self.in_keys: Sequence[tuple[str, str]] = [(GROUP, "observation")]
        self.out_keys: Sequence[tuple[str, str]] = [(GROUP, "action")]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        obs = tensordict.get(self.in_keys[0])
        o = obs.shape[-1]
        rows = obs.detach().reshape(-1, o).cpu().numpy()
        act = self.expert.act(rows)
        a = torch.from_numpy(act).reshape(*obs.shape[:-1], act.shape[-1])
        tensordict.set(self.out_keys[0], a.to(obs.device))
        return tensordict

    def reset(self, seed: int | None = None) -> None:
        """Restart the planner's random streams (from `seed`, or its construction seed)."""
        self.expert.reset(seed)

    def __repr__(self) -> str:
        return f"ExpertPolicy({self.expert!r})"


# Observation layout (``ObsLayout`` in rust/observe.rs): the own block, then K slots.
_OWN_DIM = 20
_SLOT_DIM = 9
#: Width of :func:`formation_features`' output.
FORMATION_FEATURES = 23 + 3 + 2 * 12


def formation_features(obs: torch.Tensor) -> torch.Tensor:
    """Parameter-free formation-error features of raw observations (..., O) → (..., 50).

    The planning cost (SPEC §4, eqs. 7–13) is a function of the distance errors
    e_T = ‖P_d − x_i‖ − d_p and e_j = ‖x_j − x_i‖ − d_ij along their unit directions; a policy
    that reads raw coordinates has to learn those to the centimetre first (docs/TRAINING.md).
    From the agent's own observation only:

    - own (23): e_T·u_T, e_T, u_T, v_i, q_i, ω_i, the target's velocity, the last h;
    - the pull Σ_j e_j·u_j (3) of the neighbours, masked by alive·valid;
    - per slot (e_j·u_j, u_j, e_j, v_j − v_i, exp(−‖x_j − x_i‖), the mask), pooled by sum
      and by max over the slots (2 × 12): the nearest-first slot order swaps on the ring, and
      pooled features do not depend on it.
    """
    o = obs
    r = o[..., 0:3]
    dist = torch.linalg.vector_norm(r, dim=-1, keepdim=True).clamp_min(1e-6)
    u = r / dist
    e = dist - o[..., 16:17]
    own = torch.cat([e * u, e, u, o[..., 3:16], o[..., 17:20]], dim=-1)
    k = (o.shape[-1] - _OWN_DIM) // _SLOT_DIM
    if k == 0:
        return torch.cat([own, own.new_zeros((*own.shape[:-1], 27))], dim=-1)
    slots = o[..., _OWN_DIM:].reshape(*o.shape[:-1], k, _SLOT_DIM)
    rel = slots[..., 0:3]
    dj = torch.linalg.vector_norm(rel, dim=-1, keepdim=True).clamp_min(1e-6)
    mask = slots[..., 7:8] * slots[..., 8:9]
    uj = rel / dj
    ej = dj - slots[..., 6:7]
    pull = ej * uj * mask
    per_slot = torch.cat(
        [pull, uj * mask, ej * mask, slots[..., 3:6] * mask, torch.exp(-dj) * mask, mask], -1
    )
    return torch.cat(
        [own, pull.sum(dim=-2), per_slot.sum(dim=-2), per_slot.max(dim=-2).values], dim=-1
    )


class FormationObservation(Transform):
    """Adds ``("uav", "formation")``: :func:`formation_features` of ``("uav", "observation")``.

    A TorchRL transform (``TransformedEnv(FleetEnv(...), FormationObservation())``), so any
    policy or BenchMARL model can read the formation errors instead of raw coordinates.
    """

    def __init__(
        self,
        in_key: tuple[str, str] = (GROUP, "observation"),
        out_key: tuple[str, str] = (GROUP, "formation"),
    ) -> None:
        super().__init__(in_keys=[in_key], out_keys=[out_key])

    def _apply_transform(self, obs: torch.Tensor) -> torch.Tensor:
        return formation_features(obs)

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> Any:
        return self._call(tensordict_reset)

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        src = observation_spec[self.in_keys[0]]
        observation_spec[self.out_keys[0]] = Unbounded(
            (*src.shape[:-1], FORMATION_FEATURES), dtype=src.dtype, device=src.device
        )
        return observation_spec
