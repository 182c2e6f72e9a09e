"""Cost of the read-only views `FleetBatch.step` returns (and of `copy=True`), against the
core's raw call, in the same run. Median of 7 runs of 2000 steps each.

    python benches/bench_views.py
"""

from __future__ import annotations

import statistics
import time

import numpy as np

import uav_env


def rate(step, a, steps: int = 2000) -> float:
    for _ in range(100):
        step(a)
    t0 = time.perf_counter()
    for _ in range(steps):
        step(a)
    return steps / (time.perf_counter() - t0)


def main() -> None:
    for e in (1, 64):
        b = uav_env.FleetBatch(e, seed=0, num_threads=1)
        a = np.zeros((e, 3, 2), np.float32)
        ways = {
            "core (no views)": b._core.step,
            # FleetBatch.step before the views: the input check, then the buffers themselves.
            "input check + buffers": lambda x, b=b: b._core.step(uav_env.batch.as_float32(x, "a")),
            "FleetBatch.step (views)": b.step,
            "FleetBatch.step(copy=True)": lambda x, b=b: b.step(x, copy=True),
        }
        runs: dict[str, list[float]] = {k: [] for k in ways}
        for _ in range(7):  # interleaved, so drift hits every variant alike
            for k, f in ways.items():
                runs[k].append(rate(f, a))
        base = statistics.median(runs["core (no views)"])
        for k, r in runs.items():
            m = statistics.median(r)
            print(f"E={e:4d}  {k:28s} {m:10.0f} steps/s  ratio {m / base:.3f}")


if __name__ == "__main__":
    main()
