"""SAC (off-policy baseline) with parameter sharing on uav_env, tuned for a 2-core CPU.

Same options and outputs as ``train_ppo.py`` (VecNormalize, tensorboard, periodic PSO
comparison, checkpoints, run.json). SAC's cost is one gradient step per ``--train-freq``
vector steps, independent of the number of slots, so a handful of fleets with a large batch
and a low update-to-data ratio keep it usable on a CPU:

    python examples/train_sac.py --scenario fixed_target --n-agents 3 --timesteps 1000000 \
        --seed 0 --out runs/sac_fixed_target

The replay buffer stores raw observations; SB3 normalises them with the current VecNormalize
statistics when it samples.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch
from stable_baselines3 import SAC

sys.path.insert(0, str(Path(__file__).resolve().parent))

from train_ppo import add_common_args, build_training_env, check_training_args, set_help, train

from uav_env.eval._checks import (
    DefaultsFormatter,
    finite_positive_float,
    non_negative_int,
    positive_int,
    positive_unit_float,
)

#: Defaults (see the module docstring).
SAC_DEFAULTS = {
    "num_fleets": 16,
    "batch_size": 1024,
    "buffer_size": 1_000_000,
    "learning_starts": 10_000,
    "train_freq": 1,
    "gradient_steps": 1,
    "learning_rate": 3e-4,
    "gamma": 0.99,
    "tau": 0.005,
    "net_arch": [64, 64],
}

#: The help text of every :data:`SAC_DEFAULTS` option.
SAC_HELP = {
    "num_fleets": "fleets of the training VecEnv; every (fleet, agent) is one env slot",
    "batch_size": "SAC's batch_size: minibatch size of each gradient step, agent samples",
    "buffer_size": "SAC's buffer_size: replay buffer capacity, agent samples",
    "learning_starts": "SAC's learning_starts: agent samples collected before the first update",
    "train_freq": "SAC's train_freq: update every this many VecEnv steps (one sample per slot "
    "each)",
    "gradient_steps": "SAC's gradient_steps: gradient steps per update (-1: one per agent "
    "sample collected since the last)",
    "learning_rate": "SAC's learning_rate: Adam's step size (actor, critics, entropy coefficient)",
    "gamma": "SAC's gamma: discount per env step (sim.plan_dt, 0.1 s), also VecNormalize's for "
    "the reward normalisation",
    "tau": "SAC's tau: the soft (Polyak) update coefficient of the target critics",
    "net_arch": "hidden layer widths of the actor's and the critics' MLPs (net_arch)",
}


def gradient_steps_int(text: str) -> int:
    """-1 (as many gradient steps as env steps in the rollout, SB3's convention) or ≥ 1."""
    try:
        value = int(text)
    except ValueError:
        value = 0
    if value != -1 and value < 1:
        raise argparse.ArgumentTypeError(f"{text!r}: expected -1 or an integer ≥ 1")
    return value


#: The argparse ``type=`` of every :data:`SAC_DEFAULTS` number (a list: of each element).
SAC_TYPES = {
    "num_fleets": positive_int,
    "batch_size": positive_int,
    "buffer_size": positive_int,
    "learning_starts": non_negative_int,
    "train_freq": positive_int,
    "gradient_steps": gradient_steps_int,
    "learning_rate": finite_positive_float,
    "gamma": positive_unit_float,
    "tau": positive_unit_float,
    "net_arch": positive_int,
}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=DefaultsFormatter
    )
    add_common_args(p, timesteps=1_000_000)
    set_help(
        p,
        out="directory of the models, checkpoints, tb/ and run.json (default: "
        "runs/sac_SCENARIO_nN_sSEED)",
        obs_std_floor="lower bound of the observation normalisation std (SI units; 0: off)",
    )
    for k, v in SAC_DEFAULTS.items():
        flag = "--" + k.replace("_", "-")
        if isinstance(v, list):
            p.add_argument(flag, type=SAC_TYPES[k], nargs="+", default=v, help=SAC_HELP[k])
        else:
            p.add_argument(flag, type=SAC_TYPES[k], default=v, help=SAC_HELP[k])
    args = p.parse_args(argv)
    torch.set_num_threads(args.torch_threads)
    hp = {k: getattr(args, k) for k in SAC_DEFAULTS}
    out = args.out or Path("runs") / f"sac_{args.scenario}_n{args.n_agents}_s{args.seed}"
    check_training_args(p, args, hp, out)
    out.mkdir(parents=True, exist_ok=True)
    env, timer, _ = build_training_env(args, hp)
    model = SAC(
        "MlpPolicy",
        env,
        batch_size=hp["batch_size"],
        buffer_size=hp["buffer_size"],
        learning_starts=hp["learning_starts"],
        train_freq=hp["train_freq"],
        gradient_steps=hp["gradient_steps"],
        learning_rate=hp["learning_rate"],
        gamma=hp["gamma"],
        tau=hp["tau"],
        policy_kwargs={"net_arch": list(hp["net_arch"])},
        tensorboard_log=str(out / "tb"),
        seed=args.seed,
        device="cpu",
    )
    train(model, env, timer, args, out, "sac", {"hyperparameters": hp})
    return 0


if __name__ == "__main__":
    sys.exit(main())
