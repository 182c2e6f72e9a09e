"""PPO with parameter sharing on uav_env, tuned for a 2-core CPU.

Every (fleet, agent) is one slot of ``uav_env.vec_env`` and one shared policy acts for all of
them from local observations. By default the policy reads them through
:class:`uav_env.learn.features.FormationFeatures` (the cost's distance errors, neighbour slots
pooled symmetrically; raw SI units, so VecNormalize normalises rewards only), and the training
reward is the env's with φ = |e| and a small action-norm cost (:data:`TRAIN_REWARD`); ``--extractor
mlp`` and ``--paper-reward`` give the plain MLP and the env's own reward.

    python examples/train_ppo.py --scenario fixed_target --n-agents 3 --timesteps 6000000 \
        --seed 0 --out runs/ppo_fixed_target

Writes to --out: ``final_model.zip`` + ``vecnormalize.pkl`` (load both with
``uav_env.learn.policies.load_policy``), ``best_model.zip`` + ``best_vecnormalize.pkl`` (best
periodic evaluation against PSO), ``checkpoints/``, ``tb/`` (tensorboard --logdir), and
``run.json`` (command, seed, hyperparameters, wall time, samples/s, env-time fraction,
evaluation history).

Why these defaults (measured on 2 shared cores, see docs/TRAINING.md): SB3's PPO spends
almost all its time in gradient updates (batch 64 × 10 epochs); the env steps ~200 k agent
samples/s on one thread. So: many slots (64 fleets × n agents) with short rollouts
(n_steps 64 → 12 288 samples per update), minibatches of 2048, 5 epochs, 2×64 MLP heads, and
one torch thread plus one env thread so the two alternate on one core each.

``--benchmark`` instead measures SB3-default PPO against these settings in the same process
(samples/s and the fraction of wall time spent inside the env) and exits.
"""

from __future__ import annotations

import argparse
import difflib
import importlib.util
import json
import math
import shlex
import sys
import time
import warnings
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from stable_baselines3 import PPO
from stable_baselines3.common.callbacks import BaseCallback, CallbackList, CheckpointCallback
from stable_baselines3.common.utils import LinearSchedule
from stable_baselines3.common.vec_env import VecEnv, VecEnvWrapper, VecMonitor, VecNormalize

import uav_env
from uav_env.batch import check_count, check_threads, config_fields, resolved_config
from uav_env.envs.sb3 import mixed_vec_env, vec_env
from uav_env.errors import UavEnvError
from uav_env.eval._checks import (
    DefaultsFormatter,
    check_out_dir,
    finite_float,
    finite_non_negative_float,
    finite_positive_float,
    non_negative_int,
    positive_int,
    positive_unit_float,
    seed_int,
    unit_interval_float,
)
from uav_env.eval.evaluate import comparison_callback
from uav_env.learn.features import (
    BASIS,
    DEFAULT_BASIS,
    ErrorBasisPolicy,
    FormationFeatures,
    check_fleet_radial,
    check_pull_boost,
)

# VecNormalize warns about the unbounded Box observation space; the env is in SI units.
warnings.filterwarnings("ignore", message=".*infinity.*")

#: The training env's reward overrides unless ``--reward-config``/``--paper-reward`` say
#: otherwise: the |e| form of the cost (a SPEC §4 option) keeps a slope at the optimum, where
#: e² is flat, and a small per-step cost of the action norm makes agents settle instead of
#: drifting. Evaluation and the PSO reference always use the scenario's own config.
TRAIN_REWARD = ('cost={"phi": "abs"}', "action_penalty=0.02")

#: Tuned defaults (see the module docstring and docs/TRAINING.md).
TUNED: dict[str, Any] = {
    "num_fleets": 64,
    "n_steps": 64,
    "batch_size": 2048,
    "n_epochs": 5,
    "learning_rate": 3e-4,
    "gamma": 0.99,
    "gae_lambda": 0.95,
    "clip_range": 0.2,
    "ent_coef": 0.0,
    "net_arch": [64, 64],
    "extractor": "formation",
    "log_std_init": -0.5,
    "lr_schedule": "constant",
    "head": "free",
}


def minibatch_int(text: str) -> int:
    """An integer ≥ 2 (argparse ``type=``): SB3's PPO normalises advantages over a minibatch."""
    value = positive_int(text)
    if value < 2:
        raise argparse.ArgumentTypeError(f"{text!r}: expected an integer ≥ 2")
    return value


#: The argparse ``type=`` of every :data:`TUNED` number (a list: of each element), and the
#: choices of its strings: a bad value is a usage error before anything is built.
TUNED_TYPES: dict[str, Callable[[str], Any]] = {
    "num_fleets": positive_int,
    "n_steps": positive_int,
    "batch_size": minibatch_int,
    "n_epochs": positive_int,
    "learning_rate": finite_positive_float,
    "gamma": positive_unit_float,
    "gae_lambda": unit_interval_float,
    "clip_range": finite_positive_float,
    "ent_coef": finite_non_negative_float,
    "net_arch": positive_int,
    "log_std_init": finite_float,
}
TUNED_CHOICES: dict[str, tuple[str, ...]] = {
    "extractor": ("formation", "mlp"),
    "lr_schedule": ("constant", "linear"),
    "head": ("free", "basis"),
}
#: The help text of every :data:`TUNED` option.
TUNED_HELP: dict[str, str] = {
    "num_fleets": "fleets of the training VecEnv; every (fleet, agent) is one env slot",
    "n_steps": "PPO's n_steps: rollout steps per env slot (an update learns from n_steps × "
    "slots agent samples)",
    "batch_size": "PPO's batch_size: minibatch size, agent samples (≥ 2: advantages are "
    "normalised over it)",
    "n_epochs": "PPO's n_epochs: passes over each rollout",
    "learning_rate": "PPO's learning_rate: Adam's step size (its start with --lr-schedule linear)",
    "gamma": "PPO's gamma: discount per env step (sim.plan_dt, 0.1 s), also VecNormalize's "
    "for the reward normalisation",
    "gae_lambda": "PPO's gae_lambda: the λ of the advantages (GAE)",
    "clip_range": "PPO's clip_range: clip of the probability ratio",
    "ent_coef": "PPO's ent_coef: weight of the entropy bonus in the loss",
    "net_arch": "hidden layer widths of the actor's and of the critic's MLP (each its own: "
    "net_arch pi and vf)",
    "extractor": "what the policy reads: formation, FormationFeatures (the cost's distance "
    "errors, neighbour slots pooled symmetrically, raw SI units; π and V each their own); mlp, "
    "SB3's flat observation, normalised by VecNormalize",
    "log_std_init": "policy_kwargs log_std_init: starting log std of the Gaussian actions "
    "(actions in [-1, 1])",
    "lr_schedule": "constant, or linear: the learning rate falls linearly from "
    "--learning-rate to 0 over --timesteps (SB3's LinearSchedule)",
    "head": "the actor's mean action: free, SB3's linear layer on the MLP; basis, "
    "ErrorBasisPolicy: a learned combination of the cost's error vectors (--basis; needs "
    "--extractor formation)",
}


class UsageError(ValueError):
    """A bad combination of flags, found after parsing (:func:`hyperparameters`); the
    scripts report it as an argparse usage error (exit 2)."""


class EnvTimer(VecEnvWrapper):
    """Accumulates the wall time spent inside the wrapped VecEnv (reset/step)."""

    def __init__(self, venv: VecEnv) -> None:
        super().__init__(venv)
        self.seconds = 0.0
        self.samples = 0

    def reset(self) -> Any:
        t = time.perf_counter()
        obs = self.venv.reset()
        self.seconds += time.perf_counter() - t
        return obs

    def step_async(self, actions: np.ndarray) -> None:
        t = time.perf_counter()
        self.venv.step_async(actions)
        self.seconds += time.perf_counter() - t

    def step_wait(self) -> Any:
        t = time.perf_counter()
        out = self.venv.step_wait()
        self.seconds += time.perf_counter() - t
        self.samples += self.num_envs
        return out


def floor_obs_std(env: VecNormalize, floor: float) -> None:
    """Raise the normalisation std of every observation entry to at least `floor`.

    Entries that hardly vary in training (altitude error, vertical speed, yaw, target velocity
    and d_p in fixed_target, ...) otherwise get std ~1e-6 and VecNormalize blows a millimetre
    of change in them up to ±clip: the policy then depends on numerical noise and breaks
    when those entries do move (a moving target, a failed neighbour, a rebuilt core). A no-op
    when `floor` ≤ 0 or the observations are not normalised (the formation features)."""
    if floor <= 0 or not env.norm_obs:
        return
    rms = env.obs_rms
    rms.var = np.maximum(rms.var, floor**2)


class ObsStdFloor(BaseCallback):
    """Applies :func:`floor_obs_std` at the start and after every rollout."""

    def __init__(self, env: VecNormalize, floor: float) -> None:
        super().__init__()
        self.env, self.floor = env, floor

    def _on_training_start(self) -> None:
        floor_obs_std(self.env, self.floor)

    def _on_rollout_end(self) -> None:
        floor_obs_std(self.env, self.floor)

    def _on_step(self) -> bool:
        return True


class WallClockLimit(BaseCallback):
    """Stops training after `seconds` of wall time (checked after each env step)."""

    def __init__(self, seconds: float | None) -> None:
        super().__init__()
        self.seconds = seconds
        self.t0 = time.perf_counter()

    def _on_training_start(self) -> None:
        self.t0 = time.perf_counter()

    def _on_step(self) -> bool:
        return self.seconds is None or time.perf_counter() - self.t0 < self.seconds


def parse_config(items: list[str]) -> dict[str, Any]:
    """``key=value`` pairs (values parsed as JSON when they parse) → scenario overrides."""
    out: dict[str, Any] = {}
    for it in items:
        k, _, v = it.partition("=")
        try:
            out[k] = json.loads(v)
        except json.JSONDecodeError:
            out[k] = v
    return out


def deep_merge(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    """`over` on top of `base`, merging nested dicts key by key (``cost``, ``target``, ...)."""
    out = dict(base)
    for k, v in over.items():
        nested = isinstance(v, dict) and isinstance(out.get(k), dict)
        out[k] = deep_merge(out[k], v) if nested else v
    return out


def reward_items(args: argparse.Namespace) -> list[str]:
    """The training-reward overrides in effect: ``--reward-config``, else :data:`TRAIN_REWARD`
    (none with ``--paper-reward``)."""
    if args.reward_config is not None:
        return list(args.reward_config)
    return [] if getattr(args, "paper_reward", False) else list(TRAIN_REWARD)


def train_config(args: argparse.Namespace) -> dict[str, Any]:
    """The training env's overrides: ``--config``, then the reward overrides on top."""
    return deep_merge(parse_config(args.config), parse_config(reward_items(args)))


def set_help(p: argparse.ArgumentParser, **helps: str) -> None:
    """Replace the help text of the options with these dests (a script's own meaning of a
    shared option); nothing else about them changes."""
    for action in p._actions:
        if action.dest in helps:
            action.help = helps.pop(action.dest)
    if helps:
        raise ValueError(f"no options {sorted(helps)}")


def check_config_items(p: argparse.ArgumentParser, flag: str, items: Sequence[str]) -> None:
    """Every ``--config``-style item is ``KEY=VALUE`` with KEY a configuration field."""
    fields = config_fields()
    for item in items:
        key, sep, _ = item.partition("=")
        if not sep or not key:
            p.error(f"{flag} takes KEY=VALUE items, got {item!r}")
        if key not in fields:
            close = difflib.get_close_matches(key, fields, n=1)
            hint = f"; did you mean {close[0]!r}?" if close else ""
            p.error(
                f"{flag} {item!r}: {key!r} is not a configuration field{hint} (expected one of "
                f"{', '.join(sorted(fields))})"
            )


def check_resolves(
    p: argparse.ArgumentParser, flag: str, scenario: str, n_agents: int, **config: Any
) -> None:
    """The scenario's configuration with these overrides resolves; else a usage error naming
    `flag`. Builds nothing."""
    try:
        resolved_config(scenario, n_agents, **config)
    except UavEnvError as e:
        p.error(f"{flag}: {e}")


def check_uav(p: argparse.ArgumentParser, flag: str, check: Callable[[], Any]) -> None:
    """`check()` raises no uav_env error; else a usage error naming `flag`."""
    try:
        check()
    except UavEnvError as e:
        p.error(f"{flag}: {e}")


def check_out(p: argparse.ArgumentParser, out: Path) -> None:
    """``--out`` is a writable directory or can be made there (nothing is created)."""
    try:
        check_out_dir(out, "--out")
    except UavEnvError as e:
        p.error(str(e))


def check_training_args(
    p: argparse.ArgumentParser,
    args: argparse.Namespace,
    hp: dict[str, Any],
    out: Path | None,
    train_configs: bool = True,
) -> None:
    """Refuse, as usage errors, the values argparse's types cannot judge alone: the counts'
    upper bounds, the scenario overrides (``--config``, ``--reward-config``: fields and
    values), fleets enough for the mixed scenarios and a writable ``--out``. Builds, writes
    and trains nothing. With `train_configs` false the caller checks the training env's
    configuration itself (train_general.py's parts)."""
    check_uav(p, "--env-threads", lambda: check_threads(args.env_threads))
    check_uav(p, "--num-fleets", lambda: check_count(hp["num_fleets"], "num_fleets", 1, 1 << 20))
    check_resolves(p, "--n-agents", args.scenario, args.n_agents)
    check_config_items(p, "--config", args.config)
    if args.reward_config is not None:
        check_config_items(p, "--reward-config", args.reward_config)
    # Evaluation and the PSO reference fly --config alone, training --config plus the reward.
    check_resolves(p, "--config", args.scenario, args.n_agents, **parse_config(args.config))
    if train_configs:
        flag = "--config" if args.reward_config is None else "--reward-config"
        mix = list(getattr(args, "mix_scenarios", []))
        for scenario in dict.fromkeys([args.scenario, *mix]):
            check_resolves(p, flag, scenario, args.n_agents, **train_config(args))
        if mix and hp["num_fleets"] < 1 + len(mix):
            p.error(
                f"--num-fleets {hp['num_fleets']} is fewer than the {1 + len(mix)} scenarios "
                "of --scenario and --mix-scenarios; expected at least one fleet each"
            )
        if "n_steps" in hp and hp["n_steps"] * hp["num_fleets"] * args.n_agents < 2:
            p.error("--n-steps × --num-fleets × --n-agents must be at least 2 (PPO's rollout)")
    if out is not None:
        check_out(p, out)


def normalises_obs(hp: dict[str, Any]) -> bool:
    """Whether VecNormalize normalises observations: not for the formation features, which
    read raw SI units (SAC's hyperparameters have no extractor: normalised)."""
    return hp.get("extractor") != "formation"


def build_training_env(args: argparse.Namespace, hp: dict[str, Any]) -> tuple[Any, Any, Any]:
    """:func:`build_env` for a script's parsed arguments and hyperparameters (the training
    env: scenario config plus the reward-only overrides)."""
    return build_env(
        args.scenario,
        args.n_agents,
        hp["num_fleets"],
        args.seed,
        args.env_threads,
        hp["gamma"],
        norm_obs=normalises_obs(hp),
        mix=getattr(args, "mix_scenarios", ()),
        **train_config(args),
    )


def build_env(
    scenario: str,
    n_agents: int,
    num_fleets: int,
    seed: int,
    env_threads: int = 1,
    gamma: float = 0.99,
    norm_obs: bool = True,
    mix: Sequence[str] = (),
    **config: Any,
) -> tuple[VecNormalize, EnvTimer, Any]:
    """uav_env VecEnv → EnvTimer → VecMonitor → VecNormalize; returns (top, timer, raw).

    With `mix`, the fleets are split evenly over `scenario` and the `mix` scenarios
    (:func:`uav_env.envs.sb3.mixed_vec_env`)."""
    if mix:
        raw: Any = mixed_vec_env(
            [scenario, *mix], num_fleets, n_agents, seed, env_threads, **config
        )
    else:
        raw = vec_env(
            num_fleets, scenario, n_agents=n_agents, seed=seed, num_threads=env_threads, **config
        )
    timer = EnvTimer(raw)
    env = VecNormalize(VecMonitor(timer), norm_obs=norm_obs, norm_reward=True, gamma=gamma)
    return env, timer, raw


def make_ppo(env: VecEnv, seed: int, hp: dict[str, Any], tb: str | None, verbose: int = 0) -> PPO:
    """PPO with the given hyperparameters (keys of :data:`TUNED`)."""
    lr: Any = hp["learning_rate"]
    if hp["lr_schedule"] == "linear":
        lr = LinearSchedule(lr, 0.0, 1.0)
    elif hp["lr_schedule"] != "constant":
        raise ValueError(f"lr_schedule must be 'constant' or 'linear', got {hp['lr_schedule']!r}")
    policy_kwargs: dict[str, Any] = {
        "net_arch": {"pi": list(hp["net_arch"]), "vf": list(hp["net_arch"])},
        "log_std_init": hp["log_std_init"],
    }
    if hp["extractor"] == "formation":
        # Distance-error features, slot-symmetric (uav_env.learn.features); π and V each get their
        # own, like their own MLPs.
        policy_kwargs.update(
            features_extractor_class=FormationFeatures,
            share_features_extractor=False,
        )
    elif hp["extractor"] != "mlp":
        raise ValueError(f"extractor must be 'formation' or 'mlp', got {hp['extractor']!r}")
    policy: Any = "MlpPolicy"
    if hp.get("head", "free") == "basis":
        # The mean action as a learned combination of the cost's error vectors (zero in the
        # formation at rest); it reads the raw observation, like the formation features.
        if hp["extractor"] != "formation":
            raise ValueError("head 'basis' reads raw observations: it needs extractor 'formation'")
        policy = ErrorBasisPolicy
        policy_kwargs.update(
            basis=list(hp["basis"]),
            basis_init=list(hp["basis_init"]),
            squash=bool(hp.get("squash", False)),
            guard=float(hp.get("guard", 0.0)),
        )
    elif hp.get("head", "free") != "free":
        raise ValueError(f"head must be 'free' or 'basis', got {hp['head']!r}")
    model = PPO(
        policy,
        env,
        n_steps=hp["n_steps"],
        batch_size=hp["batch_size"],
        n_epochs=hp["n_epochs"],
        learning_rate=lr,
        gamma=hp["gamma"],
        gae_lambda=hp["gae_lambda"],
        clip_range=hp["clip_range"],
        ent_coef=hp["ent_coef"],
        policy_kwargs=policy_kwargs,
        tensorboard_log=tb,
        seed=seed,
        device="cpu",
        verbose=verbose,
    )
    # Saved with the order guard and the deployed gains, trained without (see deploy_guards).
    if hp.get("order_guard"):
        model.policy_kwargs["order_guard"] = True
    if hp.get("deploy_gains"):
        model.policy_kwargs["gains"] = dict(hp["deploy_gains"])
    if hp.get("deploy_pull_boost"):
        model.policy_kwargs["pull_boost"] = list(hp["deploy_pull_boost"])
    if hp.get("deploy_fleet_radial"):
        model.policy_kwargs["fleet_radial"] = list(hp["deploy_fleet_radial"])
    return model


def deploy_guards(model: Any) -> None:
    """The live policy takes the guards its model files are saved with: the error-basis
    policy's order guard (``ErrorBasisPolicy(order_guard=True)``), which :func:`make_ppo`
    writes into ``model.policy_kwargs`` (the policy arguments a file is loaded with) with
    ``--order-guard``, so that every file saved loads with it on.

    Training runs with it off until this is called, when learning is done: its bounds (an
    angle per slot and the nearest ring neighbours) cost as much per forward pass as the
    error basis itself, 13 % of the training time, and training with it came out no
    different (docs/TRAINING.md, "The order guard"). Checkpoints and ``best_model.zip`` load
    with it on all the same.

    The same holds for ``--deploy-gain`` (``ErrorBasisPolicy(gains=...)``): factors on the
    learned coefficients, a calibration of the trained policy that training itself never
    sees (docs/TRAINING.md, "The deployed damping"), for ``--deploy-pull-boost``
    (``ErrorBasisPolicy(pull_boost=...)``, "Deployment probes after the order repair") and
    for ``--deploy-fleet-radial`` (``ErrorBasisPolicy(fleet_radial=...)``, "The fleet
    radial")."""
    if model.policy_kwargs.get("order_guard"):
        model.policy.order_guard = True
    if model.policy_kwargs.get("gains"):
        model.policy.set_gains(model.policy_kwargs["gains"])
    if model.policy_kwargs.get("pull_boost"):
        model.policy.set_pull_boost(model.policy_kwargs["pull_boost"])
    if model.policy_kwargs.get("fleet_radial"):
        model.policy.set_fleet_radial(model.policy_kwargs["fleet_radial"])


def train(
    model: Any,
    env: VecNormalize,
    timer: EnvTimer,
    args: argparse.Namespace,
    out: Path,
    tb_name: str = "ppo",
    extra: dict[str, Any] | None = None,
    eval_at_start: bool = False,
) -> dict[str, Any]:
    """Learn with periodic PSO comparison, checkpoints and a wall-clock cap; save and report."""
    config = parse_config(args.config)
    callbacks: list[BaseCallback] = [
        WallClockLimit(args.max_minutes * 60 if args.max_minutes else None)
    ]
    callbacks.insert(0, ObsStdFloor(env, args.obs_std_floor))
    cmp_cb = None
    if args.eval_freq > 0:
        cmp_cb = comparison_callback(
            args.scenario,
            args.n_agents,
            env,
            args.eval_freq,
            runs=args.eval_runs,
            save_dir=out,
            at_start=eval_at_start,
            **config,
        )
        callbacks.append(cmp_cb)
    if args.checkpoint_freq > 0:
        callbacks.append(
            CheckpointCallback(
                max(1, args.checkpoint_freq // env.num_envs),
                str(out / "checkpoints"),
                name_prefix=tb_name,
                save_vecnormalize=True,
            )
        )
    progress = not args.no_progress
    if progress and importlib.util.find_spec("rich") is None:
        print("SB3's progress bar needs rich and tqdm (pip install rich); training without it")
        progress = False
    t0 = time.perf_counter()
    timer.seconds, timer.samples = 0.0, 0
    model.learn(
        args.timesteps,
        callback=CallbackList(callbacks),
        progress_bar=progress,
        tb_log_name=tb_name,
        reset_num_timesteps=False,
    )
    wall = time.perf_counter() - t0
    # Evaluation time inside the training wall time; read before the final evaluation, which
    # runs after `wall` was taken.
    eval_time = cmp_cb.eval_time if cmp_cb is not None else 0.0
    deploy_guards(model)
    final = cmp_cb.run() if cmp_cb is not None else None
    model.save(out / "final_model.zip")
    env.save(str(out / "vecnormalize.pkl"))
    report = {
        "command": shlex.join([Path(sys.executable).name, *sys.argv]),
        "seed": args.seed,
        "scenario": args.scenario,
        "mix_scenarios": list(getattr(args, "mix_scenarios", [])),
        "n_agents": args.n_agents,
        "config": config,
        "reward_config": parse_config(reward_items(args)),
        "uav_env": uav_env.__version__,
        # A re-run is bit for bit on one torch build and machine; on another the weights may
        # differ (docs/TRAINING.md, "The deployed damping").
        "torch": torch.__version__,
        "timesteps": int(timer.samples),
        "wall_seconds": round(wall, 1),
        "samples_per_second": round(timer.samples / max(wall - eval_time, 1e-9)),
        "env_time_fraction": round(timer.seconds / max(wall - eval_time, 1e-9), 4),
        "eval_seconds": round(eval_time, 1),
        "torch_threads": torch.get_num_threads(),
        "final_eval": final,
        "reference": cmp_cb.reference if cmp_cb is not None else None,
        "history": cmp_cb.history if cmp_cb is not None else [],
        **(extra or {}),
    }
    (out / "run.json").write_text(json.dumps(report, indent=1) + "\n")
    print(
        f"trained {timer.samples} samples in {wall:.0f} s "
        f"({report['samples_per_second']} samples/s outside evaluation, "
        f"{100 * report['env_time_fraction']:.1f} % of it in the env); saved to {out}"
    )
    return report


def benchmark(args: argparse.Namespace, hp: dict[str, Any]) -> dict[str, Any]:
    """SB3-default PPO vs the tuned settings, same process, same scenario: samples/s.

    One short warm-up of each, then ``--benchmark-repeats`` alternating runs of each; the
    medians are reported (the machine is shared and noisy)."""
    config = parse_config(args.config)

    def one(label: str, steps: int) -> dict[str, float]:
        if label == "sb3_default":
            # SB3 defaults (n_steps 2048 per env, batch 64, 10 epochs, 2×64 MLP) on 4 fleets.
            env, timer, _ = build_env(args.scenario, args.n_agents, 4, args.seed, **config)
            model = PPO("MlpPolicy", env, seed=args.seed, device="cpu")
        else:
            env, timer, _ = build_env(
                args.scenario,
                args.n_agents,
                hp["num_fleets"],
                args.seed,
                args.env_threads,
                norm_obs=normalises_obs(hp),
                **config,
            )
            model = make_ppo(env, args.seed, hp, None)
        t0 = time.perf_counter()
        timer.seconds = 0.0
        model.learn(steps)
        wall = time.perf_counter() - t0
        return {"samples_per_second": steps / wall, "env_time_fraction": timer.seconds / wall}

    labels = ("sb3_default", "tuned")
    for label in labels:  # warm-up: imports, allocator, first-call overheads
        one(label, 24_576)
    runs: dict[str, list[dict[str, float]]] = {k: [] for k in labels}
    for r in range(args.benchmark_repeats):
        for label in labels:
            runs[label].append(one(label, args.benchmark_samples))
            print(label, r, {k: round(v, 4) for k, v in runs[label][-1].items()}, flush=True)
    results: dict[str, Any] = {"samples": args.benchmark_samples}
    for label in labels:
        sps = [x["samples_per_second"] for x in runs[label]]
        frac = [x["env_time_fraction"] for x in runs[label]]
        results[label] = {
            "median_samples_per_second": round(float(np.median(sps))),
            "median_env_time_fraction": round(float(np.median(frac)), 4),
            "samples_per_second": [round(x) for x in sps],
            "env_time_fraction": [round(x, 4) for x in frac],
        }
    results["hyperparameters"] = hp
    results["speedup"] = round(
        results["tuned"]["median_samples_per_second"]
        / results["sb3_default"]["median_samples_per_second"],
        2,
    )
    print(json.dumps(results, indent=1))
    return results


def add_common_args(p: argparse.ArgumentParser, timesteps: int) -> None:
    """Options shared by the training scripts."""
    p.add_argument(
        "--scenario",
        choices=uav_env.SCENARIOS,
        default="fixed_target",
        help="the scenario trained on, and the one the periodic evaluation against PSO flies",
    )
    p.add_argument(
        "--mix-scenarios",
        nargs="*",
        choices=uav_env.SCENARIOS,
        default=[],
        metavar="SCENARIO",
        help="train on these scenarios too (fleets split evenly); evaluation stays on --scenario",
    )
    p.add_argument("--n-agents", type=positive_int, default=3, help="drones per fleet")
    p.add_argument(
        "--seed",
        type=seed_int,
        default=0,
        help="seed of the training envs' starts and of SB3's weights and sampling",
    )
    p.add_argument(
        "--timesteps",
        type=non_negative_int,
        default=timesteps,
        help="length of training, agent samples (SB3's total_timesteps: one per env slot and step)",
    )
    p.add_argument(
        "--out",
        type=Path,
        default=None,
        help="directory of the models, checkpoints, tb/ and run.json (default: "
        "runs/<algorithm>_SCENARIO_nN_sSEED)",
    )
    p.add_argument(
        "--max-minutes",
        type=finite_non_negative_float,
        default=None,
        help="stop training after this wall time, minutes (0 or none given: no limit)",
    )
    p.add_argument(
        "--torch-threads",
        type=positive_int,
        default=1,
        help="torch.set_num_threads: the threads of the gradient updates",
    )
    p.add_argument(
        "--env-threads",
        type=positive_int,
        default=1,
        help="threads the batched env steps its fleets on",
    )
    p.add_argument(
        "--eval-freq",
        type=non_negative_int,
        default=250_000,
        help="evaluate against PSO every this many agent samples, keeping the best as "
        "best_model.zip (0: no periodic evaluation)",
    )
    p.add_argument(
        "--eval-runs",
        type=positive_int,
        default=8,
        help="seeded runs (seed 10000, held out) of each evaluation against PSO",
    )
    p.add_argument(
        "--checkpoint-freq",
        type=non_negative_int,
        default=1_000_000,
        help="save a checkpoint (model and VecNormalize) into checkpoints/ every this many "
        "agent samples (0: no checkpoints)",
    )
    p.add_argument(
        "--config",
        nargs="*",
        default=[],
        metavar="KEY=VALUE",
        help="scenario overrides for training and evaluation, e.g. episode_time=20",
    )
    reward = p.add_mutually_exclusive_group()
    reward.add_argument(
        "--reward-config",
        nargs="*",
        default=None,
        metavar="KEY=VALUE",
        help="overrides for the training env only (its reward); default: "
        + " ".join(TRAIN_REWARD)
        + "; evaluation and the PSO reference use the scenario's own config",
    )
    reward.add_argument(
        "--paper-reward",
        action="store_true",
        help="train on the env's own reward (-0.1·Λ_i with φ = e², no effort term)",
    )
    p.add_argument(
        "--obs-std-floor",
        type=finite_non_negative_float,
        default=0.05,
        help="lower bound of the observation normalisation std (SI units; 0: off; only where "
        "VecNormalize normalises observations: not with --extractor formation)",
    )
    p.add_argument(
        "--no-progress", action="store_true", help="no SB3 progress bar (it needs rich and tqdm)"
    )


def add_ppo_args(p: argparse.ArgumentParser) -> None:
    """The tunable PPO hyperparameters (defaults: :data:`TUNED`)."""
    for k, v in TUNED.items():
        flag = "--" + k.replace("_", "-")
        if k in TUNED_CHOICES:
            p.add_argument(flag, choices=TUNED_CHOICES[k], default=v, help=TUNED_HELP[k])
        elif isinstance(v, list):
            p.add_argument(flag, type=TUNED_TYPES[k], nargs="+", default=v, help=TUNED_HELP[k])
        else:
            p.add_argument(flag, type=TUNED_TYPES[k], default=v, help=TUNED_HELP[k])
    p.add_argument(
        "--basis",
        nargs="+",
        choices=list(BASIS),
        default=None,
        help="with --head basis: the error vectors the mean action combines (default: the "
        "script's recipe: DEFAULT_BASIS in train_ppo.py, GENERAL_BASIS in train_general.py)",
    )
    p.add_argument(
        "--basis-init",
        type=finite_float,
        nargs="+",
        default=None,
        help="with --head basis: their starting coefficients (default: the recipe's for its "
        "own vectors, BASIS's for a --basis given here)",
    )
    p.add_argument(
        "--guard",
        type=finite_non_negative_float,
        default=None,
        help="with --head basis: drop the part of the mean action towards a neighbour closer "
        "than this, m (0: off; default: the script's recipe)",
    )
    p.add_argument(
        "--order-guard",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="with --head basis: ring neighbours of fleets of more than three may not pass "
        "each other round the target (pso.keep_order's rule; default: the script's recipe)",
    )
    p.add_argument(
        "--deploy-gain",
        nargs="*",
        default=None,
        metavar="VECTOR=FACTOR",
        help="with --head basis: multiply the learned coefficients of these --basis vectors "
        "by these factors in the saved policy (training runs without; none given: no gains; "
        "default: the script's recipe)",
    )
    p.add_argument(
        "--deploy-pull-boost",
        nargs=3,
        type=float,
        default=None,
        metavar=("GAIN", "ONSET", "RAMP"),
        help="with --head basis: in the saved policy, multiply the chord pull of a neighbour "
        "closer than desired by more than ONSET m by up to GAIN, reached RAMP m further "
        "(training runs without; GAIN 1: none; default: the script's recipe)",
    )
    p.add_argument(
        "--deploy-fleet-radial",
        nargs=4,
        type=float,
        default=None,
        metavar=("WEIGHT", "ONSET", "FULL", "INTACT"),
        help="with --head basis: in the saved policy, blend the radial vector with the mean "
        "radial error of the agent and its live neighbours, by up to WEIGHT while every one "
        "of them is more than ONSET m off the ring (WEIGHT from FULL m) and no chord in view "
        "is more than INTACT m off (none from twice that; training runs without; WEIGHT 0: "
        "none; default: the script's recipe)",
    )
    # A script's own recipe (train_general.py sets its own with set_defaults).
    p.set_defaults(
        recipe_basis=list(DEFAULT_BASIS),
        recipe_basis_init=None,
        recipe_guard=0.0,
        recipe_order_guard=False,
        recipe_deploy_gain={},
        recipe_deploy_pull_boost=None,
        recipe_deploy_fleet_radial=None,
    )
    p.add_argument(
        "--squash",
        action="store_true",
        help="with --head basis: scale the mean action into the box along its direction "
        "instead of clipping each axis",
    )


def hyperparameters(
    args: argparse.Namespace, parser: argparse.ArgumentParser | None = None
) -> dict[str, Any]:
    """The PPO hyperparameters of the parsed flags (keys of :data:`TUNED`, plus the basis
    head's). A bad combination is ``parser``'s usage error (exit 2; without a parser,
    ``SystemExit`` with the message)."""
    try:
        return _hyperparameters(args)
    except UsageError as e:
        if parser is None:
            raise SystemExit(str(e)) from None
        parser.error(str(e))


def _hyperparameters(args: argparse.Namespace) -> dict[str, Any]:
    hp = {k: getattr(args, k) for k in TUNED}
    if hp["head"] != "basis":
        if (
            args.basis is not None
            or args.basis_init is not None
            or args.squash
            or args.guard
            or args.order_guard
            or args.deploy_gain
            or args.deploy_pull_boost
            or args.deploy_fleet_radial
        ):
            raise UsageError(
                "--basis, --basis-init, --squash, --guard, --order-guard, --deploy-gain, "
                "--deploy-pull-boost and --deploy-fleet-radial need --head basis"
            )
        return hp
    basis = list(args.recipe_basis) if args.basis is None else list(args.basis)
    if args.basis_init is not None:
        if len(args.basis_init) != len(basis):
            raise UsageError(
                f"--basis-init needs one coefficient per --basis vector ({len(basis)}: "
                f"{' '.join(basis)}), got {len(args.basis_init)}"
            )
        if not np.isfinite(args.basis_init).all():
            raise UsageError(f"--basis-init must be finite numbers; got {args.basis_init}")
        init = list(args.basis_init)
    elif args.basis is None and args.recipe_basis_init is not None:
        init = list(args.recipe_basis_init)
    else:
        init = [BASIS[n] for n in basis]
    guard = args.recipe_guard if args.guard is None else args.guard
    if not (np.isfinite(guard) and guard >= 0.0):
        raise UsageError(f"--guard must be a distance ≥ 0 m; got {guard}")
    hp["basis"] = basis
    hp["basis_init"] = init
    if guard > 0.0:
        hp["guard"] = float(guard)
    if args.recipe_order_guard if args.order_guard is None else args.order_guard:
        hp["order_guard"] = True
    if args.squash:
        hp["squash"] = True
    gains = (
        dict(args.recipe_deploy_gain) if args.deploy_gain is None else parse_gains(args.deploy_gain)
    )
    unknown = [n for n in gains if n not in basis]
    if unknown:
        raise UsageError(f"--deploy-gain names {unknown}, not --basis vectors ({' '.join(basis)})")
    if gains:
        hp["deploy_gains"] = gains
    boost = _deploy_option(args, "pull_boost", check_pull_boost)
    if boost is not None and boost[0] > 1.0:  # a gain of 1 is none
        hp["deploy_pull_boost"] = list(boost)
    fleet = _deploy_option(args, "fleet_radial", check_fleet_radial)
    if fleet is not None and fleet[0] > 0.0:  # a weight of 0 is none
        hp["deploy_fleet_radial"] = list(fleet)
    return hp


def _deploy_option(
    args: argparse.Namespace, name: str, check: Callable[[Any], tuple[float, ...] | None]
) -> tuple[float, ...] | None:
    """``--deploy-NAME`` as given, else the script's recipe, through `check`; a bad value
    exits naming the flag."""
    value = getattr(args, f"deploy_{name}")
    if value is None:
        value = getattr(args, f"recipe_deploy_{name}")
    try:
        return check(value)
    except ValueError as e:
        raise UsageError(f"--deploy-{name.replace('_', '-')}: {e}") from None


def parse_gains(items: list[str]) -> dict[str, float]:
    """``VECTOR=FACTOR`` items → {vector: factor}, each factor finite and ≥ 0."""
    out: dict[str, float] = {}
    for item in items:
        name, sep, f = item.partition("=")
        try:
            factor = float(f)
        except ValueError:
            factor = math.nan
        if not sep or not (math.isfinite(factor) and factor >= 0.0):
            raise UsageError(f"--deploy-gain takes VECTOR=FACTOR items (factor ≥ 0), got {item!r}")
        out[name] = factor
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=DefaultsFormatter
    )
    add_common_args(p, timesteps=6_000_000)
    add_ppo_args(p)
    set_help(
        p,
        out="directory of the models, checkpoints, tb/ and run.json (default: "
        "runs/ppo_SCENARIO_nN_sSEED; --benchmark: benchmark.json, only if given)",
    )
    p.add_argument(
        "--benchmark",
        action="store_true",
        help="measure SB3-default vs tuned PPO samples/s and exit",
    )
    p.add_argument(
        "--benchmark-samples",
        type=positive_int,
        default=98_304,
        help="agent samples per configuration and run (4 rollouts of SB3's stock PPO, 8 of "
        "the tuned one)",
    )
    p.add_argument(
        "--benchmark-repeats", type=positive_int, default=5, help="runs per configuration"
    )
    args = p.parse_args(argv)
    torch.set_num_threads(args.torch_threads)
    hp = hyperparameters(args, p)
    if args.benchmark:
        check_training_args(p, args, hp, args.out)
        res = benchmark(args, hp)
        if args.out:
            args.out.mkdir(parents=True, exist_ok=True)
            (args.out / "benchmark.json").write_text(json.dumps(res, indent=1) + "\n")
        return 0
    out = args.out or Path("runs") / f"ppo_{args.scenario}_n{args.n_agents}_s{args.seed}"
    check_training_args(p, args, hp, out)
    out.mkdir(parents=True, exist_ok=True)
    env, timer, _ = build_training_env(args, hp)
    model = make_ppo(env, args.seed, hp, str(out / "tb"))
    train(model, env, timer, args, out, "ppo", {"hyperparameters": hp})
    return 0


if __name__ == "__main__":
    sys.exit(main())
