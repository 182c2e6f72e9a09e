"""The exception tree of uav_env.

Every error the library raises on bad input derives from :class:`UavEnvError` and also from
the matching builtin, so ``except ValueError`` keeps working in user code.
"""

from __future__ import annotations

__all__ = [
    "ConfigError",
    "InputTypeError",
    "InternalError",
    "MemoryLimitError",
    "NonFiniteError",
    "ReplayError",
    "ReplayVersionError",
    "ShapeError",
    "StateError",
    "UavEnvError",
    "UnknownAgentError",
    "UnknownArgumentError",
    "UnknownScenarioError",
]


class UavEnvError(Exception):
    """Root of every error raised by uav_env for bad input or misuse."""


class ConfigError(UavEnvError, ValueError):
    """A configuration value is unknown, out of range or inconsistent."""


class UnknownScenarioError(ConfigError):
    """A scenario name or Gymnasium id that is not registered; the message lists the valid ones."""


class UnknownArgumentError(ConfigError, TypeError):
    """A constructor got a keyword argument that is neither its own nor a configuration field.

    Also a ``TypeError`` whose message has Python's own wording ("got an unexpected keyword
    argument 'x'"): libraries probe optional keywords that way (TorchRL's ``GymEnv`` retries
    without ``frameskip`` on exactly that error).
    """


class ShapeError(UavEnvError, ValueError):
    """An input array has the wrong shape; the message names the expected one."""


class NonFiniteError(UavEnvError, ValueError):
    """An input holds NaN or infinity."""


class InputTypeError(UavEnvError, TypeError):
    """An input has the wrong type or dtype (e.g. strings where numbers are expected)."""


class UnknownAgentError(UavEnvError, ValueError):
    """An action dict names agents that are not in the env, or misses live ones."""


class MemoryLimitError(UavEnvError, MemoryError):
    """A request needs more memory than the limit or the system allows (a batch of too many
    fleets or agents); the message gives the estimate. Nothing was built."""


class InternalError(UavEnvError, RuntimeError):
    """A bug inside the core (a Rust panic, caught at the boundary instead of aborting or
    raising ``PanicException``). An env that raised it refuses to step until ``reset()``."""


class StateError(UavEnvError, RuntimeError):
    """A call that is not valid now, e.g. stepping before reset or after every agent is done."""


class ReplayError(UavEnvError, ValueError):
    """A replay file that cannot be used: missing, not a replay, corrupted, truncated or
    inconsistent, or a replay that cannot be re-simulated; the message names the problem."""


class ReplayVersionError(ReplayError):
    """A replay file written in a format version this uav_env cannot read; the message names
    the file's version and the supported one."""
