"""Two builds of uav_env side by side: `FleetBatch.step` agent-steps/s of checkout A and
checkout B (each with its compiled `_core`), alternated A, B, A, B, ... in fresh processes so
that the machine's drift hits both alike; medians of `--rounds` and the ratio B/A.

    git worktree add /tmp/old <commit> && (cd /tmp/old && cargo build --release \
        --features extension-module && cp target/release/lib_core.so uav_env/_core.abi3.so)
    python benches/bench_ab.py /tmp/old . --fleets 1024 --threads 2
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
from pathlib import Path

# Runs inside each checkout: the same measurement as bench_core.py.
_PROBE = """
import json, sys, time
import numpy as np
import uav_env
e, t, n, scenario = int(sys.argv[1]), int(sys.argv[2]), int(sys.argv[3]), sys.argv[4]
b = uav_env.FleetBatch(e, scenario, n_agents=n, seed=0, num_threads=t)
acts = np.random.default_rng(0).uniform(-1, 1, (e, n, b.action_dim)).astype(np.float32)
steps = max(10, int(300_000 / (e * n)))
for _ in range(max(3, steps // 5)):
    b.step(acts)
t0 = time.perf_counter()
for _ in range(steps):
    b.step(acts)
print(json.dumps({"rate": e * n * steps / (time.perf_counter() - t0), "file": uav_env.__file__}))
"""


def run(root: Path, args: argparse.Namespace) -> float:
    env = {**os.environ, "PYTHONPATH": str(root.resolve())}
    out = subprocess.run(
        [
            sys.executable,
            "-c",
            _PROBE,
            str(args.fleets),
            str(args.threads),
            str(args.n_agents),
            args.scenario,
        ],
        cwd=root,
        env=env,
        capture_output=True,
        text=True,
        check=True,
    )
    r = json.loads(out.stdout.strip().splitlines()[-1])
    if not r["file"].startswith(str(root.resolve())):
        raise SystemExit(f"{root} imported uav_env from {r['file']}")
    return float(r["rate"])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("a", type=Path, help="checkout A (e.g. the previous commit)")
    ap.add_argument("b", type=Path, help="checkout B (e.g. this one)")
    ap.add_argument("--fleets", type=int, default=1024)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--n-agents", type=int, default=3)
    ap.add_argument("--scenario", default="fixed_target")
    ap.add_argument("--rounds", type=int, default=7)
    args = ap.parse_args()
    rates: dict[str, list[float]] = {"a": [], "b": []}
    run(args.a, args)  # warm-up of both (page cache, CPU frequency)
    run(args.b, args)
    for _ in range(args.rounds):
        rates["a"].append(run(args.a, args))
        rates["b"].append(run(args.b, args))
    ma, mb = statistics.median(rates["a"]), statistics.median(rates["b"])
    print(f"E = {args.fleets}, n = {args.n_agents}, {args.threads} threads, {args.scenario}")
    print(f"A {args.a}: median {ma:,.0f} agent-steps/s  {[round(x) for x in rates['a']]}")
    print(f"B {args.b}: median {mb:,.0f} agent-steps/s  {[round(x) for x in rates['b']]}")
    print(f"B/A = {mb / ma:.3f}")


if __name__ == "__main__":
    main()
