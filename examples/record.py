"""Record one episode of an expert to a GIF (or MP4 when ffmpeg is installed).

python examples/record.py --scenario member_failure --expert pso --out member_failure.gif
"""

from __future__ import annotations

import argparse
import shutil
import sys
from pathlib import Path

import uav_env
from uav_env.errors import UavEnvError
from uav_env.eval._checks import (
    DefaultsFormatter,
    check_out_file,
    non_negative_int,
    positive_int,
)
from uav_env.experts import make_expert
from uav_env.render import record_episode


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        description=__doc__.splitlines()[0], formatter_class=DefaultsFormatter
    )
    ap.add_argument(
        "--scenario", choices=uav_env.SCENARIOS, default="member_failure", help="the scenario"
    )
    ap.add_argument("--n-agents", type=positive_int, default=3, help="drones in the fleet")
    ap.add_argument(
        "--expert", choices=uav_env.EXPERTS, default="pso", help="the planner that flies"
    )
    ap.add_argument(
        "--seed",
        type=non_negative_int,
        default=0,
        help="seed of the episode's start and the expert",
    )
    ap.add_argument(
        "--out", default="episode.gif", help="the recording: a .gif or .mp4 path (.mp4: ffmpeg)"
    )
    args = ap.parse_args(argv)
    # Checked before the flight: writing the file is the last thing it does.
    try:
        uav_env.resolved_config(args.scenario, args.n_agents)
    except UavEnvError as e:
        ap.error(f"--n-agents: {e}")
    if args.seed >= 2**64:
        ap.error(f"--seed: expected a seed in [0, 2**64), got {args.seed}")
    try:
        check_out_file(args.out, "--out", (".gif", ".mp4"))
    except UavEnvError as e:
        ap.error(str(e))
    if Path(args.out).suffix.lower() == ".mp4" and shutil.which("ffmpeg") is None:
        ap.error(f"--out {args.out!r}: writing .mp4 needs ffmpeg on PATH; give a .gif path")
    env = uav_env.parallel_env(
        scenario=args.scenario, n_agents=args.n_agents, render_mode="rgb_array"
    )
    expert = make_expert(args.expert, env, seed=args.seed)
    path = record_episode(env, args.out, policy=expert.act, seed=args.seed)
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
