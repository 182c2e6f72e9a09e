"""Inference cost of the shipped general policy, with and without its order guard, its
order repair, its guard after the env's clip (``keep_off``), its deployed gains and its fleet
radial (``ErrorBasisPolicy(fleet_radial=...)``), and with the pull boost it does not ship
with (``ErrorBasisPolicy(pull_boost=...)``), against
a core step and the PSO expert on the same batch, in the same run. The order repair only
looks at agents near the ring, so it is also timed on the batch flown for 10 s (settled).
Median of 7 interleaved runs of 50 calls each after a warm-up; one torch thread, one rayon
thread.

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
from stable_baselines3.common.policies import ActorCriticPolicy

import uav_env
from uav_env.learn import features
from uav_env.learn.policies import load_shipped_policy


def rate(f: Callable[[], object], calls: int = 50) -> float:
    """Calls per second of `f` after 5 warm-up calls."""
    for _ in range(5):
        f()
    t0 = time.perf_counter()
    for _ in range(calls):
        f()
    return calls / (time.perf_counter() - t0)


def act(
    pol: Any,
    obs: np.ndarray,
    order_guard: bool,
    after_clip: bool = True,
    gains: dict[str, float] | None = None,
    pull_boost: tuple[float, float, float] | None = None,
    fleet_radial: tuple[float, float, float, float] | None = None,
) -> object:
    pol.policy.order_guard = order_guard
    pol.policy.set_gains(gains)
    pol.policy.set_pull_boost(pull_boost)
    pol.policy.set_fleet_radial(fleet_radial)
    if after_clip:
        pol.policy.__dict__.pop("_predict", None)  # the class's: guarded after the clip
    else:
        # SB3's own: the distribution's mean, guarded before the env's clip only.
        pol.policy._predict = partial(ActorCriticPolicy._predict, pol.policy)
    return pol(obs)


def act_unrepaired(
    pol: Any,
    obs: np.ndarray,
    gains: dict[str, float],
    fleet_radial: tuple[float, float, float, float] | None,
) -> object:
    """The shipped policy with :func:`features.order_repair` taken out."""
    repair = features.order_repair
    features.order_repair = lambda obs, mean, errors=None: mean
    try:
        return act(pol, obs, True, True, gains, fleet_radial=fleet_radial)
    finally:
        features.order_repair = repair


def main() -> None:
    torch.set_num_threads(1)
    pol = load_shipped_policy()
    shipped = dict(pol.policy.gains)
    fleet = pol.policy.fleet_radial
    for e, n in ((64, 3), (64, 6), (16, 10)):
        b = uav_env.FleetBatch(e, scenario="fixed_target", n_agents=n, seed=0, num_threads=1)
        obs = b.obs.copy()
        zero = np.zeros((e, n, 2), np.float32)
        flown = uav_env.FleetBatch(e, "fixed_target", n, 0, 1, autoreset="disabled")
        for _ in range(100):
            flown.step(pol(flown.obs.copy()))  # as shipped: the fleet radial on
        settled = flown.obs.copy()

        ship = partial(act, pol, fleet_radial=fleet)
        ways = {
            "policy, order guard on (shipped)": partial(ship, obs, True, True, shipped),
            "policy, order guard off": partial(ship, obs, False, True, shipped),
            "policy, guarded before the clip only": partial(ship, obs, True, False, shipped),
            "policy, no deployed gains": partial(ship, obs, True, True, None),
            "policy, no fleet radial": partial(act, pol, obs, True, True, shipped),
            "policy, no order repair": partial(act_unrepaired, pol, obs, shipped, fleet),
            "policy, pull boost (2, 0.6, 0.3)": partial(
                ship, obs, True, True, shipped, (2.0, 0.6, 0.3)
            ),
            "settled: policy (shipped)": partial(ship, settled, True, True, shipped),
            "settled: policy, no order repair": partial(
                act_unrepaired, pol, settled, shipped, fleet
            ),
            "PSO expert actions": lambda b=b: b.expert_actions("pso"),
            "core step": lambda b=b, z=zero: b.step(z),
        }
        runs: dict[str, list[float]] = {k: [] for k in ways}
        for _ in range(7):  # interleaved, so drift hits every variant alike
            for k, f in ways.items():
                runs[k].append(rate(f))
        ship(obs, True, True, shipped)  # leave it as shipped
        med = {k: statistics.median(v) for k, v in runs.items()}
        base = med["policy, order guard off"]
        print(f"E = {e} fleets of n = {n} ({e * n} agent rows per call):")
        for k, v in med.items():
            rel = base / v
            print(
                f"  {k:38s} {v * e * n:12,.0f} agent-steps/s ({rel:5.2f}x without the order guard)"
            )


if __name__ == "__main__":
    main()
