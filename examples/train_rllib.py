"""Multi-agent PPO on uav_env with Ray RLlib: a local Ray by default, a cluster with --address.

    python examples/train_rllib.py --scenario fixed_target --n-agents 3 --iterations 200 \\
        --env-runners 2 --envs-per-runner 1 --num-fleets 16 --num-cpus 2 --out runs/rllib

    # on a Ray cluster (see docs/SCALING.md): the head's address, more runners
    python examples/train_rllib.py --address ray://head:10001 --env-runners 32 ...

    # resume from a checkpoint
    python examples/train_rllib.py --restore runs/rllib/checkpoint_000100 --iterations 200

Each iteration prints the agent steps sampled, agent steps/s, the mean return per agent and
the fleets' final D_T and D_I. Every --checkpoint-every iterations (and at the end) it writes
``<out>/checkpoint_<iter>`` (RLlib's checkpoint plus ``uav_env_rllib.json``); ``<out>/final``
is the last one. Load one as a batch policy with ``uav_env.envs.rllib.load_policy(path)``; at the
end the script flies it on --eval-runs seeded runs beside PSO, APF and MPC (the same initial
conditions) and prints the table (``--eval-runs 0`` skips that).

``--benchmark`` measures RLlib's sampling throughput (agent steps/s) of the native fleet env
and of the PettingZoo wrapper with 1 and 2 env runners, and exits.
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys
import time
from pathlib import Path
from typing import Any

import ray

import uav_env
from uav_env.batch import check_count, resolved_config
from uav_env.envs.rllib import (
    BACKENDS,
    POLICY_MODES,
    is_checkpoint,
    load_policy,
    ppo_config,
    save_checkpoint,
)
from uav_env.errors import UavEnvError
from uav_env.eval._checks import (
    DefaultsFormatter,
    check_out_dir,
    finite_non_negative_float,
    finite_positive_float,
    non_negative_int,
    positive_int,
    seed_int,
)


def build_config(args: argparse.Namespace, **over: Any) -> Any:
    kw: dict[str, Any] = {
        "n_agents": args.n_agents,
        "num_fleets": args.num_fleets,
        "backend": args.backend,
        "policies": args.policies,
        "num_env_runners": args.env_runners,
        "num_envs_per_env_runner": args.envs_per_runner,
        "seed": args.seed,
        "train_batch_size": args.train_batch_size,
        "minibatch_size": args.minibatch_size,
        "num_epochs": args.num_epochs,
        "lr": args.lr,
        "num_cpus_per_env_runner": args.cpus_per_runner,
        "num_cpus_for_main_process": args.cpus_main,
    }
    kw.update(over)
    return ppo_config(args.scenario, **kw)


def progress_line(r: dict[str, Any], wall: float) -> str:
    er = r.get("env_runners", {})
    steps = er.get("num_agent_steps_sampled", {})
    total = sum(steps.values()) if isinstance(steps, dict) else float(steps or 0)
    parts = [
        f"iter {r['training_iteration']:4d}",
        f"agent steps {total:8.0f}",
        f"{total / max(wall, 1e-9):8.0f} agent-steps/s",
    ]
    for key, label in (
        ("agent_return_mean", "return/agent"),
        ("fleet_d_t", "D_T"),
        ("fleet_d_i", "D_I"),
        ("fleet_collisions", "collisions"),
    ):
        if key in er:
            parts.append(f"{label} {er[key]:.3f}")
    return " | ".join(parts)


def evaluate_policy(args: argparse.Namespace, ckpt: Path) -> str:
    """The trained policy beside the experts on the same seeded runs (a markdown table)."""
    from uav_env.eval.experiments import markdown_table, simulate, summarise

    rows = []
    pols: dict[str, Any] = {e: e for e in args.experts}
    pols["rllib_ppo"] = load_policy(ckpt, name="rllib_ppo")
    for label, p in pols.items():
        tr = simulate(p, args.scenario, args.eval_runs, 0, args.n_agents, name=label)
        rows.append(summarise(tr))
    return markdown_table(rows)


def train(args: argparse.Namespace) -> int:
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    algo = build_config(args).build_algo()
    try:
        if args.restore:
            algo.restore_from_path(str(Path(args.restore).resolve()))
            print(f"restored {args.restore} at iteration {algo.iteration}", flush=True)
        history = []
        t_start = time.perf_counter()
        ckpt = None
        while algo.iteration < args.iterations:
            t0 = time.perf_counter()
            r = algo.train()
            wall = time.perf_counter() - t0
            print(progress_line(r, wall), flush=True)
            er = r.get("env_runners", {})
            history.append(
                {
                    "iteration": r["training_iteration"],
                    "seconds": round(wall, 3),
                    **{
                        k: float(er[k])
                        for k in ("agent_return_mean", "fleet_d_t", "fleet_d_i")
                        if k in er
                    },
                }
            )
            it = algo.iteration
            if args.checkpoint_every and it % args.checkpoint_every == 0:
                ckpt = save_checkpoint(algo, out / f"checkpoint_{it:06d}", iterations=it)
        ckpt = save_checkpoint(algo, out / "final", iterations=algo.iteration)
        report = {
            "command": shlex.join(sys.argv),
            "uav_env": uav_env.__version__,
            "ray": ray.__version__,
            "iterations": algo.iteration,
            "wall_seconds": round(time.perf_counter() - t_start, 1),
            "history": history,
        }
        (out / "run.json").write_text(json.dumps(report, indent=1) + "\n")
        print(f"wrote {ckpt}", flush=True)
    finally:
        algo.stop()
    if args.eval_runs > 0:
        print(evaluate_policy(args, ckpt))
    return 0


def benchmark(args: argparse.Namespace) -> int:
    """Sampling throughput (agent steps/s) of both backends with 1 and 2 env runners."""
    fleets = args.num_fleets
    rows = []
    for runners in (1, 2):
        for backend in ("fleet", "pettingzoo"):
            # The same agents per runner: one env of E fleets, or E one-fleet envs.
            envs = 1 if backend == "fleet" else fleets
            cfg = build_config(
                args,
                backend=backend,
                num_env_runners=runners,
                num_envs_per_env_runner=envs,
                num_cpus_per_env_runner=1,
                num_cpus_for_main_process=0,  # idle while the runners sample
            )
            algo = cfg.build_algo()
            try:
                group = algo.env_runner_group
                env_steps = args.benchmark_steps * (1 if backend == "fleet" else fleets)

                def sample(r: Any, n: int = env_steps) -> int:
                    return sum(e.agent_steps() for e in r.sample(num_timesteps=n))

                group.foreach_env_runner(sample, local_env_runner=False)  # warm-up
                t0 = time.perf_counter()
                steps = sum(group.foreach_env_runner(sample, local_env_runner=False))
                wall = time.perf_counter() - t0
            finally:
                algo.stop()
            row = {
                "env_runners": runners,
                "backend": backend,
                "envs_per_runner": envs,
                "fleets_per_env": fleets if backend == "fleet" else 1,
                "agent_steps": steps,
                "seconds": round(wall, 2),
                "agent_steps_per_s": round(steps / wall),
            }
            rows.append(row)
            print(json.dumps(row), flush=True)
    if args.out:
        Path(args.out).mkdir(parents=True, exist_ok=True)
        (Path(args.out) / "benchmark.json").write_text(json.dumps(rows, indent=1) + "\n")
    return 0


def check_args(p: argparse.ArgumentParser, args: argparse.Namespace) -> None:
    """Refuse, as usage errors, what argparse's types cannot judge alone, before Ray starts:
    the env's bounds, the checkpoint to resume from and a writable ``--out``."""
    try:
        resolved_config(args.scenario, args.n_agents)
    except UavEnvError as e:
        p.error(f"--n-agents: {e}")
    try:
        check_count(args.num_fleets, "num_fleets", 1, 1 << 20)
    except UavEnvError as e:
        p.error(f"--num-fleets: {e}")
    if args.restore is not None and not args.benchmark and not is_checkpoint(Path(args.restore)):
        p.error(
            f"--restore {args.restore!r} is not an RLlib algorithm checkpoint directory "
            "(no learner_group/learner/rl_module in it)"
        )
    try:
        check_out_dir(args.out, "--out")
    except UavEnvError as e:
        p.error(str(e))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=DefaultsFormatter
    )
    p.add_argument(
        "--address",
        default=None,
        help="the Ray cluster's address, e.g. ray://head:10001 (default: a local Ray)",
    )
    p.add_argument(
        "--num-cpus",
        type=positive_int,
        default=None,
        help="CPUs of the local Ray (ray.init's num_cpus; none given: the machine's; "
        "ignored with --address)",
    )
    p.add_argument(
        "--scenario",
        choices=uav_env.SCENARIOS,
        default="fixed_target",
        help="the scenario trained on and evaluated on",
    )
    p.add_argument("--n-agents", type=positive_int, default=3, help="drones per fleet")
    p.add_argument(
        "--backend",
        choices=list(BACKENDS),
        default="fleet",
        help="the env: fleet, the native multi-agent env of --num-fleets fleets (one call "
        "per step for all of them); pettingzoo, the PettingZoo wrapper of one fleet",
    )
    p.add_argument(
        "--policies",
        choices=POLICY_MODES,
        default="shared",
        help="shared: one RLModule for every agent; per_agent: one per drone index "
        "(uav_0 … uav_{n-1}), shared by the fleets",
    )
    p.add_argument(
        "--env-runners",
        type=non_negative_int,
        default=1,
        help="RLlib's num_env_runners: remote sampling actors (0: sample in the driver)",
    )
    p.add_argument(
        "--envs-per-runner",
        type=positive_int,
        default=1,
        help="RLlib's num_envs_per_env_runner: envs each runner steps",
    )
    p.add_argument(
        "--num-fleets",
        type=positive_int,
        default=16,
        help="fleets per env (fleet backend; --benchmark: also the PettingZoo envs per runner)",
    )
    p.add_argument(
        "--cpus-per-runner",
        type=finite_non_negative_float,
        default=1,
        help="RLlib's num_cpus_per_env_runner: the CPUs Ray reserves per runner (lower it to "
        "fit several runners on a small local Ray)",
    )
    p.add_argument(
        "--cpus-main",
        type=finite_non_negative_float,
        default=1,
        help="RLlib's num_cpus_for_main_process: CPUs of the driver (learner)",
    )
    p.add_argument(
        "--iterations",
        type=non_negative_int,
        default=100,
        help="train until the algorithm's iteration count reaches this (a --restore's "
        "iterations count)",
    )
    p.add_argument(
        "--train-batch-size",
        type=positive_int,
        default=24_576,
        help="PPO's train_batch_size: agent steps per iteration",
    )
    p.add_argument(
        "--minibatch-size",
        type=positive_int,
        default=4096,
        help="PPO's minibatch_size, agent steps (at most --train-batch-size)",
    )
    p.add_argument(
        "--num-epochs",
        type=positive_int,
        default=5,
        help="PPO's num_epochs: passes over each train batch",
    )
    p.add_argument(
        "--lr", type=finite_positive_float, default=3e-4, help="PPO's lr: Adam's step size"
    )
    p.add_argument(
        "--seed",
        type=seed_int,
        default=0,
        help="RLlib's seed (runner k's sub-env j resets with seed + k + j)",
    )
    p.add_argument(
        "--torch-threads",
        type=positive_int,
        default=1,
        help="torch threads of the driver's learner (each runner uses one)",
    )
    p.add_argument(
        "--out",
        default="runs/rllib",
        help="directory of the checkpoints, final/ and run.json (--benchmark: benchmark.json)",
    )
    p.add_argument(
        "--checkpoint-every",
        type=non_negative_int,
        default=10,
        help="write checkpoint_<iter> every this many iterations (0: only final/, at the end)",
    )
    p.add_argument(
        "--restore",
        default=None,
        help="an RLlib checkpoint directory to resume training from (its iteration count too)",
    )
    p.add_argument(
        "--eval-runs",
        type=non_negative_int,
        default=20,
        help="after training, fly the policy on this many seeded runs beside --experts and "
        "print the table (0: no evaluation)",
    )
    p.add_argument(
        "--experts",
        nargs="*",
        choices=list(uav_env.EXPERTS),
        default=list(uav_env.EXPERTS),
        help="the experts of the evaluation (none: the policy alone)",
    )
    p.add_argument(
        "--benchmark",
        action="store_true",
        help="measure RLlib's sampling (agent steps/s) of both backends with 1 and 2 env "
        "runners and exit",
    )
    p.add_argument(
        "--benchmark-steps",
        type=positive_int,
        default=600,
        help="env steps per runner and measurement (the pettingzoo backend: this × "
        "--num-fleets, one-fleet envs)",
    )
    args = p.parse_args(argv)
    check_args(p, args)

    import torch

    torch.set_num_threads(args.torch_threads)
    if args.address:
        ray.init(address=args.address)
    else:
        ray.init(num_cpus=args.num_cpus, include_dashboard=False)
    try:
        return benchmark(args) if args.benchmark else train(args)
    finally:
        ray.shutdown()


if __name__ == "__main__":
    sys.exit(main())
