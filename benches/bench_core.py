"""Throughput of FleetBatch.step from Python: agent-steps/s and drone-substeps/s.

Default physics (sim_dt = 5 ms, 20 substeps per 0.1 s step), random actions, observations and
rewards computed. Median of 5 timed runs after a warm-up. The header names the SIMD kernel that
ran (`UAV_ENV_SIMD=baseline|avx2|avx512` forces one).

    python benches/bench_core.py [--fleets 1 64 1024 4096] [--threads 1 2] [--runs 5]
    python benches/bench_core.py --vmas   # FleetBatch 1024 x 3 against VMAS simple_spread

`--vmas` times `FleetBatch` (1024 fleets x 3, 2 threads) and VMAS `simple_spread` on the CPU
(4096 envs x 3 agents, torch on 2 threads) in the same process, alternating one run of each
`--runs` times, and reports the medians and their ratio (the machine is shared: only same-run
ratios compare). An agent-step is one agent through one env step on both sides.
`--vmas-threads 1` runs both sides on one thread: torch's two OpenMP threads lose much more
than rayon's when another process holds a core, so under load the 2-thread ratio flatters us.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import time

import numpy as np

import uav_env


def measure(
    fleets: int, threads: int, n_agents: int, runs: int, scenario: str, precision: str
) -> float:
    b = uav_env.FleetBatch(
        fleets,
        scenario=scenario,
        n_agents=n_agents,
        seed=0,
        num_threads=threads,
        sim={"precision": precision},
    )
    rng = np.random.default_rng(0)
    acts = rng.uniform(-1, 1, (fleets, n_agents, b.action_dim)).astype(np.float32)
    # Aim for ~0.3 s a run whatever the batch size.
    steps = max(10, int(300_000 / (fleets * n_agents)))
    for _ in range(max(3, steps // 5)):
        b.step(acts)
    rates = []
    for _ in range(runs):
        t = time.perf_counter()
        for _ in range(steps):
            b.step(acts)
        rates.append(fleets * n_agents * steps / (time.perf_counter() - t))
    return statistics.median(rates)


class Timed:
    """One side of a comparison: `run()` returns agent-steps/s of one timed run."""

    def __init__(self, step: object, agents_per_step: int, steps: int) -> None:
        self.step, self.agents, self.steps = step, agents_per_step, steps
        for _ in range(max(3, steps // 5)):
            step()

    def run(self) -> float:
        t = time.perf_counter()
        for _ in range(self.steps):
            self.step()
        return self.agents * self.steps / (time.perf_counter() - t)


def uav_side(fleets: int, threads: int, n_agents: int, precision: str) -> Timed:
    b = uav_env.FleetBatch(
        fleets,
        "fixed_target",
        n_agents=n_agents,
        seed=0,
        num_threads=threads,
        sim={"precision": precision},
    )
    rng = np.random.default_rng(0)
    acts = rng.uniform(-1, 1, (fleets, n_agents, b.action_dim)).astype(np.float32)
    return Timed(
        lambda: b.step(acts), fleets * n_agents, max(10, int(1_500_000 / (fleets * n_agents)))
    )


def vmas_side(num_envs: int, n_agents: int, threads: int) -> tuple[Timed, str]:
    import torch
    import vmas

    torch.set_num_threads(threads)
    env = vmas.make_env(
        "simple_spread",
        num_envs=num_envs,
        device="cpu",
        continuous_actions=True,
        n_agents=n_agents,
        seed=0,
    )
    env.reset()
    g = torch.Generator().manual_seed(0)
    acts = [torch.rand(num_envs, 2, generator=g) * 2 - 1 for _ in range(n_agents)]
    side = Timed(
        lambda: env.step(acts), num_envs * n_agents, max(10, 1_500_000 // (num_envs * n_agents))
    )
    return side, f"vmas {vmas.__version__}, torch {torch.__version__}"


def compare_vmas(runs: int, threads: int, precisions: list[str]) -> None:
    ours = {p: uav_side(1024, threads, 3, p) for p in precisions}
    theirs, versions = vmas_side(4096, 3, threads)
    a: dict[str, list[float]] = {p: [] for p in precisions}
    b = []
    for _ in range(runs):  # alternate, so drifts in machine load hit every side alike
        for p in precisions:
            a[p].append(ours[p].run())
        b.append(theirs.run())
    mb = statistics.median(b)
    print(f"# {versions}; medians of {runs} alternating runs; load {os.getloadavg()[0]:.2f}")
    print("| what | agent-steps/s | ratio to VMAS |")
    print("|---|---:|---:|")
    for p in precisions:
        ma = statistics.median(a[p])
        per_round = statistics.median(x / y for x, y in zip(a[p], b, strict=True))
        print(
            f"| FleetBatch 1024 x 3, {threads} threads, fixed_target, {p} | {ma:,.0f} | "
            f"**{ma / mb:.2f}x** (per round {per_round:.2f}x) |"
        )
    print(f"| VMAS simple_spread 4096 x 3, CPU, torch {threads} threads | {mb:,.0f} | 1x |")
    runs_ours = ", ".join(f"{p} {[round(x) for x in a[p]]}" for p in precisions)
    print(f"# runs: {runs_ours}, vmas {[round(x) for x in b]}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--fleets", type=int, nargs="+", default=[1, 64, 1024, 4096])
    ap.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--n-agents", type=int, default=3)
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--scenario", default="fixed_target")
    ap.add_argument("--vmas", action="store_true", help="1024 x 3 against VMAS, same threads")
    ap.add_argument("--vmas-threads", type=int, default=2, help="threads of both sides")
    ap.add_argument(
        "--precision",
        nargs="+",
        choices=["f64", "f32"],
        default=["f64", "f32"],
        help="sim.precision of the FleetBatch side (each one timed)",
    )
    args = ap.parse_args()
    sub = uav_env.FleetBatch(1).substeps
    print(
        f"# uav_env {uav_env.__version__}, {platform.processor() or platform.machine()}, "
        f"simd={uav_env.simd_level()}, {time.strftime('%Y-%m-%d')}, scenario={args.scenario}, "
        f"n={args.n_agents}, {sub} substeps/step"
    )
    if args.vmas:
        compare_vmas(args.runs, args.vmas_threads, args.precision)
        return
    print("| precision | fleets | threads | agent-steps/s | drone-substeps/s |")
    print("|---|---:|---:|---:|---:|")
    for p in args.precision:
        for e in args.fleets:
            for t in args.threads:
                r = measure(e, t, args.n_agents, args.runs, args.scenario, p)
                print(f"| {p} | {e} | {t} | {r:,.0f} | {r * sub:,.0f} |", flush=True)


if __name__ == "__main__":
    main()
