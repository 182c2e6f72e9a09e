"""Scale parts of the shipped policy's action at evaluation and compare it with PSO on the
same seeds (docs/TRAINING.md, "Deployment probes after the order repair").

    python examples/gain_probe.py --scenarios switching_target fixed_target --seeds 10-19 \\
        --split common 1.75 1.3

A probe, not an option of the package: it changes the error vectors the policy's learned
coefficients multiply, while the coefficients themselves (the network) stay as trained.

- ``--gain NAME=F``: the deployment gain of one basis vector (``ErrorBasisPolicy.set_gains``;
  the shipped gains, ``target_error=1.25`` and ``velocity=1.7``, are kept unless given);
- ``--split radial|common A B``: the velocity damping in two parts, with factors A and B on
  the learned velocity coefficient instead of the shipped factor. ``radial``: v_i along u_T
  (towards the target) and across it; ``common``: the mean velocity v̄ of the agent and its
  live neighbours, and v_i − v̄ (the formation's own motion);
- ``--pull-boost G ONSET RAMP``: the policy's pull boost (``ErrorBasisPolicy.set_pull_boost``:
  the chord pull of a pair closer than desired by more than ONSET m multiplied by up to G,
  reached RAMP m further; G = 1: none). Unless given, the shipped one is kept;
- ``--fleet-radial W ONSET FULL INTACT``: the policy's fleet radial
  (``ErrorBasisPolicy.set_fleet_radial``: the radial vector blended with the mean radial error
  of the agent and its live neighbours, by up to W while all are more than ONSET m off the
  ring and every chord within INTACT m of its length; W = 0: none). Unless given, the shipped
  one is kept;
- ``--radial-near G R``: the radial term multiplied by up to G on the ring, falling to 1 at
  R m from it;
- ``--survivor-gain NAME=F``: one basis vector multiplied by F (on top of the deployment
  gains) only for an agent that sees a failed member in one of its slots, the case
  ``ring_angle_failure`` acts in, so the other scenarios fly as shipped.

Prints the table of ``uav_env.eval.evaluate.evaluate_seeds`` (seeds where the policy's mean
t_c is below PSO's and its oscillation no worse, paired differences with bootstrap intervals)
and, with ``--legs``, how the policy's and PSO's legs converged on the first three seeds:
the share whose radius entered the band last, D_T − d_p at t_c and the std of D_T after it.
"""

from __future__ import annotations

import argparse
import contextlib
import math
import sys
from collections.abc import Iterator, Sequence
from typing import Any

import numpy as np
import torch

import uav_env.learn.features as features
from uav_env.eval._checks import DefaultsFormatter, positive_int
from uav_env.eval.evaluate import evaluate_seeds
from uav_env.eval.experiments import leg_metrics, simulate

SCENARIOS = ("fixed_target", "switching_target", "disturbance", "moving_target", "member_failure")


def split_velocity(
    x: features._Errors, v: torch.Tensor, kind: str, a: float, b: float
) -> torch.Tensor:
    """v_i as A·(its first part) + B·(the rest): see the module docstring."""
    if kind == "radial":
        first = (v * x.u).sum(dim=1, keepdim=True) * x.u
    elif x.k:
        live = x.mask.sum(dim=1)
        rel = (x.s[..., features._SLOT["rel_vel"]] * x.mask).sum(dim=1)
        first = v + rel / (live + 1.0)  # v̄: rel is Σ_j (v_j − v_i) over the live neighbours
    else:
        first = v
    return a * first + b * (v - first)


@contextlib.contextmanager
def probed(args: argparse.Namespace) -> Iterator[None]:
    """The policy's error vectors as the flags change them, for the block's duration."""
    plain = features.error_basis

    def basis(
        obs: torch.Tensor,
        names: Sequence[str] = features.DEFAULT_BASIS,
        errors: features._Errors | None = None,
        pull_boost: Sequence[float] | None = None,
        fleet_radial: Sequence[float] | None = None,
    ) -> torch.Tensor:
        out = plain(obs, names, errors, pull_boost, fleet_radial).clone()
        x = features._Errors(obs) if errors is None else errors
        names = list(names)
        if args.split and "velocity" in names:
            i = names.index("velocity")
            out[:, i] = split_velocity(x, out[:, i], args.split[0], *map(float, args.split[1:]))
        if args.radial_near and "target_error" in names:
            g_max, r = args.radial_near
            g = 1.0 + (g_max - 1.0) * (1.0 - x.e.abs() / r).clamp(0.0, 1.0)
            out[:, names.index("target_error")] *= g
        if args.survivor_gain and x.k:
            for name, f in args.survivor_gain:
                if name in names:
                    i = names.index(name)
                    out[:, i] = torch.where(x.sees_failed, f * out[:, i], out[:, i])
        return out

    features.error_basis = basis
    try:
        yield
    finally:
        features.error_basis = plain


def _seeds(text: str) -> list[int]:
    """'10-19' or '0,3,5' or '7' (argparse ``type=``): distinct seeds ≥ 0, a range's first
    not above its last."""
    expected = "expected seeds ≥ 0 as 'LO-HI' (LO ≤ HI), 'A,B,C' (distinct) or 'N'"
    try:
        if "-" in text:
            lo, hi = (int(v) for v in text.split("-", 1))
            seeds = list(range(lo, hi + 1))
        else:
            seeds = [int(v) for v in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: {expected}") from None
    if not seeds or min(seeds) < 0 or max(seeds) >= 2**64 or len(set(seeds)) != len(seeds):
        raise argparse.ArgumentTypeError(f"{text!r}: {expected}")
    return seeds


def _gain(text: str) -> tuple[str, float]:
    name, _, value = text.partition("=")
    try:
        return name, float(value)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected NAME=FACTOR, got {text!r}") from None


def check_gains(ap: argparse.ArgumentParser, flag: str, gains: Sequence[tuple[str, float]]) -> None:
    """Refuse (a usage error) a `flag` item (``NAME=F``) that names no basis vector or whose
    factor is not finite and ≥ 0."""
    for name, f in gains:
        if name not in features.BASIS or not (math.isfinite(f) and f >= 0.0):
            ap.error(
                f"{flag} needs a basis vector of {list(features.BASIS)} and a finite "
                f"factor ≥ 0, got {name}={f}"
            )


def check_survivor_gains(ap: argparse.ArgumentParser, gains: Sequence[tuple[str, float]]) -> None:
    """:func:`check_gains` of ``--survivor-gain``."""
    check_gains(ap, "--survivor-gain", gains)


def legs(policy: Any, scenario: str, seeds: Sequence[int], runs: int) -> str:
    """How each planner's converged legs entered the band (see the module docstring)."""
    lines = []
    for label, p in (("pso", "pso"), ("ppo", policy)):
        m = [leg_metrics(simulate(p, scenario, runs, s)) for s in seeds]
        ok = np.concatenate([(x.samples > 0).ravel() for x in m])

        def cat(name: str, m: list = m, ok: np.ndarray = ok) -> np.ndarray:
            return np.concatenate([getattr(x, name).ravel() for x in m])[ok]

        lines.append(
            f"{scenario} {label}: {ok.sum()} legs, "
            f"radius last {100 * cat('radius_last').mean():.0f} %, "
            f"D_T − d_p at t_c {1e3 * cat('d_t_at_t_c').mean():+.1f} mm, "
            f"std after {1e3 * cat('std').mean():.1f} mm, t_c {cat('t_c').mean():.2f} s"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=DefaultsFormatter
    )
    ap.add_argument(
        "--scenarios",
        nargs="+",
        choices=SCENARIOS,
        default=list(SCENARIOS[:2]),
        help="the scenarios both planners fly (n = 3)",
    )
    ap.add_argument(
        "--seeds",
        type=_seeds,
        default=list(range(10, 20)),
        help="seeds of the runs' starts, as 'LO-HI', 'A,B,C' or 'N'; each one compared "
        "separately (default: 10-19)",
    )
    ap.add_argument(
        "--runs", type=positive_int, default=20, help="runs per seed and scenario, PSO the same"
    )
    ap.add_argument(
        "--gain",
        type=_gain,
        action="append",
        default=[],
        metavar="NAME=F",
        help="the deployment gain F of basis vector NAME (repeatable; set_gains; the shipped "
        "gains are kept unless given)",
    )
    ap.add_argument(
        "--split",
        nargs=3,
        metavar=("KIND", "A", "B"),
        help="the velocity vector as A × its first part + B × the rest, replacing the shipped "
        "velocity gain; KIND radial: v_i along u_T, and across; common: the mean velocity of "
        "the agent and its live neighbours, and v_i minus it",
    )
    ap.add_argument(
        "--pull-boost",
        nargs=3,
        type=float,
        metavar=("G", "ONSET", "RAMP"),
        help="the policy's pull boost (set_pull_boost): the chord pull of a pair closer than "
        "desired by more than ONSET m times up to G, reached RAMP m further (G 1: none; not "
        "given: the shipped one)",
    )
    ap.add_argument(
        "--fleet-radial",
        nargs=4,
        type=float,
        metavar=("W", "ONSET", "FULL", "INTACT"),
        help="the policy's fleet radial (set_fleet_radial): the radial vector blended with "
        "the mean radial error of the agent and its live neighbours, by W times a ramp from 0 "
        "to 1 as the least radial error in view goes from ONSET to FULL m, fading out as the "
        "largest chord error in view goes from INTACT to twice that (W 0: none; not given: "
        "the shipped one)",
    )
    ap.add_argument(
        "--radial-near",
        nargs=2,
        type=float,
        metavar=("G", "R"),
        help="the radial vector (target_error) times up to G on the ring, falling linearly to "
        "1 at R m from it",
    )
    ap.add_argument(
        "--survivor-gain",
        type=_gain,
        action="append",
        default=[],
        metavar="NAME=F",
        help="basis vector NAME times F (on top of the gains) only for an agent that sees a "
        "failed member in a slot (repeatable)",
    )
    ap.add_argument(
        "--legs", action="store_true", help="also how the legs converged (the first 3 seeds)"
    )
    args = ap.parse_args(argv)
    check_gains(ap, "--gain", args.gain)
    for flag, value, none, check in (
        ("--pull-boost", args.pull_boost, 1.0, features.check_pull_boost),
        ("--fleet-radial", args.fleet_radial, 0.0, features.check_fleet_radial),
    ):
        if value is not None and value[0] != none:
            try:
                check(value)
            except ValueError as e:
                ap.error(f"{flag}: {e}")
    if args.split:
        if args.split[0] not in ("radial", "common"):
            ap.error(f"--split KIND must be 'radial' or 'common', got {args.split[0]!r}")
        try:
            factors = [float(v) for v in args.split[1:]]
        except ValueError:
            factors = [math.nan]
        if not all(math.isfinite(f) and f >= 0.0 for f in factors):
            ap.error(f"--split factors must be finite numbers ≥ 0, got {args.split[1:]}")
    if args.radial_near and not (
        math.isfinite(args.radial_near[0])
        and args.radial_near[0] >= 0.0
        and math.isfinite(args.radial_near[1])
        and args.radial_near[1] > 0.0
    ):
        ap.error(f"--radial-near needs a finite G ≥ 0 and R > 0, got {args.radial_near}")
    check_survivor_gains(ap, args.survivor_gain)

    from uav_env.learn.policies import load_shipped_policy

    pol = load_shipped_policy()
    gains = dict(pol.policy.gains)
    if args.split:
        gains["velocity"] = 1.0  # the split's factors replace the shipped one
    gains.update(dict(args.gain))
    try:
        pol.policy.set_gains(gains)
        if args.pull_boost is not None:
            pol.policy.set_pull_boost(None if args.pull_boost[0] == 1.0 else args.pull_boost)
        if args.fleet_radial is not None:
            fleet = args.fleet_radial
            pol.policy.set_fleet_radial(None if fleet[0] == 0.0 else fleet)
    except ValueError as e:
        ap.error(str(e))
    print(
        f"gains {gains}; pull boost {pol.policy.pull_boost}; "
        f"fleet radial {pol.policy.fleet_radial}; split {args.split}; "
        f"radial near {args.radial_near}; survivor gains {dict(args.survivor_gain)}\n"
    )
    with probed(args):
        ev = evaluate_seeds({"pso": "pso", "ppo": pol}, args.scenarios, args.seeds, args.runs)
        print(ev.markdown)
        if args.legs:
            print()
            for s in args.scenarios:
                print(legs(pol, s, args.seeds[:3], args.runs))
    return 0


if __name__ == "__main__":
    sys.exit(main())
