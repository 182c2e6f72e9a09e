"""Feature extractors for SB3 policies on uav_env observations.

:class:`FormationFeatures` turns an agent's raw local observation (``rust/observe.rs``: its own
block, then K neighbour slots, nearest first) into the quantities the paper's cost is made of —
the distance errors to the target ring and to each neighbour, along their directions — and
pools the neighbour slots symmetrically. Both matter for a learned policy to be as precise as
the planner; see the class docstring and docs/TRAINING.md for the measurements.

Needs torch and stable-baselines3 (``pip install -e .[sb3]``).
"""

from __future__ import annotations

import gymnasium as gym
import torch
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
from torch import nn

from uav_env import _core

__all__ = ["OWN_DIM", "SLOT_DIM", "FormationFeatures", "slot_count"]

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
        r = o[:, _OWN["target_offset"]]
        dist = torch.linalg.vector_norm(r, dim=1, keepdim=True).clamp_min(1e-6)
        u = r / dist
        e = dist - o[:, _OWN["target_distance"]]
        # v_i, q_i, ω_i and the target velocity are contiguous in the row.
        motion = slice(_OWN["velocity"].start, _OWN["target_velocity"].stop)
        own = torch.cat([e * u, e, u, o[:, motion], o[:, _OWN["last_h"]]], dim=1)
        if self.k == 0:
            return own
        s = o[:, OWN_DIM:].reshape(-1, self.k, SLOT_DIM)
        rel = s[..., _SLOT["rel_pos"]]
        dj = torch.linalg.vector_norm(rel, dim=2, keepdim=True).clamp_min(1e-6)
        mask = s[..., _SLOT["alive"]] * s[..., _SLOT["valid"]]
        uj = rel / dj
        ej = dj - s[..., _SLOT["desired"]]
        pull = ej * uj * mask
        feats = torch.cat(
            [pull, uj * mask, ej * mask, s[..., _SLOT["rel_vel"]], torch.exp(-dj) * mask, mask], 2
        )
        pooled = (self.phi(feats) * mask).sum(dim=1)
        return torch.cat([own, pull.sum(dim=1), pooled], dim=1)
