"""The general policy's acceptance bars against PSO, seed by seed (docs/TRAINING.md).

    python examples/seed_bars.py --seeds 0-29
    python examples/seed_bars.py --seeds 10-19 --survivor-gain target_error=1.6

`uav-env paper --runs 20` judges one seed. Where both planners fly at the limit the action box
sets, which of two means is lower changes from seed to seed, so this script asks the same
questions of each seed in turn. Per seed, the shipped policy and PSO fly the same 20 starts of
the five scenarios at n = 3 and of `fixed_target` at n = 6 and 10, and a seed meets:

- ``conv``: converged in ≥ 19 of 20 runs on the fixed, switching, disturbance and moving
  targets, in at least as many runs as PSO with the member failure, no collision at n = 3;
- ``tc1.1``: its mean t_c within 1.1× of PSO's on every scenario;
- ``tc3``: its mean t_c below PSO's on at least 3 of the 5;
- ``osc4``: its mean oscillation (std of D_T after t_c) no worse than PSO's on at least 4;
- ``n6/10``: on `fixed_target` at n = 6 and n = 10, converged in at least as many runs as
  PSO, with no collision.

Means are over each planner's own converged runs, as `uav-env paper` reports them; a
scenario where PSO converges in none counts as a win for a policy that converges.
``--gain`` and ``--survivor-gain`` change the policy as ``gain_probe.py``'s flags of those
names do. Prints one line per seed and the counts.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
import types
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from uav_env.eval._checks import DefaultsFormatter, positive_int
from uav_env.eval.experiments import Policy, RunMetrics, run_metrics, simulate

sys.path.insert(0, str(Path(__file__).resolve().parent))
import gain_probe  # its flags and probe, beside this script

SCENARIOS = gain_probe.SCENARIOS
BARS = ("conv", "tc1.1", "tc3", "osc4", "n6/10")


@dataclass(frozen=True)
class Summary:
    """One planner on one seed and scenario: converged runs, colliding pair-steps, and the
    mean t_c and oscillation over the converged runs (NaN if none converged)."""

    converged: int
    collisions: float
    t_c: float
    oscillation: float

    @classmethod
    def of(cls, m: RunMetrics) -> Summary:
        ok = np.isfinite(m.t_c)
        osc = m.oscillation[np.isfinite(m.oscillation)]
        return cls(
            int(m.converged.sum()),
            float(m.collisions.sum()),
            float(m.t_c[ok].mean()) if ok.any() else math.nan,
            float(osc.mean()) if osc.size else math.nan,
        )


def _within(p: Summary, r: Summary, factor: float) -> bool:
    """The policy's mean t_c at most `factor` × the reference's."""
    if math.isnan(r.t_c):
        return p.converged > 0
    return not math.isnan(p.t_c) and p.t_c <= factor * r.t_c


def _below(p: Summary, r: Summary) -> bool:
    """The policy's mean t_c below the reference's."""
    if math.isnan(r.t_c):
        return p.converged > 0
    return not math.isnan(p.t_c) and p.t_c < r.t_c


def _steadier(p: Summary, r: Summary) -> bool:
    """The policy's mean oscillation no worse than the reference's."""
    if math.isnan(r.oscillation):
        return p.converged > 0
    return not math.isnan(p.oscillation) and p.oscillation <= r.oscillation


def bars(
    policy: Mapping[tuple[str, int], Summary], pso: Mapping[tuple[str, int], Summary]
) -> dict[str, bool]:
    """The five bars of one seed from both planners' summaries keyed by (scenario, n)."""
    n3 = [(s, 3) for s in SCENARIOS]
    failure = ("member_failure", 3)
    conv = (
        all(policy[k].converged >= 19 for k in n3 if k != failure)
        and policy[failure].converged >= pso[failure].converged
        and all(policy[k].collisions == 0 for k in n3)
    )
    big = [("fixed_target", n) for n in (6, 10)]
    return {
        "conv": conv,
        "tc1.1": all(_within(policy[k], pso[k], 1.1) for k in n3),
        "tc3": sum(_below(policy[k], pso[k]) for k in n3) >= 3,
        "osc4": sum(_steadier(policy[k], pso[k]) for k in n3) >= 4,
        "n6/10": all(
            policy[k].converged >= pso[k].converged and policy[k].collisions == 0 for k in big
        ),
    }


def judge_seed(policy: Policy, seed: int, runs: int) -> tuple[dict[str, bool], str]:
    """Fly one seed for both planners; its bars and a line saying where it misses."""
    keys = [(s, 3) for s in SCENARIOS] + [("fixed_target", 6), ("fixed_target", 10)]
    got: dict[str, dict[tuple[str, int], Summary]] = {"ppo": {}, "pso": {}}
    for label, planner in (("ppo", policy), ("pso", "pso")):
        for scenario, n in keys:
            trace = simulate(planner, scenario, runs, seed, n_agents=n)
            got[label][scenario, n] = Summary.of(run_metrics(trace))
    b = bars(got["ppo"], got["pso"])
    p, r = got["ppo"], got["pso"]
    ratio = " ".join(f"{s[:4]} {p[s, 3].t_c / r[s, 3].t_c:.2f}" for s in SCENARIOS)
    worse = [s[:4] for s in SCENARIOS if not _steadier(p[s, 3], r[s, 3])]
    missed = [name for name in BARS if not b[name]]
    line = (
        f"seed {seed}: {'every bar' if not missed else 'misses ' + ', '.join(missed)}; "
        f"t_c / PSO's: {ratio}; oscillation worse: {', '.join(worse) or 'none'}"
    )
    return b, line


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=DefaultsFormatter
    )
    ap.add_argument(
        "--seeds",
        type=gain_probe._seeds,
        default=list(range(10)),
        help="the seeds judged one by one: '0-29', '0,3,5' or '7' (default: 0-9)",
    )
    ap.add_argument(
        "--runs", type=positive_int, default=20, help="runs per seed, scenario and fleet size"
    )
    ap.add_argument(
        "--gain",
        type=gain_probe._gain,
        action="append",
        default=[],
        metavar="NAME=F",
        help="a deployment gain of one basis vector (repeatable; the shipped ones are kept "
        "unless given)",
    )
    ap.add_argument(
        "--survivor-gain",
        type=gain_probe._gain,
        action="append",
        default=[],
        metavar="NAME=F",
        help="one basis vector times F only for agents that see a failed member (repeatable)",
    )
    args = ap.parse_args(argv)
    gain_probe.check_gains(ap, "--gain", args.gain)
    gain_probe.check_survivor_gains(ap, args.survivor_gain)
    from uav_env.learn.policies import load_shipped_policy

    pol = load_shipped_policy()
    gains = {**pol.policy.gains, **dict(args.gain)}
    try:
        pol.policy.set_gains(gains)
    except ValueError as e:
        ap.error(str(e))
    print(f"gains {gains}; survivor gains {dict(args.survivor_gain)}; {args.runs} runs a seed")
    probe = types.SimpleNamespace(
        split=None, radial_near=None, survivor_gain=list(args.survivor_gain)
    )
    t0 = time.perf_counter()
    counts = dict.fromkeys(BARS, 0)
    every = 0
    with gain_probe.probed(probe):
        for seed in args.seeds:
            b, line = judge_seed(pol, seed, args.runs)
            print(line, flush=True)
            every += all(b.values())
            for name in BARS:
                counts[name] += b[name]
    n = len(args.seeds)
    print(
        f"every bar on {every}/{n} seeds; per bar: "
        + ", ".join(f"{name} {counts[name]}/{n}" for name in BARS)
        + f"; {time.perf_counter() - t0:.0f} s"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
