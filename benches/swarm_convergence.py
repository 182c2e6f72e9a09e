"""PSO swarm convergence (SPEC §10, the Swarms issue's bar): does every run of `fixed_target`
end with every agent inside the dead-band and holding (h = 0), with no collision?

For each fleet size n and batch seed: 10 seeded runs (fleet k of a batch built with that seed,
as in `simulate`), default geometry and episode. Per batch it prints the settled runs, when the
last agent of a run settled (from then on all agents in the dead-band and holding to the end),
the final formation error E_F, |D_T − d_p(n)|, the closest approach and the collisions; with
`--failures` the runs that did not settle, classified as a tangle (the agents' order around the
target is not their index order, so ring neighbours are not chord neighbours) or not. Exits
non-zero if any batch misses the bar.

    python benches/swarm_convergence.py                       # n = 6, 12, 24; seeds 0 and 1
    python benches/swarm_convergence.py --n 24 --seeds 2 3 4 --settle 0.01
    python benches/swarm_convergence.py --n 6 --seeds 0 1 2 3 4 5 6 7 8 9 --failures
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from typing import Any

import numpy as np

from uav_env.eval.experiments import Trace, run_metrics, simulate


def settle_times(tr: Trace) -> np.ndarray:
    """Per run, the first time from which every live agent is in the dead-band and every agent
    holds (zero action) to the end of the episode; NaN if the last step fails."""
    # effort[k] is the mean ‖action‖ of step k, taken from state k: state k is settled when it
    # is in the dead-band and the step taken from it holds. The final state has no step.
    ok = (tr.dead_band[:-1] | ~tr.alive[:-1]).all(-1) & (tr.effort == 0.0)
    out = np.full(ok.shape[1], np.nan)
    for e in range(ok.shape[1]):
        if ok[-1, e] and tr.dead_band[-1, e][tr.alive[-1, e]].all():
            bad = np.flatnonzero(~ok[:, e])
            out[e] = tr.time[0 if len(bad) == 0 else bad[-1] + 1]
    return out


def tangled(tr: Trace) -> np.ndarray:
    """Per run: the agents' final order around the target is not a cyclic shift of 0..n−1."""
    rel = tr.position[-1, ..., :2] - tr.target[-1, :, None, :2]
    n = rel.shape[1]
    order = np.argsort(np.arctan2(rel[..., 1], rel[..., 0]), axis=-1)
    step = (np.diff(np.concatenate([order, order[:, :1]], axis=1), axis=1)) % n
    return ~(step == 1).all(-1)


def batch(n: int, seed: int, runs: int, config: dict[str, Any]) -> dict[str, Any]:
    t0 = time.perf_counter()
    tr = simulate("pso", "fixed_target", runs=runs, seed=seed, n_agents=n, **config)
    wall = time.perf_counter() - t0
    m = run_metrics(tr)
    t_s = settle_times(tr)
    ok = ~np.isnan(t_s) & (m.collisions == 0)
    tang = tangled(tr)
    return {
        "n": n,
        "seed": seed,
        "settled": int(ok.sum()),
        "runs": runs,
        "t_settle_mean": float(np.nanmean(t_s)) if ok.any() else float("nan"),
        "t_settle_max": float(np.nanmax(t_s)) if ok.any() else float("nan"),
        "in_band_min": float(m.in_dead_band.min()),
        "e_f_mean": float(m.final_e_f.mean()),
        "e_f_max": float(m.final_e_f.max()),
        "d_t_err_max": float(np.abs(m.final_d_t - tr.target_distance).max()),
        "d_min": float(np.nanmin(m.min_d_min)),
        "collisions": int(m.collisions.sum()),
        "episode": float(tr.time[-1]),
        "wall_s": wall,
        "failures": [
            {"run": int(k), "tangle": bool(tang[k]), "e_f": round(float(m.final_e_f[k]), 3)}
            for k in np.flatnonzero(~ok)
        ],
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, nargs="+", default=[6, 12, 24])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    ap.add_argument("--runs", type=int, default=10)
    ap.add_argument("--settle", type=float, help="override pso.settle")
    ap.add_argument(
        "--keep-order",
        choices=["on", "off"],
        help="override pso.keep_order, the ring-order guard (default on for n > 3)",
    )
    ap.add_argument("--episode-time", type=float, help="override sim.episode_time, s")
    ap.add_argument("--failures", action="store_true", help="list the runs that miss the bar")
    ap.add_argument("--json", help="also write the rows to this file")
    args = ap.parse_args()
    config: dict[str, Any] = {}
    pso: dict[str, Any] = {}
    if args.settle is not None:
        pso["settle"] = args.settle
    if args.keep_order is not None:
        pso["keep_order"] = args.keep_order == "on"
    if pso:
        config["pso"] = pso
    if args.episode_time is not None:
        config["sim"] = {"episode_time": args.episode_time}
    print(
        "| n | seed | settled | t_settle mean / max (s) | min in-band | E_F mean / max (m) "
        "| max abs(D_T − d_p) (m) | min d_min (m) | collisions | wall (s) |"
    )
    print("|---:|---:|---:|---|---:|---|---:|---:|---:|---:|")
    rows, missed = [], 0
    for n in args.n:
        for seed in args.seeds:
            r = batch(n, seed, args.runs, config)
            rows.append(r)
            missed += r["settled"] < r["runs"]
            print(
                f"| {n} | {seed} | {r['settled']}/{r['runs']} | {r['t_settle_mean']:.1f} / "
                f"{r['t_settle_max']:.1f} | {100 * r['in_band_min']:.0f} % | "
                f"{r['e_f_mean']:.3f} / {r['e_f_max']:.3f} | {r['d_t_err_max']:.3f} | "
                f"{r['d_min']:.2f} | {r['collisions']} | {r['wall_s']:.1f} |",
                flush=True,
            )
            if args.failures and r["failures"]:
                print(f"|   | failures | {r['failures']} |")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(rows, f, indent=1)
    return 1 if missed else 0


if __name__ == "__main__":
    sys.exit(main())
