"""Record one episode of an expert to a GIF (or MP4 when ffmpeg is installed).

python examples/record.py --scenario member_failure --expert pso --out member_failure.gif
"""

from __future__ import annotations

import argparse

import uav_env
from uav_env.experts import make_expert
from uav_env.render import record_episode


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", choices=uav_env.SCENARIOS, default="member_failure")
    ap.add_argument("--n-agents", type=int, default=3)
    ap.add_argument("--expert", choices=uav_env.EXPERTS, default="pso")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default="episode.gif")
    args = ap.parse_args()
    env = uav_env.parallel_env(
        scenario=args.scenario, n_agents=args.n_agents, render_mode="rgb_array"
    )
    expert = make_expert(args.expert, env, seed=args.seed)
    path = record_episode(env, args.out, policy=expert.act, seed=args.seed)
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
