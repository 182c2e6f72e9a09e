"""uav_env: fast, faithful multi-UAV reinforcement-learning environments.

Batched quaternion quadrotor fleets simulated in Rust, with the local controllers and the
distributed PSO path planner of Liu et al., "A multi-UAV distributed path planning algorithm"
(Telecommunication Engineering, 2023).
"""

from __future__ import annotations

from uav_env._core import __version__
from uav_env.batch import EXPERTS, SCENARIOS, STATUS, FleetBatch, resolved_config
from uav_env.env import UavParallelEnv, env, parallel_env
from uav_env.errors import (
    ConfigError,
    InputTypeError,
    NonFiniteError,
    ReplayError,
    ReplayVersionError,
    ShapeError,
    StateError,
    UavEnvError,
    UnknownAgentError,
    UnknownScenarioError,
)
from uav_env.gym_env import UavGymEnv, UavVectorEnv
from uav_env.registration import GYM_IDS, register_envs
from uav_env.render import FleetRenderer, record_episode

__all__ = [
    "EXPERTS",
    "GYM_IDS",
    "SCENARIOS",
    "STATUS",
    "ConfigError",
    "FleetBatch",
    "FleetRenderer",
    "InputTypeError",
    "NonFiniteError",
    "ReplayError",
    "ReplayVersionError",
    "ShapeError",
    "StateError",
    "UavEnvError",
    "UavGymEnv",
    "UavParallelEnv",
    "UavVectorEnv",
    "UnknownAgentError",
    "UnknownScenarioError",
    "__version__",
    "env",
    "parallel_env",
    "record_episode",
    "register_envs",
    "resolved_config",
]

register_envs()


def __getattr__(name: str) -> object:
    # The SB3 VecEnv (uav_env.vec_env, uav_env.UavVecEnv) loads lazily, and stays out of
    # __all__: importing stable-baselines3 imports torch (seconds), and SB3 is an extra.
    if name in ("UavVecEnv", "vec_env"):
        from uav_env import vector

        return getattr(vector, name)
    raise AttributeError(f"module 'uav_env' has no attribute {name!r}")
