"""BenchMARL: the uav_env task family and a CI-sized run of examples/train_benchmarl.py."""

from __future__ import annotations

import json
import math
import sys
import warnings
from pathlib import Path
from typing import Any

import pytest

pytest.importorskip(
    "benchmarl", reason="BenchMARL is part of the [torchrl] extra: pip install -e '.[torchrl]'"
)

import benchmarl.environments
import torch
from torchrl.envs import TransformedEnv
from torchrl.envs.utils import check_env_specs

import uav_env
from uav_env.envs.benchmarl import (
    UavTask,
    UavTaskClass,
    UavTaskConfig,
    register,
    task_yaml,
)
from uav_env.torchrl import FORMATION_FEATURES, GROUP, FleetEnv

EXAMPLES = Path(__file__).resolve().parent.parent / "examples"


@pytest.fixture(autouse=True)
def _quiet() -> None:
    warnings.filterwarnings("ignore", category=DeprecationWarning)


def test_one_task_per_scenario_with_yaml_defaults() -> None:
    assert tuple(t.name.lower() for t in UavTask) == uav_env.SCENARIOS
    for t in UavTask:
        assert task_yaml(t.name.lower()).is_file()
        task = t.get_from_yaml()
        assert isinstance(task, UavTaskClass) and task.scenario == t.name.lower()
        assert UavTaskConfig(**task.config).observation == "formation"
        assert task.config["config"] == {"cost": {"phi": "abs"}, "action_penalty": 0.02}


@pytest.mark.parametrize("task", list(UavTask), ids=lambda t: t.name.lower())
def test_task_builds_a_checked_fleet_env(task: UavTask) -> None:
    t = task.get_task({"n_agents": 4, "max_steps": 50, "num_threads": 1})
    base = t.get_env_fun(num_envs=6, continuous_actions=True, seed=3, device="cpu")()
    assert isinstance(base, FleetEnv) and base.batch_size == (6,) and base.n_agents == 4
    env = TransformedEnv(base, *t.get_env_transforms(base))
    check_env_specs(env)
    assert t.max_steps(env) == 50 and t.group_map(env) == {GROUP: [f"uav_{i}" for i in range(4)]}
    obs = t.observation_spec(env)
    assert list(obs.keys(True, True)) == [(GROUP, "formation")]
    assert obs[GROUP, "formation"].shape == (4, FORMATION_FEATURES)
    assert t.action_spec(env)[GROUP, "action"].shape == (4, 2)
    assert t.supports_continuous_actions() and not t.supports_discrete_actions()
    with pytest.raises(uav_env.ConfigError, match="continuous actions only"):
        t.get_env_fun(2, continuous_actions=False, seed=0, device="cpu")
    raw = task.get_task({"observation": "raw"})
    raw_env = raw.get_env_fun(2, True, 0, "cpu")()
    assert list(raw.observation_spec(raw_env).keys(True, True)) == [(GROUP, "observation")]


def test_log_info_reports_final_metrics() -> None:
    t = UavTask.FIXED_TARGET.get_task({"max_steps": 5})
    env = t.get_env_fun(3, True, 0, "cpu")()
    td = env.rollout(5, break_when_any_done=False)
    info = t.log_info(td)
    assert set(info) == {f"uav_env/final_{m}" for m in uav_env.batch.METRIC_NAMES}
    assert info["uav_env/final_d_t"] == pytest.approx(
        float(td["next", "metrics", "d_t"][:, -1].mean())
    )
    assert t.log_info(td[:, :2]) == {}  # no episode ended


def test_bad_task_configs_name_the_problem(tmp_path: Path) -> None:
    with pytest.raises(uav_env.ConfigError, match="observation = 'pixels'"):
        UavTask.FIXED_TARGET.get_task({"observation": "pixels"})
    with pytest.raises(uav_env.UnknownArgumentError, match="'frameskip'"):
        UavTask.DISTURBANCE.get_task({"config": {"frameskip": 2}})
    with pytest.raises(uav_env.ConfigError, match="max_steps = 0"):
        UavTask.DISTURBANCE.get_task({"max_steps": 0})
    bad = tmp_path / "t.yaml"
    bad.write_text("n_agents: 3\nn_agnets: 4\n")
    with pytest.raises(uav_env.ConfigError, match="the task fields are n_agents"):
        UavTask.MOVING_TARGET.get_from_yaml(str(bad))


def test_register_lists_the_tasks_by_name() -> None:
    register()
    registry = benchmarl.environments.task_config_registry
    assert registry["uav_env/member_failure"] is UavTask.MEMBER_FAILURE


@pytest.mark.parametrize("algorithm", ["mappo", "ippo", "masac"])
def test_train_benchmarl_ci_sized(algorithm: str, tmp_path: Path) -> None:
    sys.path.insert(0, str(EXAMPLES))
    try:
        import train_benchmarl
    finally:
        sys.path.remove(str(EXAMPLES))
    torch_threads = torch.get_num_threads()
    out = tmp_path / algorithm
    args = [
        "--algorithm",
        algorithm,
        "--frames",
        "1280",
        "--num-fleets",
        "8",
        "--frames-per-batch",
        "640",
        "--minibatch-size",
        "320",
        "--off-policy-steps",
        "2",
        "--off-policy-batch",
        "64",
        "--eval-runs",
        "2",
        "--out",
        str(out),
    ]
    try:
        assert train_benchmarl.main(args) == 0
    finally:
        torch.set_num_threads(torch_threads)
    run = json.loads((out / "run.json").read_text())
    assert run["frames"] == 1280 and run["algorithm"] == algorithm
    assert math.isfinite(run["eval"]["policy"]["d_t_err"]) and run["eval"]["pso"]["d_t_err"] < 0.05
    assert (out / "report.md").read_text().count("| pso") == 1


@pytest.mark.parametrize(
    ("config", "error", "match"),
    [
        ({"reward_multiplier": float("inf")}, uav_env.ConfigError, "reward_multiplier = inf"),
        ({"reward_multiplier": float("nan")}, uav_env.ConfigError, "reward_multiplier = nan"),
        ({"reward_multiplier": 1e308}, uav_env.ConfigError, r"reward_multiplier = 1e\+308"),
        ({"reward_multiplier": 1e-9}, uav_env.ConfigError, "reward_multiplier = 1e-09"),
        ({"reward_multiplier": 0}, uav_env.ConfigError, "reward_multiplier = 0"),
        ({"reward_multiplier": True}, uav_env.InputTypeError, "real number, got True"),
        ({"reward_multiplier": "0.1"}, uav_env.InputTypeError, "real number"),
        ({"max_steps": 2.5}, uav_env.InputTypeError, "max_steps must be an int"),
        ({"max_steps": "7"}, uav_env.InputTypeError, "max_steps must be an int"),
        ({"max_steps": "abc"}, uav_env.InputTypeError, "max_steps must be an int"),
        ({"max_steps": 10**8}, uav_env.ConfigError, "max_steps = 100000000"),
        ({"n_agents": 0}, uav_env.ConfigError, "n_agents = 0"),
        ({"n_agents": -2}, uav_env.ConfigError, "n_agents = -2"),
        ({"n_agents": "3"}, uav_env.InputTypeError, "n_agents must be an int"),
        ({"n_agents": 2.5}, uav_env.InputTypeError, "n_agents must be an int"),
        ({"num_threads": 0}, uav_env.ConfigError, "num_threads = 0"),
        ({"num_threads": -1}, uav_env.ConfigError, "num_threads = -1"),
        ({"observation": ["raw"]}, uav_env.ConfigError, "observation = "),
        ({"bogus": 1}, uav_env.UnknownArgumentError, "unknown task field 'bogus'"),
        ({"n_agnets": 4}, uav_env.UnknownArgumentError, "did you mean 'n_agents'"),
        ({"config": None}, uav_env.InputTypeError, "config must be a mapping"),
        ({"config": {"cost": {"rho": -1}}}, uav_env.ConfigError, "cost.rho"),
        (
            {"max_steps": 5, "config": {"sim": {"episode_time": 3.0}}},
            uav_env.ConfigError,
            "both set the episode length",
        ),
    ],
    ids=str,
)
def test_task_fields_are_checked_when_the_task_is_made(config, error, match) -> None:
    with pytest.raises(error, match=f"uav_env/disturbance: .*{match}"):
        UavTask.DISTURBANCE.get_task(config)


def test_task_config_values_are_normalised_and_kept() -> None:
    import numpy as np

    t = UavTask.FIXED_TARGET.get_task(
        {"n_agents": np.int64(4), "max_steps": np.int32(20), "reward_multiplier": 2}
    )
    assert t.config["n_agents"] == 4 and type(t.config["n_agents"]) is int
    assert t.config["max_steps"] == 20 and type(t.config["max_steps"]) is int
    assert t.config["reward_multiplier"] == 2.0
    with pytest.raises(uav_env.InputTypeError, match="must be a mapping of n_agents"):
        UavTask.FIXED_TARGET.get_task([("n_agents", 3)])
    assert UavTask.FIXED_TARGET.get_task(None) == UavTask.FIXED_TARGET.get_from_yaml()


def test_edited_task_config_is_checked_again_when_the_env_is_built() -> None:
    t = UavTask.FIXED_TARGET.get_task({"max_steps": 5})
    t.config.update({"n_agents": 2.5})  # BenchMARL's way to edit a task
    with pytest.raises(uav_env.InputTypeError, match="n_agents must be an int"):
        t.get_env_fun(2, True, 0, "cpu")
    t.config.pop("n_agents")
    t.config["bogus"] = 1
    with pytest.raises(uav_env.UnknownArgumentError, match="'bogus'"):
        t.get_env_fun(2, True, 0, "cpu")


@pytest.mark.parametrize(
    ("text", "error", "match"),
    [
        ("- 1\n- 2\n", uav_env.ConfigError, "must hold a mapping of task fields .* got list"),
        ("3\n", uav_env.ConfigError, "must hold a mapping of task fields .* got int"),
        ("n_agents: [1, 2\n", uav_env.ConfigError, "is not valid YAML"),
        ("n_agents: 0\n", uav_env.ConfigError, "n_agents = 0"),
        ("max_steps: 2.5\n", uav_env.InputTypeError, "max_steps must be an int"),
        ("config:\nn_agents: 3\n", uav_env.InputTypeError, "config must be a mapping"),
    ],
)
def test_bad_task_files_name_the_file(tmp_path: Path, text, error, match) -> None:
    f = tmp_path / "task.yaml"
    f.write_text(text)
    with pytest.raises(error, match=f"{f}.*{match}"):
        UavTask.FIXED_TARGET.get_from_yaml(str(f))


def test_missing_or_unreadable_task_file(tmp_path: Path) -> None:
    missing = tmp_path / "nope.yaml"
    with pytest.raises(uav_env.ConfigError, match=f"no task YAML file at {missing}"):
        UavTask.FIXED_TARGET.get_from_yaml(str(missing))
    with pytest.raises(uav_env.ConfigError, match="cannot read the task YAML file"):
        UavTask.FIXED_TARGET.get_from_yaml(tmp_path)
    with pytest.raises(uav_env.InputTypeError, match="path must be a str"):
        UavTask.FIXED_TARGET.get_from_yaml(3)
    empty = tmp_path / "empty.yaml"
    empty.write_text("defaults:\n  - x\n")  # BenchMARL: empty config, Hydra's defaults dropped
    assert UavTask.FIXED_TARGET.get_from_yaml(empty).config["n_agents"] == 3


def test_scaled_rewards_stay_finite_or_raise() -> None:
    t = UavTask.FIXED_TARGET.get_task({"max_steps": 3, "reward_multiplier": 1e6})
    base = t.get_env_fun(2, True, 0, "cpu")()
    env = TransformedEnv(base, *t.get_env_transforms(base))
    td = env.rollout(3, break_when_any_done=False)
    assert torch.isfinite(td["next", GROUP, "reward"]).all()
    # A factor in range on a reward near float32's maximum: refused, never inf.
    (scaling,) = [x for x in t.get_env_transforms(base) if "Reward" in type(x).__name__]
    with pytest.raises(uav_env.NonFiniteError, match="turns a reward of magnitude"):
        scaling._apply_transform(torch.tensor([[-1.0], [-1e33]]))


def _tiny_experiment(algorithm: str, tmp_path: Path) -> Any:
    from benchmarl import algorithms
    from benchmarl.experiment import Experiment, ExperimentConfig
    from benchmarl.models import MlpConfig

    task = UavTask.MEMBER_FAILURE.get_task({"n_agents": 2, "max_steps": 10, "num_threads": 1})
    cfg = ExperimentConfig.get_from_yaml()
    cfg.max_n_frames = 80
    for kind in ("on", "off"):
        setattr(cfg, f"{kind}_policy_n_envs_per_worker", 4)
        setattr(cfg, f"{kind}_policy_collected_frames_per_batch", 40)
    cfg.on_policy_minibatch_size, cfg.on_policy_n_minibatch_iters = 20, 1
    cfg.off_policy_n_optimizer_steps, cfg.off_policy_train_batch_size = 2, 16
    cfg.off_policy_init_random_frames = 0
    # BenchMARL's own evaluation too (the vectorised test env, cut at each fleet's end).
    cfg.evaluation, cfg.evaluation_interval, cfg.evaluation_episodes = True, 40, 2
    cfg.loggers, cfg.create_json, cfg.checkpoint_at_end = [], False, False
    cfg.save_folder = str(tmp_path)
    model = MlpConfig.get_from_yaml()
    model.num_cells = [8]
    config_class = getattr(algorithms, f"{algorithm.capitalize()}Config")
    return Experiment(
        task=task,
        algorithm_config=config_class.get_from_yaml(),
        model_config=model,
        critic_model_config=model,
        seed=0,
        config=cfg,
    )


@pytest.mark.parametrize("algorithm", ["isac", "maddpg", "iddpg", "iql", "qmix", "vdn"])
def test_continuous_algorithms_run_and_discrete_ones_are_refused(
    algorithm: str, tmp_path: Path
) -> None:
    # The tasks have continuous actions only: BenchMARL refuses its discrete-action
    # algorithms (IQL, QMIX, VDN) before building an env; the continuous ones not run by
    # test_train_benchmarl_ci_sized train and evaluate (MAPPO, IPPO, MASAC are run there).
    torch_threads = torch.get_num_threads()
    try:
        if algorithm in ("iql", "qmix", "vdn"):
            with pytest.raises(ValueError, match="not compatible with the action space"):
                _tiny_experiment(algorithm, tmp_path)
            return
        experiment = _tiny_experiment(algorithm, tmp_path)
        experiment.run()
        assert experiment.total_frames == 80
    finally:
        torch.set_num_threads(torch_threads)
