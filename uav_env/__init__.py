"""uav_env: fast, faithful multi-UAV reinforcement-learning environments.

Batched quaternion quadrotor fleets simulated in Rust, with the local controllers and the
distributed PSO path planner of Liu et al., "A multi-UAV distributed path planning algorithm"
(Telecommunication Engineering, 2023).
"""

from __future__ import annotations

from uav_env._core import __version__
from uav_env.batch import EXPERTS, SCENARIOS, STATUS, FleetBatch, resolved_config
from uav_env.errors import (
    ConfigError,
    InputTypeError,
    NonFiniteError,
    ShapeError,
    StateError,
    UavEnvError,
    UnknownAgentError,
    UnknownScenarioError,
)

__all__ = [
    "EXPERTS",
    "SCENARIOS",
    "STATUS",
    "ConfigError",
    "FleetBatch",
    "InputTypeError",
    "NonFiniteError",
    "ShapeError",
    "StateError",
    "UavEnvError",
    "UnknownAgentError",
    "UnknownScenarioError",
    "__version__",
    "resolved_config",
]
