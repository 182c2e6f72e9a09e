"""The module paths of uav_env 0.1's flat layout, kept importable, and short public paths.

``uav_env.env``, ``uav_env.vector``, ``uav_env.policies`` ... moved into ``uav_env.envs``,
``uav_env.eval`` and ``uav_env.learn``. Each old path is an *alias* of its new module (the
same module object, so classes, private helpers and monkeypatching are shared), not a copy:
an old path loads its module only when imported, so ``import uav_env`` still does not import
stable-baselines3, Ray or torch. ``uav_env.torchrl`` is the short path of
``uav_env.envs.torchrl`` in the same way.
"""

from __future__ import annotations

import importlib
import importlib.abc
import importlib.machinery
import importlib.util
import sys
from types import CodeType, ModuleType

__all__ = ["MOVED_MODULES", "SHORT_PATHS", "install"]

#: Old module path → new module path.
MOVED_MODULES: dict[str, str] = {
    "uav_env.env": "uav_env.envs.pettingzoo",
    "uav_env.gym_env": "uav_env.envs.gymnasium",
    "uav_env.vector": "uav_env.envs.sb3",
    "uav_env.rllib": "uav_env.envs.rllib",
    "uav_env.registration": "uav_env.envs.registration",
    "uav_env.experiments": "uav_env.eval.experiments",
    "uav_env.evaluate": "uav_env.eval.evaluate",
    "uav_env.cli": "uav_env.eval.cli",
    "uav_env.features": "uav_env.learn.features",
    "uav_env.policies": "uav_env.learn.policies",
}
#: Short public paths of modules that live deeper in the package.
SHORT_PATHS: dict[str, str] = {"uav_env.torchrl": "uav_env.envs.torchrl"}

_ALIASES: dict[str, str] = {**MOVED_MODULES, **SHORT_PATHS}


class _AliasLoader(importlib.abc.Loader):
    """Loads an old path as the already-importable module at its new path."""

    def __init__(self, target: str) -> None:
        self.target = target
        self._own_spec: importlib.machinery.ModuleSpec | None = None

    def create_module(self, spec: importlib.machinery.ModuleSpec) -> ModuleType:
        module = importlib.import_module(self.target)
        self._own_spec = module.__spec__
        return module

    def exec_module(self, module: ModuleType) -> None:
        # The target module ran when create_module imported it. The import system has just
        # stamped the alias's spec on it: give it back its own, so reload, pickling by
        # reference and multiprocessing see the module where it lives.
        module.__spec__ = self._own_spec

    def get_code(self, fullname: str) -> CodeType | None:
        # ``python -m uav_env.cli`` (runpy) runs the new module's code as __main__.
        spec = importlib.util.find_spec(self.target)
        if spec is None or spec.loader is None:
            return None
        # get_code is InspectLoader's, not Loader's; the loaders find_spec gives here have it.
        return spec.loader.get_code(self.target)  # type: ignore[attr-defined]

    def is_package(self, fullname: str) -> bool:
        return False


class _AliasFinder(importlib.abc.MetaPathFinder):
    def find_spec(
        self, fullname: str, path: object = None, target: object = None
    ) -> importlib.machinery.ModuleSpec | None:
        new = _ALIASES.get(fullname)
        if new is None:
            return None
        return importlib.machinery.ModuleSpec(fullname, _AliasLoader(new))


def install() -> None:
    """Make every old path importable (idempotent).

    Old paths whose new module is already imported are bound at once, so importing one later
    does not rebind the package attribute: ``uav_env.env`` stays the PettingZoo AEC factory
    function even after ``import uav_env.env`` (which gives the module, as it always did).
    """
    for old, new in _ALIASES.items():
        if old not in sys.modules and new in sys.modules:
            sys.modules[old] = sys.modules[new]
    if not any(isinstance(f, _AliasFinder) for f in sys.meta_path):
        sys.meta_path.append(_AliasFinder())
