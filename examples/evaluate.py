"""Evaluate saved SB3 models and the experts on the paper's scenarios (same as ``uav-env eval``).

Every policy flies the same 20 seeded runs per scenario (identical initial conditions); writes
one markdown table per scenario into ``--out/report.md`` plus the paper's distance-over-time
figures with all policies overlaid and the trajectories of run 0.

    python examples/evaluate.py --model ppo=runs/ppo_fixed_target/final_model.zip \
        --model bc_ppo=runs/bc_ppo_fixed_target/final_model.zip --shipped \
        --scenarios fixed_target --out eval_results

``--model LABEL=PATH`` loads ``PATH`` with its VecNormalize statistics (``vecnormalize.pkl``
or ``<stem>_vecnormalize.pkl`` next to it, or ``LABEL=PATH:STATS``); ``--shipped`` adds the
pretrained PPO policy of the package; ``--experts`` picks the experts (default PSO, APF, MPC).
"""

from __future__ import annotations

import sys

from uav_env.eval.evaluate import main

if __name__ == "__main__":
    sys.exit(main())
