"""Gymnasium ids of the uav_env scenarios (registered when ``uav_env`` is imported).

======================================  ====================
id                                      scenario
======================================  ====================
``uav_env/FixedTarget-v0``              ``fixed_target``
``uav_env/SwitchingTarget-v0``          ``switching_target``
``uav_env/Disturbance-v0``              ``disturbance``
``uav_env/MovingTarget-v0``             ``moving_target``
``uav_env/MemberFailure-v0``            ``member_failure``
======================================  ====================

``gymnasium.make(id, n_agents=..., seed=..., **config)`` builds
:class:`~uav_env.envs.gymnasium.UavGymEnv`; ``gymnasium.make_vec(id, num_envs=E,
vectorization_mode="vector_entry_point", ...)`` builds the native
:class:`~uav_env.envs.gymnasium.UavGymVectorEnv`.
"""

from __future__ import annotations

import gymnasium

__all__ = ["GYM_IDS", "register_envs"]

#: Gymnasium id → scenario name.
GYM_IDS: dict[str, str] = {
    "uav_env/FixedTarget-v0": "fixed_target",
    "uav_env/SwitchingTarget-v0": "switching_target",
    "uav_env/Disturbance-v0": "disturbance",
    "uav_env/MovingTarget-v0": "moving_target",
    "uav_env/MemberFailure-v0": "member_failure",
}


def register_envs() -> None:
    """Register every id of :data:`GYM_IDS` with Gymnasium (idempotent)."""
    for env_id, scenario in GYM_IDS.items():
        if env_id in gymnasium.registry:
            continue
        gymnasium.register(
            id=env_id,
            entry_point="uav_env.envs.gymnasium:UavGymEnv",
            vector_entry_point="uav_env.envs.gymnasium:UavGymVectorEnv",
            kwargs={"scenario": scenario},
        )
