"""One PPO policy for every scenario and any fleet size (parameter sharing, fixed slots).

The training env is a :class:`uav_env.envs.sb3.MixedVecEnv` of one part per (scenario, n)
pair — by default all five scenarios × n = 2 … 8 — every part with the same number of
neighbour slots (``--slots``, default 6, the default K of large fleets), so every agent of
every fleet is a slot of one VecEnv with one observation space. Unused slots are zero with
valid = 0, exactly as a fleet with fewer neighbours in range reports them, and
:class:`uav_env.learn.features.FormationFeatures` pools the slots symmetrically under the
alive·valid mask, so the network does not depend on n or K. At evaluation,
:class:`uav_env.learn.policies.SB3Policy` pads (or truncates, nearest first) the
observation of an env built with the default slot count min(n − 1, 6) to the trained K.

    python examples/train_general.py --seed 0 --out runs/general_s0

Each part gets about ``--slots-per-part`` agents (fleets = round(slots / n), at least one),
times the part's weight (``--n-weight N=W``: n = 3 counts double by default, the paper's
fleet). The PPO settings are ``train_ppo.py``'s (:data:`train_ppo.TUNED`), the training
reward the same φ = |e| + effort form; the periodic PSO comparison runs on ``--scenario``
(fixed_target) at ``--n-agents`` (3). Outputs are those of ``train_ppo.py`` plus
``parts.json`` (the mixture). Evaluate the result over the grid with
``python examples/evaluate.py --grid --model OUT/final_model.zip``.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
from stable_baselines3.common.vec_env import VecEnvWrapper, VecMonitor, VecNormalize
from train_ppo import (
    EnvTimer,
    add_common_args,
    add_ppo_args,
    check_resolves,
    check_training_args,
    hyperparameters,
    make_ppo,
    parse_config,
    set_help,
    train,
    train_config,
)

import uav_env
from uav_env.envs.sb3 import MixedVecEnv, _part_seed, vec_env
from uav_env.eval._checks import (
    DefaultsFormatter,
    finite_non_negative_float,
    non_negative_int,
    positive_int,
)
from uav_env.eval.evaluate import (
    CALIBRATION_BLOCK,
    CALIBRATION_FACTORS,
    CALIBRATION_RUNS,
    CALIBRATION_SEED,
    calibrate_gain,
)
from uav_env.learn.features import _OWN, _SLOT, DEFAULT_BASIS, OWN_DIM, SLOT_DIM
from uav_env.learn.policies import load_policy

#: The general policy's training reward overrides: the |e| form of the cost only.
GENERAL_REWARD = ('cost={"phi": "abs"}',)

#: The general policy's error vectors (``uav_env.learn.features.BASIS``): the defaults plus
#: the survivors' angle spread, which brings the failed member's t_c to PSO's.
GENERAL_BASIS = (*DEFAULT_BASIS, "ring_angle_failure")
#: Their starting coefficients. Training hardly moves the radial gain from where it starts
#: (docs/TRAINING.md, "The error-basis head"), so it is a choice: 8 settles the radius fast,
#: which keeps the oscillation after t_c below PSO's; the chord pull along the ring (4) sets
#: how fast the spacing, which decides t_c, converges.
GENERAL_BASIS_INIT = (8.0, 1.25, 4.0, 0.0, 0.0, 0.0, 4.0, 2.5)
#: The policy's guard distance, m: no part of the mean action towards a neighbour nearer than
#: this. With a radial gain of 8 a drone 1 m behind another on the way in otherwise runs into
#: it (n = 10); the formation's spacing is at least 1.9 m, so the guard never acts there.
GENERAL_GUARD = 1.0
#: Ring neighbours may not pass each other (fleets of more than three; ``order_mean``), and a
#: ring settled out of order is repaired (``order_repair``): the policy's misses at n = 6 were
#: rings settled with two neighbours swapped.
GENERAL_ORDER_GUARD = True
#: The saved policy's fleet radial (``ErrorBasisPolicy(fleet_radial=...)``; weight, onset m,
#: full m, intact m): while every drone in view is more than 0.2 m off the ring and the
#: formation within 0.3 m of its chords, the radial vector is the mean of the fleet's, so a
#: formation whose target jumped 3 m flies over as one instead of collapsing onto the near
#: side of the new ring. Training runs without it, like the order guard (docs/TRAINING.md,
#: "The fleet radial").
GENERAL_FLEET_RADIAL = (1.0, 0.2, 0.6, 0.3)
#: The saved policy's gains before the calibration (``ErrorBasisPolicy(gains=...)``): the
#: radial coefficient ×1.25. A stiffer radius brings each drone onto the ring before the
#: formation closes, so fewer legs start their settled part at the band's edge and the
#: oscillation after t_c drops on every scenario, at some t_c, paid for out of the switching
#: target's lead over PSO that the fleet radial bought. ×1.5 cost the member failure's t_c
#: its 1.1× margin on the paper's seed (docs/TRAINING.md, "The radial gain").
GENERAL_DEPLOY_GAINS = {"target_error": 1.25}
#: The torch release the shipped weights were trained on (uav_env/data/ppo_general.json).
SHIPPED_TORCH = "2.15.0"
#: The vector whose learned coefficient the recipe calibrates after training
#: (``uav_env.eval.evaluate.calibrate_gain``), and the saved policy multiplies: the velocity
#: damping. Training brings it from 0 to about −1.1, where on the switching target's 3 m
#: jumps the drones overrun the ring, a quarter of the legs converge on the radius with D_T
#: at the band's edge, and the oscillation after t_c is 1.4–1.8 mm above PSO's on every seed.
#: A factor of 1.75–2 removes that and keeps t_c better than PSO's (1.7 with the radial gain
#: of GENERAL_DEPLOY_GAINS on, which the calibration keeps); where exactly differs between two
#: trainings, so the recipe probes it on 200 held-out runs (docs/TRAINING.md, "The deployed
#: damping").
GENERAL_CALIBRATE = "velocity"

#: Default fleet sizes of the mixture: 2 … 8 (n = 10 stays unseen, for evaluation).
N_AGENTS = (2, 3, 4, 5, 6, 7, 8)


def parse_weights(items: list[str], key: Any = int) -> dict[Any, float]:
    """``K=W`` items → {key(K): weight}."""
    out: dict[Any, float] = {}
    for item in items:
        k, sep, w = item.partition("=")
        if not sep:
            raise SystemExit(f"weights are K=W items, got {item!r}")
        out[key(k)] = float(w)
    return out


def check_weights(p: argparse.ArgumentParser, args: argparse.Namespace) -> None:
    """``--n-weight`` and ``--scenario-weight``: ``K=W`` items, each K once and one of
    ``--n-list`` / ``--scenarios``, each W a finite number > 0 (a part has at least one fleet
    whatever its weight, so a weight cannot drop one: leave it out of the list instead). The
    default ``--n-weight`` (3=2) is left alone when ``--n-list`` has no 3."""
    for flag, items, known in (
        ("--n-weight", args.n_weight, [str(n) for n in args.n_list]),
        ("--scenario-weight", args.scenario_weight, list(args.scenarios)),
    ):
        what = "--n-list" if flag == "--n-weight" else "--scenarios"
        seen: set[str] = set()
        for item in items:
            k, sep, w = item.partition("=")
            try:
                weight = float(w)
            except ValueError:
                weight = math.nan
            if not sep or not (math.isfinite(weight) and weight > 0.0):
                p.error(f"{flag} takes K=W items with W a finite number > 0, got {item!r}")
            key = k.strip()
            if flag == "--n-weight":
                try:
                    key = str(int(key))
                except ValueError:
                    p.error(f"{flag} {item!r}: {k!r} is not a fleet size (an integer)")
            if key not in known:
                if items is p.get_default(flag[2:].replace("-", "_")):
                    continue  # the default weight of a size this --n-list leaves out
                p.error(f"{flag} {item!r}: {k} is not in {what} ({' '.join(known)})")
            if key in seen:
                p.error(f"{flag} gives {k} twice")
            seen.add(key)


def mixture(args: argparse.Namespace) -> list[dict[str, Any]]:
    """The parts of the training mixture: scenario, n, fleets, seed."""
    weights = parse_weights(args.n_weight)
    by_scenario = parse_weights(args.scenario_weight, str)
    parts = []
    for s in args.scenarios:
        for n in args.n_list:
            w = weights.get(n, 1.0) * by_scenario.get(s, 1.0)
            fleets = max(1, round(args.slots_per_part * w / n))
            parts.append({"scenario": s, "n_agents": n, "fleets": fleets})
    for k, p in enumerate(parts):
        p["seed"] = _part_seed(args.seed, k)
    return parts


def own_errors(obs: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Per row of observations (N, O): the target error |‖P_d − x_i‖ − d_p| (N,), the
    neighbour errors |‖x_j − x_i‖ − d_ij| (N, K), the neighbour distances (N, K) and the
    alive·valid mask of the slots (N, K)."""
    r_t = np.linalg.norm(obs[:, _OWN["target_offset"]], axis=1)
    e_t = np.abs(r_t - obs[:, _OWN["target_distance"]][:, 0])
    k = (obs.shape[1] - OWN_DIM) // SLOT_DIM
    s = obs[:, OWN_DIM:].reshape(len(obs), k, SLOT_DIM)
    mask = (s[..., _SLOT["alive"]] * s[..., _SLOT["valid"]])[..., 0] > 0
    dist = np.linalg.norm(s[..., _SLOT["rel_pos"]], axis=2)
    e_j = np.abs(dist - s[..., _SLOT["desired"]][..., 0])
    return e_t, e_j, dist, mask


def _within(e_t: np.ndarray, e_j: np.ndarray, mask: np.ndarray, tol: float) -> np.ndarray:
    """Rows whose target error and every live, valid neighbour's error are all ≤ `tol`."""
    return (e_t <= tol) & ~(mask & (e_j > tol)).any(axis=1)


def in_band(obs: np.ndarray, tol: float = 0.1) -> np.ndarray:
    """Per row of observations (N, O): whether the agent's own errors are all within `tol` —
    |‖P_d − x_i‖ − d_p| and |‖x_j − x_i‖ − d_ij| for every valid, live neighbour slot (the
    per-agent form of the convergence band of SPEC §7)."""
    e_t, e_j, _, mask = own_errors(obs)
    return _within(e_t, e_j, mask, tol)


class BandBonus(VecEnvWrapper):
    """Reward shaping on the agent's own observation after the step (for a slot whose episode
    just ended, judged on its terminal observation):

    - ``bonus`` for every agent whose errors are all inside the convergence band (0.1 m,
      :func:`in_band`). The paper's t_c counts from the moment the whole fleet is inside and
      stays; −Λ alone pays little for the last few centimetres, this pays for being there.
    - ``precise_bonus`` more inside ``precise_tol``: the oscillation metric is the std of D_T
      after t_c, mostly the tail of the approach inside the band, so it pays for getting
      from the band's edge to the ring quickly.
    - ``proximity`` · Σ_j max(0, 1 − d_j / ``margin``) over live, valid neighbours: a
      gradient before the collision penalty's cliff (drones crossing on the way to the ring).
    - ``band_speed`` · ‖v_i‖ (m/s) for an agent inside the band: arriving fast overshoots
      the ring (the policy commands several times the remaining error to beat the
      controller's lag), and the overshoot inside the band is the oscillation after t_c.
    - ``fleet_bonus`` for every live agent of a fleet whose live agents are all inside the
      band: t_c is a property of the fleet, and this pays each agent for the fleet's
      convergence, not only its own (``fleets``: the fleet index of every slot).
    """

    def __init__(
        self,
        venv: Any,
        bonus: float,
        tol: float = 0.1,
        *,
        precise_bonus: float = 0.0,
        precise_tol: float = 0.02,
        proximity: float = 0.0,
        margin: float = 0.8,
        band_speed: float = 0.0,
        fleet_bonus: float = 0.0,
        fleets: np.ndarray | None = None,
    ) -> None:
        super().__init__(venv)
        if fleet_bonus and (fleets is None or len(fleets) != venv.num_envs):
            raise ValueError("fleet_bonus needs the fleet index of every slot")
        self.fleet_bonus = float(fleet_bonus)
        self.fleets = None if fleets is None else np.asarray(fleets, np.int64)
        self.bonus = float(bonus)
        self.tol = float(tol)
        self.precise_bonus = float(precise_bonus)
        self.precise_tol = float(precise_tol)
        self.proximity = float(proximity)
        self.margin = float(margin)
        self.band_speed = float(band_speed)

    def reset(self) -> Any:
        return self.venv.reset()

    def step_wait(self) -> Any:
        obs, rew, done, infos = self.venv.step_wait()
        judged = obs
        if done.any():
            judged = obs.copy()
            for i in np.flatnonzero(done):
                term = infos[i].get("terminal_observation")
                if term is not None:
                    judged[i] = term
        active = np.fromiter((i.get("active", True) for i in infos), bool, len(infos))
        e_t, e_j, dist, mask = own_errors(judged)
        shaped = np.zeros(len(rew))
        band = _within(e_t, e_j, mask, self.tol)
        if self.bonus:
            shaped += self.bonus * band
        if self.band_speed:
            speed = np.linalg.norm(judged[:, _OWN["velocity"]], axis=1)
            shaped -= self.band_speed * speed * band
        if self.precise_bonus:
            shaped += self.precise_bonus * _within(e_t, e_j, mask, self.precise_tol)
        if self.fleet_bonus and self.fleets is not None:
            # A fleet is in when none of its live agents is out (the dead are not counted).
            out = np.bincount(self.fleets, weights=(active & ~band).astype(float))
            shaped += self.fleet_bonus * (out[self.fleets] == 0)
        if self.proximity:
            near = np.clip(1.0 - dist / self.margin, 0.0, None) * mask
            shaped -= self.proximity * near.sum(axis=1)
        rew = rew + shaped * active
        return obs, rew.astype(np.float32), done, infos


def check_shaping(p: argparse.ArgumentParser, args: argparse.Namespace) -> None:
    """Refuse shaping values that would make the reward non-finite or flip a term's sign."""
    for flag in (
        "band_bonus",
        "precise_bonus",
        "proximity_penalty",
        "band_speed_penalty",
        "fleet_band_bonus",
    ):
        v = getattr(args, flag)
        if not (np.isfinite(v) and v >= 0):
            p.error(f"--{flag.replace('_', '-')} must be a finite number >= 0; got {v}")
    for flag in ("precise_tol", "proximity_margin"):
        v = getattr(args, flag)
        if not (np.isfinite(v) and v > 0):
            p.error(f"--{flag.replace('_', '-')} must be a finite distance > 0 m; got {v}")


def reward_weight(n_agents: int, slots: int, per_term: bool) -> float:
    """Weight of a part's cost in the reward: with `per_term`, 3 / (terms of Λ_i), the
    terms being the target and the min(n − 1, K) neighbours, so an agent's reward has the same
    scale at every n as at the paper's n = 3 (PPO normalises advantages over the whole
    mixture, and the sum over eight agents' neighbours would drown the three-agent signal)."""
    if not per_term:
        return 1.0
    return 3.0 / (1 + min(n_agents - 1, slots))


def part_config(
    args: argparse.Namespace,
) -> tuple[dict[str, Any], dict[str, Any], dict[str, Any], float]:
    """The mixture's training overrides (``--config`` and the reward's) as every part gets
    them: the other fields, the geometry (``--slots`` neighbour slots), the reward section
    and its scale before a part's weight."""
    config = train_config(args)
    geometry = {**config.pop("geometry", {}), "neighbour_slots": args.slots}
    reward = dict(config.pop("reward", {}))
    # The flat reward keywords (train_ppo's TRAIN_REWARD uses them) into the section.
    for key in ("action_penalty", "speed_penalty", "collision_penalty", "crash_penalty"):
        if key in config:
            reward[key] = config.pop(key)
    if "reward_scale" in config:
        reward["scale"] = config.pop("reward_scale")
    base_scale = float(reward.get("scale", uav_env.resolved_config()["reward"]["scale"]))
    return config, geometry, reward, base_scale


def check_general_args(
    p: argparse.ArgumentParser, args: argparse.Namespace, hp: dict[str, Any], out: Path
) -> None:
    """Everything :func:`main` builds resolves, before it builds anything: the fleet sizes,
    the slot count, every part's configuration, the warm-up's and the evaluation's."""
    if args.mix_scenarios:
        p.error("--mix-scenarios is not used here; the mixture's scenarios are --scenarios")
    if args.paper_reward:
        # --reward-config has a value by default here, which would win without a word.
        p.error(
            "--paper-reward is not used here; give --reward-config with no items for the "
            "env's own reward"
        )
    check_weights(p, args)
    for n in dict.fromkeys(args.n_list):
        check_resolves(p, "--n-list", "fixed_target", n)
    check_resolves(p, "--slots", "fixed_target", 3, geometry={"neighbour_slots": args.slots})
    # --n-agents, --env-threads, --num-fleets, --config (evaluation) and --out.
    check_training_args(p, args, hp, out, train_configs=False)
    flag = "--config" if args.reward_config is None else "--config/--reward-config"
    try:
        config, geometry, reward, scale = part_config(args)
    except (TypeError, ValueError) as e:  # e.g. a reward section that is not a dict
        p.error(f"{flag}: {e}")
    if not math.isfinite(scale):
        p.error(f"{flag}: the reward scale must be a finite number, got {scale}")
    for s in args.scenarios:
        for n in dict.fromkeys(args.n_list):
            weighted = scale * reward_weight(n, args.slots, args.per_term_reward)
            check_resolves(
                p, flag, s, n, geometry=geometry, reward={**reward, "scale": weighted}, **config
            )
    if args.warmup_timesteps > 0:
        warm = train_config(args)
        warm_geometry = {**warm.pop("geometry", {}), "neighbour_slots": args.slots}
        check_resolves(p, flag, args.scenario, args.n_agents, geometry=warm_geometry, **warm)


def build_general_env(
    args: argparse.Namespace, hp: dict[str, Any]
) -> tuple[VecNormalize, EnvTimer, MixedVecEnv, list[dict[str, Any]]]:
    """The mixture as one VecEnv → EnvTimer → VecMonitor → VecNormalize (rewards only: the
    formation features read raw SI units)."""
    parts = mixture(args)
    config, geometry, reward, base_scale = part_config(args)
    envs = []
    for p in parts:
        scale = base_scale * reward_weight(p["n_agents"], args.slots, args.per_term_reward)
        p["reward_scale"] = scale
        envs.append(
            vec_env(
                p["fleets"],
                p["scenario"],
                p["n_agents"],
                p["seed"],
                args.env_threads,
                geometry=geometry,
                reward={**reward, "scale": scale},
                **config,
            )
        )
    raw = MixedVecEnv(envs)
    timer = EnvTimer(raw)
    norm_obs = hp["extractor"] != "formation"
    shaping = (
        args.band_bonus
        or args.precise_bonus
        or args.proximity_penalty
        or args.band_speed_penalty
        or args.fleet_band_bonus
    )
    # The fleet of every slot: each part's slots are its fleets' agents, fleet-major.
    first = np.cumsum([0] + [p["fleets"] for p in parts])
    fleets = np.concatenate(
        [np.repeat(first[k] + np.arange(p["fleets"]), p["n_agents"]) for k, p in enumerate(parts)]
    )
    shaped: Any = (
        BandBonus(
            timer,
            args.band_bonus,
            precise_bonus=args.precise_bonus,
            precise_tol=args.precise_tol,
            proximity=args.proximity_penalty,
            margin=args.proximity_margin,
            band_speed=args.band_speed_penalty,
            fleet_bonus=args.fleet_band_bonus,
            fleets=fleets,
        )
        if shaping
        else timer
    )
    env = VecNormalize(VecMonitor(shaped), norm_obs=norm_obs, norm_reward=True, gamma=hp["gamma"])
    return env, timer, raw, parts


def warm_up(args: argparse.Namespace, hp: dict[str, Any], out: Path) -> dict[str, Any]:
    """Curriculum stage 1: PPO on ``--scenario`` with ``--n-agents`` alone (``num_fleets``
    fleets, the mixture's slot count K), for ``--warmup-timesteps`` agent samples."""
    config = train_config(args)
    geometry = {**config.pop("geometry", {}), "neighbour_slots": args.slots}
    raw = vec_env(
        hp["num_fleets"],
        args.scenario,
        args.n_agents,
        _part_seed(args.seed, 1_000_003),
        args.env_threads,
        geometry=geometry,
        **config,
    )
    env = VecNormalize(VecMonitor(raw), norm_obs=False, norm_reward=True, gamma=hp["gamma"])
    model = make_ppo(env, args.seed, hp, str(out / "tb"))
    t0 = time.perf_counter()
    model.learn(args.warmup_timesteps, tb_log_name="warmup", progress_bar=False)
    wall = time.perf_counter() - t0
    print(f"warm-up: {model.num_timesteps} samples in {wall:.0f} s", flush=True)
    return {"model": model, "env": env, "timesteps": model.num_timesteps, "wall_seconds": wall}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=DefaultsFormatter
    )
    add_common_args(p, timesteps=6_000_000)
    add_ppo_args(p)
    # What the shared options mean here (the mixture is --scenarios × --n-list).
    set_help(
        p,
        scenario="the scenario of the periodic evaluation against PSO and of the "
        "--warmup-timesteps stage (the mixture's: --scenarios)",
        n_agents="the fleet size of the periodic evaluation against PSO and of the warm-up "
        "(the mixture's: --n-list)",
        mix_scenarios="not used here (refused): the mixture's scenarios are --scenarios",
        num_fleets="fleets of the --warmup-timesteps stage (the mixture's come from "
        "--slots-per-part)",
        out="directory of the models, checkpoints, tb/, run.json and parts.json (default: "
        "runs/general_sSEED)",
        reward_config="overrides for the training env only (its reward, every part's); "
        "evaluation and the PSO reference use the scenario's own config",
        paper_reward="refused here, where --reward-config has a value by default (give "
        "--reward-config with no items for the env's own reward)",
    )
    p.add_argument(
        "--scenarios",
        nargs="+",
        choices=uav_env.SCENARIOS,
        default=list(uav_env.SCENARIOS),
        help="scenarios of the mixture",
    )
    p.add_argument(
        "--n-list",
        type=positive_int,
        nargs="+",
        default=list(N_AGENTS),
        help="fleet sizes of the mixture",
    )
    p.add_argument(
        "--slots",
        type=non_negative_int,
        default=6,
        help="neighbour slots K of every part (geometry.neighbour_slots)",
    )
    p.add_argument(
        "--slots-per-part",
        type=positive_int,
        default=12,
        help="agents per (scenario, n) part before the weights: round(this × weight / n) "
        "fleets, at least one",
    )
    p.add_argument(
        "--n-weight",
        nargs="*",
        default=["3=2"],
        metavar="N=W",
        help="relative weight of fleet size N in the mixture (default 3=2)",
    )
    p.add_argument(
        "--scenario-weight",
        nargs="*",
        default=[],
        metavar="SCENARIO=W",
        help="relative weight of a scenario in the mixture (default 1 each)",
    )
    p.add_argument(
        "--per-term-reward",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="scale each part's cost by 3 / (1 + min(n − 1, K)): the same reward scale at "
        "every n (default: on)",
    )
    p.add_argument(
        "--band-bonus",
        type=float,
        default=0.05,
        help="reward per step for an agent whose errors are all within 0.1 m (0: off)",
    )
    p.add_argument(
        "--precise-bonus",
        type=float,
        default=0.0,
        help="further reward per step for an agent whose errors are all within --precise-tol "
        "(0: off)",
    )
    p.add_argument(
        "--precise-tol", type=float, default=0.02, help="tolerance of --precise-bonus, m"
    )
    p.add_argument(
        "--proximity-penalty",
        type=float,
        default=0.0,
        help="penalty per step, times Σ max(0, 1 − d_j / --proximity-margin) over the live, "
        "valid neighbour slots (0: off)",
    )
    p.add_argument(
        "--proximity-margin",
        type=float,
        default=0.8,
        help="neighbour distance below which --proximity-penalty acts, m",
    )
    p.add_argument(
        "--band-speed-penalty",
        type=float,
        default=0.0,
        help="penalty per step and m/s of speed, for an agent whose errors are all within "
        "0.1 m (0: off)",
    )
    p.add_argument(
        "--fleet-band-bonus",
        type=float,
        default=0.0,
        help="reward per step for every live agent of a fleet whose live agents are all within "
        "0.1 m (the fleet-level convergence t_c counts; 0: off)",
    )
    p.add_argument(
        "--warmup-timesteps",
        type=non_negative_int,
        default=0,
        help="curriculum: first train on --scenario with --n-agents alone (--num-fleets "
        "fleets) for this many agent samples (0: no warm-up)",
    )
    p.add_argument(
        "--calibrate",
        default=GENERAL_CALIBRATE,
        metavar="VECTOR",
        help="after training, choose the deployment gain of this basis vector on held-out "
        "runs of the switching target against PSO (uav_env.eval.evaluate.calibrate_gain) "
        "and save the policy with it ('none': keep --deploy-gain as given)",
    )
    p.add_argument(
        "--calibrate-seed",
        type=non_negative_int,
        default=CALIBRATION_SEED,
        help="the calibration's seed (default 10: not one the docs report)",
    )
    p.add_argument(
        "--calibrate-runs",
        type=positive_int,
        default=CALIBRATION_RUNS,
        help="runs of the switching target it flies per factor (PSO the same starts), judged "
        "in blocks of --calibrate-block",
    )
    p.add_argument(
        "--calibrate-block",
        type=positive_int,
        default=CALIBRATION_BLOCK,
        help="runs per block (each like one seed of uav-env paper): the factor chosen has the "
        "most blocks with mean t_c below PSO's and oscillation no worse",
    )
    p.add_argument(
        "--calibrate-factors",
        type=finite_non_negative_float,
        nargs="+",
        default=list(CALIBRATION_FACTORS),
        help="the factors of the vector's learned coefficient it tries",
    )
    # The general recipe (docs/TRAINING.md, "One policy for every scenario and any fleet size"):
    # the learning rate decays to 0, and the training reward is φ = |e| without the effort term
    # (it slowed the approach at every n; t_c is one of the bars).
    # The actor's mean action is a learned combination of the cost's error vectors
    # (uav_env.learn.features.ErrorBasisPolicy): exactly still in the formation, which took
    # the member failure from 12/20 to 20/20 and every final error to under a millimetre.
    p.set_defaults(
        lr_schedule="linear",
        reward_config=list(GENERAL_REWARD),
        head="basis",
        recipe_basis=list(GENERAL_BASIS),
        recipe_basis_init=list(GENERAL_BASIS_INIT),
        recipe_guard=GENERAL_GUARD,
        recipe_order_guard=GENERAL_ORDER_GUARD,
        recipe_deploy_fleet_radial=GENERAL_FLEET_RADIAL,
        recipe_deploy_gain=dict(GENERAL_DEPLOY_GAINS),
    )
    args = p.parse_args(argv)
    check_shaping(p, args)
    torch.set_num_threads(args.torch_threads)
    hp = hyperparameters(args, p)
    check_calibration(p, args, hp)
    out = args.out or Path("runs") / f"general_s{args.seed}"
    check_general_args(p, args, hp, out)
    out.mkdir(parents=True, exist_ok=True)
    env, timer, raw, parts = build_general_env(args, hp)
    (out / "parts.json").write_text(json.dumps(parts, indent=1) + "\n")
    print(
        f"{len(parts)} parts, {raw.num_envs} agent slots "
        f"({hp['n_steps'] * raw.num_envs} samples per update)",
        flush=True,
    )
    if torch.__version__.split("+")[0] != SHIPPED_TORCH:
        # The weights depend on torch's kernels: the recorded command re-trains the shipped
        # file bit for bit on torch 2.15.0 and gives other (run-to-run identical) weights on
        # 2.16.0 (docs/TRAINING.md, "Re-running the recipe").
        print(
            f"note: torch {torch.__version__}; the shipped policy was trained on torch "
            f"{SHIPPED_TORCH}, so its weights come out bit for bit only on that install "
            '(pip install -e ".[sb3]" -c examples/constraints-train.txt)',
            flush=True,
        )
    model = make_ppo(env, args.seed, hp, str(out / "tb"))
    warm = None
    if args.warmup_timesteps > 0:
        warm = warm_up(args, hp, out)
        # The mixture's slot count differs from the warm-up's: load the warm-up's weights
        # into a model on the mixture (same spaces); its reward statistics carry over too.
        model.policy.load_state_dict(warm["model"].policy.state_dict())
        env.ret_rms = warm["env"].ret_rms.copy()
        warm["env"].close()
    extra = {
        "hyperparameters": hp,
        "mixture": {
            "scenarios": list(args.scenarios),
            "n_agents": list(args.n_list),
            "slots": args.slots,
            "slots_per_part": args.slots_per_part,
            "n_weight": parse_weights(args.n_weight),
            "scenario_weight": parse_weights(args.scenario_weight, str),
            "agent_slots": raw.num_envs,
            "per_term_reward": args.per_term_reward,
            "band_bonus": args.band_bonus,
            "precise_bonus": args.precise_bonus,
            "precise_tol": args.precise_tol,
            "proximity_penalty": args.proximity_penalty,
            "proximity_margin": args.proximity_margin,
            "band_speed_penalty": args.band_speed_penalty,
            "fleet_band_bonus": args.fleet_band_bonus,
        },
        "config": parse_config(args.config),
        "warmup": None
        if warm is None
        else {
            "scenario": args.scenario,
            "n_agents": args.n_agents,
            "timesteps": warm["timesteps"],
            "wall_seconds": warm["wall_seconds"],
        },
    }
    report = train(model, env, timer, args, out, "ppo", extra)
    if args.calibrate != "none":
        calibrate(model, args, out, report)
    return 0


def check_calibration(
    p: argparse.ArgumentParser, args: argparse.Namespace, hp: dict[str, Any]
) -> None:
    """Refuse a calibration that would fail after training, before it starts (a usage
    error)."""
    if args.calibrate == "none":
        return
    if args.calibrate not in hp.get("basis", []):
        p.error(
            f"--calibrate {args.calibrate!r} is not a --basis vector of the policy "
            f"({' '.join(hp.get('basis', [])) or 'none: --head free'}); use --calibrate none"
        )
    if args.calibrate_seed < 0:
        p.error(f"--calibrate-seed must be ≥ 0, got {args.calibrate_seed}")
    if not all(np.isfinite(f) and f >= 0.0 for f in args.calibrate_factors):
        p.error(f"--calibrate-factors must be finite and ≥ 0, got {args.calibrate_factors}")
    runs, block = args.calibrate_runs, args.calibrate_block
    if block < 1 or runs < block or runs % block:
        p.error(
            "--calibrate-runs must be a positive multiple of --calibrate-block, got "
            f"{runs}, {block}"
        )


def calibrate(model: Any, args: argparse.Namespace, out: Path, report: dict[str, Any]) -> None:
    """Choose the deployment gain of ``--calibrate`` on held-out runs and save the final
    policy with it; the choice and every factor's figures go into ``run.json``. Checkpoints
    and ``best_model.zip`` keep the gains they were saved with."""
    policy = load_policy(out / "final_model.zip", out / "vecnormalize.pkl", "PPO", "ppo")
    cal = calibrate_gain(
        policy,
        args.calibrate,
        args.calibrate_factors,
        seed=args.calibrate_seed,
        runs=args.calibrate_runs,
        block=args.calibrate_block,
    )
    gains = {**model.policy.gains, cal.vector: cal.factor}
    model.policy.set_gains(gains)
    model.policy_kwargs["gains"] = dict(gains)
    model.save(out / "final_model.zip")
    report["hyperparameters"]["deploy_gains"] = dict(gains)
    report["calibration"] = {
        "vector": cal.vector,
        "factor": cal.factor,
        "scenario": "switching_target",
        "seed": args.calibrate_seed,
        "runs": args.calibrate_runs,
        "block": args.calibrate_block,
        "rows": cal.rows,
        "wall_seconds": round(cal.wall_time, 1),
    }
    (out / "run.json").write_text(json.dumps(report, indent=1) + "\n")
    print(
        f"calibrated {cal.vector} ×{cal.factor:g} on {args.calibrate_runs} runs of seed "
        f"{args.calibrate_seed} in "
        f"{cal.wall_time:.0f} s; saved to {out / 'final_model.zip'}"
    )


if __name__ == "__main__":
    sys.exit(main())
