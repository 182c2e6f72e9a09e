"""Behaviour cloning from the PSO expert, then PPO fine-tuning from the cloned policy.

Demonstrations come from the batch itself: every step, ``expert_actions("pso")`` labels the
current observation of every agent of every fleet (the PSO is cheap: ~15–20 k plans/s). Plain
cloning drifts off the expert's state distribution (the cloned fleet never quite stops on the
ring), so after the first round on PSO-flown episodes the script runs DAgger rounds: the
cloned policy flies (with a little action noise), PSO labels what it visits, and the policy is
refit on everything so far. Every round is scored on held-out seeds against PSO and the best
round's policy (with its observation statistics) is kept. Then:

1. the value function is fitted by PPO with the actor frozen (``--critic-steps``), so the
   first policy updates see sensible advantages instead of a random critic's;
2. PPO fine-tunes actor and critic together on the training reward (φ = |e|), from a small
   action std.

    python examples/bc_from_pso.py --scenario fixed_target --n-agents 3 --seed 0 \
        --timesteps 3000000 --out runs/bc_ppo_fixed_target

Outputs are those of ``train_ppo.py`` (final/best model + VecNormalize, checkpoints, tb/,
run.json) plus ``bc_model.zip`` (the cloned policy before fine-tuning).
"""

from __future__ import annotations

import argparse
import copy
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
from stable_baselines3.common.policies import BasePolicy

sys.path.insert(0, str(Path(__file__).resolve().parent))

from train_ppo import (
    add_common_args,
    add_ppo_args,
    build_training_env,
    check_training_args,
    floor_obs_std,
    hyperparameters,
    make_ppo,
    parse_config,
    set_help,
    train,
)

from uav_env.eval._checks import (
    DefaultsFormatter,
    finite_non_negative_float,
    finite_positive_float,
    non_negative_int,
    positive_int,
)
from uav_env.eval.evaluate import final_errors
from uav_env.eval.experiments import simulate
from uav_env.experts import PSOExpert
from uav_env.learn.policies import SB3Policy


def collect(
    env: Any,
    raw: Any,
    expert: PSOExpert,
    model: Any | None,
    steps: int,
    noise: float,
    rng: np.random.Generator,
) -> tuple[np.ndarray, np.ndarray]:
    """Fly `steps` steps (PSO if `model` is None, else the model with Gaussian action noise);
    return raw observations and PSO labels of the agents that were active."""
    obs_l, act_l = [], []
    for _ in range(steps):
        raw_obs = env.get_original_obs()
        label = expert.act(raw_obs)
        live = raw.active
        obs_l.append(raw_obs[live].copy())
        act_l.append(label[live])
        if model is None:
            a = label
        else:
            a, _ = model.policy.predict(env.normalize_obs(raw_obs), deterministic=True)
            a = a + noise * rng.standard_normal(a.shape).astype(np.float32)
        env.step(np.clip(a, -1.0, 1.0).astype(np.float32))
    return np.concatenate(obs_l), np.concatenate(act_l)


def actor_parameters(policy: Any) -> list[torch.nn.Parameter]:
    """The parameters of the mean action (features, policy MLP, action head)."""
    mods = [policy.pi_features_extractor, policy.mlp_extractor.policy_net, policy.action_net]
    return [p for m in mods for p in m.parameters()]


def fit(
    policy: Any, obs: np.ndarray, act: np.ndarray, epochs: int, lr: float, batch: int = 512
) -> float:
    """Regress the policy's mean action onto the labels (MSE); returns the last epoch's loss."""
    x = torch.as_tensor(obs, dtype=torch.float32)
    y = torch.as_tensor(act, dtype=torch.float32)
    params = actor_parameters(policy)
    opt = torch.optim.Adam(params, lr=lr)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, max(1, epochs))
    policy.set_training_mode(True)
    loss_sum = 0.0
    for _ in range(epochs):
        perm = torch.randperm(len(x))
        loss_sum = 0.0
        for i in range(0, len(x), batch):
            idx = perm[i : i + batch]
            # BasePolicy's version: the actor's features whether or not π and V share them.
            feat = BasePolicy.extract_features(policy, x[idx], policy.pi_features_extractor)
            mean = policy.action_net(policy.mlp_extractor.forward_actor(feat))
            loss = ((mean - y[idx]) ** 2).mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
            loss_sum += float(loss.detach()) * len(idx)
        sched.step()
    policy.set_training_mode(False)
    return loss_sum / len(x)


def set_actor_trainable(policy: Any, on: bool) -> None:
    for p in [*actor_parameters(policy), policy.log_std]:
        p.requires_grad_(on)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=DefaultsFormatter
    )
    add_common_args(p, timesteps=3_000_000)
    add_ppo_args(p)
    # What the shared options mean here.
    set_help(
        p,
        mix_scenarios="not supported here (refused): the PSO labels use --scenario's config",
        timesteps="length of the PPO fine-tuning after cloning and --critic-steps, agent samples",
        max_minutes="stop the PPO fine-tuning after this wall time, minutes (0 or none given: "
        "no limit; --total-minutes caps it too)",
        eval_runs="seeded runs (seed 10000, held out) of each DAgger round's score and of each "
        "evaluation against PSO",
        out="directory of the models, bc_model.zip, checkpoints, tb/ and run.json (default: "
        "runs/bc_ppo_SCENARIO_nN_sSEED)",
        reward_config="overrides for the training env only (its reward: the critic warm-up's "
        "and the fine-tuning's); the PSO labels, evaluation and PSO reference use the "
        "scenario's own config",
        paper_reward="refused here, where --reward-config has a value by default (give "
        "--reward-config with no items for the env's own reward)",
    )
    # Fine-tuning defaults: a small step size and clip range and a small action std keep PPO
    # from undoing the clone; the φ = |e| cost as reward values the last centimetres (with
    # the default φ = e² the reward near the ring is ~1e-5 and PPO trades precision for speed).
    p.set_defaults(
        learning_rate=5e-5,
        lr_schedule="linear",
        clip_range=0.1,
        log_std_init=-3.0,
        eval_runs=20,
        reward_config=['cost={"phi": "abs"}'],
        # The clone was tuned and measured on the plain MLP over normalised observations.
        extractor="mlp",
        timesteps=2_000_000,
    )
    p.add_argument(
        "--total-minutes",
        type=finite_non_negative_float,
        default=3.0,
        help="wall-time budget of the whole script, minutes: the fine-tuning gets what "
        "cloning and the critic warm-up left (0: none)",
    )
    p.add_argument(
        "--dagger-rounds",
        type=non_negative_int,
        default=4,
        help="DAgger rounds after the first, PSO-flown one: the clone flies, PSO labels what "
        "it visits, the policy is refit on every label so far (0: plain cloning)",
    )
    p.add_argument(
        "--round-steps",
        type=positive_int,
        default=300,
        help="env steps per round; each labels every active agent of every fleet",
    )
    p.add_argument(
        "--bc-epochs",
        type=positive_int,
        default=30,
        help="epochs of the first round's fit of the mean action to PSO's (MSE; later rounds: "
        "max(5, half of it))",
    )
    p.add_argument(
        "--bc-lr",
        type=finite_positive_float,
        default=1e-3,
        help="Adam's learning rate of each round's fit, cosine-annealed to 0 over its epochs",
    )
    p.add_argument(
        "--dagger-noise",
        type=finite_non_negative_float,
        default=0.1,
        help="std of the Gaussian noise on the clone's actions while it flies the DAgger "
        "rounds (actions in [-1, 1], clipped after)",
    )
    p.add_argument(
        "--critic-steps",
        type=non_negative_int,
        default=200_000,
        help="agent samples of PPO with the actor (and its std) frozen, to fit the value "
        "function before fine-tuning (0: none)",
    )
    p.add_argument(
        "--no-freeze-obs-stats",
        dest="freeze_obs_stats",
        action="store_false",
        help="let PPO keep updating the observation statistics after cloning",
    )
    args = p.parse_args(argv)
    if args.mix_scenarios:
        p.error("--mix-scenarios is not supported here: the PSO labels use --scenario's config")
    if args.paper_reward:
        # --reward-config has a value by default here, which would win without a word.
        p.error(
            "--paper-reward is not used here; give --reward-config with no items for the "
            "env's own reward"
        )
    torch.set_num_threads(args.torch_threads)
    hp = hyperparameters(args, p)
    config = parse_config(args.config)
    out = args.out or Path("runs") / f"bc_ppo_{args.scenario}_n{args.n_agents}_s{args.seed}"
    check_training_args(p, args, hp, out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    env, timer, raw = build_training_env(args, hp)
    # Labels come from PSO on the scenario's own cost, whatever --reward-config says.
    expert = PSOExpert(
        None,
        seed=args.seed,
        num_threads=args.env_threads,
        scenario=args.scenario,
        n_agents=args.n_agents,
        **config,
    )
    model = make_ppo(env, args.seed, hp, str(out / "tb"))
    rng = np.random.default_rng(args.seed)

    # --- behaviour cloning + DAgger ----------------------------------------------------------
    env.reset()
    obs, act = collect(env, raw, expert, None, args.round_steps, 0.0, rng)
    bc_log = []
    # Each round is scored on held-out seeds against PSO there; the best round is kept (its
    # weights and its observation statistics): later rounds do not always improve the clone.
    ref = final_errors(
        simulate("pso", args.scenario, args.eval_runs, 10_000, args.n_agents, **config)
    )
    best: tuple[float, int, Any, Any] | None = None
    for r in range(args.dagger_rounds + 1):
        if r > 0:
            o2, a2 = collect(env, raw, expert, model, args.round_steps, args.dagger_noise, rng)
            obs, act = np.concatenate([obs, o2]), np.concatenate([act, a2])
        epochs = args.bc_epochs if r == 0 else max(5, args.bc_epochs // 2)
        floor_obs_std(env, args.obs_std_floor)
        t_fit = time.perf_counter()
        loss = fit(model.policy, env.normalize_obs(obs), act, epochs, args.bc_lr)
        t_fit = time.perf_counter() - t_fit
        pol = SB3Policy.from_vec_normalize(model, env)
        err = final_errors(
            simulate(pol, args.scenario, args.eval_runs, 10_000, args.n_agents, **config)
        )
        score = max(
            err["d_t_err"] / max(ref["d_t_err"], 1e-9), err["d_i_err"] / max(ref["d_i_err"], 1e-9)
        ) + float(err["collisions"])
        if best is None or score < best[0]:
            stats = copy.deepcopy(env.obs_rms) if env.norm_obs else None
            best = (score, r, copy.deepcopy(model.policy.state_dict()), stats)
        bc_log.append(
            {
                "round": r,
                "samples": len(obs),
                "loss": loss,
                **err,
                "score": score,
                "seconds": round(time.perf_counter() - t0, 1),
            }
        )
        print(
            f"[bc round {r}] {len(obs)} labelled samples, mse {loss:.4f}, "
            f"|D_T-d_p| {err['d_t_err']:.4f}, |D_I-d_ij| {err['d_i_err']:.4f}, "
            f"collisions {err['collisions']:.0f} (fit {t_fit:.0f} s, total "
            f"{time.perf_counter() - t0:.0f} s)",
            flush=True,
        )
    assert best is not None
    print(f"[bc] keeping round {best[1]} (score {best[0]:.2f}: max error ratio to PSO)")
    model.policy.load_state_dict(best[2])
    if best[3] is not None:
        env.obs_rms = best[3]
    with torch.no_grad():
        model.policy.log_std.fill_(hp["log_std_init"])
    if args.freeze_obs_stats and env.norm_obs:
        # The cloned policy is sensitive to its input statistics; VecNormalize keeps updating
        # them (one flag covers observations and returns), so give the current statistics a
        # huge weight: later batches move them by ~1e-10 and the file stays plain SB3.
        env.obs_rms.count = 1e12
    model.save(out / "bc_model.zip")
    env.save(str(out / "bc_vecnormalize.pkl"))
    bc_seconds = time.perf_counter() - t0

    # --- critic warm-up with the actor frozen, then PPO fine-tuning ----------------------------
    env.reset()
    model._last_obs = None  # let learn() reset the env afresh
    if args.critic_steps > 0:
        set_actor_trainable(model.policy, False)
        model.learn(args.critic_steps, progress_bar=False, tb_log_name="bc_critic")
        set_actor_trainable(model.policy, True)
    critic_seconds = time.perf_counter() - t0 - bc_seconds
    if args.total_minutes:
        left = args.total_minutes * 60 - (time.perf_counter() - t0)
        args.max_minutes = (
            max(left, 1.0) / 60
            if args.max_minutes is None
            else min(args.max_minutes, max(left, 1.0) / 60)
        )
    train(
        model,
        env,
        timer,
        args,
        out,
        "bc_ppo",
        {
            "hyperparameters": hp,
            "bc": bc_log,
            "bc_round_kept": best[1],
            "bc_seconds": round(bc_seconds, 1),
            "critic_seconds": round(critic_seconds, 1),
            "total_seconds_before_finetune": round(time.perf_counter() - t0, 1),
        },
        eval_at_start=True,
    )
    print(f"total wall time {time.perf_counter() - t0:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
