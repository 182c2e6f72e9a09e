"""BenchMARL: the five scenarios as a task family, the way BenchMARL ships VMAS's.

:class:`UavTask` is the task enum (``UavTask.FIXED_TARGET``, ...), :class:`UavTaskClass`
builds the batched :class:`~uav_env.torchrl.FleetEnv` for BenchMARL's collectors and
evaluation, and each task's defaults are a YAML file in ``uav_env/data/benchmarl/`` checked
against :class:`UavTaskConfig`::

    from benchmarl.algorithms import MappoConfig
    from benchmarl.experiment import Experiment, ExperimentConfig
    from benchmarl.models import MlpConfig
    from uav_env.envs.benchmarl import UavTask

    task = UavTask.FIXED_TARGET.get_from_yaml()          # or .get_task({"n_agents": 5, ...})
    Experiment(task=task, algorithm_config=MappoConfig.get_from_yaml(),
               model_config=MlpConfig.get_from_yaml(), seed=0,
               config=ExperimentConfig.get_from_yaml()).run()

:func:`register` also lists the tasks in BenchMARL's registry (``"uav_env/fixed_target"``)
for code that looks tasks up by name. :func:`policy_from_experiment` turns a trained
experiment's policy into a batch policy (E, n, O) → (E, n, A) that
:func:`uav_env.eval.evaluate.evaluate` flies against the experts.

Importing this module imports BenchMARL (the ``[torchrl]`` extra).
"""

from __future__ import annotations

import copy
import dataclasses
import difflib
import math
import os
from collections.abc import Callable, Iterable, Mapping
from importlib import resources
from pathlib import Path
from typing import Any, cast

import numpy as np

try:
    import benchmarl.environments as _benchmarl_envs
    import torch
    import yaml
    from benchmarl.environments.common import Task, TaskClass
    from tensordict import TensorDict
    from torchrl.data import Composite
    from torchrl.envs import EnvBase, RewardScaling, Transform
    from torchrl.envs.utils import ExplorationType, set_exploration_type
except ImportError as e:  # pragma: no cover - depends on the install
    raise ImportError(
        "uav_env.envs.benchmarl needs BenchMARL: pip install 'uav_env[torchrl]' "
        "(or pip install -e '.[torchrl]' from a checkout)"
    ) from e

from uav_env.batch import (
    SCENARIOS,
    check_config_keywords,
    check_count,
    check_threads,
    resolved_config,
)
from uav_env.envs.torchrl import GROUP, METRICS, FleetEnv, FormationObservation, formation_features
from uav_env.errors import (
    ConfigError,
    InputTypeError,
    NonFiniteError,
    UavEnvError,
    UnknownArgumentError,
)

__all__ = [
    "ENV_NAME",
    "OBSERVATIONS",
    "BenchMARLPolicy",
    "UavTask",
    "UavTaskClass",
    "UavTaskConfig",
    "policy_from_experiment",
    "register",
    "task_yaml",
]

#: The environment's name in BenchMARL (tasks are ``"uav_env/<scenario>"``).
ENV_NAME = "uav_env"
#: What a policy can read: the formation-error features or the raw observation.
OBSERVATIONS: dict[str, str] = {"formation": "formation", "raw": "observation"}
#: The range of ``reward_multiplier``. Below 1e-6 TorchRL's ``RewardScaling`` would silently
#: clamp the factor to 1e-6; above 1e6 it is no rescaling of this env's rewards (O(0.1-10)
#: per step) but a typo (1e308 · reward is inf in float32). The core keeps every reward
#: finite in float32, not 1e6 times below its maximum, so the scaled rewards are checked
#: as well (:class:`_CheckedRewardScaling`).
REWARD_MULTIPLIER_RANGE: tuple[float, float] = (1e-6, 1e6)
#: Upper bound of ``max_steps``: the core's limit of steps per episode (docs/LIMITS.md).
MAX_STEPS_LIMIT = 10_000_000


@dataclasses.dataclass
class UavTaskConfig:
    """The configuration of a uav_env BenchMARL task (the fields of its YAML file).

    Attributes:
        n_agents: drones per fleet n.
        max_steps: episode length in steps (None: the scenario's ``episode_time``); also
            BenchMARL's evaluation rollout length.
        observation: ``"formation"`` (:func:`uav_env.torchrl.formation_features`) or
            ``"raw"`` (the observation in SI units).
        config: scenario overrides (:func:`uav_env.resolved_config` field names), e.g. the
            training reward.
        reward_multiplier: factor on every reward the learner sees (a TorchRL
            ``RewardScaling`` transform): BenchMARL's PPO losses do not normalise advantages,
            and returns of the env's own scale (tens to hundreds over an episode) make the
            policy's steps too big.
        num_threads: threads of each batch (None: one per core).
    """

    n_agents: int = 3
    max_steps: int | None = None
    observation: str = "formation"
    config: dict[str, Any] = dataclasses.field(default_factory=dict)
    reward_multiplier: float = 1.0
    num_threads: int | None = None

    def __post_init__(self) -> None:
        # Every field is checked (and normalised: numpy ints to int, the factor to float)
        # here, when the task is made, rather than when BenchMARL builds the env.
        if not isinstance(self.observation, str) or self.observation not in OBSERVATIONS:
            raise ConfigError(
                f"observation = {self.observation!r} is not one of {sorted(OBSERVATIONS)}"
            )
        self.n_agents = check_count(self.n_agents, "n_agents", 1, 1024)
        if self.max_steps is not None:
            if isinstance(self.max_steps, (bool, np.bool_)) or not isinstance(
                self.max_steps, (int, np.integer)
            ):
                raise InputTypeError(
                    f"max_steps must be an int >= 1 or null, got {self.max_steps!r} "
                    f"({type(self.max_steps).__name__})"
                )
            self.max_steps = check_count(self.max_steps, "max_steps", 1, MAX_STEPS_LIMIT)
        if not isinstance(self.config, Mapping):
            raise InputTypeError(
                f"config must be a mapping of scenario overrides ({{}} for none), got "
                f"{self.config!r} ({type(self.config).__name__})"
            )
        self.config = dict(self.config)
        check_config_keywords(self.config, "UavTaskConfig(config=...)")
        self.reward_multiplier = _check_multiplier(self.reward_multiplier)
        self.num_threads = check_threads(self.num_threads)
        sim = self.config.get("sim")
        if self.max_steps is not None and (
            "episode_time" in self.config or (isinstance(sim, Mapping) and "episode_time" in sim)
        ):
            raise ConfigError("max_steps and config.episode_time both set the episode length")


def _check_multiplier(value: Any) -> float:
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, float, np.number)):
        raise InputTypeError(
            f"reward_multiplier must be a real number, got {value!r} ({type(value).__name__})"
        )
    v = float(value)
    lo, hi = REWARD_MULTIPLIER_RANGE
    if not (math.isfinite(v) and lo <= v <= hi):
        raise ConfigError(
            f"reward_multiplier = {v!r} must be a finite number in [{lo:g}, {hi:g}] (a factor "
            "on the rewards; 1 leaves them as they are)"
        )
    return v


_TASK_FIELDS = tuple(f.name for f in dataclasses.fields(UavTaskConfig))


def _task_config(config: Any, where: str) -> UavTaskConfig:
    """`config` (a task's config dict) checked against :class:`UavTaskConfig`, or the
    uav_env error naming `where` (the task or file) and the bad key."""
    if not isinstance(config, Mapping):
        raise InputTypeError(
            f"{where}: a task config must be a mapping of {', '.join(_TASK_FIELDS)}; got "
            f"{type(config).__name__}"
        )
    for key in config:
        if key not in _TASK_FIELDS:
            close = difflib.get_close_matches(str(key), _TASK_FIELDS, n=1)
            hint = f"did you mean {close[0]!r}? " if close else ""
            raise UnknownArgumentError(
                f"{where}: unknown task field {key!r}; {hint}the task fields are "
                f"{', '.join(_TASK_FIELDS)} (scenario overrides go under config)"
            )
    try:
        return UavTaskConfig(**config)
    except UavEnvError as e:
        raise type(e)(f"{where}: {e}") from None


def task_yaml(scenario: str) -> Path:
    """Path of a task's default YAML file."""
    return Path(str(resources.files("uav_env") / "data" / "benchmarl" / f"{scenario}.yaml"))


def _env_config(cfg: dict[str, Any], scenario: str) -> dict[str, Any]:
    """FleetEnv keyword overrides of a task config (max_steps → episode_time)."""
    out = copy.deepcopy(dict(cfg.get("config") or {}))
    if cfg.get("max_steps") is not None:
        from uav_env.batch import resolved_config

        plan_dt = float(resolved_config(scenario, cfg.get("n_agents", 3), **out)["sim"]["plan_dt"])
        out["episode_time"] = int(cfg["max_steps"]) * plan_dt
    return out


class UavTaskClass(TaskClass):
    """Builds FleetEnv for BenchMARL (continuous actions; one agent group, ``"uav"``)."""

    @property
    def scenario(self) -> str:
        return self.name.lower()

    def _settings(self) -> UavTaskConfig:
        # self.config is BenchMARL's plain dict, which callers may edit
        # (task.config.update(...)): checked again each time it is read.
        return _task_config(self.config, f"task {ENV_NAME}/{self.scenario}")

    def get_env_fun(
        self,
        num_envs: int,
        continuous_actions: bool,
        seed: int | None,
        device: Any,
    ) -> Callable[[], EnvBase]:
        if not continuous_actions:
            raise ConfigError("uav_env tasks have continuous actions only")
        s = self._settings()
        config = _env_config(dataclasses.asdict(s), self.scenario)
        scenario = self.scenario

        def make() -> EnvBase:
            return FleetEnv(
                num_envs,
                scenario,
                s.n_agents,
                device=device,
                seed=seed,
                num_threads=s.num_threads,
                **config,
            )

        return make

    def supports_continuous_actions(self) -> bool:
        return True

    def supports_discrete_actions(self) -> bool:
        return False

    def has_render(self, env: EnvBase) -> bool:
        return False

    def max_steps(self, env: EnvBase) -> int:
        return int(_base(env).max_steps)

    def group_map(self, env: EnvBase) -> dict[str, list[str]]:
        return dict(_base(env).group_map)

    def get_env_transforms(self, env: EnvBase) -> list[Transform]:
        s = self._settings()
        out: list[Transform] = []
        if s.observation == "formation":
            out.append(FormationObservation())
        if s.reward_multiplier != 1.0:
            out.append(_CheckedRewardScaling(0.0, s.reward_multiplier, in_keys=[(GROUP, "reward")]))
        return out

    def observation_spec(self, env: EnvBase) -> Composite:
        # Only what the policy reads: BenchMARL's models take every entry of the group.
        key = OBSERVATIONS[self._settings().observation]
        spec = env.full_observation_spec_unbatched
        group = Composite({key: spec[GROUP, key].clone()}, shape=spec[GROUP].shape)
        return Composite({GROUP: group})

    def info_spec(self, env: EnvBase) -> Composite | None:
        return None

    def state_spec(self, env: EnvBase) -> Composite | None:
        return None

    def action_spec(self, env: EnvBase) -> Composite:
        return env.full_action_spec_unbatched

    def action_mask_spec(self, env: EnvBase) -> Composite | None:
        return None

    @staticmethod
    def env_name() -> str:
        return ENV_NAME

    @staticmethod
    def log_info(batch: Any) -> dict[str, float]:
        """The paper's metrics of the fleets whose episode ended in the batch (means)."""
        done = batch.get(("next", "done"), None)
        if done is None or not bool(done.any()):
            return {}
        out = {}
        for m in METRICS:
            v = batch.get(("next", "metrics", m))[done]
            v = v[torch.isfinite(v)]
            if v.numel():
                out[f"uav_env/final_{m}"] = float(v.mean())
        return out


class _CheckedRewardScaling(RewardScaling):
    """TorchRL's ``RewardScaling`` that refuses to hand on rewards the factor overflowed.

    :data:`REWARD_MULTIPLIER_RANGE` bounds the factor, but the core only guarantees rewards
    finite in float32 (docs/LIMITS.md), not a margin of 1e6 below its maximum: with the
    widest documented weights (``reward.scale``, ``cost.rho``, ``cost.c / cost.sigma``) a
    reward can be many orders beyond the defaults' O(1), and a large factor could then reach
    inf. One vectorised check per step raises :class:`~uav_env.NonFiniteError` instead of
    handing inf to the learner (the env's own rewards are finite, so nothing else can)."""

    def _apply_transform(self, reward: torch.Tensor) -> torch.Tensor:
        out = super()._apply_transform(reward)
        if not bool(torch.isfinite(out).all()):
            big = float(reward[~torch.isfinite(out)].abs().max())
            raise NonFiniteError(
                f"reward_multiplier = {float(self.scale):g} turns a reward of magnitude "
                f"{big:g} into inf in {out.dtype}; use a smaller reward_multiplier or reward "
                "weights (config.reward)"
            )
        return out


def _base(env: EnvBase) -> FleetEnv:
    while not isinstance(env, FleetEnv) and hasattr(env, "base_env"):
        env = env.base_env
    if not isinstance(env, FleetEnv):
        raise ConfigError(f"expected a uav_env FleetEnv (or a transform of one), got {env!r}")
    return env


class UavTask(Task):
    """The uav_env scenarios as BenchMARL tasks (defaults: ``uav_env/data/benchmarl/``)."""

    FIXED_TARGET = None
    SWITCHING_TARGET = None
    DISTURBANCE = None
    MOVING_TARGET = None
    MEMBER_FAILURE = None

    @staticmethod
    def associated_class() -> type[UavTaskClass]:
        return UavTaskClass

    def get_from_yaml(self, path: str | os.PathLike[str] | None = None) -> UavTaskClass:
        """The task with its defaults from ``uav_env/data/benchmarl/<scenario>.yaml`` (or
        `path`), checked against :class:`UavTaskConfig`. As in BenchMARL, an empty file is
        an empty config and a top-level ``defaults`` key (Hydra's) is dropped; a missing,
        unreadable or unparsable file, or one that does not hold a mapping, is a
        :class:`~uav_env.ConfigError` naming it."""
        if path is not None and not isinstance(path, (str, os.PathLike)):
            raise InputTypeError(
                f"path must be a str or path of a task YAML file, got {type(path).__name__}"
            )
        file = Path(path) if path is not None else task_yaml(self.name.lower())
        try:
            text = file.read_text()
        except FileNotFoundError:
            raise ConfigError(f"no task YAML file at {file}") from None
        except (OSError, UnicodeDecodeError) as e:
            raise ConfigError(f"cannot read the task YAML file {file}: {e}") from None
        try:
            raw = yaml.safe_load(text)
        except yaml.YAMLError as e:
            raise ConfigError(f"{file} is not valid YAML: {e}") from None
        if raw is None:
            raw = {}
        if not isinstance(raw, dict):
            raise ConfigError(
                f"{file} must hold a mapping of task fields ({', '.join(_TASK_FIELDS)}), got "
                f"{type(raw).__name__}"
            )
        raw.pop("defaults", None)
        cfg = _task_config(raw, str(file))
        return UavTaskClass(name=self.name, config=_checked_for(cfg, self.name, str(file)))

    def get_task(self, config: dict[str, Any] | None = None) -> UavTaskClass:
        """The task with `config` (checked against :class:`UavTaskConfig`, and its scenario
        overrides against the scenario), or its YAML defaults when None (BenchMARL's
        convention)."""
        if config is None:
            return self.get_from_yaml()
        where = f"task {ENV_NAME}/{self.name.lower()}"
        cfg = _task_config(config, where)
        return UavTaskClass(name=self.name, config=_checked_for(cfg, self.name, where))


def _checked_for(cfg: UavTaskConfig, name: str, where: str) -> dict[str, Any]:
    """`cfg` as the task's config dict, once its overrides resolve for the scenario (their
    values and max_steps' episode length checked by the core now, not when the env is
    built)."""
    d = dataclasses.asdict(cfg)
    try:
        resolved_config(name.lower(), cfg.n_agents, **_env_config(d, name.lower()))
    except UavEnvError as e:
        raise type(e)(f"{where}: {e}") from None
    return d


# UavTask is an Enum (BenchMARL's Task is one), which mypy cannot see: benchmarl is Any to it.
assert tuple(t.name.lower() for t in cast(Iterable[UavTask], UavTask)) == SCENARIOS


def register() -> None:
    """List the tasks in BenchMARL's registry as ``"uav_env/<scenario>"`` (idempotent)."""
    for task in cast(Iterable[UavTask], UavTask):  # an Enum (see above)
        _benchmarl_envs.task_config_registry[f"{ENV_NAME}/{task.name.lower()}"] = task


class BenchMARLPolicy:
    """A trained BenchMARL experiment's policy as a batch policy (E, n, O) → (E, n, A) with
    deterministic actions, for :func:`uav_env.eval.experiments.simulate` and
    :func:`uav_env.eval.evaluate.evaluate`; it computes the task's observation (the
    formation features, or the raw one) from the raw observation as the training env did."""

    def __init__(self, experiment: Any, name: str = "benchmarl") -> None:
        self.policy = experiment.policy
        self.reads = OBSERVATIONS[
            _task_config(experiment.task.config, "experiment.task").observation
        ]
        self.device = next(self.policy.parameters()).device
        self.name = name

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        o = torch.as_tensor(np.ascontiguousarray(obs, dtype=np.float32), device=self.device)
        td = TensorDict({GROUP: {"observation": o}}, batch_size=o.shape[:1], device=self.device)
        if self.reads == "formation":
            td[GROUP, "formation"] = formation_features(o)
        with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
            out = self.policy(td)
        return out[GROUP, "action"].cpu().numpy().astype(np.float32)

    def __repr__(self) -> str:
        return f"BenchMARLPolicy(name={self.name!r}, reads={self.reads!r})"


def policy_from_experiment(experiment: Any, name: str = "benchmarl") -> BenchMARLPolicy:
    """A trained experiment's policy as a :class:`BenchMARLPolicy`."""
    return BenchMARLPolicy(experiment, name)
