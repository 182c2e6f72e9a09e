"""PSO plans/s: uav_env's Rust PSO (80 particles × 30 iterations, 3 agents) on 1 and 2 threads,
against pyswarms' GlobalBestPSO optimising the same cost (eqs. 7, 8, 13) with the same
particles, iterations and coefficients, in the same run. Median of 5 runs after a warm-up.

    python benches/bench_pso.py [--rows 3000] [--runs 5]
"""

from __future__ import annotations

import argparse
import logging
import statistics
import time

import numpy as np

import uav_env
from uav_env.experts import PSOExpert


def observations(rows: int) -> np.ndarray:
    """Start-of-episode observations (far from the ring, so no plan is cut short by the
    dead-band), tiled to `rows` rows."""
    b = uav_env.FleetBatch(max(1, rows // 3), n_agents=3, seed=0, num_threads=1)
    return np.ascontiguousarray(b.obs.reshape(-1, b.obs_dim)[:rows])


def ours(rows: np.ndarray, threads: int, runs: int) -> float:
    e = PSOExpert(scenario="fixed_target", n_agents=3, num_threads=threads)
    e.act(rows)
    rates = []
    for _ in range(runs):
        t = time.perf_counter()
        e.act(rows)
        rates.append(len(rows) / (time.perf_counter() - t))
    return statistics.median(rates)


def pyswarms_rate(obs: np.ndarray, runs: int, plans: int) -> float:
    import pyswarms as ps

    logging.getLogger("pyswarms").setLevel(logging.ERROR)
    f = uav_env.FleetBatch(1).obs_fields
    rho, sigma, c = 5.0, 0.4, 0.5

    def make_cost(row: np.ndarray):
        to_t = row[f["target_offset"]][:2].astype(np.float64)
        nbrs = [
            (
                row[f[f"neighbour_{k}.rel_pos"]][:2].astype(np.float64),
                float(row[f[f"neighbour_{k}.desired"]][0]),
            )
            for k in range(2)
            if row[f[f"neighbour_{k}.valid"]][0] > 0.5
        ]

        def cost(h: np.ndarray) -> np.ndarray:  # h: (particles, 2)
            lam = rho * (np.linalg.norm(to_t - h, axis=1) - 1.9) ** 2
            for rel, d in nbrs:
                dist = np.linalg.norm(rel - h, axis=1)
                lam += (1 + np.exp((c - dist) / sigma)) * (dist - d) ** 2
            return lam

        return cost

    costs = [make_cost(r) for r in obs[:plans]]
    opts = {"c1": 1.494, "c2": 1.494, "w": 0.729}
    bounds = (np.array([-0.4, -0.4]), np.array([0.4, 0.4]))

    def one(cost) -> None:
        opt = ps.single.GlobalBestPSO(n_particles=80, dimensions=2, options=opts, bounds=bounds)
        opt.optimize(cost, iters=30, verbose=False)

    one(costs[0])
    rates = []
    for _ in range(runs):
        t = time.perf_counter()
        for cst in costs:
            one(cst)
        rates.append(len(costs) / (time.perf_counter() - t))
    return statistics.median(rates)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rows", type=int, default=3000)
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--pyswarms-plans", type=int, default=30)
    args = ap.parse_args()
    obs = observations(args.rows)
    r1 = ours(obs, 1, args.runs)
    r2 = ours(obs, 2, args.runs)
    rp = pyswarms_rate(obs, args.runs, args.pyswarms_plans)
    print(
        f"# PSO 80 particles x 30 iterations, 3 agents (2 neighbours), {time.strftime('%Y-%m-%d')}"
    )
    print("| planner | threads | plans/s | ratio to pyswarms |")
    print("|---|---:|---:|---:|")
    print(f"| uav_env PSO (Rust) | 1 | {r1:,.0f} | {r1 / rp:,.0f}x |")
    print(
        f"| uav_env PSO (Rust) | 2 | {r2:,.0f} | {r2 / rp:,.0f}x ({r2 / rp / 2:,.0f}x per core) |"
    )
    print(f"| pyswarms GlobalBestPSO | 1 | {rp:,.1f} | 1x |")


if __name__ == "__main__":
    main()
