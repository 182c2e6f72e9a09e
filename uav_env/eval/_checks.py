"""Checks of the command line's values, made before a command simulates anything.

The numeric ones are argparse ``type=`` functions (a bad value is a usage error, exit 2); the
output-path ones raise :class:`~uav_env.ConfigError` naming the flag, which ``uav-env`` reports
as ``uav-env: error: ...`` with exit 2.
"""

from __future__ import annotations

import argparse
import math
import os
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TypeVar

from uav_env.errors import ConfigError

__all__ = [
    "DefaultsFormatter",
    "check_out_dir",
    "check_out_file",
    "finite_float",
    "finite_non_negative_float",
    "finite_positive_float",
    "non_negative_int",
    "positive_int",
    "positive_unit_float",
    "seed_int",
    "unit_interval_float",
]


_N = TypeVar("_N", int, float)


def _number(text: str, parse: Callable[[str], _N], ok: Callable[[_N], bool], expected: str) -> _N:
    """`text` parsed by `parse` (int or float), finite and passing `ok`, or the argparse
    error saying what was expected."""
    try:
        value: _N | None = parse(text)
    except ValueError:
        value = None
    finite = not isinstance(value, float) or math.isfinite(value)
    if value is None or not finite or not ok(value):
        raise argparse.ArgumentTypeError(f"{text!r}: expected {expected}")
    return value


def positive_int(text: str) -> int:
    """An integer ≥ 1 (argparse ``type=``)."""
    return _number(text, int, lambda v: v >= 1, "a positive integer (≥ 1)")


def non_negative_int(text: str) -> int:
    """An integer ≥ 0 (argparse ``type=``)."""
    return _number(text, int, lambda v: v >= 0, "a non-negative integer (≥ 0)")


def seed_int(text: str) -> int:
    """A seed in [0, 2**32) (argparse ``type=``): what numpy's legacy seeding, and so SB3,
    BenchMARL and RLlib, accept."""
    return _number(text, int, lambda v: 0 <= v < 2**32, "an integer seed in [0, 2**32)")


def finite_float(text: str) -> float:
    """A finite number (argparse ``type=``)."""
    return _number(text, float, lambda v: True, "a finite number")


def finite_non_negative_float(text: str) -> float:
    """A finite number ≥ 0 (argparse ``type=``)."""
    return _number(text, float, lambda v: v >= 0, "a finite number ≥ 0")


def finite_positive_float(text: str) -> float:
    """A finite number > 0 (argparse ``type=``)."""
    return _number(text, float, lambda v: v > 0, "a finite number > 0")


def unit_interval_float(text: str) -> float:
    """A number in [0, 1] (argparse ``type=``)."""
    return _number(text, float, lambda v: 0.0 <= v <= 1.0, "a number in [0, 1]")


def positive_unit_float(text: str) -> float:
    """A number in (0, 1] (argparse ``type=``), e.g. a discount factor."""
    return _number(text, float, lambda v: 0.0 < v <= 1.0, "a number in (0, 1]")


def _writable_dir(d: Path, flag: str, value: str | Path) -> None:
    if not d.is_dir():
        raise ConfigError(f"{flag} {str(value)!r}: {d} is not a directory")
    if not os.access(d, os.W_OK | os.X_OK):
        raise ConfigError(f"{flag} {str(value)!r}: the directory {d} is not writable")


def check_out_file(path: str | Path, flag: str, suffixes: Sequence[str] | None = None) -> Path:
    """`path` can be written as a file: its directory exists and is writable, it is not a
    directory itself, and (with `suffixes`) it ends in one of them. Creates nothing."""
    p = Path(path)
    if suffixes is not None and p.suffix.lower() not in suffixes:
        raise ConfigError(
            f"{flag} {str(path)!r}: expected a path ending in {' or '.join(suffixes)}"
        )
    if p.is_dir():
        raise ConfigError(f"{flag} {str(path)!r} is a directory; expected a file path")
    parent = p.parent
    if not parent.exists():
        raise ConfigError(
            f"{flag} {str(path)!r}: the directory {parent} does not exist; create it first"
        )
    _writable_dir(parent, flag, path)
    return p


def check_out_dir(path: str | Path, flag: str, *, create: bool = False) -> Path:
    """`path` is a writable directory or one can be made there (its nearest existing ancestor
    is a writable directory). With `create`, makes it (and its parents)."""
    p = Path(path)
    if p.exists():
        if not p.is_dir():
            raise ConfigError(
                f"{flag} {str(path)!r} is not a directory; expected a directory to write into"
            )
        _writable_dir(p, flag, path)
    else:
        ancestor = Path(os.path.abspath(p)).parent
        while not ancestor.exists() and ancestor != ancestor.parent:
            ancestor = ancestor.parent
        if not ancestor.is_dir():
            raise ConfigError(
                f"{flag} {str(path)!r}: cannot make a directory there, {ancestor} is not a "
                "directory"
            )
        if not os.access(ancestor, os.W_OK | os.X_OK):
            raise ConfigError(
                f"{flag} {str(path)!r}: cannot make a directory there, {ancestor} is not writable"
            )
    if create:
        try:
            p.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise ConfigError(f"{flag} {str(path)!r}: cannot make the directory: {e}") from None
    return p


class DefaultsFormatter(argparse.HelpFormatter):
    """Ends an option's help with its default, so that ``--help`` is the reference (``uav-env
    CMD`` and the scripts in examples/); not for switches, defaults of None or [] (they mean
    "not given"), nor where the help already says it."""

    def _get_help_string(self, action: argparse.Action) -> str | None:
        text, d = action.help or "", action.default
        if action.nargs == 0 or d is None or d is argparse.SUPPRESS or "default" in text:
            return action.help
        if isinstance(d, list):
            if not d:
                return action.help
            d = " ".join(map(str, d))
        return f"{text} (default: {d})"
