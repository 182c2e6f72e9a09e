"""Feature extractors for SB3 policies on uav_env observations.

:class:`FormationFeatures` turns an agent's raw local observation (``rust/observe.rs``: its own
block, then K neighbour slots, nearest first) into the quantities the paper's cost is made of —
the distance errors to the target ring and to each neighbour, along their directions — and
pools the neighbour slots symmetrically. Both matter for a learned policy to be as precise as
the planner; see the class docstring and docs/TRAINING.md for the measurements.

Needs torch and stable-baselines3 (``pip install -e .[sb3]``).
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from functools import cached_property
from typing import Any

import gymnasium as gym
import torch
from stable_baselines3.common.distributions import DiagGaussianDistribution, Distribution
from stable_baselines3.common.policies import ActorCriticPolicy
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
from torch import nn

from uav_env import _core
from uav_env.learn.policies import OBS_LIMIT, check_observations

__all__ = [
    "BASIS",
    "DEFAULT_BASIS",
    "FLEET_RADIAL_LIMITS",
    "OWN_DIM",
    "PULL_BOOST_LIMITS",
    "SATURATION",
    "SLOT_DIM",
    "ErrorBasisPolicy",
    "FormationFeatures",
    "check_fleet_radial",
    "check_pull_boost",
    "error_basis",
    "guard_mean",
    "keep_off",
    "order_mean",
    "order_repair",
    "slot_count",
]

# The observation layout, read from the core (``ObsLayout`` in ``rust/observe.rs``) rather
# than written out again: (start, stop) of each own field, and of each field within a slot.
_ONE = {name: (a, b) for name, a, b in _core.obs_layout(1)}
#: Size of the own block and of one neighbour slot.
OWN_DIM = _ONE["neighbour_0.rel_pos"][0]
SLOT_DIM = max(b for _, b in _ONE.values()) - OWN_DIM
_OWN = {k: slice(*v) for k, v in _ONE.items() if not k.startswith("neighbour_")}
_SLOT = {
    k.split(".", 1)[1]: slice(a - OWN_DIM, b - OWN_DIM)
    for k, (a, b) in _ONE.items()
    if k.startswith("neighbour_0.")
}


def slot_count(obs_dim: int) -> int:
    """Number of neighbour slots K of an observation row of `obs_dim` entries."""
    k, rem = divmod(obs_dim - OWN_DIM, SLOT_DIM)
    if obs_dim < OWN_DIM or rem:
        raise ValueError(
            f"observation dim {obs_dim} is not {OWN_DIM} + {SLOT_DIM}·K: not a uav_env "
            "per-agent observation"
        )
    return k


class _Errors:
    """The cost's distance errors of raw observation rows (B, O), shared by the features and
    the error basis: r = P_d − x_i, its norm, u_T and e_T; with K > 0 slots also the slot
    block s (B, K, SLOT_DIM), x_j − x_i, its norm d_j, u_j, e_j and the alive·valid mask.
    The ring views (:attr:`ring_members`, :attr:`around_target`) are computed on first use
    and kept, so the order guard and the order repair share them."""

    def __init__(self, o: torch.Tensor) -> None:
        self.r = o[:, _OWN["target_offset"]]
        self.dist = torch.linalg.vector_norm(self.r, dim=1, keepdim=True).clamp_min(1e-6)
        self.u = self.r / self.dist
        self.d_p = o[:, _OWN["target_distance"]][:, 0]
        self.e = self.dist - o[:, _OWN["target_distance"]]
        self.k = slot_count(int(o.shape[1]))
        if self.k:
            self.s = o[:, OWN_DIM:].reshape(-1, self.k, SLOT_DIM)
            self.rel = self.s[..., _SLOT["rel_pos"]]
            self.dj = torch.linalg.vector_norm(self.rel, dim=2, keepdim=True).clamp_min(1e-6)
            self.mask = self.s[..., _SLOT["alive"]] * self.s[..., _SLOT["valid"]]
            self.uj = self.rel / self.dj
            self.ej = self.dj - self.s[..., _SLOT["desired"]]

    @cached_property
    def sees_failed(self) -> torch.Tensor:
        """(B, 1) bool: whether a slot of the row holds a failed member (valid, not alive),
        the case ``ring_angle_failure`` acts in. Needs K > 0."""
        failed = self.s[..., _SLOT["valid"]] * (1.0 - self.s[..., _SLOT["alive"]])
        return failed.sum(dim=1) > 0

    @cached_property
    def ring_members(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(live (B, K), ring (B, K), swarm (B,)): the live neighbours; among them the ring
        neighbours, the live ones of least desired distance; and whether the row's ring has
        more than three members (that distance below 1.6·d_p). Needs K > 0."""
        live = self.mask[..., 0] > 0.5
        desired = self.s[..., _SLOT["desired"]][..., 0]
        least = torch.where(live, desired, torch.full_like(desired, math.inf)).amin(dim=1)
        ring = live & (desired <= (least * (1.0 + 1e-4)).unsqueeze(1))
        return live, ring, least < _SWARM_CHORD * self.d_p

    @cached_property
    def around_target(
        self,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """Seen from the target, in the plane: the length (B,) of x_i − P_d, its unit vector
        (B, 2), the unit vector across it (anticlockwise), each neighbour's x_j − P_d
        (B, K, 2) and the angle (B, K) from x_i's ray to x_j's, anticlockwise, in (−π, π].
        Needs K > 0."""
        frm = -self.r[:, :2]
        rad = torch.linalg.vector_norm(frm, dim=1).clamp_min(1e-6)
        rhat = frm / rad.unsqueeze(1)
        that = torch.stack([-rhat[:, 1], rhat[:, 0]], dim=1)
        b = (self.rel - self.r.unsqueeze(1))[..., :2]
        cross = frm[:, None, 0] * b[..., 1] - frm[:, None, 1] * b[..., 0]
        phi = torch.atan2(cross, (frm.unsqueeze(1) * b).sum(dim=2))
        return rad, rhat, that, b, phi


class FormationFeatures(BaseFeaturesExtractor):
    """Formation-error features of a raw (SI-unit, unnormalised) observation, slot-symmetric.

    The planning cost (SPEC §4, eqs. 7–13) is a function of the distance errors
    e_T = ‖P_d − x_i‖ − d_p and e_j = ‖x_j − x_i‖ − d_ij along their unit directions; a
    policy as good as the planner has to resolve them to a centimetre. An MLP on the raw row
    has to learn ‖·‖ − d from coordinates first, and reinforcement learning's noisy gradients
    do not get it that precise in minutes. This extractor computes them (from the observation
    only, nothing the agent does not see):

    - own: e_T·u_T, e_T, u_T, v_i, q_i, ω_i, target velocity, last h (23 values);
    - per neighbour slot, masked by alive·valid: e_j·u_j, u_j, e_j, v_j − v_i, exp(−‖x_j − x_i‖),
      the mask; encoded by a shared layer φ and summed (Deep Sets: invariant to the slot
      order, which swaps on the ring), and the plain sum Σ_j e_j·u_j (the direction the pair
      terms pull in) alongside.

    Use it without observation normalisation (``VecNormalize(norm_obs=False)``): the inputs
    are already O(1) in SI units, and the errors must stay exact."""

    OWN_OUT = 23
    SLOT_IN = 12

    def __init__(self, observation_space: gym.spaces.Box, slot_width: int = 64):
        k = slot_count(int(observation_space.shape[0]))
        super().__init__(observation_space, self.OWN_OUT + (3 + slot_width if k else 0))
        self.k = k
        self.phi = nn.Sequential(nn.Linear(self.SLOT_IN, slot_width), nn.Tanh())

    def forward(self, observations: torch.Tensor) -> torch.Tensor:
        o = observations
        x = _Errors(o)
        # v_i, q_i, ω_i and the target velocity are contiguous in the row.
        motion = slice(_OWN["velocity"].start, _OWN["target_velocity"].stop)
        own = torch.cat([x.e * x.u, x.e, x.u, o[:, motion], o[:, _OWN["last_h"]]], dim=1)
        if x.k == 0:
            return own
        pull = x.ej * x.uj * x.mask
        feats = torch.cat(
            [
                pull,
                x.uj * x.mask,
                x.ej * x.mask,
                x.s[..., _SLOT["rel_vel"]],
                torch.exp(-x.dj) * x.mask,
                x.mask,
            ],
            2,
        )
        pooled = (self.phi(feats) * x.mask).sum(dim=1)
        return torch.cat([own, pull.sum(dim=1), pooled], dim=1)


#: The vectors :func:`error_basis` can return, by name, with the coefficient each starts from
#: in :class:`ErrorBasisPolicy` (in normalised action units per metre or per m/s: the action
#: ``a`` moves the reference by 0.4·a m, so 2.5 puts the reference on the ring).
BASIS: dict[str, float] = {
    "target_error": 2.5,  # e_T·u_T: towards the ring along the line to the target
    "pull": 1.25,  # Σ_j e_j·u_j: towards (or away from) each neighbour by its chord error
    "pull_tangential": 0.0,  # the pull's part across u_T: along the ring, radius unchanged
    "velocity": 0.0,  # v_i
    "target_velocity": 0.0,  # the target's velocity (feed-forward on a moving target)
    "relative_velocity": 0.0,  # Σ_j (v_j − v_i)
    "proximity": 1.0,  # Σ_j max(0, 1 − d_j / 1 m)²·(−u_j): away from a neighbour too close
    # Σ_j d_p·(θ_j − α_j)·t_j: along the ring towards (or away from) each neighbour by the
    # error of its angle θ_j around the target against the formation's α_j (the chord d_ij
    # seen from the ring). On the way in, the chord errors mislead (far out, every pair is
    # too far apart); the angles are right at any radius.
    "ring_angle": 0.0,
    # The same for an agent with exactly one live, valid neighbour (zero otherwise): the
    # survivors of a failure can only spread by angle, an intact ring by its chords.
    "ring_angle_single": 0.0,
    # The same for an agent that sees a failed member in one of its slots (zero otherwise):
    # only the survivors of a failure spread by angle, and an intact fleet whose far members
    # are still out of range flies in by its chords as before.
    "ring_angle_failure": 0.0,
    # The same errors saturated to unit length beyond SATURATION: a coefficient on these is a
    # speed, not a gain, until the last few centimetres.
    "target_direction": 0.0,  # e_T·u_T / max(|e_T|, ε)
    "pull_direction": 0.0,  # Σ_j e_j·u_j / max(|e_j|, ε)
    "pull_tangential_direction": 0.0,  # its part across u_T
}
#: The vectors of :class:`ErrorBasisPolicy` unless told otherwise.
DEFAULT_BASIS: tuple[str, ...] = (
    "target_error",
    "pull",
    "pull_tangential",
    "velocity",
    "target_velocity",
    "relative_velocity",
    "proximity",
)
#: ε of the saturated vectors, m.
SATURATION = 0.05
_PROXIMITY_MARGIN = 1.0


def _ring_angle(
    r: torch.Tensor,
    dist: torch.Tensor,
    d_p: torch.Tensor,
    rel: torch.Tensor,
    s: torch.Tensor,
    mask: torch.Tensor,
) -> torch.Tensor:
    """Σ_j d_p·(θ_j − α_j)·t_j (see :data:`BASIS`): θ_j the angle between x_i and x_j seen
    from the target, α_j = 2·asin(d_ij / 2·d_p), t_j the unit vector across x_i − P_d towards
    x_j."""
    a = (-r / dist).unsqueeze(1)  # (B, 1, 3): the target to x_i, unit
    b = rel - r.unsqueeze(1)  # (B, K, 3): the target to x_j
    along = (b * a).sum(dim=2, keepdim=True)
    across = b - along * a
    width = torch.linalg.vector_norm(across, dim=2, keepdim=True)
    theta = torch.atan2(width, along)
    ring = d_p.unsqueeze(1).clamp_min(1e-6)
    alpha = 2.0 * torch.asin((s[..., _SLOT["desired"]] / (2.0 * ring)).clamp(0.0, 1.0))
    t = across / width.clamp_min(1e-6)
    return (ring * (theta - alpha) * t * mask).sum(dim=1)


def _check_basis(names: Sequence[str]) -> None:
    unknown = [n for n in names if n not in BASIS]
    if unknown:
        raise ValueError(f"unknown basis vectors {unknown}; expected names from {list(BASIS)}")


#: The pull boost's admissible ranges (gain, onset m, ramp m). Beyond them the float32 basis
#: is no longer finite: a gain near float32's largest value times a zero ramp term is NaN, and
#: a ramp below float32's resolution divides by zero.
PULL_BOOST_LIMITS = {"gain": (1.0, 100.0), "onset": (0.0, 100.0), "ramp": (1e-3, 100.0)}


def _ranged(
    option: str,
    spec: Sequence[float],
    limits: Mapping[str, tuple[float, float]],
    what: Mapping[str, str],
    units: Mapping[str, str],
) -> tuple[float, ...]:
    """`spec` as floats, one per field of `limits`, each finite within its range; ValueError
    naming `option` and the field otherwise (`what`: the field's kind, `units`: its unit)."""
    count = {3: "three", 4: "four"}.get(len(limits), str(len(limits)))
    fields = ", ".join(f"{n} {units[n]}".rstrip() for n in limits)
    try:
        values = tuple(float(v) for v in spec)
        if len(values) != len(limits):
            raise ValueError
    except (TypeError, ValueError):
        raise ValueError(
            f"{option} must be {count} numbers ({fields}) or None; got {spec!r}"
        ) from None
    for (name, (lo, hi)), v in zip(limits.items(), values, strict=True):
        if not (math.isfinite(v) and lo <= v <= hi):
            raise ValueError(
                f"{option}'s {name} must be a finite {what[name]} (from {lo:g} to {hi:g}); "
                f"got {v!r}"
            )
    return values


def check_pull_boost(boost: Sequence[float] | None) -> tuple[float, float, float] | None:
    """`boost` as (gain, onset, ramp) floats, or None for none; ValueError unless each is a
    finite number within :data:`PULL_BOOST_LIMITS`: a gain ≥ 1, an onset ≥ 0 m and a ramp
    > 0 m."""
    if boost is None:
        return None
    gain, onset, ramp = _ranged(
        "pull_boost",
        boost,
        PULL_BOOST_LIMITS,
        {"gain": "factor ≥ 1", "onset": "distance ≥ 0 m", "ramp": "distance > 0 m"},
        {"gain": "", "onset": "m", "ramp": "m"},
    )
    return gain, onset, ramp


#: The fleet radial's admissible ranges (weight, onset m, full m, intact m); full must exceed
#: onset by at least 1 mm, the ramp's width, which it divides by.
FLEET_RADIAL_LIMITS = {
    "weight": (0.0, 1.0),
    "onset": (0.0, 100.0),
    "full": (1e-3, 100.0),
    "intact": (1e-3, 100.0),
}


def check_fleet_radial(
    spec: Sequence[float] | None,
) -> tuple[float, float, float, float] | None:
    """`spec` as (weight, onset, full, intact) floats, or None for none; ValueError unless
    each is a finite number within :data:`FLEET_RADIAL_LIMITS` and full ≥ onset + 1 mm."""
    if spec is None:
        return None
    weight, onset, full, intact = _ranged(
        "fleet_radial",
        spec,
        FLEET_RADIAL_LIMITS,
        {
            "weight": "share from 0 to 1",
            "onset": "distance ≥ 0 m",
            "full": "distance > 0 m",
            "intact": "distance > 0 m",
        },
        {"weight": "", "onset": "m", "full": "m", "intact": "m"},
    )
    if full < onset + 1e-3:
        raise ValueError(
            f"fleet_radial's full ({full:g} m) must exceed its onset ({onset:g} m) by at least 1 mm"
        )
    return weight, onset, full, intact


def _fleet_radial(x: _Errors, spec: tuple[float, float, float, float]) -> torch.Tensor:
    """The radial vector e_T·u_T blended with the mean of the radial error vectors of the
    agent and its live, valid neighbours, by weight·ramp(m)·intact(c): m the least |e_T|
    among them (the ramp 0 below onset m, 1 beyond full m), c the largest chord error |e_j|
    in view (1 up to intact m, 0 from twice that; see :class:`ErrorBasisPolicy`)."""
    own = x.e * x.u
    if not x.k:
        return own
    weight, onset, full, intact = spec
    to_target = x.r.unsqueeze(1) - x.rel  # (B, K, 3): P_d − x_j
    dist = torch.linalg.vector_norm(to_target, dim=2, keepdim=True).clamp_min(1e-6)
    ej = dist - x.d_p[:, None, None]
    live = x.mask
    mean = (own + (ej * to_target / dist * live).sum(dim=1)) / (1.0 + live.sum(dim=1))
    # The least radial error in view; a dead or empty slot cannot close the gate.
    nearest = torch.where(live > 0, ej.abs(), torch.full_like(ej, math.inf)).amin(dim=1)
    nearest = torch.minimum(nearest, x.e.abs())
    chord = (x.ej.abs() * live).amax(dim=1)
    w = (
        weight
        * ((nearest - onset) / (full - onset)).clamp(0.0, 1.0)
        * (2.0 - chord / intact).clamp(0.0, 1.0)
    )
    return own + w * (mean - own)


def error_basis(
    obs: torch.Tensor,
    names: Sequence[str] = DEFAULT_BASIS,
    errors: _Errors | None = None,
    pull_boost: Sequence[float] | None = None,
    fleet_radial: Sequence[float] | None = None,
) -> torch.Tensor:
    """The named vectors of :data:`BASIS` for each raw observation row:
    (B, O) → (B, len(names), 3).

    Every one of them is zero when the agent and its live, valid neighbours are at rest in
    the formation (each distance error zero, each neighbour farther than the 1 m margin),
    so any combination of them is too. `errors`: the rows' :class:`_Errors`, if the caller
    has them already. `pull_boost` (gain, onset, ramp): in ``pull`` and
    ``pull_tangential``, the term of a neighbour closer than desired by more than onset m
    is multiplied by up to gain, reached onset + ramp m too close (linearly in between; see
    :class:`ErrorBasisPolicy`). `fleet_radial` (weight, onset, full, intact):
    ``target_error`` blended with the fleet's mean radial error while every agent in view is
    off the ring and the formation intact (:class:`ErrorBasisPolicy`). Both leave every
    vector zero in the formation."""
    _check_basis(names)
    boost = check_pull_boost(pull_boost)
    fleet = check_fleet_radial(fleet_radial)
    o = obs
    x = _Errors(o) if errors is None else errors
    need = set(names)
    # The vectors some others are made from.
    for derived, base in (
        ("pull_tangential", "pull"),
        ("pull_tangential_direction", "pull_direction"),
        ("ring_angle_single", "ring_angle"),
        ("ring_angle_failure", "ring_angle"),
    ):
        if derived in need:
            need.add(base)

    def across(w: torch.Tensor) -> torch.Tensor:
        return w - (w * x.u).sum(dim=1, keepdim=True) * x.u

    v: dict[str, torch.Tensor] = {
        "target_error": x.e * x.u if fleet is None else _fleet_radial(x, fleet),
        "target_direction": x.e * x.u / x.e.abs().clamp_min(SATURATION),
        "velocity": o[:, _OWN["velocity"]],
        "target_velocity": o[:, _OWN["target_velocity"]],
    }
    if x.k:
        # Only what is asked for: the basis is evaluated on every PPO minibatch.
        if "pull" in need:
            ej = x.ej
            if boost is not None:
                gain, onset, ramp = boost
                ej = ej * (1.0 + (gain - 1.0) * ((-ej - onset) / ramp).clamp(0.0, 1.0))
            v["pull"] = (ej * x.uj * x.mask).sum(dim=1)
        if "pull_direction" in need:
            sat = x.ej / x.ej.abs().clamp_min(SATURATION)
            v["pull_direction"] = (sat * x.uj * x.mask).sum(dim=1)
        if "relative_velocity" in need:
            v["relative_velocity"] = (x.s[..., _SLOT["rel_vel"]] * x.mask).sum(dim=1)
        if "proximity" in need:
            close = (1.0 - x.dj / _PROXIMITY_MARGIN).clamp_min(0.0) ** 2
            v["proximity"] = -(close * x.uj * x.mask).sum(dim=1)
        if "ring_angle" in need:
            d_p = o[:, _OWN["target_distance"]]
            v["ring_angle"] = _ring_angle(x.r, x.dist, d_p, x.rel, x.s, x.mask)
        if "ring_angle_single" in need:
            v["ring_angle_single"] = v["ring_angle"] * (x.mask.sum(dim=1) == 1)
        if "ring_angle_failure" in need:
            v["ring_angle_failure"] = v["ring_angle"] * x.sees_failed
    else:
        # No slots: every neighbour term is zero.
        v.update(dict.fromkeys(set(BASIS) - set(v), torch.zeros_like(x.r)))
    if "pull_tangential" in need:
        v["pull_tangential"] = across(v["pull"])
    if "pull_tangential_direction" in need:
        v["pull_tangential_direction"] = across(v["pull_direction"])
    return torch.stack([v[n] for n in names], dim=1)


def guard_mean(
    obs: torch.Tensor, mean: torch.Tensor, guard: float, errors: _Errors | None = None
) -> torch.Tensor:
    """`mean` (B, A) without its part towards each valid neighbour, live or failed, closer
    than `guard` m, slot by slot (nearest first): see :class:`ErrorBasisPolicy`. `errors` as
    in :func:`error_basis`."""
    x = _Errors(obs) if errors is None else errors
    if not x.k:
        return mean
    near, u = _near(x, mean.shape[1], guard)
    for j in range(x.k):
        toward = (mean * u[:, j]).sum(dim=1, keepdim=True).clamp_min(0.0)
        mean = mean - near[:, j, None] * toward * u[:, j]
    return mean


def _near(x: _Errors, a: int, guard: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Which slots hold a valid neighbour closer than `guard` m, (B, K) as 0/1, and the unit
    directions to them in the first `a` action axes, (B, K, a)."""
    # Valid, not alive·valid: a failed member still falls through the fleet's airspace, and
    # no cost term keeps a survivor off it (`cost.failed_as_obstacle` is off by default).
    near = (x.s[..., _SLOT["valid"]] * (x.dj < guard))[..., 0]
    u = x.uj[..., :a]
    return near, u / torch.linalg.vector_norm(u, dim=2, keepdim=True).clamp_min(1e-6)


def keep_off(
    obs: torch.Tensor, action: torch.Tensor, guard: float, errors: _Errors | None = None
) -> torch.Tensor:
    """The action (B, A) nearest to `action` that steps towards no valid neighbour closer
    than `guard` m: its Euclidean projection onto the cone {a : a·u_j ≤ 0 for each such j}.

    :func:`guard_mean` removes the part towards each near neighbour in turn, which with two
    near neighbours can bring back part of the first; this is exact. The projection is
    `action` itself if it is in the cone, else on a face of it (one constraint active), on
    an edge (two, in 3-D), or zero, so the nearest admissible of those candidates is it."""
    x = _Errors(obs) if errors is None else errors
    if not x.k:
        return action
    near, u = _near(x, action.shape[1], guard)
    if not bool(near.any()):
        return action
    cands = [action.unsqueeze(1)]
    cands.append(action.unsqueeze(1) - (action.unsqueeze(1) * u).sum(2, keepdim=True) * u)
    if action.shape[1] == 3:
        j, k = torch.triu_indices(x.k, x.k, 1)
        w = torch.linalg.cross(u[:, j], u[:, k], dim=2)
        w = w / torch.linalg.vector_norm(w, dim=2, keepdim=True).clamp_min(1e-9)
        cands.append((action.unsqueeze(1) * w).sum(2, keepdim=True) * w)
    cands.append(torch.zeros_like(action).unsqueeze(1))
    c = torch.cat(cands, dim=1)  # (B, C, A)
    toward = torch.einsum("bca,bka->bck", c, u)
    ok = ~((toward > 1e-6) & (near[:, None, :] > 0.5)).any(dim=2)
    gap = torch.linalg.vector_norm(c - action.unsqueeze(1), dim=2)
    best = torch.where(ok, gap, torch.full_like(gap, math.inf)).argmin(dim=1)
    return c[torch.arange(len(c)), best]


#: The displacement bound (m) an action of 1 stands for: the env's `cost.h_box` default
#: (SPEC §4, eq. 6), read from the core. :func:`order_mean` needs the step in metres to know
#: how far round the target it goes; with another `h_box` the policy's own scale is off by as
#: much.
_H_BOX = float(json.loads(_core.resolved_config("fixed_target", 3, "{}"))["cost"]["h_box"])
#: The least arc (m) :func:`order_mean` keeps to a neighbour's ray: `pso.keep_order`'s.
_ORDER_MIN_ARC = 0.1
#: Ring neighbours' chord over d_p below which the ring has more than three members:
#: 2·sin(π/n) is 1.73 for n = 3 and at most 1.41 from n = 4. Three drones are in ring order
#: whichever way round, so, as `pso.keep_order` defaults to n > 3, the guard is for swarms.
_SWARM_CHORD = 1.6


def order_mean(
    obs: torch.Tensor, mean: torch.Tensor, errors: _Errors | None = None
) -> torch.Tensor:
    """`mean` (B, A) with its step round the target limited so that ring neighbours do not
    pass each other: the rule of `pso.keep_order` (``OrderGuard`` in ``rust/planner/cost.rs``)
    applied to one mean action. See :class:`ErrorBasisPolicy`.

    Seen from the target (in the plane), agent i may go at most half-way, less a 0.1 m arc,
    to the ray of each neighbour that bounds it, so two agents that both keep to their half
    of a gap cannot cross; one squeezed between two is sent to the middle. What bounds it:

    - with its two ring neighbours in view (the live ones of least desired distance): those
      two, if i lies between them on the shorter arc **and no other live neighbour lies on
      that arc** — the order there is the ring's. Otherwise i is free, so a fleet whose order
      a jump of the target has scrambled can sort itself out (a guard without that test held
      the scrambled order, and the n = 6 switching target converged in none of 20 runs);
    - otherwise: the nearest live neighbour on each side.

    Only the part of the step across the radius changes (its radial part and any vertical
    one are kept), and only for rings of more than three members. `errors` as in
    :func:`error_basis`."""
    x = _Errors(obs) if errors is None else errors
    if not x.k:
        return mean
    live, ring, swarm = x.ring_members
    if not bool(swarm.any()):
        return mean  # trios only (a batch at n = 3): nothing to guard, no cost
    rad, rhat, that, _, phi = x.around_target
    inf = torch.full_like(phi, math.inf)
    two = ring.sum(dim=1) == 2

    def nearest(sel: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        ahead = torch.where(sel & (phi > 0), phi, inf).amin(dim=1)
        behind = torch.where(sel & (phi < 0), -phi, inf).amin(dim=1)
        return ahead, behind

    r_ahead, r_behind = nearest(ring)
    # 0.2 rad of slack for n = 4, whose ring neighbours are half a turn apart.
    between = two & (r_ahead + r_behind < math.pi + 0.2)
    on_arc = live & ~ring & (phi < r_ahead.unsqueeze(1)) & (phi > -r_behind.unsqueeze(1))
    between &= on_arc.sum(dim=1) == 0
    n_ahead, n_behind = nearest(live)
    ahead = torch.where(between, r_ahead, torch.where(two, inf[:, 0], n_ahead))
    behind = torch.where(between, r_behind, torch.where(two, inf[:, 0], n_behind))
    margin = (_ORDER_MIN_ARC / torch.minimum(rad, x.d_p).clamp_min(1e-3)).clamp(max=math.pi / 2)
    # The sector [lo, hi] of angles (from i's ray) the step may end in (1.4 rad: tan finite);
    # a side with no neighbour is open.
    hi = (0.5 * (ahead - margin)).clamp(max=1.4)
    lo = (-0.5 * (behind - margin)).clamp(min=-1.4)
    squeezed = lo > hi
    mid = 0.5 * (lo + hi)
    hi, lo = torch.where(squeezed, mid, hi), torch.where(squeezed, mid, lo)
    step = _H_BOX * mean[:, :2]
    out_r = (rad + (step * rhat).sum(dim=1)).clamp_min(0.1)  # the step's end, from the target
    across = (step * that).sum(dim=1)
    no_limit = torch.full_like(across, math.inf)
    bounded = across.clamp(
        torch.where(behind.isfinite(), out_r * torch.tan(lo), -no_limit),
        torch.where(ahead.isfinite(), out_r * torch.tan(hi), no_limit),
    )
    bounded = torch.where(swarm, bounded, across)
    out = mean.clone()
    out[:, :2] = mean[:, :2] + ((bounded - across) / _H_BOX).unsqueeze(1) * that
    return out


#: How near the ring (|e_T|, m) an agent is before :func:`order_repair` looks at its order: a
#: ring that has settled, not a fleet still on its way in, whose order the approach sorts out.
_REPAIR_NEAR = 0.3
#: How far (m) inside or outside the ring :func:`order_repair` sends an agent to pass others.
_REPAIR_OFFSET = 0.6


def order_repair(
    obs: torch.Tensor, mean: torch.Tensor, errors: _Errors | None = None
) -> torch.Tensor:
    """`mean` (B, A) with the step of an agent caught out of ring order replaced by one that
    takes it back into its place; rows not caught are returned as they are.

    The index-based cost has local minima in which a ring of more than three settles with a
    member between the wrong neighbours: both ring neighbours of agent i pulled one way and
    pushed the other cancel out, and the 1 m guard keeps i from squeezing past anyone on the
    ring (the fixed target at n = 6, seeds 3, 4, 15 and 16: 19/20 each; docs/TRAINING.md,
    "The order repair"). Seen from the target, i's two ring neighbours cut the circle into
    two arcs. In a ring in order the arc holding i holds no one else. Agent i is **caught**
    when it is near the ring (|e_T| < 0.3 m), both ring neighbours are in view, some other
    live neighbour is on i's own arc, and no one is on the other arc, the empty place i
    belongs in. A caught agent steps at full speed round the target towards that arc, the
    shorter way, and 0.6 m outside the ring if it is farther from the target than the first
    agent in its way, inside otherwise, so that it passes at another radius; the proximity
    guard still applies after. A looser test (both ring neighbours on one side) also fired
    on ordinary approaches and slowed them by seconds; this one left the convergence time of
    the n = 6 runs it did not rescue unchanged (−0.03 s on average). Only for rings of more
    than three members (a trio is in order either way round), like :func:`order_mean`; the
    step's vertical part is kept. `errors` as in :func:`error_basis`."""
    x = _Errors(obs) if errors is None else errors
    if not x.k:
        return mean
    live, ring, swarm = x.ring_members
    candidate = swarm & (x.e[:, 0].abs() < _REPAIR_NEAR) & (ring.sum(dim=1) == 2)
    if not bool(candidate.any()):
        return mean
    rad, rhat, that, b, phi = x.around_target
    # Each neighbour's angle round the target from i, anticlockwise, in [0, 2π).
    turn = 2.0 * math.pi
    a = torch.remainder(phi, turn)
    first = torch.where(ring, a, torch.full_like(a, math.inf)).amin(dim=1)
    last = torch.where(ring, a, torch.full_like(a, -1.0)).amax(dim=1)
    others = live & ~ring
    away = others & (a > first.unsqueeze(1)) & (a < last.unsqueeze(1))  # the arc without i
    caught = candidate & ((others & ~away).sum(dim=1) > 0) & (away.sum(dim=1) == 0)
    if not bool(caught.any()):
        return mean
    ccw = first <= turn - last  # the empty arc is nearer anticlockwise
    on_way = torch.where(ccw.unsqueeze(1), a, turn - a)
    j = torch.where(live, on_way, torch.full_like(a, math.inf)).argmin(dim=1)
    r_j = torch.linalg.vector_norm(b, dim=2)[torch.arange(len(obs)), j]
    goal = x.d_p + torch.where(rad >= r_j, _REPAIR_OFFSET, -_REPAIR_OFFSET)
    radial = ((goal - rad) / _H_BOX).clamp(-1.0, 1.0)
    side = torch.where(ccw, 1.0, -1.0)
    out = mean.clone()
    step = radial.unsqueeze(1) * rhat + side.unsqueeze(1) * that
    out[:, :2] = torch.where(caught.unsqueeze(1), step, mean[:, :2])
    return out


def _factor(g: Any) -> float:
    """A gain as a float, NaN for anything that is not a real number (refused by the caller)."""
    try:
        return float(g)
    except (TypeError, ValueError):
        return math.nan


class ErrorBasisPolicy(ActorCriticPolicy):
    """An actor-critic whose mean action is a learned, state-dependent combination of the
    formation's error vectors (:func:`error_basis`), not a free output.

    The actor's last layer gives one coefficient per vector of :data:`BASIS`, and the mean
    displacement is Σ_k c_k·b_k (its first A components: x, y in 2-D planning). So the action
    is exactly zero in the formation at rest, whatever the network's weights. A free output
    head has to learn that zero: in the earlier general policy its residual (a few
    millimetres of reference) let the two survivors of a member failure drift 0.1–0.2 m off
    the ring over 20 s, and made the last centimetres of the approach slow
    (docs/TRAINING.md, "The error-basis head"). The coefficients start at `basis_init`
    (default :data:`BASIS`'s values, a plain gradient step on the cost), so training starts
    from a fleet that already flies towards the formation. With `squash`, a mean outside the
    [−1, 1] action box is scaled back into it along its own direction instead of being
    clipped per axis by the env. With `guard` g > 0 (m), the part of the mean that points
    towards a valid neighbour closer than g is removed, a failed one included: a drone never
    asks to close in on one that is already near, however strongly the other vectors pull it
    (a gain on the proximity vector cannot guarantee that: it competes with the radial
    error, which is large far out). The deterministic action keeps that promise after the
    env's clip too (:meth:`_predict`, :func:`keep_off`). Nothing changes while every
    neighbour is farther than g, so the policy is still exactly still in the formation.
    With `order_guard`, ring neighbours of a fleet of more than three may not pass each
    other round the target (:func:`order_mean`, the rule of `pso.keep_order`): the one
    structural miss of the unguarded policy at n = 6 was a ring settled with two neighbours
    swapped. In the formation every gap is wider than the guard's margin, so a zero step
    stays zero there too. The order guard also repairs a ring that settled out of order
    anyway (:func:`order_repair`), which never fires in the formation. `gains` (by vector
    name; 1 for any not named) multiply the learned coefficients before they combine the
    vectors: a calibration of a trained policy, set at deployment (:meth:`set_gains`;
    ``train_ppo.deploy_guards``) and saved with it, which keeps the action zero in the
    formation at rest. The general policy is trained without and deployed with 1.25 on
    ``target_error`` and 1.7 on ``velocity`` (docs/TRAINING.md, "The deployed damping" and
    "The radial gain"). `pull_boost` (gain, onset, ramp; :func:`error_basis`), also set at
    deployment (:meth:`set_pull_boost`), multiplies the chord pull of a neighbour much closer
    than desired: when the switching target jumps 3 m, the drones head for the near side of
    the new ring, and with the learned pull the triangle shrinks by up to 1 m on the way and
    opens again only on the ring. The shipped policy has none: (2, 0.6, 0.3) made the
    switching target faster but the fixed target's oscillation worse on other seeds
    (docs/TRAINING.md, "Deployment probes after the order repair"). `fleet_radial` (weight,
    onset, full, intact), also set at deployment (:meth:`set_fleet_radial`), mends that
    collapse at its cause. While every agent in view
    (itself and its live, valid neighbours) is more than onset m off the ring, and no chord
    in view is more than intact m off its length, the radial vector is blended with the mean
    of their radial error vectors, reaching `weight` at full m. That mean is what the
    fleet's errors have in common, a translation of the whole formation: after a jump the
    drones move together instead of each to its nearest point of the new ring. The blend
    fades out as the first of them nears the ring, so the settling is the learned one, and
    out as the formation breaks (to zero at 2·intact), so a fleet still forming from
    scattered starts flies as trained; every vector stays zero in the formation. The shipped
    policy has (1, 0.2, 0.6, 0.3) (docs/TRAINING.md, "The fleet radial"). Use it with
    :class:`FormationFeatures`, which reads the same raw observation."""

    def __init__(
        self,
        *args: Any,
        basis: Sequence[str] = DEFAULT_BASIS,
        basis_init: Sequence[float] | None = None,
        squash: bool = False,
        guard: float = 0.0,
        order_guard: bool = False,
        gains: Mapping[str, float] | None = None,
        pull_boost: Sequence[float] | None = None,
        fleet_radial: Sequence[float] | None = None,
        **kwargs: Any,
    ):
        self.basis = tuple(basis)
        self.squash = bool(squash)
        self.guard = float(guard)
        self.order_guard = bool(order_guard)
        if not (math.isfinite(self.guard) and self.guard >= 0.0):
            raise ValueError(f"guard must be a distance ≥ 0 m; got {guard!r}")
        _check_basis(self.basis)
        self.basis_init = (
            [BASIS[n] for n in self.basis] if basis_init is None else [float(c) for c in basis_init]
        )
        if len(self.basis_init) != len(self.basis):
            raise ValueError(
                f"basis_init needs {len(self.basis)} coefficients (one per vector of "
                f"{list(self.basis)}), got {list(basis_init or [])}"
            )
        if not all(math.isfinite(c) for c in self.basis_init):
            raise ValueError(f"basis_init must be finite numbers; got {self.basis_init}")
        self.set_gains(gains)
        self.set_pull_boost(pull_boost)
        self.set_fleet_radial(fleet_radial)
        super().__init__(*args, **kwargs)

    def set_pull_boost(self, boost: Sequence[float] | None) -> None:
        """From now on multiply the chord pull of a neighbour closer than desired by more than
        onset m by up to gain (`boost` = (gain ≥ 1, onset ≥ 0 m, ramp > 0 m); None for none):
        see :func:`error_basis`."""
        self.pull_boost = check_pull_boost(boost)

    def set_fleet_radial(self, spec: Sequence[float] | None) -> None:
        """From now on blend the radial vector with the fleet's mean radial error while every
        agent in view is off the ring and the formation intact (`spec` = (weight 0–1,
        onset ≥ 0 m, full > onset m, intact > 0 m); None for none): see
        :class:`ErrorBasisPolicy`."""
        self.fleet_radial = check_fleet_radial(spec)

    def set_gains(self, gains: Mapping[str, float] | None) -> None:
        """Multiply the learned coefficients of the named vectors by these factors from now
        on (finite, ≥ 0; the vectors not named keep theirs; None or {} for none)."""
        gains = dict(gains or {})
        unknown = [n for n in gains if n not in self.basis]
        if unknown:
            raise ValueError(
                f"gains name vectors {unknown} that are not in this policy's basis "
                f"{list(self.basis)}"
            )
        factors = {n: _factor(g) for n, g in gains.items()}
        bad = {n: gains[n] for n, f in factors.items() if not (math.isfinite(f) and f >= 0.0)}
        if bad:
            raise ValueError(f"gains must be finite factors ≥ 0; got {bad}")
        self.gains = factors
        # One factor per coefficient, or None: a policy without gains computes nothing more.
        self._gain = (
            torch.tensor([self.gains.get(n, 1.0) for n in self.basis]) if self.gains else None
        )

    def _build(self, lr_schedule: Any) -> None:
        super()._build(lr_schedule)
        if not isinstance(self.action_dist, DiagGaussianDistribution):
            raise ValueError("ErrorBasisPolicy needs a continuous (Box) action space")
        self.action_dim = int(self.action_space.shape[0])
        if not 1 <= self.action_dim <= 3:
            raise ValueError(f"ErrorBasisPolicy acts in 1–3 dimensions, not {self.action_dim}")
        self.action_net = nn.Linear(self.mlp_extractor.latent_dim_pi, len(self.basis))
        nn.init.orthogonal_(self.action_net.weight, gain=0.01)
        with torch.no_grad():
            self.action_net.bias.copy_(torch.tensor(self.basis_init))
        # The optimiser was made over the replaced head: make it again over the new one.
        self.optimizer = self.optimizer_class(
            self.parameters(), lr=lr_schedule(1), **self.optimizer_kwargs
        )

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data["basis"] = self.basis
        data["basis_init"] = self.basis_init
        data["squash"] = self.squash
        data["guard"] = self.guard
        data["order_guard"] = self.order_guard
        data["gains"] = dict(self.gains)
        data["pull_boost"] = None if self.pull_boost is None else list(self.pull_boost)
        data["fleet_radial"] = None if self.fleet_radial is None else list(self.fleet_radial)
        return data

    def _distribution(self, obs: torch.Tensor, latent_pi: torch.Tensor) -> Distribution:
        obs = obs.float()
        mean = self._mean(obs, latent_pi, _Errors(obs))
        return self.action_dist.proba_distribution(mean, self.log_std)

    def _mean(self, obs: torch.Tensor, latent_pi: torch.Tensor, errors: _Errors) -> torch.Tensor:
        """The distribution's mean; `errors` (one computation for the basis and the guards)
        of the float rows `obs`."""
        coeff = self.action_net(latent_pi)
        if self._gain is not None:
            coeff = coeff * self._gain.to(coeff)
        basis = error_basis(obs, self.basis, errors, self.pull_boost, self.fleet_radial)
        basis = basis[..., : self.action_dim]
        mean = torch.einsum("bk,bkd->bd", coeff, basis)
        if self.squash:
            # Into the action box along its own direction: clipping each axis on its own
            # turns a long radial step plus a small tangential one into a diagonal.
            mean = mean / mean.abs().amax(dim=1, keepdim=True).clamp_min(1.0)
        if self.order_guard:
            mean = order_repair(obs, order_mean(obs, mean, errors), errors)
        if self.guard > 0.0:
            # Last: keeping off a near neighbour outranks keeping the order.
            mean = guard_mean(obs, mean, self.guard, errors)
        return mean

    def _predict(self, observation: torch.Tensor, deterministic: bool = False) -> torch.Tensor:
        """The action. Deterministic with the proximity guard on, it keeps off near
        neighbours in the step the drone will take, not only in the mean.

        The env clips each axis of an action into [−1, 1], and a mean far outside the box is
        usual on the way in. The clip turns a guarded mean and can bring back part of what
        the guard removed: in the n = 6 member failure (seed 1, run 11) two survivors 0.85 m
        apart each stepped 1.0 action units towards the other although their guarded means
        had nothing towards it, and they came within 0.31 m. So the distribution's mean is
        clipped as the env would clip it, then projected onto the actions that step towards
        no near neighbour (:func:`keep_off`), then scaled back into the box along its own
        direction (which keeps it admissible). Where no neighbour is near, this is the
        clipped mean, the action the env would take anyway. Training samples around the
        unclipped mean of :meth:`_distribution`, so the recipe's gradients are unchanged.

        Observations with NaN, inf or values beyond ±``OBS_LIMIT`` (where the float32
        error vectors overflow to NaN actions) raise :class:`~uav_env.NonFiniteError`."""
        if not bool((observation.abs() <= OBS_LIMIT).all()):  # False for NaN too
            check_observations(observation.detach().cpu().numpy())
        if not deterministic or self.guard <= 0.0:
            return super()._predict(observation, deterministic)
        features = super(ActorCriticPolicy, self).extract_features(
            observation, self.pi_features_extractor
        )
        obs = observation.float()
        errors = _Errors(obs)
        mean = self._mean(obs, self.mlp_extractor.forward_actor(features), errors)
        mean = keep_off(obs, mean.clamp(-1.0, 1.0), self.guard, errors)
        return mean / mean.abs().amax(dim=1, keepdim=True).clamp_min(1.0)

    def _latents(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        features = self.extract_features(obs)
        if self.share_features_extractor:
            return self.mlp_extractor(features)
        pi_features, vf_features = features
        return (
            self.mlp_extractor.forward_actor(pi_features),
            self.mlp_extractor.forward_critic(vf_features),
        )

    def forward(
        self, obs: torch.Tensor, deterministic: bool = False
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        latent_pi, latent_vf = self._latents(obs)
        distribution = self._distribution(obs, latent_pi)
        actions = distribution.get_actions(deterministic=deterministic)
        log_prob = distribution.log_prob(actions)
        return actions.reshape((-1, *self.action_space.shape)), self.value_net(latent_vf), log_prob

    def evaluate_actions(
        self, obs: torch.Tensor, actions: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
        latent_pi, latent_vf = self._latents(obs)
        distribution = self._distribution(obs, latent_pi)
        return self.value_net(latent_vf), distribution.log_prob(actions), distribution.entropy()

    def get_distribution(self, obs: torch.Tensor) -> Distribution:
        features = super(ActorCriticPolicy, self).extract_features(obs, self.pi_features_extractor)
        return self._distribution(obs, self.mlp_extractor.forward_actor(features))
