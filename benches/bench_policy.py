"""Inference cost of the shipped general policy, with and without its order guard, against a
core step and the PSO expert on the same batch, in the same run. Median of 7 interleaved runs
of 50 calls each after a warm-up; one torch thread, one rayon thread.

    RAYON_NUM_THREADS=1 python benches/bench_policy.py
"""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable
from functools import partial
from typing import Any

import numpy as np
import torch

import uav_env
from uav_env.learn.policies import load_shipped_policy


def rate(f: Callable[[], object], calls: int = 50) -> float:
    """Calls per second of `f` after 5 warm-up calls."""
    for _ in range(5):
        f()
    t0 = time.perf_counter()
    for _ in range(calls):
        f()
    return calls / (time.perf_counter() - t0)


def act(pol: Any, obs: np.ndarray, order_guard: bool) -> object:
    pol.policy.order_guard = order_guard
    return pol(obs)


def main() -> None:
    torch.set_num_threads(1)
    pol = load_shipped_policy()
    for e, n in ((64, 3), (64, 6), (16, 10)):
        b = uav_env.FleetBatch(e, scenario="fixed_target", n_agents=n, seed=0, num_threads=1)
        obs = b.obs.copy()
        zero = np.zeros((e, n, 2), np.float32)

        ways = {
            "policy, order guard on (shipped)": partial(act, pol, obs, True),
            "policy, order guard off": partial(act, pol, obs, False),
            "PSO expert actions": lambda b=b: b.expert_actions("pso"),
            "core step": lambda b=b, z=zero: b.step(z),
        }
        runs: dict[str, list[float]] = {k: [] for k in ways}
        for _ in range(7):  # interleaved, so drift hits every variant alike
            for k, f in ways.items():
                runs[k].append(rate(f))
        pol.policy.order_guard = True
        med = {k: statistics.median(v) for k, v in runs.items()}
        base = med["policy, order guard off"]
        print(f"E = {e} fleets of n = {n} ({e * n} agent rows per call):")
        for k, v in med.items():
            rel = base / v
            print(f"  {k:34s} {v * e * n:12,.0f} agent-steps/s ({rel:5.2f}x the unguarded time)")


if __name__ == "__main__":
    main()
