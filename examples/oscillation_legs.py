"""What a planner's oscillation after t_c is made of: its legs, by which condition entered
the band last (docs/TRAINING.md, "Why the oscillation bar is met on seed 0 only").

    python examples/oscillation_legs.py --scenario switching_target --runs 20 --seed 1

Every planner flies the same seeded runs (PSO and the shipped policy by default). Each
converged leg of each run (the switching target has four; every other scenario one) is
counted as *radius last* when D_T was out of the band on the sample before t_c, else as
*formation last*. For each planner and kind the table gives the number of legs, their mean
t_c, their std of D_T after t_c (the run's oscillation is the std of its legs' samples put
together) and D_T − d_p at t_c.
"""

from __future__ import annotations

import argparse
import sys

import numpy as np

from uav_env.batch import resolved_config
from uav_env.errors import UavEnvError
from uav_env.eval._checks import DefaultsFormatter, non_negative_int, positive_int
from uav_env.eval.experiments import leg_metrics, markdown_table, run_metrics, simulate

SCENARIOS = ("fixed_target", "switching_target", "disturbance", "moving_target", "member_failure")


def rows(planner: str, scenario: str, runs: int, seed: int, n_agents: int) -> list[dict[str, str]]:
    """The table's rows of one planner: 'pso', 'apf', 'mpc' or 'ppo' (the shipped policy)."""
    if planner == "ppo":
        from uav_env.learn.policies import load_shipped_policy

        tr = simulate(load_shipped_policy(), scenario, runs, seed, n_agents, name="ppo")
    else:
        tr = simulate(planner, scenario, runs, seed, n_agents)
    m, legs = run_metrics(tr), leg_metrics(tr)
    out = []
    converged = legs.samples > 0
    for kind, sel in (
        ("radius last", converged & legs.radius_last),
        ("formation last", converged & ~legs.radius_last),
    ):
        some = bool(sel.any())
        out.append(
            {
                "planner": planner,
                "legs": kind,
                "count": f"{int(sel.sum())} / {int(converged.sum())}",
                "t_c (s)": f"{legs.t_c[sel].mean():.2f}" if some else "—",
                "std of D_T after t_c (mm)": f"{1e3 * legs.std[sel].mean():.1f}" if some else "—",
                "D_T − d_p at t_c (mm)": f"{1e3 * legs.d_t_at_t_c[sel].mean():+.0f}"
                if some
                else "—",
                "run osc. (mm)": f"{1e3 * np.nanmean(m.oscillation):.1f}",
                "run t_c (s)": f"{np.nanmean(m.t_c):.2f}",
            }
        )
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=DefaultsFormatter
    )
    ap.add_argument(
        "--scenario", choices=SCENARIOS, default="switching_target", help="the scenario flown"
    )
    ap.add_argument(
        "--runs", type=positive_int, default=20, help="seeded runs, the same for every planner"
    )
    ap.add_argument("--seed", type=non_negative_int, default=0, help="seed of the runs' starts")
    ap.add_argument("--n-agents", type=positive_int, default=3, help="drones per fleet")
    ap.add_argument(
        "--planners",
        nargs="+",
        choices=("pso", "apf", "mpc", "ppo"),
        default=["pso", "ppo"],
        help="the planners compared; ppo: the shipped policy",
    )
    args = ap.parse_args(argv)
    try:
        resolved_config(args.scenario, args.n_agents)
    except UavEnvError as e:
        ap.error(f"--n-agents: {e}")
    if args.seed >= 2**64:
        ap.error(f"--seed: expected a seed in [0, 2**64), got {args.seed}")
    table = [
        r
        for p in args.planners
        for r in rows(p, args.scenario, args.runs, args.seed, args.n_agents)
    ]
    print(f"{args.scenario}, n = {args.n_agents}, {args.runs} runs, seed {args.seed}\n")
    print(markdown_table(table))
    return 0


if __name__ == "__main__":
    sys.exit(main())
