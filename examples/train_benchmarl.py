"""MAPPO / IPPO / MASAC from BenchMARL on uav_env, on a CPU, evaluated against PSO.

Trains on a uav_env BenchMARL task (``uav_env.envs.benchmarl.UavTask``; the batched TorchRL
``FleetEnv`` underneath, policies reading the formation-error features) and then flies the
trained policy and the experts on the paper's 20 seeded runs with the SPEC §7 metrics:

    python examples/train_benchmarl.py --algorithm mappo --scenario fixed_target --n-agents 3 \\
        --frames 1500000 --max-minutes 10 --seed 0 --out runs/benchmarl_mappo

Writes to --out: ``report.md`` (the evaluation table and figures), ``run.json`` (command,
seed, configuration, wall time, frames, the headline errors against PSO) and BenchMARL's own
output folder. ``--frames`` counts fleet steps (each holds n agent samples), as BenchMARL
does; a run is fixed by its frames and seed. ``--max-minutes`` is a safety net: it stops
training at the first collection after the limit and evaluates the policy as it is then.

Why these defaults (2 shared CPU cores): few big minibatches a batch (the update dominates
the wall time), BenchMARL's MLP at 2 × 64 (256 wide layers cost 4× the time for no gain
here), learning rate 3e-4 instead of 5e-5, an initial action σ of 0.5, and the training
reward of ``train_ppo.py`` (φ = |e| and a small effort term, in the task's YAML defaults).
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys
import time
from pathlib import Path
from typing import Any

import torch
from benchmarl.algorithms import IppoConfig, MappoConfig, MasacConfig
from benchmarl.experiment import Callback, Experiment, ExperimentConfig
from benchmarl.models import MlpConfig

import uav_env
from uav_env.batch import resolved_config
from uav_env.envs.benchmarl import UavTask, policy_from_experiment
from uav_env.errors import UavEnvError
from uav_env.eval._checks import (
    DefaultsFormatter,
    check_out_dir,
    finite_non_negative_float,
    finite_positive_float,
    non_negative_int,
    positive_int,
    positive_unit_float,
    seed_int,
    unit_interval_float,
)
from uav_env.eval.evaluate import evaluate, final_errors

ALGORITHMS = {"mappo": MappoConfig, "ippo": IppoConfig, "masac": MasacConfig}

#: Experiment defaults (see the module docstring); each is a command-line option.
DEFAULTS: dict[str, Any] = {
    "num_fleets": 64,
    "frames_per_batch": 6400,
    "minibatch_size": 1600,
    "epochs": 4,
    "lr": 3e-4,
    "gamma": 0.99,
    "lmbda": 0.95,
    "hidden": [64, 64],
    "init_std": 0.5,
    "off_policy_steps": 200,
    "off_policy_batch": 1024,
}

#: The argparse ``type=`` of every :data:`DEFAULTS` number (a list: of each element).
TYPES = {
    "num_fleets": positive_int,
    "frames_per_batch": positive_int,
    "minibatch_size": positive_int,
    "epochs": positive_int,
    "lr": finite_positive_float,
    "gamma": positive_unit_float,
    "lmbda": unit_interval_float,
    "hidden": positive_int,
    "init_std": finite_positive_float,
    "off_policy_steps": positive_int,
    "off_policy_batch": positive_int,
}

#: The help text of every :data:`DEFAULTS` option; a frame is one fleet step.
HELP = {
    "num_fleets": "fleets of the collecting env (BenchMARL's on_policy_n_envs_per_worker and "
    "off_policy_n_envs_per_worker)",
    "frames_per_batch": "frames collected per training batch (on/off_policy_collected_frames_"
    "per_batch); masac's replay holds max(10 × this, 100000)",
    "minibatch_size": "mappo/ippo: frames per minibatch (on_policy_minibatch_size)",
    "epochs": "mappo/ippo: passes over each batch (on_policy_n_minibatch_iters = max(1, "
    "epochs × frames-per-batch / minibatch-size))",
    "lr": "BenchMARL's lr: Adam's step size",
    "gamma": "BenchMARL's gamma: discount per env step (sim.plan_dt, 0.1 s)",
    "lmbda": "mappo/ippo: the GAE λ (lmbda)",
    "hidden": "hidden layer widths of the actor's and the critic's MLPs (num_cells)",
    "init_std": "starting action σ (the algorithm's scale_mapping biased_softplus_σ)",
    "off_policy_steps": "masac: optimiser steps per collected batch (off_policy_n_optimizer_steps)",
    "off_policy_batch": "masac: frames per optimiser step, sampled from the replay "
    "(off_policy_train_batch_size)",
}


class _TimeUp(Exception):
    """Raised by :class:`_WallClock` to end training at the time limit."""


class _WallClock(Callback):
    def __init__(self, seconds: float) -> None:
        super().__init__()
        self.seconds = seconds
        self.start = time.perf_counter()

    def on_batch_collected(self, batch: Any) -> None:
        if time.perf_counter() - self.start > self.seconds:
            raise _TimeUp


def experiment_config(args: argparse.Namespace, out: Path) -> ExperimentConfig:
    cfg = ExperimentConfig.get_from_yaml()
    on_policy = args.algorithm != "masac"
    cfg.max_n_frames = args.frames
    cfg.gamma = args.gamma
    cfg.lr = args.lr
    cfg.on_policy_n_envs_per_worker = args.num_fleets
    cfg.on_policy_collected_frames_per_batch = args.frames_per_batch
    cfg.on_policy_minibatch_size = args.minibatch_size
    cfg.on_policy_n_minibatch_iters = max(
        1, args.epochs * args.frames_per_batch // args.minibatch_size
    )
    cfg.off_policy_n_envs_per_worker = args.num_fleets
    cfg.off_policy_collected_frames_per_batch = args.frames_per_batch
    cfg.off_policy_n_optimizer_steps = args.off_policy_steps
    cfg.off_policy_train_batch_size = args.off_policy_batch
    cfg.off_policy_memory_size = max(10 * args.frames_per_batch, 100_000)
    # We evaluate against the experts ourselves, on the paper's seeds, after training.
    cfg.evaluation = False
    cfg.render = False
    cfg.loggers = ["csv"]
    cfg.create_json = False
    cfg.checkpoint_at_end = False
    cfg.save_folder = str(out)
    if not on_policy and cfg.max_n_frames < cfg.off_policy_collected_frames_per_batch:
        cfg.max_n_frames = cfg.off_policy_collected_frames_per_batch
    return cfg


def algorithm_config(args: argparse.Namespace) -> Any:
    cfg = ALGORITHMS[args.algorithm].get_from_yaml()
    # biased_softplus_<b>: the action scale starts at b.
    cfg.scale_mapping = f"biased_softplus_{args.init_std}"
    if args.algorithm != "masac":
        cfg.lmbda = args.lmbda
    return cfg


def model_config(args: argparse.Namespace) -> MlpConfig:
    cfg = MlpConfig.get_from_yaml()
    cfg.num_cells = list(args.hidden)
    return cfg


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=DefaultsFormatter
    )
    p.add_argument(
        "--algorithm",
        choices=sorted(ALGORITHMS),
        default="mappo",
        help="BenchMARL's algorithm: mappo, ippo (on-policy) or masac (off-policy)",
    )
    p.add_argument(
        "--scenario", choices=uav_env.SCENARIOS, default="fixed_target", help="the task's scenario"
    )
    p.add_argument("--n-agents", type=positive_int, default=3, help="drones per fleet")
    p.add_argument("--seed", type=seed_int, default=0, help="the experiment's seed")
    p.add_argument(
        "--frames",
        type=positive_int,
        default=1_500_000,
        help="BenchMARL's max_n_frames: fleet steps of training (n agent samples each)",
    )
    p.add_argument(
        "--max-minutes",
        type=finite_non_negative_float,
        default=None,
        help="stop training at the first collection after this wall time, minutes, and "
        "evaluate the policy as it is (0 or none given: no limit)",
    )
    p.add_argument(
        "--observation",
        choices=["formation", "raw"],
        default="formation",
        help="what the policies read: formation, the formation-error features; raw, the "
        "observation in SI units",
    )
    p.add_argument(
        "--eval-runs",
        type=positive_int,
        default=20,
        help="seeded runs the trained policy and PSO fly after training",
    )
    p.add_argument(
        "--eval-seed", type=non_negative_int, default=0, help="seed of the evaluation's starts"
    )
    p.add_argument(
        "--torch-threads",
        type=positive_int,
        default=1,
        help="torch threads of training and evaluation (torch.set_num_threads)",
    )
    p.add_argument(
        "--out",
        type=Path,
        default=None,
        help="directory of report.md, run.json and BenchMARL's output (default: "
        "runs/benchmarl_ALGORITHM_SCENARIO_sSEED)",
    )
    for k, v in DEFAULTS.items():
        flag = "--" + k.replace("_", "-")
        if isinstance(v, list):
            p.add_argument(flag, type=TYPES[k], nargs="+", default=v, help=HELP[k])
        else:
            p.add_argument(flag, type=TYPES[k], default=v, help=HELP[k])
    args = p.parse_args(argv)
    try:
        resolved_config(args.scenario, args.n_agents)
    except UavEnvError as e:
        p.error(f"--n-agents: {e}")
    if args.eval_seed >= 2**64:
        p.error(f"--eval-seed: expected a seed in [0, 2**64), got {args.eval_seed}")
    torch.set_num_threads(args.torch_threads)
    out = args.out or Path("runs") / f"benchmarl_{args.algorithm}_{args.scenario}_s{args.seed}"
    try:
        check_out_dir(out, "--out")
    except UavEnvError as e:
        p.error(str(e))
    out = out.resolve()
    out.mkdir(parents=True, exist_ok=True)

    task = getattr(UavTask, args.scenario.upper()).get_from_yaml()
    task = getattr(UavTask, args.scenario.upper()).get_task(
        {
            **task.config,
            "n_agents": args.n_agents,
            "observation": args.observation,
            "num_threads": 1,
        }
    )
    clock = _WallClock(60 * args.max_minutes if args.max_minutes else float("inf"))
    experiment = Experiment(
        task=task,
        algorithm_config=algorithm_config(args),
        model_config=model_config(args),
        critic_model_config=model_config(args),
        seed=args.seed,
        config=experiment_config(args, out),
        callbacks=[clock],
    )
    t0 = time.perf_counter()
    stopped_early = False
    try:
        experiment.run()
    except _TimeUp:
        # BenchMARL prints "Experiment failed and is closing gracefully" for any exception
        # out of its loop; this one is the time limit, and the policy is kept.
        stopped_early = True
        print(f"training stopped at the {args.max_minutes}-minute limit")
    train_time = time.perf_counter() - t0
    frames = int(experiment.total_frames)
    print(f"trained {frames} frames in {train_time:.0f} s (stopped early: {stopped_early})")

    policy = policy_from_experiment(experiment, args.algorithm)
    ev = evaluate(
        {"pso": "pso", args.algorithm: policy},
        scenarios=[args.scenario],
        runs=args.eval_runs,
        seed=args.eval_seed,
        n_agents=args.n_agents,
        out=out,
        title=f"# BenchMARL {args.algorithm.upper()} against PSO",
    )
    pso, learned = (final_errors(tr) for tr in ev.traces[args.scenario])
    ratio = learned["d_t_err"] / pso["d_t_err"]
    print(ev.markdown)
    print(f"err D_T: {args.algorithm} {learned['d_t_err']:.4f} m, PSO {pso['d_t_err']:.4f} m")
    print(f"ratio to PSO: {ratio:.2f}x")
    report = {
        "command": shlex.join([sys.executable, *sys.argv]) if argv is None else shlex.join(argv),
        "algorithm": args.algorithm,
        "scenario": args.scenario,
        "n_agents": args.n_agents,
        "seed": args.seed,
        "settings": {k: getattr(args, k) for k in DEFAULTS},
        "task": task.config,
        "train_seconds": train_time,
        "frames": frames,
        "agent_samples_per_second": frames * args.n_agents / max(train_time, 1e-9),
        "stopped_early": stopped_early,
        "eval": {"runs": args.eval_runs, "seed": args.eval_seed, "pso": pso, "policy": learned},
        "d_t_err_ratio_to_pso": ratio,
        "versions": {"uav_env": uav_env.__version__, "torch": torch.__version__},
    }
    (out / "run.json").write_text(json.dumps(report, indent=1, default=float) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
