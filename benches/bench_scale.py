"""Swarm scaling (SPEC §10): cost per agent as the fleet grows, at a fixed total of drones.

For n = 3 … 192 (E = total / n fleets) and one fleet of 1024: `FleetBatch.step` agent-steps/s
(random actions, default physics) and PSO agent-plans/s (`expert_actions("pso")` on the
current observations, which are mid-flight after a warm-up of 30 PSO steps). Each timed run
starts from the state after that warm-up, restored with `set_state`, then `--warm` untimed
steps (default 2) bring that batch's data back into the caches the other sizes used. Median of
`--runs` timed runs on `--threads` threads, the sizes taking turns in each round. With linear
total cost the per-agent rates stay flat.

    python benches/bench_scale.py [--total 3072] [--threads 2] [--runs 5] [--warm 2] [--plot F.png]
"""

from __future__ import annotations

import argparse
import platform
import statistics
import time

import numpy as np

import uav_env


class Row:
    """One fleet size: its batch, warmed up, and the rates measured so far."""

    def __init__(self, n: int, fleets: int, threads: int) -> None:
        self.n, self.fleets = n, fleets
        self.b = uav_env.FleetBatch(fleets, n_agents=n, seed=0, num_threads=threads)
        rng = np.random.default_rng(0)
        self.acts = rng.uniform(-1, 1, (fleets, n, self.b.action_dim)).astype(np.float32)
        self.agents = fleets * n
        self.steps = max(5, int(150_000 / self.agents))
        for _ in range(30):  # leave the start square: neighbours as in flight
            self.b.step(self.b.expert_actions("pso"))
        # Every timed run starts from this state (`set_state`, outside the timing), so every
        # round times the same steps and no episode ends (and resets) inside a timed run.
        self.state = self.b.get_state()
        self.step_rates: list[float] = []
        self.plan_rates: list[float] = []

    def run(self, warm: int) -> None:
        self.b.set_state(self.state)
        for _ in range(warm):  # untimed: this batch's data back in cache after the others ran
            self.b.step(self.acts)
        t = time.perf_counter()
        for _ in range(self.steps):
            self.b.step(self.acts)
        self.step_rates.append(self.agents * self.steps / (time.perf_counter() - t))
        plans = max(2, self.steps // 10)
        t = time.perf_counter()
        for _ in range(plans):
            self.b.expert_actions("pso")
        self.plan_rates.append(self.agents * plans / (time.perf_counter() - t))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--total", type=int, default=3072)
    ap.add_argument("--sizes", type=int, nargs="+", default=[3, 6, 12, 24, 48, 96, 192])
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument(
        "--warm",
        type=int,
        default=2,
        help="untimed steps before each timed run (0: time it straight after the other sizes)",
    )
    ap.add_argument("--plot", default=None, help="write a log-log plot (PNG) here")
    args = ap.parse_args()
    print(
        f"# uav_env {uav_env.__version__}, {platform.processor() or platform.machine()}, "
        f"{time.strftime('%Y-%m-%d')}, {args.total} drones, {args.threads} threads"
    )
    print("| n | fleets | agent-steps/s | PSO agent-plans/s | K (slots) |")
    print("|---:|---:|---:|---:|---:|")
    # Every size runs once per round, the rounds one after the other: a slow spell of the
    # machine then hits all sizes alike, and the medians compare across rows.
    sizes = [(n, args.total // n) for n in args.sizes] + [(1024, 1)]
    table = [Row(n, e, args.threads) for n, e in sizes]
    for _ in range(args.runs):
        for row in table:
            row.run(args.warm)
    rows = []
    for row in table:
        s, p = statistics.median(row.step_rates), statistics.median(row.plan_rates)
        k = row.b.neighbour_slots
        rows.append((row.n, row.fleets, s, p))
        print(f"| {row.n} | {row.fleets} | {s:,.0f} | {p:,.0f} | {k} |", flush=True)
    base = next(r for r in rows if r[0] == 12)
    for n, _, s, p in rows:
        print(f"n = {n}: step cost per agent {base[2] / s:.2f}x n = 12's, plan {base[3] / p:.2f}x")
    if args.plot:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        ns = [r[0] for r in rows]
        fig, ax = plt.subplots(figsize=(6, 4))
        ax.loglog(ns, [1e6 / r[2] for r in rows], "o-", label="step (µs per agent)")
        ax.loglog(ns, [1e6 / r[3] for r in rows], "s-", label="PSO plan (µs per agent)")
        ax.set_xlabel("agents per fleet n")
        ax.set_ylabel("µs per agent")
        ax.set_title(f"cost per agent at {args.total} drones (n = 1024: one fleet)")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend()
        fig.tight_layout()
        fig.savefig(args.plot, dpi=110)
        print(f"wrote {args.plot}")


if __name__ == "__main__":
    main()
