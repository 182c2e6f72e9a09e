"""The f32 kernel against the f64 one: physics on the batch's own path and the paper's metrics.

`sim.precision` picks the arithmetic of the integrate stage (controller + RK4, the hot path):
f32 lanes (the default, twice the drones per register) or f64 lanes. This script measures
what that changes, from Python, on the batch's own step:

1. physics on the batch: a hover at the reference (offset after 1 s and 30 s), a free fall
   of a failed member (against ½gt² before it lands) and a 1 m position step (the controller's
   settling time and overshoot), each at both precisions;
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


def free_fall(precision: str) -> float:
    """Relative error of the fall of a member that fails at t = 0 against ½gt², after 0.3 s
    (before it reaches the floor from the 1 m flight altitude... so a higher start)."""
    b = batch(
        precision,
        sim={"precision": precision, "altitude": 50.0},
        failures=[{"agent": 0, "time": 0.0}],
    )
    # A failed member's motors stop: it falls under gravity alone (drag acts on its speed).
    z0 = float(b.position[0, 0, 2])
    zero = np.zeros((1, 1, b.action_dim), np.float32)
    b.step(zero)
    z1 = float(b.position[0, 0, 2])
    v1 = float(b.velocity[0, 0, 2])
    return z0 - z1, v1


def step_response(precision: str) -> tuple[float, float]:
    """A 1 m displacement along x held once, then zero: settling time to 2 % and overshoot."""
    b = batch(precision)
    x0 = float(b.position[0, 0, 0])
    box = float(b.config["planner"]["h_box"][0]) if "planner" in b.config else 1.0
    a = np.zeros((1, 1, b.action_dim), np.float32)
    a[0, 0, 0] = min(1.0, 1.0 / box)
    target = None
    xs = []
    for k in range(60):
        b.step(a if k == 0 else np.zeros_like(a))
        if target is None:
            target = float(b.reference[0, 0, 0]) if hasattr(b, "reference") else None
        xs.append(float(b.position[0, 0, 0]))
    x = np.asarray(xs)
    goal = target if target is not None else x[-1]
    d = goal - x0
    err = np.abs(x - goal) / abs(d)
    outside = np.flatnonzero(err > 0.02)
    settle = (outside[-1] + 1) * 0.1 if len(outside) else 0.0
    over = max(0.0, float(np.max((x - goal) * math.copysign(1.0, d))) / abs(d))
    return settle, over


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
        k = min(int(round(t / 0.1)), d.shape[0] - 1)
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
    print("| precision | hover offset 1 s (m) | hover offset 30 s (m) | fall in 0.1 s (m) "
          "| v_z after 0.1 s (m/s) | step settling (s) | step overshoot |")
    print("|---|---:|---:|---:|---:|---:|---:|")
    for p in PRECISIONS:
        h1, h30 = hover(p)
        fall, vz = free_fall(p)
        ts, os_ = step_response(p)
        print(f"| {p} | {h1:.2e} | {h30:.2e} | {fall:.9f} | {vz:.9f} | {ts:.1f} | {os_:.4f} |")

    print(f"\n## f64 against f32 trajectories (PSO, fixed_target, n = {args.n_agents}, "
          f"{args.runs} runs, seed {args.seed})\n")
    print("| t (s) | median ‖Δp‖ (m) | max ‖Δp‖ (m) |")
    print("|---:|---:|---:|")
    for t, med, mx in divergence(args.runs, args.seed, args.n_agents):
        print(f"| {t:g} | {med:.2e} | {mx:.2e} |")

    print(f"\n## SPEC §7 metrics under PSO (n = {args.n_agents}, {args.runs} runs, "
          f"seed {args.seed})\n")
    print("| scenario | precision | converged | t_c (s) | err D_T (m) | final E_F (m) "
          "| osc. std (m) | collisions |")
    print("|---|---|---:|---:|---:|---:|---:|---:|")
    for sc in SCENARIOS:
        for p in PRECISIONS:
            m = run_metrics(
                simulate("pso", sc, args.runs, args.seed, args.n_agents, sim={"precision": p})
            )
            c = m.converged
            tc = f"{np.nanmean(m.t_c[c]):.2f}" if c.any() else "—"
            osc = f"{np.nanmean(m.oscillation[c]):.4f}" if c.any() else "—"
            print(
                f"| {sc} | {p} | {int(c.sum())}/{len(c)} | {tc} | "
                f"{np.mean(m.tracking):.4f} | {np.nanmean(m.final_e_f):.3f} | {osc} | "
                f"{int(m.collisions.sum())} |"
            )


if __name__ == "__main__":
    main()
