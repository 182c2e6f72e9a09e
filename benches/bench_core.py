"""Throughput of FleetBatch.step from Python: agent-steps/s and drone-substeps/s.

Default physics (sim_dt = 5 ms, 20 substeps per 0.1 s step), random actions, observations and
rewards computed. Median of 5 timed runs after a warm-up.

    python benches/bench_core.py [--fleets 1 64 1024 4096] [--threads 1 2] [--runs 5]
"""

from __future__ import annotations

import argparse
import platform
import statistics
import time

import numpy as np

import uav_env


def measure(fleets: int, threads: int, n_agents: int, runs: int, scenario: str) -> float:
    b = uav_env.FleetBatch(
        fleets, scenario=scenario, n_agents=n_agents, seed=0, num_threads=threads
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


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--fleets", type=int, nargs="+", default=[1, 64, 1024, 4096])
    ap.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--n-agents", type=int, default=3)
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--scenario", default="fixed_target")
    args = ap.parse_args()
    sub = uav_env.FleetBatch(1).substeps
    print(
        f"# uav_env {uav_env.__version__}, {platform.processor() or platform.machine()}, "
        f"{time.strftime('%Y-%m-%d')}, scenario={args.scenario}, n={args.n_agents}, "
        f"{sub} substeps/step"
    )
    print("| fleets | threads | agent-steps/s | drone-substeps/s |")
    print("|---:|---:|---:|---:|")
    for e in args.fleets:
        for t in args.threads:
            r = measure(e, t, args.n_agents, args.runs, args.scenario)
            print(f"| {e} | {t} | {r:,.0f} | {r * sub:,.0f} |", flush=True)


if __name__ == "__main__":
    main()
