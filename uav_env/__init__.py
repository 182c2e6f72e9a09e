"""uav_env: fast, faithful multi-UAV reinforcement-learning environments.

Batched quaternion quadrotor fleets simulated in Rust, with the local controllers and the
distributed PSO path planner of Liu et al., "A multi-UAV distributed path planning algorithm"
(Telecommunication Engineering, 2023).
"""

from __future__ import annotations

from uav_env import _compat, experts
from uav_env._core import __version__, simd_level, simd_levels
from uav_env.batch import EXPERTS, SCENARIOS, STATUS, STATUS_NAMES, FleetBatch, resolved_config
from uav_env.envs.gymnasium import UavGymEnv, UavGymVectorEnv, UavVectorEnv
from uav_env.envs.pettingzoo import UavParallelEnv, env, parallel_env
from uav_env.envs.registration import GYM_IDS, register_envs
from uav_env.errors import (
    ConfigError,
    InputTypeError,
    InternalError,
    MemoryLimitError,
    NonFiniteError,
    ReplayError,
    ReplayVersionError,
    ShapeError,
    StateError,
    UavEnvError,
    UnknownAgentError,
    UnknownArgumentError,
    UnknownScenarioError,
)
from uav_env.render import FleetRenderer, record_episode

__all__ = [
    "EXPERTS",
    "GYM_IDS",
    "SCENARIOS",
    "STATUS",
    "STATUS_NAMES",
    "ConfigError",
    "FleetBatch",
    "FleetRenderer",
    "InputTypeError",
    "InternalError",
    "MemoryLimitError",
    "NonFiniteError",
    "ReplayError",
    "ReplayVersionError",
    "ShapeError",
    "StateError",
    "UavEnvError",
    "UavGymEnv",
    "UavGymVectorEnv",
    "UavParallelEnv",
    "UavVectorEnv",
    "UnknownAgentError",
    "UnknownArgumentError",
    "UnknownScenarioError",
    "__version__",
    "env",
    "experts",
    "parallel_env",
    "record_episode",
    "register_envs",
    "resolved_config",
    "simd_level",
    "simd_levels",
]

register_envs()
# The 0.1 module paths (uav_env.env, uav_env.vector, ...) stay importable as aliases.
_compat.install()


def __getattr__(name: str) -> object:
    # The SB3 VecEnv (uav_env.vec_env, uav_env.UavSB3VecEnv and its 0.1 name UavVecEnv) loads
    # lazily, and stays out of __all__: importing stable-baselines3 imports torch (seconds),
    # and SB3 is an extra.
    if name in ("UavSB3VecEnv", "UavVecEnv", "vec_env"):
        from uav_env.envs import sb3

        return getattr(sb3, name)
    if name == "torchrl":  # uav_env.torchrl without importing it first (the [torchrl] extra)
        import importlib

        return importlib.import_module("uav_env.torchrl")
    raise AttributeError(f"module 'uav_env' has no attribute {name!r}")
