"""Throughput of the native TorchRL env against raw FleetBatch (and VMAS's TorchRL env).

Random actions, E fleets × n drones, autoresets on. Every contender runs in the same process,
alternated run by run, and the table gives the median of `--runs` timed runs after a warm-up
with each one's ratio to raw ``FleetBatch`` in the same run (the machine is shared: only
same-run ratios compare), by wall time and by the process's CPU time (all its threads: less
sensitive to other processes taking the cores, but blind to a core left idle):

* ``FleetBatch.step`` — numpy actions drawn each step, Rust's next-step autoreset;
* ``FleetEnv`` step loop — ``rand_action`` + ``step_and_maybe_reset``, the loop TorchRL's
  collectors run;
* ``FleetEnv.rollout`` — ``env.rollout(steps, break_when_any_done=False)``: FleetEnv's fast
  path, which writes each step straight into preallocated (E, T) arrays;
* ``EnvBase.rollout`` — the same call through TorchRL's generic loop
  (``EnvBase.rollout(env, ...)``: a tensordict per step, stacked at the end), what the fast
  path returns the same data as;
* VMAS ``simple_spread`` through TorchRL's ``VmasEnv`` (same E and n, CPU, continuous actions),
  if ``vmas`` is installed: a 2-D point-mass world integrated once a step, so a reference for
  the TorchRL overhead rather than the same work.

    python benches/bench_torchrl.py [--fleets 1024] [--n-agents 3] [--threads 2] [--runs 5]
"""

from __future__ import annotations

import argparse
import functools
import importlib.util
import platform
import statistics
import time
from collections.abc import Callable

import numpy as np
import torch
from torchrl.envs import EnvBase

import uav_env
from uav_env.torchrl import FleetEnv


def raw_batch(fleets: int, n: int, threads: int, steps: int) -> Callable[[], float]:
    b = uav_env.FleetBatch(fleets, n_agents=n, seed=0, num_threads=threads)
    b.reset()
    rng = np.random.default_rng(0)
    shape = (fleets, n, b.action_dim)

    def run() -> float:
        t = time.perf_counter()
        for _ in range(steps):
            b.step(rng.uniform(-1.0, 1.0, shape).astype(np.float32))
        return time.perf_counter() - t

    return run


def torchrl_loop(env: torch.nn.Module, steps: int) -> Callable[[], float]:
    state = {"td": env.reset()}

    def run() -> float:
        td = state["td"]
        t = time.perf_counter()
        for _ in range(steps):
            td = env.rand_action(td)
            _, td = env.step_and_maybe_reset(td)
        state["td"] = td
        return time.perf_counter() - t

    return run


def torchrl_rollout(env: FleetEnv, steps: int, generic: bool = False) -> Callable[[], float]:
    rollout = functools.partial(EnvBase.rollout, env) if generic else env.rollout

    def run() -> float:
        t = time.perf_counter()
        rollout(steps, break_when_any_done=False)
        return time.perf_counter() - t

    return run


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--fleets", type=int, default=1024)
    ap.add_argument("--n-agents", type=int, default=3)
    ap.add_argument("--threads", type=int, default=2, help="batch threads and torch threads")
    ap.add_argument("--steps", type=int, default=100, help="steps per timed run")
    ap.add_argument("--runs", type=int, default=5)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    e, n, steps = args.fleets, args.n_agents, args.steps
    contenders: dict[str, Callable[[], float]] = {
        "FleetBatch.step (raw)": raw_batch(e, n, args.threads, steps),
        "FleetEnv step loop": torchrl_loop(
            FleetEnv(e, n_agents=n, seed=0, num_threads=args.threads), steps
        ),
        "FleetEnv.rollout": torchrl_rollout(
            FleetEnv(e, n_agents=n, seed=0, num_threads=args.threads), steps
        ),
        "EnvBase.rollout (TorchRL's generic loop)": torchrl_rollout(
            FleetEnv(e, n_agents=n, seed=0, num_threads=args.threads), steps, generic=True
        ),
    }
    if importlib.util.find_spec("vmas") is not None:
        import vmas
        from torchrl.envs.libs.vmas import VmasEnv

        vmas_env = VmasEnv(
            "simple_spread", num_envs=e, n_agents=n, continuous_actions=True, device="cpu", seed=0
        )
        contenders[f"VMAS {vmas.__version__} simple_spread (VmasEnv)"] = torchrl_loop(
            vmas_env, steps
        )
    times: dict[str, list[float]] = {k: [] for k in contenders}
    cpu: dict[str, list[float]] = {k: [] for k in contenders}
    for run in contenders.values():  # warm-up
        run()
    for _ in range(args.runs):
        for name, run in contenders.items():
            c = time.process_time()
            times[name].append(run())
            cpu[name].append(time.process_time() - c)
    import tensordict
    import torchrl

    print(
        f"# uav_env {uav_env.__version__}, torchrl {torchrl.__version__}, tensordict "
        f"{tensordict.__version__}, torch {torch.__version__}, "
        f"{platform.processor() or platform.machine()}, {time.strftime('%Y-%m-%d')}; "
        f"E = {e}, n = {n}, {args.threads} threads, {steps} steps a run, median of {args.runs}"
    )
    print("| contender | agent-steps/s | ratio to raw FleetBatch (same run) | ratio by CPU time |")
    print("|---|---:|---:|---:|")
    raw = "FleetBatch.step (raw)"
    base, base_cpu = statistics.median(times[raw]), statistics.median(cpu[raw])
    for name, ts in times.items():
        med, med_cpu = statistics.median(ts), statistics.median(cpu[name])
        print(
            f"| {name} | {e * n * steps / med:,.0f} | {base / med:.2f} | {base_cpu / med_cpu:.2f} |"
        )


if __name__ == "__main__":
    main()
