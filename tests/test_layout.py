"""The package layout: every 0.1 import path and name still works, as the same objects."""

from __future__ import annotations

import importlib
import io
import os
import pickle
import subprocess
import sys
from pathlib import Path

import gymnasium as gym
import pytest

import uav_env
from uav_env._compat import MOVED_MODULES
from uav_env.envs.gymnasium import UavGymVectorEnv

# Old path → names user code imported from it (0.1).
OLD_NAMES: dict[str, tuple[str, ...]] = {
    "uav_env.env": ("UavParallelEnv", "env", "parallel_env", "fleet_spaces", "check_agent_action"),
    "uav_env.gym_env": ("UavGymEnv", "UavVectorEnv"),
    "uav_env.registration": ("GYM_IDS", "register_envs"),
    "uav_env.experiments": (
        "PAPER_FIGURES",
        "Trace",
        "markdown_table",
        "run_metrics",
        "simulate",
        "summarise",
    ),
    "uav_env.evaluate": ("evaluate", "final_errors", "summary_row", "comparison_callback", "main"),
    "uav_env.cli": ("build_parser", "main"),
    "uav_env.policies": ("SB3Policy", "load_policy", "load_shipped_policy", "shipped_policy_path"),
    "uav_env.vector": (
        "MixedVecEnv",
        "ReadOnlyInfo",
        "UavVecEnv",
        "_part_seed",
        "mixed_vec_env",
        "vec_env",
    ),
    "uav_env.features": ("OWN_DIM", "SLOT_DIM", "FormationFeatures", "slot_count"),
    "uav_env.rllib": ("FleetMultiAgentEnv", "PettingZooFleetEnv", "load_policy", "ppo_config"),
}
# The library an old module needs (its tests skip without it, as the module's own do).
NEEDS = {"uav_env.vector": "stable_baselines3", "uav_env.features": "torch", "uav_env.rllib": "ray"}


def test_every_moved_module_is_listed() -> None:
    assert set(OLD_NAMES) == set(MOVED_MODULES)


@pytest.mark.parametrize("old", sorted(OLD_NAMES))
def test_old_module_path_is_the_new_module(old: str) -> None:
    if old in NEEDS:
        pytest.importorskip(NEEDS[old])
    mod = importlib.import_module(old)
    new = importlib.import_module(MOVED_MODULES[old])
    assert mod is new
    assert sys.modules[old] is new
    # The module keeps its own identity (reload, pickling by reference).
    assert new.__name__ == MOVED_MODULES[old] and new.__spec__.name == MOVED_MODULES[old]
    for name in OLD_NAMES[old]:
        assert getattr(mod, name) is getattr(new, name), name
    ns: dict[str, object] = {}
    exec(f"from {old} import {', '.join(OLD_NAMES[old])}", ns)
    assert all(ns[name] is getattr(new, name) for name in OLD_NAMES[old])


def test_renamed_classes_keep_their_old_names() -> None:
    assert uav_env.UavVectorEnv is uav_env.UavGymVectorEnv is UavGymVectorEnv
    pytest.importorskip("stable_baselines3")
    from uav_env.envs.sb3 import UavSB3VecEnv

    assert uav_env.UavVecEnv is uav_env.UavSB3VecEnv is UavSB3VecEnv
    assert uav_env.vec_env(1, seed=0).__class__ is UavSB3VecEnv


def test_env_is_still_the_aec_factory() -> None:
    # PettingZoo's pattern: uav_env.env() builds the AEC env, and uav_env.env the module path
    # still imports.
    import uav_env.env
    from uav_env.env import parallel_env

    assert callable(uav_env.env) and uav_env.env is uav_env.envs.pettingzoo.env
    e = uav_env.env(seed=0)
    e.reset(seed=0)
    assert e.agents == parallel_env(seed=0).possible_agents


def test_old_pickled_references_and_gym_entry_points_resolve() -> None:
    finder = pickle.Unpickler(io.BytesIO(b""))
    assert finder.find_class("uav_env.gym_env", "UavVectorEnv") is UavGymVectorEnv
    assert finder.find_class("uav_env.env", "UavParallelEnv") is uav_env.UavParallelEnv
    load = gym.envs.registration.load_env_creator
    assert load("uav_env.gym_env:UavGymEnv") is uav_env.UavGymEnv
    assert load("uav_env.gym_env:UavVectorEnv") is UavGymVectorEnv


def test_import_stays_light_and_old_cli_path_runs() -> None:
    code = (
        "import sys, uav_env, uav_env.experiments, uav_env.evaluate\n"
        "heavy = [m for m in ('stable_baselines3', 'torch', 'ray') if m in sys.modules]\n"
        "assert not heavy, heavy\n"
    )
    # The children import the uav_env under test, not whichever the current directory holds.
    env = {**os.environ, "PYTHONPATH": str(Path(uav_env.__file__).resolve().parents[1])}
    subprocess.run([sys.executable, "-c", code], check=True, env=env)
    out = subprocess.run(
        [sys.executable, "-m", "uav_env.cli", "--help"],
        check=True,
        capture_output=True,
        text=True,
        env=env,
    ).stdout
    assert "paper" in out and "eval" in out


def test_every_cli_option_says_what_it_does() -> None:
    # `uav-env CMD --help` is the CLI's reference: each option has a help text, and a default
    # that means something is shown.
    import argparse

    from uav_env.eval.cli import build_parser

    sub = next(a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction))
    assert set(sub.choices) == {"demo", "paper", "view", "eval"}
    for name, p in sub.choices.items():
        for a in p._actions:
            if isinstance(a, argparse._HelpAction):
                continue
            assert a.help, f"uav-env {name} {a.option_strings or a.dest} has no help"
        text = " ".join(p.format_help().split())  # whatever the terminal's width
        assert "(default: " in text, name
        assert "(default: False)" not in text and "(default: None)" not in text, name
    assert "starts (default: 20)" in " ".join(sub.choices["paper"].format_help().split())
