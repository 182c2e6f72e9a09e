"""The f32 kernel against the f64 one: physics on the batch's own path and the paper's metrics.

`sim.precision` picks the arithmetic of the integrate stage (controller + RK4, the hot path):
f32 lanes (the default, twice the drones per register) or f64 lanes. This script measures
what that changes, from Python, on the batch's own step:

1. physics on the batch: a hover in place (offset after 1 s and 30 s), the speed under a
   constant displacement action, a failed member's landing (the Rust tests check free
   fall, energy and momentum, the quaternion's norm and the step response on both kernels);
2. how far the two trajectories of one seed drift apart under the PSO planner (chaotic
   divergence: the planner's decisions amplify any difference);
3. the SPEC §7 metrics of every scenario under PSO at both precisions, on the same seeds.

    python benches/precision_study.py [--runs 20] [--seed 0] [--n-agents 3]
"""

from __future__ import annotations

import argparse
import math
import platform
import time

import numpy as np

import uav_env
from uav_env.eval.experiments import run_metrics, simulate

PRECISIONS = ("f64", "f32")
SCENARIOS = ("fixed_target", "switching_target", "disturbance", "moving_target", "member_failure")


def batch(precision: str, n_agents: int = 1, **config: object) -> uav_env.FleetBatch:
    return uav_env.FleetBatch(
        1,
        "fixed_target",
        n_agents=n_agents,
        seed=0,
        num_threads=1,
        autoreset="disabled",
        sim={"precision": precision},
        **config,
    )


def hover(precision: str) -> tuple[float, float]:
    """Offset from the start after 1 s and after 30 s of zero displacement (hold in place)."""
    b = batch(precision)
    p0 = b.position[0, 0].copy()
    zero = np.zeros((1, 1, b.action_dim), np.float32)
    out = []
    for steps in (10, 290):
        for _ in range(steps):
            b.step(zero)
        out.append(float(np.linalg.norm(b.position[0, 0] - p0)))
    return out[0], out[1]


def cruise(precision: str) -> float:
    """Speed after 6 s of the same displacement action (+x) every step."""
    b = batch(precision)
    a = np.zeros((1, 1, b.action_dim), np.float32)
    a[0, 0, 0] = 1.0
    for _ in range(60):
        b.step(a)
    return float(b.velocity[0, 0, 0])


def landing(precision: str) -> tuple[float, float]:
    """A member that fails at 3 s lands under its position loop: when it touches down, and
    its speed one step before."""
    b = uav_env.FleetBatch(
        1,
        "member_failure",
        seed=3,
        num_threads=1,
        autoreset="disabled",
        sim={"precision": precision},
    )
    zero = np.zeros((1, 3, b.action_dim), np.float32)
    speed = 0.0
    for _ in range(b.max_steps):
        b.step(zero)
        if b.position[0, 0, 2] == 0.0:
            return float(b.time[0]), speed
        speed = float(np.linalg.norm(b.velocity[0, 0]))
    return math.nan, speed


def divergence(runs: int, seed: int, n_agents: int) -> list[tuple[float, float, float]]:
    """Median and max position difference (m) between the f64 and f32 runs of the same seeds
    under PSO, at a few times."""
    tr = {
        p: simulate("pso", "fixed_target", runs, seed, n_agents, sim={"precision": p})
        for p in PRECISIONS
    }
    d = np.linalg.norm(tr["f64"].position - tr["f32"].position, axis=-1)  # (T+1, E, n)
    out = []
    for t in (0.1, 1.0, 5.0, 10.0, 30.0):
        k = min(round(t / 0.1), d.shape[0] - 1)
        out.append((t, float(np.median(d[k])), float(np.max(d[k]))))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=20)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--n-agents", type=int, default=3)
    args = ap.parse_args()
    print(
        f"# uav_env {uav_env.__version__}, {platform.processor() or platform.machine()}, "
        f"simd={uav_env.simd_level()}, {time.strftime('%Y-%m-%d %H:%M')}"
    )
    print("\n## Physics on the batch\n")
    print(
        "| precision | hover offset after 1 s (m) | after 30 s (m) | cruise speed (m/s) "
        "| failed member lands at (s) | at speed (m/s) |"
    )
    print("|---|---:|---:|---:|---:|---:|")
    for p in PRECISIONS:
        h1, h30 = hover(p)
        land, v = landing(p)
        print(f"| {p} | {h1:.2e} | {h30:.2e} | {cruise(p):.6f} | {land:.1f} | {v:.4f} |")

    print(
        f"\n## f64 against f32 trajectories (PSO, fixed_target, n = {args.n_agents}, "
        f"{args.runs} runs, seed {args.seed})\n"
    )
    print("| t (s) | median ‖Δp‖ (m) | max ‖Δp‖ (m) |")
    print("|---:|---:|---:|")
    for t, med, mx in divergence(args.runs, args.seed, args.n_agents):
        print(f"| {t:g} | {med:.2e} | {mx:.2e} |")

    print(
        f"\n## SPEC §7 metrics under PSO (n = {args.n_agents}, {args.runs} runs, "
        f"seed {args.seed})\n"
    )
    print(
        "| scenario | precision | converged | t_c (s) | err D_T (m) | final E_F (m) "
        "| osc. std (m) | collisions |"
    )
    print("|---|---|---:|---:|---:|---:|---:|---:|")
    for sc in SCENARIOS:
        for p in PRECISIONS:
            tr = simulate("pso", sc, args.runs, args.seed, args.n_agents, sim={"precision": p})
            m = run_metrics(tr)
            c = m.converged
            tc = f"{np.nanmean(m.t_c[c]):.2f}" if c.any() else "—"
            osc = f"{np.nanmean(m.oscillation[c]):.4f}" if c.any() else "—"
            err = np.abs(m.final_d_t - tr.target_distance)
            print(
                f"| {sc} | {p} | {int(c.sum())}/{len(c)} | {tc} | "
                f"{np.mean(err):.4f} | {np.nanmean(m.final_e_f):.3f} | {osc} | "
                f"{int(m.collisions.sum())} |"
            )


if __name__ == "__main__":
    main()
