"""Throughput of the Python API layers (a script, not a test).

    python benches/bench_api.py [--runs 7] [--fleets 1024]

1. PettingZoo ParallelEnv, one fleet of 3, random actions: agent-steps/s, against MPE2's
   ``simple_spread_v4`` parallel_env (3 agents, 300-step episodes) in the same run.
2. ``gymnasium.make_vec`` (native VectorEnv) and ``uav_env.vec_env`` (SB3 VecEnv) at
   `--fleets` fleets, against the raw ``FleetBatch`` with the same autoreset mode.
3. Rendering: rgb_array frames/s for 3 drones at 480×480 (render only, and step + render).

Every figure is the median of `--runs` timed runs after one warm-up run.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import sys
import time
import warnings
from collections.abc import Callable

import gymnasium as gym
import numpy as np

import uav_env
from uav_env.envs.pettingzoo import parallel_env
from uav_env.envs.registration import register_envs


def median_rate(run: Callable[[], int], runs: int) -> float:
    """Median of units/s over `runs` timed calls of `run` (which returns units done)."""
    run()  # warm-up
    rates = []
    for _ in range(runs):
        t0 = time.perf_counter()
        units = run()
        rates.append(units / (time.perf_counter() - t0))
    return statistics.median(rates)


def paired_rates(
    a: Callable[[], int], b: Callable[[], int], runs: int
) -> tuple[float, float, float]:
    """Median rates of `a` and `b` and the median of their per-run ratio b/a, timed in
    alternation so a noisy neighbour on a shared machine hits both alike."""
    a()
    b()
    ra, rb = [], []
    for _ in range(runs):
        for run, out in ((a, ra), (b, rb)):
            t0 = time.perf_counter()
            units = run()
            out.append(units / (time.perf_counter() - t0))
    ratio = statistics.median(y / x for x, y in zip(ra, rb, strict=True))
    return statistics.median(ra), statistics.median(rb), ratio


def pettingzoo_loop(env, steps: int, predrawn: bool = False) -> Callable[[], int]:
    """Random actions sampled from the action spaces each step, or (`predrawn`) drawn once
    up front, which leaves the env's own cost."""
    env.reset(seed=0)
    pool = [{a: env.action_space(a).sample() for a in env.possible_agents} for _ in range(64)]

    def run() -> int:
        env.reset(seed=0)
        done = 0
        for k in range(steps):
            if not env.agents:
                env.reset()
            if predrawn:
                d = pool[k % 64]
                acts = {a: d[a] for a in env.agents}
            else:
                acts = {a: env.action_space(a).sample() for a in env.agents}
            env.step(acts)
            done += len(acts)
        return done

    return run


def batch_loop(step: Callable[[np.ndarray], object], actions: list[np.ndarray], steps: int):
    def run() -> int:
        for k in range(steps):
            step(actions[k % len(actions)])
        return steps

    return run


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--runs", type=int, default=7)
    p.add_argument("--steps", type=int, default=3000, help="steps per run (one fleet)")
    p.add_argument("--fleets", type=int, default=1024)
    p.add_argument("--batch-steps", type=int, default=100, help="steps per run (batched)")
    args = p.parse_args()
    warnings.filterwarnings("ignore")
    register_envs()
    print(
        f"uav_env {uav_env.__version__}, Python {platform.python_version()}, "
        f"numpy {np.__version__}, {os.cpu_count()} cores; median of {args.runs} runs"
    )

    # 1. ParallelEnv against MPE2.
    print("\n[ParallelEnv, 1 fleet × 3 agents, random actions]")
    try:
        from mpe2 import simple_spread_v4
    except ImportError:
        simple_spread_v4 = None
        print("  mpe2 not installed (pip install mpe2): no comparison")
    for predrawn, what in ((False, "sampled each step"), (True, "pre-drawn")):
        ours_loop = pettingzoo_loop(parallel_env("fixed_target", 3, seed=0), args.steps, predrawn)
        print(f"  actions {what}:")
        if simple_spread_v4 is None:
            ours = median_rate(ours_loop, args.runs)
            print(f"    uav_env parallel_env (fixed_target)  {ours:12,.0f} agent-steps/s")
            continue
        mpe = simple_spread_v4.parallel_env(N=3, max_cycles=300)
        theirs, ours, ratio = paired_rates(
            pettingzoo_loop(mpe, args.steps, predrawn), ours_loop, args.runs
        )
        print(f"    uav_env parallel_env (fixed_target)  {ours:12,.0f} agent-steps/s")
        print(f"    mpe2 simple_spread_v4                {theirs:12,.0f} agent-steps/s")
        print(f"    ratio uav_env / mpe2                 {ratio:12.2f}×")

    # 2. Batched APIs against the raw FleetBatch.
    e, n = args.fleets, 3
    rng = np.random.default_rng(0)
    acts = [rng.uniform(-1, 1, (e, n, 2)).astype(np.float32) for _ in range(8)]
    steps = args.batch_steps
    print(f"\n[{e} fleets × {n} agents, {steps} steps per run]")

    raw = uav_env.FleetBatch(e, "fixed_target", n, seed=0, autoreset="next_step")
    raw.reset(seed=0)
    vec = gym.make_vec(
        "uav_env/FixedTarget-v0", num_envs=e, vectorization_mode="vector_entry_point", seed=0
    )
    vec.reset(seed=0)
    flat = [a.reshape(e, n * 2) for a in acts]
    r_raw, r_vec, ratio = paired_rates(
        batch_loop(raw.step, acts, steps), batch_loop(vec.step, flat, steps), args.runs
    )
    print(f"  raw FleetBatch (next_step)           {r_raw * e * n:12,.0f} agent-steps/s")
    print(f"  make_vec VectorEnv                   {r_vec * e * n:12,.0f} agent-steps/s")
    print(f"  ratio make_vec / raw                 {ratio:12.2f}")
    try:
        from uav_env.envs.sb3 import vec_env

        raw_s = uav_env.FleetBatch(e, "fixed_target", n, seed=0, autoreset="same_step")
        raw_s.reset(seed=0)
        sb3 = vec_env(e, "fixed_target", n_agents=n, seed=0)
        sb3.reset()
        slots = [a.reshape(e * n, 2) for a in acts]
        r_raw_s, r_sb3, ratio = paired_rates(
            batch_loop(raw_s.step, acts, steps), batch_loop(sb3.step, slots, steps), args.runs
        )
        print(f"  raw FleetBatch (same_step)           {r_raw_s * e * n:12,.0f} agent-steps/s")
        print(f"  vec_env SB3 VecEnv                   {r_sb3 * e * n:12,.0f} agent-steps/s")
        print(f"  ratio vec_env / raw                  {ratio:12.2f}")
    except ImportError:
        print("  stable-baselines3 not installed: no vec_env figure")

    # 3. Rendering.
    env = parallel_env("moving_target", 3, seed=0, render_mode="rgb_array")
    env.reset(seed=0)
    zero = np.zeros(2, np.float32)

    def render_only() -> int:
        for _ in range(100):
            env.render()
        return 100

    def step_render() -> int:
        for _ in range(100):
            if not env.agents:
                env.reset()
            env.step({a: zero for a in env.agents})
            env.render()
        return 100

    print("\n[rendering, 3 drones, 480×480 rgb_array]")
    fps_render = median_rate(render_only, args.runs)
    fps_step = median_rate(step_render, args.runs)
    print(f"  render()                             {fps_render:12,.0f} frames/s")
    print(f"  step() + render()                    {fps_step:12,.0f} frames/s")
    sys.stdout.flush()


if __name__ == "__main__":
    main()
