"""The ``uav-env`` command line.

uav-env paper [--runs 20] [--out DIR]    the paper's experiments: tables and figures
uav-env demo  [--scenario S] [--expert pso] [--gif FILE] [--replay FILE]   fly one fleet
uav-env view  FILE [FILE ...] [-o PAGE.html] [--screenshot PNG --at T]   3-D viewer page
uav-env eval  [--model LABEL=PATH] [--shipped]   saved SB3 models vs the experts
"""

from __future__ import annotations

import argparse
import shutil
import sys
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np

import uav_env
from uav_env.batch import EXPERTS, SCENARIOS, FleetBatch
from uav_env.errors import ConfigError
from uav_env.eval._checks import (
    DefaultsFormatter,
    check_out_dir,
    check_out_file,
    finite_non_negative_float,
    non_negative_int,
    positive_int,
)


def _demo(args: argparse.Namespace) -> int:
    # The output paths are checked before the flight: writing them is the last thing it does.
    if args.gif is not None:
        check_out_file(args.gif, "--gif", (".gif", ".mp4"))
        if args.gif.suffix.lower() == ".mp4" and shutil.which("ffmpeg") is None:
            raise ConfigError(
                f"--gif {str(args.gif)!r}: writing .mp4 needs ffmpeg on PATH; install it or "
                "give a .gif path"
            )
    if args.replay is not None:
        check_out_file(args.replay, "--replay")
    b = FleetBatch(1, args.scenario, args.n_agents, args.seed, num_threads=1, autoreset="disabled")
    print(
        f"uav_env {uav_env.__version__}: {args.n_agents} drones, scenario {args.scenario!r}, "
        f"expert {args.expert!r}, {b.max_steps} steps of {b.config['sim']['plan_dt']} s "
        f"({b.substeps} RK4 substeps each)"
    )
    d_ij = b.pair_distances
    desired = d_ij[np.triu_indices(args.n_agents, 1)].mean() if args.n_agents > 1 else np.nan
    print(f"desired: D_T = {b.config['geometry']['target_distance']:.3f} m, D_I = {desired:.3f} m")
    print("   t (s) |  D_T (m) |  D_I (m) | d_min (m) | live | Λ_i < Λ_min")
    frames = []
    rec = None
    if args.replay:
        from uav_env.replay import Recorder

        b.reset(seed=args.seed)  # the replay's initial state is this seed's reset
        rec = Recorder(b, args.seed, args.expert)
    if args.gif:
        from uav_env.render import FleetRenderer

        renderer = FleetRenderer()
        frames.append(renderer.draw_batch(b, 0))
    t0 = time.perf_counter()
    every = max(1, round(2.0 / b.config["sim"]["plan_dt"]))
    for k in range(b.max_steps):
        (b if rec is None else rec).step(b.expert_actions(args.expert))
        if args.gif:
            frames.append(renderer.draw_batch(b, 0))
        if (k + 1) % every == 0 or k + 1 == b.max_steps:
            m = b.metrics[0]
            live = b.alive[0]
            band = int(((b.cost[0] < b.config["cost"]["lambda_min"]) & live).sum())
            print(
                f"{b.time[0]:8.1f} | {m[0]:8.3f} | {m[1]:8.3f} | {m[2]:9.3f} | "
                f"{int(live.sum()):4d} | {band}/{int(live.sum())}"
            )
        if b.done[0]:
            break
    wall = time.perf_counter() - t0
    print(f"simulated {b.time[0]:.1f} s in {wall:.2f} s wall ({b.time[0] / wall:.0f}× real time)")
    if args.gif:
        from uav_env.render import write_video

        write_video(frames, args.gif, fps=round(1 / b.config["sim"]["plan_dt"]))
        print(f"wrote {args.gif}")
    if rec is not None:
        print(f"wrote {rec.replay().save(args.replay)} (view it: uav-env view {args.replay})")
    return 0


def _paper(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from uav_env.eval.experiments import (
        PAPER_FIGURES,
        markdown_table,
        plot_scenario,
        simulate,
        summarise,
    )

    # --planners and --policy asked for explicitly must fly; by default (neither given) ppo
    # flies when it can, and is skipped with a note when it cannot (e.g. no stable-baselines3).
    explicit_ppo = args.policy is not None or (args.planners is not None and "ppo" in args.planners)
    planners = list(args.planners if args.planners is not None else [*EXPERTS, "ppo"])
    if args.policy is not None:
        from uav_env.learn.policies import shipped_policy_path

        if "ppo" not in planners:
            raise ConfigError(
                f"--policy {args.policy!r} picks the policy ppo flies, but --planners "
                f"{' '.join(planners)} has no ppo; add ppo to --planners"
            )
        try:
            shipped_policy_path(args.policy)
        except ConfigError as e:
            raise ConfigError(f"--policy: {e}") from None
    out = check_out_dir(args.out, "--out")
    # The shipped PPO policy (uav_env/data: every scenario, any n) flies as a fourth planner.
    policies: dict = {}
    if "ppo" in planners:
        try:
            from uav_env.learn.policies import load_shipped_policy

            policies["ppo"] = (
                load_shipped_policy(args.policy) if args.policy else load_shipped_policy()
            )
            # Raises if the policy cannot read this fleet size's observation.
            policies["ppo"].adapt(FleetBatch(1, n_agents=args.n_agents, num_threads=1).obs)
        except (ImportError, uav_env.UavEnvError) as e:
            if explicit_ppo:
                flag = "--policy" if args.policy is not None else "--planners ppo"
                raise ConfigError(f"{flag}: cannot fly the shipped PPO policy: {e}") from None
            print(f"uav-env paper: skipping the shipped PPO policy: {e}", file=sys.stderr)
            planners.remove("ppo")
            policies.pop("ppo", None)
    if not planners:
        raise ConfigError("--planners: no planner left to fly; expected at least one")
    jobs = [(s, p) for s in args.scenarios for p in planners]
    probe = {s: FleetBatch(1, s, args.n_agents, 0, num_threads=1).max_steps for s in args.scenarios}
    total = sum(probe[s] for s, _ in jobs)
    # The formation condition of t_c (SPEC §10): D_I up to three agents, E_F beyond.
    formation = (
        "|D_I − d_ij| ≤ 0.1 m"
        if args.n_agents <= 3
        else "the formation error E_F (ring neighbours, SPEC §10) ≤ 0.1 m"
    )
    report = [
        f"# uav_env {uav_env.__version__}: the paper's experiments",
        "",
        f"{args.runs} seeded runs per scenario (the same initial conditions for every planner), "
        f"{args.n_agents} agents, seed {args.seed}. Mean ± std over runs; t_c is the time after "
        f"which |D_T − d_p| ≤ 0.1 m and {formation} hold to the end (per leg for the "
        "switching target); min d_min over all runs; collisions in colliding pair-steps; "
        "tracking = mean |D_T − d_p| over the second half.",
    ]
    check_out_dir(out, "--out", create=True)  # every run writes its report.md there
    t0 = time.perf_counter()
    traces: dict[str, list] = {s: [] for s in args.scenarios}
    with tqdm(total=total, unit="step", desc="paper", disable=args.quiet) as bar:
        for s, p in jobs:
            bar.set_postfix_str(f"{s}/{p}")
            traces[s].append(
                simulate(
                    policies.get(p, p),
                    s,
                    runs=args.runs,
                    seed=args.seed,
                    n_agents=args.n_agents,
                    name=p,
                    progress=bar.update,
                )
            )
    for s in args.scenarios:
        table = markdown_table([summarise(tr) for tr in traces[s]])
        report += ["", f"## {s} ({PAPER_FIGURES[s]})", "", table]
        if not args.no_figures:
            files = plot_scenario(traces[s], out)
            report += ["", " ".join(f"![{f.stem}]({f.name})" for f in files)]
        if args.replays:
            from uav_env.replay import record_planners

            files = record_planners(
                s, planners, out, seed=args.seed, n_agents=args.n_agents, policies=policies
            )
            links = ", ".join(f"[{f.name}]({f.name})" for f in files)
            report += ["", f"Replays of run 0 (`uav-env view FILE`): {links}"]
    report += ["", f"Wall time: {time.perf_counter() - t0:.1f} s."]
    text = "\n".join(report)
    print(text)
    out.mkdir(parents=True, exist_ok=True)
    (out / "report.md").write_text(text + "\n")
    print(f"\nwrote {out / 'report.md'}" + ("" if args.no_figures else " and the figures"))
    return 0


def _view(args: argparse.Namespace) -> int:
    from uav_env import viewer
    from uav_env.replay import Replay

    if args.out is not None:
        check_out_file(args.out, "--out")
    if args.screenshot is not None:
        check_out_file(args.screenshot, "--screenshot")
        try:
            w, h = (int(x) for x in args.size.lower().split("x"))
        except ValueError:
            w = h = 0
        if w < 1 or h < 1:
            raise ConfigError(
                f"--size {args.size!r}: expected WxH of positive integers, e.g. 1000x800"
            )
    elif args.at is not None:
        raise ConfigError(
            f"--at {args.at:g} is the time of the screenshot and needs --screenshot; to open "
            f"the page at a time, add #t={args.at:g} to its address"
        )
    replays = [Replay.load(f) for f in args.files]
    at = 0.0 if args.at is None else args.at
    end = max(float(r.time[-1]) for r in replays)
    if at > end + 1e-6:  # (the float end time of "30 s" may be a hair below 30)
        # The page would show its last frame, labelled with the end time, not the one asked for.
        raise ConfigError(f"--at {at:g}: the replays end at {end:g} s; expected 0 to {end:g}")
    out = args.out or args.files[0].with_suffix(".html")
    page = viewer.write_html(replays, out, title=args.title)
    print(f"wrote {page} ({page.stat().st_size / 1e6:.2f} MB)")
    if args.screenshot is not None:
        print(f"wrote {viewer.screenshot(page, args.screenshot, at, w, h)}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    """The ``uav-env`` argument parser, with one subcommand per job."""
    p = argparse.ArgumentParser(prog="uav-env", description="uav_env command line")
    sub = p.add_subparsers(dest="command", required=True)
    fmt = DefaultsFormatter
    d = sub.add_parser(
        "demo", help="fly one fleet with an expert and print its metrics", formatter_class=fmt
    )
    d.add_argument("--scenario", choices=SCENARIOS, default="fixed_target", help="the scenario")
    d.add_argument("--n-agents", type=positive_int, default=3, help="drones in the fleet")
    d.add_argument("--expert", choices=EXPERTS, default="pso", help="the planner that flies")
    d.add_argument(
        "--seed", type=non_negative_int, default=0, help="seed of the starts and every stream"
    )
    d.add_argument(
        "--gif", type=Path, default=None, help="also record the flight (.gif, or .mp4 with ffmpeg)"
    )
    d.add_argument(
        "--replay", type=Path, default=None, help="also save the flight as a replay (.npz)"
    )
    d.set_defaults(func=_demo)
    r = sub.add_parser(
        "paper", help="run the paper's experiments: tables and figures", formatter_class=fmt
    )
    from uav_env.eval.evaluate import add_arguments, add_run_arguments, run_cli

    add_run_arguments(r)
    r.add_argument("--out", default="paper_results", help="directory of the figures and report.md")
    r.add_argument(
        "--planners",
        nargs="+",
        choices=[*EXPERTS, "ppo"],
        default=None,
        help="default: every expert and ppo. ppo: the pretrained policy shipped in "
        "uav_env/data (needs stable-baselines3; skipped without it unless asked for)",
    )
    r.add_argument(
        "--policy",
        default=None,
        help="which shipped policy flies as ppo (uav_env.learn.policies.SHIPPED_POLICIES; "
        "default: DEFAULT_SHIPPED)",
    )
    r.add_argument("--no-figures", action="store_true", help="tables and report only")
    r.add_argument(
        "--replays",
        action="store_true",
        help="also save run 0 of each scenario and planner as a replay (.npz) and a 3-D page",
    )
    r.add_argument("--quiet", action="store_true", help="no progress bar")
    r.set_defaults(func=_paper)
    v = sub.add_parser(
        "view", help="write the 3-D viewer page (HTML) of replay files", formatter_class=fmt
    )
    v.add_argument("files", nargs="+", type=Path, help="replay files, shown side by side")
    v.add_argument("-o", "--out", type=Path, default=None, help="page (default: FILE.html)")
    v.add_argument(
        "--title", default=None, help="the page's title (default: scenario, policy, seed and size)"
    )
    v.add_argument("--screenshot", type=Path, default=None, help="also save a PNG (Chromium)")
    v.add_argument(
        "--at",
        type=finite_non_negative_float,
        default=None,
        help="time of the screenshot, s (default 0)",
    )
    v.add_argument("--size", default="1000x800", help="screenshot size WxH, px")
    v.set_defaults(func=_view)
    e = sub.add_parser(
        "eval",
        help="evaluate saved SB3 models and the experts on the scenarios",
        formatter_class=fmt,
    )
    add_arguments(e)
    e.set_defaults(func=run_cli)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """Run ``uav-env`` with `argv` (default: the command line) and return its exit code: 2 for
    input uav_env refuses, reported on stderr without a traceback (argparse's usage errors
    exit with 2 themselves)."""
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args))
    except uav_env.UavEnvError as e:
        print(f"uav-env: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
