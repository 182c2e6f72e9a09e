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
on are not reset (they keep ``done``, with reward 0, until their fleet resets), so only the
fleet-level ``"done"`` drives TorchRL's autoreset. A step with a ``"_step"`` mask (E, 1)
(TorchRL's partial steps, ``rollout(break_when_all_done=True)``) steps those fleets only.

:meth:`FleetEnv.rollout` returns what ``EnvBase.rollout`` returns (keys, shapes, dtypes, names,
values, and the same draws from torch's generator for random actions), but writes each step
straight into the trajectory's (E, T) arrays instead of building a tensordict per step and
stacking them; arguments it has no fast path for run TorchRL's own loop.

Importing this module imports torch, tensordict and torchrl (the ``[torchrl]`` extra).
"""

from __future__ import annotations

import concurrent.futures
import functools
import inspect
import math
import os
import sys
import threading
from collections.abc import Callable, Mapping, Sequence
from typing import Any, cast

import numpy as np

try:
    import torch
    from tensordict import LazyStackedTensorDict, TensorDict, TensorDictBase
    from tensordict.nn import TensorDictModuleBase
    from torchrl.data import Bounded, Categorical, Composite, Unbounded
    from torchrl.envs import EnvBase
    from torchrl.envs.transforms import Transform
    from torchrl.envs.utils import _make_compatible_policy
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


#: A leaf's key as a tuple (a root leaf: one element).
_Key = tuple[str, ...]
_ACTION: _Key = (GROUP, "action")
_OBS: _Key = (GROUP, "observation")
_REWARD: _Key = (GROUP, "reward")
_CPU = torch.device("cpu")
# The block of every metric: (M, E, ..., 1), one leaf a row.
_METRICS: _Key = ("metrics",)
# Rows of at least this many bytes are written into a trajectory in place (_Trajectory).
_WIDE_ROW = 256
_TORCH_DTYPES = {
    np.float32: torch.float32,
    np.float64: torch.float64,
    np.bool_: torch.bool,
    np.uint8: torch.uint8,
}
# EnvBase.rollout's parameters; the fast path takes these, and the others at their defaults.
_ROLLOUT_PARAMS = dict(inspect.signature(EnvBase.rollout).parameters)
_FAST_KWARGS = frozenset(
    (
        "break_when_any_done",
        "break_when_all_done",
        "return_contiguous",
        "trust_policy",
        "storing_device",
    )
)


# Action dtypes converted to float32 before a step: every real dtype (numpy cannot hold
# bfloat16, and float16 or float64 would be converted by the batch anyway).
_REAL_DTYPES = frozenset(
    (
        torch.float16,
        torch.bfloat16,
        torch.float64,
        torch.uint8,
        torch.int8,
        torch.int16,
        torch.int32,
        torch.int64,
        torch.bool,
    )
)


def _as_float32_action(action: torch.Tensor) -> torch.Tensor:
    """A real action tensor as float32 (exact for bfloat16 and float16), or InputTypeError
    naming the dtype (complex, quantised, float8, ...)."""
    if action.dtype not in _REAL_DTYPES:
        names = ", ".join(sorted(str(d) for d in _REAL_DTYPES | {torch.float32}))
        raise InputTypeError(
            f"{_ACTION!r} has dtype {action.dtype}, expected torch.float32 (or a real dtype "
            f"converted to it: {names})"
        )
    return action.to(torch.float32)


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
    float32 CPU tensor; :meth:`rollout` copies them once into the whole trajectory's arrays.
    Stepping a fleet whose episode ended before it was reset raises
    :class:`~uav_env.StateError` (TorchRL's rollouts and collectors reset it first, or leave
    it out of a ``"_step"`` mask).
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
        self._make_layouts()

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
            mask = self._check_reset_mask(mask)
        self._reset_fleets(mask)
        # Non-reset fleets' rows are discarded by TorchRL (it keeps their current values).
        no = np.zeros((b.num_fleets, b.n_agents), np.bool_)
        return self._output(None, no, no, np.zeros(b.num_fleets, np.bool_))

    def _check_reset_mask(self, mask: Any, key: str = "_reset") -> np.ndarray:
        """A ``"_reset"`` (or ``"_step"``) entry as a bool array (E,), checked before any
        fleet is reset (or stepped).

        TorchRL's reset masks are boolean (the done spec's dtype; ``EnvBase.reset`` indexes
        and inverts them after ``_reset``), so a float or integer 0/1 mask is refused here,
        with nothing reset, rather than half-applied before TorchRL raises."""
        e = self._batch.num_fleets
        if not isinstance(mask, torch.Tensor):
            raise InputTypeError(
                f"{key!r} must be a bool tensor of shape ({e}, 1), got {type(mask).__name__}"
            )
        if mask.dtype != torch.bool:
            raise InputTypeError(
                f"{key!r} must be a bool tensor (TorchRL's {key[1:]} masks are boolean), got "
                f"dtype {mask.dtype}; pass e.g. mask.bool() for a 0/1 mask"
            )
        if tuple(mask.shape) not in ((e, 1), (e,)):
            raise ShapeError(
                f"{key!r} has shape {tuple(mask.shape)}, expected ({e}, 1) (one flag per fleet)"
            )
        return mask.reshape(e).cpu().numpy()

    def _reset_fleets(self, mask: np.ndarray | None) -> None:
        """Reset the fleets of `mask` (E,) (None: all); a full reset applies the next seed."""
        b = self._batch
        if self._needs_reset or mask is None or mask.all():
            b.reset(self._next_seed)
            self._next_seed = None
            self._needs_reset = False
            self._ended[:] = False
        elif mask.any():
            b.reset_fleets(mask)
            np.logical_and(self._ended, ~mask, out=self._ended)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        if self._needs_reset:
            raise StateError("reset() was not called; call reset() before step()")
        # TorchRL's partial steps (rollout(break_when_all_done=True) keeps stepping the fleets
        # still flying): a batch-locked env gets the "_step" mask (E, 1) and must step only
        # those fleets (TorchRL trusts _step with it). The batch steps those alone: the
        # others' state does not advance and their rows show their last step again, as
        # TorchRL's merge with the previous step expects. (_get_str: 0.5 µs a step; get()
        # costs 1.8.)
        partial = tensordict._get_str("_step", None)
        stepped: np.ndarray | None = None
        ended = self._ended
        if partial is not None:
            # TorchRL's loop marks the ended fleets with "_neg_step" at every level of the
            # done spec but takes back only the root's: the group's would be stored from this
            # step on and break its merge with the previous step (a KeyError).
            tensordict.pop((GROUP, "_neg_step"), None)
            stepped = self._check_reset_mask(partial, "_step")
            ended = ended & stepped
        if ended.any():
            raise StateError(
                f"fleets {np.flatnonzero(ended).tolist()} ended and were not reset; reset "
                "them (a '_reset' mask) before stepping, as TorchRL's rollouts and collectors do"
            )
        action = tensordict.get(_ACTION, None)
        if action is None:
            raise InputTypeError(f"the tensordict has no {_ACTION!r} entry")
        if not isinstance(action, torch.Tensor):
            raise InputTypeError(f"{_ACTION!r} must be a tensor, got {type(action).__name__}")
        b = self._batch
        expected = (b.num_fleets, b.n_agents, b.action_dim)
        if tuple(action.shape) != expected:
            raise ShapeError(f"actions have shape {tuple(action.shape)}, expected {expected}")
        if action.dtype != torch.float32:
            action = _as_float32_action(action)
        act = action.detach().cpu().numpy()
        if stepped is not None and stepped.all():
            stepped = None
        if stepped is not None:
            # The fleets left out do not read their actions (any values, NaN too).
            act = np.where(stepped[:, None, None], act, np.float32(0.0))
        _, rew, term, trunc = b._step_buffers(act, only=stepped)
        done = b._core.done
        # In place: assigning an attribute of an nn.Module costs ~20 µs.
        np.logical_or(self._ended, done, out=self._ended)
        return self._output(rew, term, trunc, done)

    # --- outputs --------------------------------------------------------------------------

    def _make_layouts(self) -> None:
        """Key → (shape, dtype) of a reset's and of a step's leaves, in the order the
        tensordicts hold them; and the extra batch dims of each nested tensordict."""
        b = self._batch
        e, n = b.num_fleets, b.n_agents
        flags = ("done", "terminated", "truncated")
        group: dict[_Key, tuple[tuple[int, ...], type]] = {
            (GROUP, "observation"): ((e, n, b.obs_dim), np.float32),
            (GROUP, "mask"): ((e, n), np.bool_),
            **{(GROUP, f): ((e, n, 1), np.bool_) for f in flags},
        }
        rest: dict[_Key, tuple[tuple[int, ...], type]] = {}
        if self._info:
            rest[(GROUP, "info", "position")] = ((e, n, 3), np.float64)
            rest[(GROUP, "info", "velocity")] = ((e, n, 3), np.float64)
            rest[(GROUP, "info", "status")] = ((e, n), np.uint8)
            rest[(GROUP, "info", "cost")] = ((e, n), np.float64)
        rest.update({("metrics", m): ((e, 1), np.float64) for m in METRICS})
        rest.update({(f,): ((e, 1), np.bool_) for f in flags})
        if self._state:
            rest[("state",)] = ((e, b.state_dim), np.float32)
        self._reset_layout = {**group, **rest}
        self._step_layout = {**group, _REWARD: ((e, n, 1), np.float32), **rest}
        # Batch dims of a nested tensordict beyond the leading ones: a group's are (n,).
        groups = ((GROUP,), (GROUP, "info"))
        self._sub_dims: dict[_Key, tuple[int, ...]] = {
            **{g: (n,) for g in groups},
            **{("next", *g): (n,) for g in groups},
        }

    def _fill(
        self,
        dst: Mapping[_Key, np.ndarray],
        reward: np.ndarray | None,
        terminated: np.ndarray,
        truncated: np.ndarray,
        fleet_done: np.ndarray,
    ) -> None:
        """Write the batch's current outputs into the arrays `dst` (leading dim E, any
        strides): what a step (with `reward`) or a reset returns, one copy of each buffer.
        The metrics go in one copy to ``dst[_METRICS]`` (M, E), whose rows are their leaves.

        The copies and flag arithmetic run in numpy: torch's intra-op threads would otherwise
        wake for these copies and compete with the batch's worker threads for the cores.
        """
        core = self._batch._core
        if _OBS in dst:  # (a rollout may copy them itself)
            np.copyto(dst[_OBS], core.obs)
        np.copyto(dst[(GROUP, "mask")], core.alive)
        np.copyto(dst[(GROUP, "terminated")][..., 0], terminated)
        np.copyto(dst[(GROUP, "truncated")][..., 0], truncated)
        np.logical_or(terminated, truncated, out=dst[(GROUP, "done")][..., 0])
        if reward is not None:
            np.copyto(dst[_REWARD][..., 0], reward)
        if self._info:
            np.copyto(dst[(GROUP, "info", "position")], core.position)
            np.copyto(dst[(GROUP, "info", "velocity")], core.velocity)
            np.copyto(dst[(GROUP, "info", "status")], core.status)
            np.copyto(dst[(GROUP, "info", "cost")], core.cost)
        np.copyto(dst[_METRICS], core.metrics.T)
        np.copyto(dst[("done",)][:, 0], fleet_done)
        fleet_term = dst[("terminated",)][:, 0]
        np.all(terminated, axis=1, out=fleet_term)
        # truncated = done & ~terminated
        np.greater(fleet_done, fleet_term, out=dst[("truncated",)][:, 0])
        if self._state:
            np.copyto(dst[("state",)], core.global_state())

    def _output(
        self,
        reward: np.ndarray | None,
        terminated: np.ndarray,
        truncated: np.ndarray,
        fleet_done: np.ndarray,
    ) -> TensorDictBase:
        """The step's (or reset's) tensordict, in fresh arrays (rollouts keep every step)."""
        layout = self._reset_layout if reward is None else self._step_layout
        arrays = self._new_arrays(layout)
        self._fill(arrays, reward, terminated, truncated, fleet_done)
        out = self._nest({k: torch.from_numpy(arrays[k]) for k in layout}, (self.num_fleets,))
        if self.device != _CPU:
            out = out.to(self.device, non_blocking=True)
        return out

    def _new_arrays(self, layout: Mapping[_Key, tuple]) -> dict[_Key, np.ndarray]:
        """Fresh arrays for one step of `layout`'s leaves; the metrics are the rows of one
        block, also under :data:`_METRICS` (M, E), as :meth:`_fill` writes them."""
        arrays = {k: np.empty(shape, dtype) for k, (shape, dtype) in layout.items()}
        metrics = np.empty((len(METRICS), self.num_fleets, 1), np.float64)
        rows = dict(zip(METRICS, metrics, strict=True))
        arrays.update({k: rows[k[1]] for k in layout if k[0] == "metrics"})
        arrays[_METRICS] = metrics[..., 0]
        return arrays

    def _nest(self, leaves: Mapping[_Key, torch.Tensor], lead: tuple[int, ...]) -> TensorDict:
        """Nested tensordicts of `leaves` (tuple keys) with batch dims `lead` (+ a group's n).

        Built without per-key validation (the layout is fixed): labelled with the CPU, where
        the arrays are (TorchRL moves a tensordict whose device is not the env's).
        """
        tree: dict[str, Any] = {}
        for key, value in leaves.items():
            node = tree
            for part in key[:-1]:
                node = node.setdefault(part, {})
            node[key[-1]] = value

        def build(node: dict[str, Any], prefix: _Key) -> TensorDict:
            source = {
                k: build(v, (*prefix, k)) if isinstance(v, dict) else v for k, v in node.items()
            }
            batch = torch.Size((*lead, *self._sub_dims.get(prefix, ())))
            return TensorDict._new_unsafe(source, batch_size=batch, device=_CPU)

        return build(tree, ())

    # --- rollouts -------------------------------------------------------------------------

    def rollout(
        self,
        max_steps: int,
        policy: Callable[[TensorDictBase], TensorDictBase] | None = None,
        callback: Callable[..., Any] | None = None,
        **kwargs: Any,
    ) -> TensorDictBase:
        """:meth:`torchrl.envs.EnvBase.rollout`, with a fast path that returns the same data.

        With the defaults of every other argument (except ``break_when_any_done``,
        ``return_contiguous``, ``trust_policy`` and a CPU ``storing_device``), no ``callback``
        and an env on the CPU, the trajectory is written straight into preallocated (E, T)
        arrays: no tensordict per step, no stacking at the end, random actions drawn from
        torch's global generator as ``rand_action`` draws them, a policy called on the root
        tensordict TorchRL would give it. Anything else runs TorchRL's own loop, and so does a
        policy from the step where it writes keys other than the action or returns an action
        that is not a float32 CPU tensor without gradient. The result is the same either way:
        keys, shapes, dtypes, names and values, the env's state and torch's generator after.
        """
        args = self._fast_rollout_args(max_steps, callback, kwargs)
        if args is None:
            return super().rollout(max_steps, policy, callback, **kwargs)
        return _FastRollout(self, max_steps, policy, *args).run()

    def _fast_rollout_args(
        self, max_steps: Any, callback: Any, kwargs: Mapping[str, Any]
    ) -> tuple[bool, bool, bool] | None:
        """(break_when_any_done, return_contiguous, trust_policy) if the fast path applies."""
        if callback is not None or self.device != _CPU or getattr(self, "run_type_checks", False):
            return None
        if isinstance(max_steps, bool) or not isinstance(max_steps, int) or max_steps < 1:
            return None
        for name, value in kwargs.items():
            param = _ROLLOUT_PARAMS.get(name)
            if param is None or param.kind is not inspect.Parameter.KEYWORD_ONLY:
                return None  # TorchRL raises its own error
            if name not in _FAST_KWARGS and not _is_default(value, param.default):
                return None
        merged = {k: p.default for k, p in _ROLLOUT_PARAMS.items() if k in _FAST_KWARGS}
        merged.update(kwargs)
        if merged["break_when_all_done"]:
            return None
        device = merged["storing_device"]
        if device is not None:
            try:
                if torch.device(device) != _CPU:
                    return None
            except (TypeError, RuntimeError):
                return None
        # Subclasses and TorchRL features (compiled steps, hooks) that change a step.
        cls = type(self)
        methods = (
            (cls._step, FleetEnv._step),
            (cls._reset, FleetEnv._reset),
            (cls._output, FleetEnv._output),
            (cls.step, EnvBase.step),
            (cls.reset, EnvBase.reset),
            (cls.rand_action, EnvBase.rand_action),
            (cls.step_and_maybe_reset, EnvBase.step_and_maybe_reset),
            (cls.maybe_reset, EnvBase.maybe_reset),
        )
        if any(a is not b for a, b in methods):
            return None
        if (
            self.__dict__.get("_compiled_step_and_maybe_reset") is not None
            or self.__dict__.get("_torchrl_native_autoreset", False)
            or getattr(self, "_post_step_mdp_hooks", None) is not None
        ):
            return None
        any_done = merged["break_when_any_done"]
        contiguous = merged["return_contiguous"]
        if contiguous is None:
            contiguous = True  # the specs are static
        return (
            True if any_done is None else bool(any_done),
            bool(contiguous),
            bool(merged["trust_policy"]),
        )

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


class _Replay:
    """A policy whose first call returns the tensordict as it is (the wrapped policy already
    ran on it): TorchRL's loop continues a fast rollout from the step it stopped at."""

    def __init__(self, policy: Callable[[TensorDictBase], TensorDictBase]) -> None:
        self._policy = policy
        self._first = True

    def __call__(self, tensordict: TensorDictBase) -> TensorDictBase:
        if self._first:
            self._first = False
            return tensordict
        return self._policy(tensordict)


class _Trajectory:
    """T steps of one layout's leaves, in blocks (the metrics in one, :data:`_METRICS`).

    A block with wide rows (the observations) is the trajectory's (E, T, ...) array, written
    in place each step; one with narrow rows (flags, rewards, metrics, actions) is time-major,
    (T, E, ...), and transposed at the end: written in place, each of its steps would touch a
    cache line per fleet for a few bytes.
    """

    def __init__(self, layout: Mapping[_Key, tuple[tuple[int, ...], type]]) -> None:
        self.layout = dict(layout)
        self.e = next(iter(self.layout.values()))[0][0]
        # The blocks and the (E, ...) shape and dtype of one step of each.
        self.kinds: dict[_Key, tuple[tuple[int, ...], type]] = {}
        for k, (shape, dtype) in self.layout.items():
            if k[0] != "metrics":
                self.kinds[k] = (shape, dtype)
        self.kinds[_METRICS] = ((len(METRICS), self.e, 1), np.float64)
        self.staged = {
            k: k == _METRICS or np.dtype(dtype).itemsize * math.prod(shape[1:]) < _WIDE_ROW
            for k, (shape, dtype) in self.kinds.items()
        }
        self.cap = 0
        self.blocks: dict[_Key, np.ndarray] = {}

    def alloc(self, cap: int) -> None:
        """(Re)allocate for `cap` steps, keeping the steps written so far."""
        blocks = {}
        for k, (shape, dtype) in self.kinds.items():
            lead = 2 if k == _METRICS else 1  # the metrics block is (M, E, ...)
            if self.staged[k]:
                new = _empty((cap, *shape), dtype)
                if self.cap:
                    new[: self.cap] = self.blocks[k]
            else:
                new = _empty((*shape[:lead], cap, *shape[lead:]), dtype)
                if self.cap:
                    new[(slice(None),) * lead + (slice(0, self.cap),)] = self.blocks[k]
            blocks[k] = new
        self.blocks, self.cap = blocks, cap

    def at(self, t: int) -> dict[_Key, np.ndarray]:
        """Step t of every block, as :meth:`FleetEnv._fill` writes it (the metrics (M, E))."""
        out = {}
        for k, v in self.blocks.items():
            if self.staged[k]:
                out[k] = v[t]
            elif k == _METRICS:
                out[k] = v[:, :, t]
            else:
                out[k] = v[:, t]
        out[_METRICS] = out[_METRICS][..., 0]
        return out

    def leaves_at(self, t: int) -> dict[_Key, np.ndarray]:
        """Step t of every leaf (E, ...), in the layout's order."""
        blocks = self.at(t)
        rows = dict(zip(METRICS, blocks[_METRICS][..., None], strict=True))
        return {k: rows[k[1]] if k[0] == "metrics" else blocks[k] for k in self.layout}

    def views(self, steps: int) -> dict[_Key, np.ndarray]:
        """The first `steps` steps of every leaf as (E, steps, ...) views, in the layout's
        order (a staged block's are transposed, not contiguous)."""
        out: dict[_Key, np.ndarray] = {}
        for k, v in self.blocks.items():
            if k == _METRICS:
                # (M, E, steps, 1) either way
                rows = v[:steps].transpose(1, 2, 0, 3) if self.staged[k] else v[:, :, :steps]
                out.update({("metrics", m): rows[i] for i, m in enumerate(METRICS)})
            elif self.staged[k]:
                out[k] = v[:steps].swapaxes(0, 1)
            else:
                out[k] = v[:, :steps]
        return {k: out[k] for k in self.layout}


#: Trajectory buffers of earlier rollouts, kept for reuse (see :func:`_empty`).
_POOL: list[np.ndarray] = []
_POOL_LOCK = threading.Lock()
#: Pool only buffers this large (smaller ones fault in few pages), up to this many bytes.
_POOL_MIN_BYTES = 1 << 20
_POOL_MAX_BYTES = 1 << 30


def _refs(pool: list[np.ndarray], i: int) -> int:
    return sys.getrefcount(pool[i])


#: What :func:`_refs` reads for a buffer only the pool holds, measured rather than assumed
#: (interpreters differ in the references a call adds).
_FREE_REFS = _refs([np.empty(1)], 0)


def _empty(shape: Sequence[int], dtype: type) -> np.ndarray:
    """A trajectory's array, from torch's allocator (4 KiB pages): numpy asks the kernel for
    huge pages for arrays of 4 MiB and more, and their first touch (2 MiB zeroed at once,
    out of cache by the time the rows arrive) made rollouts ~10 % slower here.

    A large array reuses the buffer of an earlier rollout that nothing refers to any more:
    the trajectory tensors share their memory with these buffers (``torch.from_numpy``), so a
    buffer whose only reference is the pool's is free. A fresh 47 MB array (E = 1024, n = 3,
    100 steps of observations) costs ~11 k page faults on its first touch, ~0.3 ms per step
    of a rollout here; a reused one is already mapped. Every element a rollout hands out is
    written by it first, so nothing of the earlier rollout shows."""
    torch_dtype = _TORCH_DTYPES[dtype]
    nbytes = math.prod(shape) * np.dtype(dtype).itemsize
    if nbytes < _POOL_MIN_BYTES:
        return torch.empty(tuple(shape), dtype=torch_dtype).numpy()
    with _POOL_LOCK:
        for i in range(len(_POOL)):
            if _POOL[i].nbytes == nbytes and _refs(_POOL, i) == _FREE_REFS:
                return _POOL[i].view(dtype).reshape(shape)
        total = sum(b.nbytes for b in _POOL)
        i = 0
        while total + nbytes > _POOL_MAX_BYTES and i < len(_POOL):
            if _refs(_POOL, i) == _FREE_REFS:
                total -= _POOL.pop(i).nbytes
            else:
                i += 1
        buf = torch.empty(nbytes, dtype=torch.uint8).numpy()
        if total + nbytes <= _POOL_MAX_BYTES:
            _POOL.append(buf)
        return buf.view(dtype).reshape(shape)


def _copy(dst: np.ndarray, src: np.ndarray) -> None:
    """``dst[...] = src`` for (E, S, ...) arrays whose rows (the trailing dims) are each
    C-contiguous: a row at a time when it has several values (numpy then copies whole rows
    rather than one value at a time along a strided axis)."""
    k = math.prod(src.shape[2:])
    if k > 1:
        row = np.dtype((np.void, src.itemsize * k))
        dst = dst.reshape(*dst.shape[:2], k).view(row)
        src = src.reshape(*src.shape[:2], k).view(row)
    np.copyto(dst, src)


class _Copies:
    """Copies between arrays, run on this thread and, with `threads` > 1, on a helper thread
    too (numpy copies without the GIL), the largest first to the less loaded thread."""

    def __init__(self, threads: int) -> None:
        self.threads = threads
        self.jobs: list[tuple[int, Callable[[], None]]] = []

    def add(self, dst: np.ndarray, src: np.ndarray, split: bool = False) -> None:
        """Copy `src` into `dst` (E, S, ...); `split`: in two halves by fleet."""
        if split and self.threads > 1 and dst.shape[0] > 1:
            h = dst.shape[0] // 2
            self.add(dst[:h], src[:h])
            self.add(dst[h:], src[h:])
            return
        self.jobs.append((dst.nbytes, functools.partial(_copy, dst, src)))

    def run(self) -> None:
        jobs = sorted(self.jobs, key=lambda j: -j[0])
        if self.threads < 2 or len(jobs) < 2:
            for _, job in jobs:
                job()
            return
        sides: tuple[list[Callable[[], None]], list[Callable[[], None]]] = ([], [])
        load = [0, 0]
        for size, job in jobs:
            side = 0 if load[0] <= load[1] else 1
            sides[side].append(job)
            load[side] += size
        done = _helper().submit(lambda: [job() for job in sides[1]])
        for job in sides[0]:
            job()
        done.result()


_HELPER: tuple[int, concurrent.futures.ThreadPoolExecutor] | None = None


def _helper() -> concurrent.futures.ThreadPoolExecutor:
    """The copies' helper thread (one per process: a forked child gets its own)."""
    global _HELPER
    if _HELPER is None or _HELPER[0] != os.getpid():
        pool = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="uav_env-copy")
        _HELPER = (os.getpid(), pool)
    return _HELPER[1]


class _FastRollout:
    """One :meth:`FleetEnv.rollout` on the fast path: the loop of ``EnvBase.rollout``, with the
    batch's outputs copied once a step into the trajectory's arrays.

    What TorchRL's loop does, step by step, and how it is mirrored here:

    * the policy (``rand_action`` without one) writes the action into the step's root
      tensordict: the same draw from torch's global generator (``Bounded.rand``), or the policy
      called on the root tensordict TorchRL would give it (the reset's at step 0, then the
      last step's ``"next"`` leaves, or the reset's merged with them after a reset);
    * ``step`` writes ``"next"``: :meth:`FleetEnv._fill` writes the batch's outputs into the
      ``"next"`` arrays at step t;
    * ``step_mdp`` makes the next root from ``"next"`` (every key but the reward; the same
      tensors, plus the action): the roots are the ``"next"`` arrays shifted by a step, copied
      once at the end, one contiguous run per fleet;
    * ``maybe_reset`` resets the fleets whose ``"done"`` is set and replaces their rows of
      the next root by the reset's outputs (kept aside and written over the shifted copy; a
      partial reset pads the carried action with zeros);
    * ``break_when_any_done`` stops after the first step where a fleet's ``"done"`` is set
      (the root flags prevail over the group's); the stack at the end is the arrays.
    """

    last_action: torch.Tensor  # the policy's action at the last step (set from step 0 on)

    def __init__(
        self,
        env: FleetEnv,
        max_steps: int,
        policy: Callable[[TensorDictBase], TensorDictBase] | None,
        break_any: bool,
        contiguous: bool,
        trust_policy: bool,
    ) -> None:
        if policy is not None:
            policy = _make_compatible_policy(
                policy, env.observation_spec, env=env, fast_wrap=True, trust_policy=trust_policy
            )
        self.env, self.policy = env, policy
        self.max_steps, self.break_any, self.contiguous = max_steps, break_any, contiguous
        b = env.batch
        self.e, self.n, self.a = b.num_fleets, b.n_agents, b.action_dim
        self.next = _Trajectory(env._step_layout)
        self.actions = _Trajectory({_ACTION: ((self.e, self.n, self.a), np.float32)})
        # The root's leaves at step 0, and what replaced the shifted "next" leaves of later
        # roots: (step, the fleets' rows (None: all), leaves).
        self.first: dict[_Key, np.ndarray] = {}
        self.patches: list[tuple[int, np.ndarray | None, dict[_Key, np.ndarray]]] = []

    # --- the loop ---

    def run(self) -> TensorDictBase:
        env, b = self.env, self.env.batch
        core = b._core
        td = env.reset()  # the root at step 0
        self.first = _numpy_leaves(td, env._reset_layout)
        cap = self.max_steps
        if self.break_any:  # it stops at the time limit at the latest
            cap = min(cap, max(env.max_steps, 1))
        self.next.alloc(cap)
        self.actions.alloc(cap)
        if self.policy is None:
            spec = env.full_action_spec[_ACTION]
            self.low, self.high = spec.space.low, spec.space.high
            self.scale = self.high - self.low
        zeros = np.zeros(self.e, np.bool_)
        no = np.zeros((self.e, self.n), np.bool_)
        reset: tuple[np.ndarray, TensorDictBase] | None = None
        # The batch's workers write the observations into the trajectory where its rows are
        # wide enough to be stored (E, T, ...) (from their caches, in parallel: a copy from
        # Python is a second pass over memory on one thread). Otherwise, with two or more
        # threads, the workers idle while Python copies a step, so the copy is split with a
        # helper thread. (The roots are copied at the end, one contiguous run per fleet: in
        # the step, their rows cost more than that copy.)
        tap = not self.next.staged[_OBS]
        split = not tap and b.num_threads > 1 and self.e > 1
        helper, h = (_helper(), self.e // 2) if split else (None, 0)
        t = 0
        action: np.ndarray | None
        while True:
            if self.policy is None:
                action = self.rand_action(t)
            else:
                action = self.policy_action(t, td, reset)
                if action is None:
                    return self.hand_over(t)
            step = self.next.at(t)
            if tap:
                del step[_OBS]
                _, rew, term, trunc = b._step_buffers(action, self.next.blocks[_OBS], t)
            else:
                _, rew, term, trunc = b._step_buffers(action)
            done = core.done
            np.logical_or(env._ended, done, out=env._ended)
            if helper is not None:  # split: the observations in halves, one on the helper thread
                obs = step.pop(_OBS)
                half = helper.submit(np.copyto, obs[h:], core.obs[h:])
                np.copyto(obs[:h], core.obs[:h])
                env._fill(step, rew, term, trunc, done)
                half.result()
            else:
                env._fill(step, rew, term, trunc, done)
            t += 1
            if t == self.max_steps or (self.break_any and done.any()):
                break
            if t == self.next.cap:
                cap = min(self.max_steps, 2 * self.next.cap)
                self.next.alloc(cap)
                self.actions.alloc(cap)
            reset = None
            if not self.break_any and done.any():
                mask = done.copy()
                env._reset_fleets(mask)
                reset = (mask, env._output(None, no, no, zeros))
                if self.policy is None:
                    rows = None if mask.all() else mask
                    self.patches.append((t, rows, _numpy_leaves(reset[1], env._reset_layout)))
        return self.result(t)

    def rand_action(self, t: int) -> np.ndarray:
        # Bounded.rand: zeros(shape).uniform_() * (high - low) + low, kept within the bounds;
        # drawn straight into the trajectory's (contiguous) row.
        out = self.actions.at(t)[_ACTION]
        a = torch.from_numpy(out)
        a.uniform_()
        a.mul_(self.scale).add_(self.low)
        a.clamp_(self.low, self.high)
        return out

    def policy_action(
        self, t: int, td: TensorDictBase, reset: tuple[np.ndarray, TensorDictBase] | None
    ) -> np.ndarray | None:
        """Run the policy on the root at step t (`td` at step 0); its action, or None where
        TorchRL's loop has to take over (from the root the policy wrote to, `self.td`).

        The root is built as TorchRL builds it, down to the tensors' layout (a policy's
        arithmetic can depend on it): fresh contiguous tensors like a step's, the last
        action tensor itself, and ``torch.where`` where a partial reset merges rows.
        """
        env = self.env
        layout = env._reset_layout
        shared: dict[_Key, torch.Tensor] = {}
        versions: dict[_Key, int] = {}
        if t > 0:
            last = self.next.at(t - 1)
            if reset is None:
                # step_mdp's root holds the last step's "next" tensors themselves.
                arrays = env._new_arrays(layout)
                for k in (*(k for k in layout if k[0] != "metrics"), _METRICS):
                    np.copyto(arrays[k], last[k])
                shared = {k: torch.from_numpy(arrays[k]) for k in layout}
                td = env._nest(shared, (self.e,))
                versions = {k: v._version for k, v in shared.items()}
            else:
                mask, td = reset
                if not mask.all():  # the last step's rows where not reset
                    keep = torch.from_numpy(~mask)
                    nxt = self.next.leaves_at(t - 1)
                    for k in layout:
                        ours = torch.from_numpy(np.ascontiguousarray(nxt[k]))
                        cond = keep.reshape(-1, *([1] * (ours.ndim - 1))).expand_as(ours)
                        td.set(k, torch.where(cond, ours, td.get(k)))
            prev = self.last_action
            if reset is not None and not reset[0].all():
                # A partial reset pads the carried action of the reset fleets with 0.
                keep = torch.from_numpy(~reset[0]).reshape(-1, 1, 1).expand_as(prev)
                prev = torch.where(keep, prev, torch.tensor(0, dtype=prev.dtype))
            td.set(_ACTION, prev)
        expected = {*td.keys(True, True), _ACTION}
        self.td = td
        # run() calls this only with a policy.
        td.update(cast(Callable[[TensorDictBase], TensorDictBase], self.policy)(td))
        # TorchRL's root shares the last "next" tensors: what the policy edits in place there
        # is in both.
        for k, v in shared.items():
            if v._version != versions[k]:
                np.copyto(self.next.leaves_at(t - 1)[k], v.numpy())
        if set(td.keys(True, True)) != expected:
            return None
        action = td.get(_ACTION)
        if not _plain(action, (self.e, self.n, self.a), torch.float32):
            return None
        leaves = {}  # the root's leaves where the policy replaced them (all at step 0)
        for k, (shape, dtype) in layout.items():
            value = td.get(k)
            if shared and value is shared[k]:
                continue
            if not _plain(value, shape, _TORCH_DTYPES[dtype]):
                return None
            leaves[k] = value.numpy()
        if t == 0:
            self.first = leaves
        elif leaves:
            self.patches.append((t, None, leaves))
        self.last_action = action
        out = self.actions.at(t)[_ACTION]
        np.copyto(out, action.numpy())
        return out

    def result(self, steps: int) -> TensorDictBase:
        """The first `steps` steps as TorchRL stacks them: the roots, and ``"next"``.

        The roots are the ``"next"`` leaves a step later (one run per fleet), the reset's at
        step 0, and what a reset or the policy put in their place.
        """
        e = self.e
        copies = _Copies(self.env.batch.num_threads)
        nxt = self.next.views(steps)
        leaves: dict[_Key, np.ndarray] = {}
        for k, (shape, dtype) in self.env._reset_layout.items():
            root = _empty((e, steps, *shape[1:]), dtype)
            root[:, 0] = self.first[k]
            copies.add(root[:, 1:], nxt[k][:, : steps - 1], split=True)
            leaves[k] = root
        act = _empty((e, steps, self.n, self.a), np.float32)
        copies.add(act, self.actions.views(steps)[_ACTION])
        leaves[_ACTION] = act
        for k, v in nxt.items():
            if not v.flags.c_contiguous:  # else the trajectory's own array
                out = _empty(v.shape, v.dtype.type)
                copies.add(out, v, split=True)
                v = out
            # Named first: mypy takes x[("next", *k)] for Python 3.11's x["next", *k].
            key = ("next", *k)
            leaves[key] = v
        copies.run()
        for t, rows, patch in self.patches:
            if t >= steps:
                continue
            for k, v in patch.items():
                if rows is None:
                    leaves[k][:, t] = v
                else:
                    leaves[k][:, t][rows] = v[rows]
        out = self.env._nest({k: torch.from_numpy(v) for k, v in leaves.items()}, (e, steps))
        out.refine_names(..., "time")
        return out

    def hand_over(self, t: int) -> TensorDictBase:
        """TorchRL's own loop from step t on (the policy already ran on the root, `self.td`)."""
        rest = EnvBase.rollout(
            self.env,
            self.max_steps - t,
            # run() hands over only with a policy.
            _Replay(cast(Callable[[TensorDictBase], TensorDictBase], self.policy)),
            auto_reset=False,
            tensordict=self.td,
            break_when_any_done=self.break_any,
            return_contiguous=self.contiguous,
            trust_policy=True,
        )
        if t == 0:
            return rest
        tds = [*self.result(t).unbind(1), *rest.unbind(1)]
        if self.contiguous:
            out = torch.stack(tds, 1)
        else:
            out = LazyStackedTensorDict.maybe_dense_stack(tds, 1)
        out.refine_names(..., "time")
        return out


def _numpy_leaves(td: TensorDictBase, layout: Mapping[_Key, Any]) -> dict[_Key, np.ndarray]:
    return {k: td.get(k).numpy() for k in layout}


def _plain(value: Any, shape: Sequence[int], dtype: torch.dtype) -> bool:
    """`value` is a CPU tensor of `shape` and `dtype` without gradient (the arrays hold it)."""
    return (
        type(value) is torch.Tensor
        and value.dtype == dtype
        and tuple(value.shape) == tuple(shape)
        and value.device == _CPU
        and not value.requires_grad
    )


def _is_default(value: Any, default: Any) -> bool:
    if value is default:
        return True
    return type(value) is bool and type(default) is bool and value == default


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
