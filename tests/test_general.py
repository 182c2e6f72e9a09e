"""One policy for every fleet size: the slot adapter, the shipped policies, the grid evaluation
and the general training script."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("stable_baselines3")


# The training tests' helpers: quiet warnings and one torch thread, and importing a script.
from test_training import _quiet, _script  # noqa: F401

import uav_env
from uav_env.errors import ConfigError, ShapeError
from uav_env.eval.evaluate import evaluate_grid, final_errors
from uav_env.eval.experiments import simulate
from uav_env.learn.features import OWN_DIM, SLOT_DIM
from uav_env.learn.policies import (
    DEFAULT_SHIPPED,
    SHIPPED_POLICIES,
    SB3Policy,
    load_policy,
    load_shipped_policy,
    shipped_policy_info,
    shipped_policy_path,
)


@pytest.mark.parametrize("which", list(SHIPPED_POLICIES))
def test_padding_slots_is_the_same_as_an_env_with_more_slots(which: str) -> None:
    pol = load_shipped_policy(which)
    assert pol.slot_invariant
    # A fleet of 4 with the default 3 slots, and the same fleet observed through 6 slots:
    # the extra slots are invalid (all zero), so padding must give the same actions.
    few = uav_env.FleetBatch(3, n_agents=4, seed=5, num_threads=1)
    many = uav_env.FleetBatch(3, n_agents=4, seed=5, num_threads=1, geometry={"neighbour_slots": 6})
    assert few.neighbour_slots == 3 and many.neighbour_slots == 6
    np.testing.assert_array_equal(few.obs, many.obs[..., : few.obs_dim])
    assert not many.obs[..., few.obs_dim :].any()
    np.testing.assert_array_equal(pol(few.obs), pol(many.obs))
    wide = pol.adapt(many.obs)
    assert wide.shape[-1] == pol.observation_dim


def test_cutting_slots_keeps_the_nearest() -> None:
    pol = load_shipped_policy("fixed_target_n3")  # trained with K = 2
    b = uav_env.FleetBatch(2, n_agents=6, seed=1, num_threads=1)
    k = (pol.observation_dim - OWN_DIM) // SLOT_DIM
    assert b.neighbour_slots > k
    cut = pol.adapt(b.obs)
    np.testing.assert_array_equal(cut, b.obs[..., : pol.observation_dim])
    assert np.isfinite(pol(b.obs)).all()


def test_a_fixed_width_policy_refuses_other_widths() -> None:
    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import VecNormalize

    env = VecNormalize(uav_env.vec_env(2, n_agents=3, seed=0, num_threads=1))
    model = PPO("MlpPolicy", env, n_steps=8, batch_size=16, seed=0, device="cpu")
    pol = SB3Policy.from_vec_normalize(model, env)
    assert not pol.slot_invariant
    obs = uav_env.FleetBatch(1, n_agents=5, seed=0, num_threads=1).obs
    with pytest.raises(ShapeError, match=r"neighbour_slots': 2"):
        pol(obs)
    with pytest.raises(ShapeError, match=r"expected \(\.\.\., 38\)"):
        pol(np.zeros((4, 37), np.float32))


def test_not_an_observation_width() -> None:
    pol = load_shipped_policy()
    with pytest.raises(ShapeError, match="not a uav_env per-agent observation"):
        pol(np.zeros((2, OWN_DIM + 4), np.float32))


def test_shipped_policies_by_name() -> None:
    assert set(SHIPPED_POLICIES) == {"general", "fixed_target_n3"}
    assert DEFAULT_SHIPPED == "general"
    for which in SHIPPED_POLICIES:
        assert shipped_policy_path(which).is_file()
        assert shipped_policy_path(which).stat().st_size < 1_000_000
        info = shipped_policy_info(which)
        assert {"command", "seed", "wall_seconds"} <= set(info)
    assert shipped_policy_path() == shipped_policy_path(DEFAULT_SHIPPED)
    # "ppo", the label older code passed positionally, still means the default policy.
    assert load_shipped_policy("ppo").observation_dim == load_shipped_policy().observation_dim
    assert load_shipped_policy(name="mine").name == "mine"
    with pytest.raises(ConfigError, match="no shipped policy 'nope'"):
        load_shipped_policy("nope")


@pytest.mark.parametrize("n", [2, 6, 10])
def test_general_policy_flies_default_envs_of_any_size(n: int) -> None:
    pol = load_shipped_policy()
    b = uav_env.FleetBatch(4, n_agents=n, seed=3, num_threads=1)
    a = pol(b.obs)
    assert a.shape == (4, n, 2) and np.isfinite(a).all() and np.abs(a).max() <= 1
    env = uav_env.parallel_env(n_agents=n, seed=3)
    obs, _ = env.reset(seed=3)
    act = pol(np.stack([obs[k] for k in env.agents]))
    assert act.shape == (n, 2)


def test_general_policy_forms_the_ring_at_sizes_it_never_saw() -> None:
    pol = load_shipped_policy()
    # n = 10 is above the n = 2 … 8 of training; 6 runs, loose bounds (the grid evaluation
    # in docs/TRAINING.md is the real measure).
    tr = simulate(pol, "fixed_target", runs=6, seed=0, n_agents=10, name="ppo")
    err = final_errors(tr)
    assert err["collisions"] == 0
    assert err["d_t_err"] < 0.1
    assert np.nanmax(tr.e_f[-1]) < 0.2


def test_general_policy_holds_the_survivors_of_a_member_failure_on_the_ring() -> None:
    from uav_env.eval.experiments import run_metrics

    # The error-basis head is still only on the formation: the two survivors reach it and stay
    # (the free head before it let them drift 0.1–0.2 m off in 8 of these 20 starts).
    tr = simulate(load_shipped_policy(), "member_failure", runs=10, seed=0, name="ppo")
    m = run_metrics(tr)
    assert m.converged.all()
    err = final_errors(tr)
    assert err["collisions"] == 0
    assert err["d_t_err"] < 0.005 and err["d_i_err"] < 0.005
    assert tr.alive[-1].sum(-1).tolist() == [2] * 10


def test_grid_evaluation_writes_a_table_and_a_figure(tmp_path: Path) -> None:
    pol = load_shipped_policy()
    ev = evaluate_grid(
        {"pso": "pso", "ppo": pol},
        ["fixed_target"],
        (3, 4),
        runs=2,
        seed=0,
        out=tmp_path,
        num_threads=1,
    )
    assert set(ev.rows) == {("fixed_target", 3), ("fixed_target", 4)}
    assert [r["planner"] for r in ev.rows[("fixed_target", 4)]] == ["pso", "ppo"]
    assert ev.traces[("fixed_target", 4)][1].position.shape[2] == 4
    text = (tmp_path / "grid.md").read_text()
    assert text.count("| 4 | ppo |") == 1 and "| 3 | pso |" in text
    assert (tmp_path / "grid.png").stat().st_size > 10_000


def test_eval_cli_grid(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from uav_env.eval.cli import main

    args = ["--scenarios", "member_failure", "--runs", "2", "--no-figures", "--quiet"]
    assert main(["eval", "--experts", "pso", "--grid", "4", "--out", str(tmp_path), *args]) == 0
    assert "| 4 | pso |" in (tmp_path / "grid.md").read_text()


def _offline(out: Path) -> list[str]:
    """train_general.py flags of a test run: no periodic evaluation, checkpoints or progress
    bar, outputs in `out`."""
    return [
        *("--eval-freq", "0", "--checkpoint-freq", "0", "--no-progress", "--out", str(out)),
        *("--calibrate", "none"),
    ]


def test_train_general_mixes_scenarios_and_sizes(tmp_path: Path) -> None:
    mod = _script("train_general")
    out = tmp_path / "gen"
    args = [
        "--scenarios",
        "fixed_target",
        "member_failure",
        "--n-list",
        "2",
        "5",
        "--slots-per-part",
        "10",
        "--n-steps",
        "16",
        "--batch-size",
        "256",
        "--n-epochs",
        "1",
        "--timesteps",
        "1000",
        *_offline(out),
        *("--calibrate", "velocity", "--calibrate-seed", "12", "--calibrate-factors", "1", "2"),
        *("--calibrate-runs", "4", "--calibrate-block", "2"),
    ]
    assert mod.main(args) == 0
    parts = json.loads((out / "parts.json").read_text())
    # 10 slots per part, n = 3 weighted double (not in this list): fleets 5 (n = 2), 2 (n = 5).
    assert [(p["scenario"], p["n_agents"], p["fleets"]) for p in parts] == [
        ("fixed_target", 2, 5),
        ("fixed_target", 5, 2),
        ("member_failure", 2, 5),
        ("member_failure", 5, 2),
    ]
    assert len({p["seed"] for p in parts}) == 4
    run = json.loads((out / "run.json").read_text())
    assert run["mixture"]["agent_slots"] == 2 * (10 + 10)
    assert run["timesteps"] >= 1000
    pol = load_policy(out / "final_model.zip")
    assert pol.slot_invariant
    assert pol(uav_env.FleetBatch(1, n_agents=9, num_threads=1).obs).shape == (1, 9, 2)
    # The recipe trains without the order guard and saves the policy with it on.
    assert run["hyperparameters"]["order_guard"] is True
    assert pol.policy.order_guard and pol.policy.guard == 1.0
    # ... and with the recipe's radial gain and the velocity damping its calibration chose,
    # with that gain on, on the held-out seed.
    cal = run["calibration"]
    assert cal["vector"] == "velocity" and (cal["seed"], cal["runs"], cal["block"]) == (12, 4, 2)
    assert [r["factor"] for r in cal["rows"]] == [1.0, 2.0] and cal["factor"] in (1.0, 2.0)
    gains = {**mod.GENERAL_DEPLOY_GAINS, "velocity": cal["factor"]}
    assert mod.GENERAL_DEPLOY_GAINS == {"target_error": 1.25}
    assert run["hyperparameters"]["deploy_gains"] == gains
    assert pol.policy.gains == gains
    # ... and with the recipe's fleet radial, which training never sees either.
    assert run["hyperparameters"]["deploy_fleet_radial"] == list(mod.GENERAL_FLEET_RADIAL)
    assert pol.policy.fleet_radial == mod.GENERAL_FLEET_RADIAL


def test_shipped_policy_keeps_the_ring_order_of_a_hexagon() -> None:
    from uav_env.eval.experiments import run_metrics

    # Seed 1, run 18 of the n = 6 fixed target: without the order guard two ring neighbours
    # pass each other on the way in and the hexagon settles with them swapped.
    pol = load_shipped_policy()
    assert pol.policy.order_guard
    guarded = run_metrics(simulate(pol, "fixed_target", 20, 1, 6))
    pol.policy.order_guard = False
    plain = simulate(pol, "fixed_target", 20, 1, 6)
    assert plain.e_f[-1, 18] > 0.4
    assert guarded.converged.all() and guarded.collisions.sum() == 0


def test_shipped_policy_repairs_a_hexagon_settled_out_of_order() -> None:
    from uav_env.eval.experiments import run_metrics
    from uav_env.learn import features

    # Seed 3, run 4 of the n = 6 fixed target: two drones start at the same angle seen from
    # the target and settle swapped round the ring (E_F 0.54 m), a minimum of the cost that
    # the order guard alone and the 1 m guard keep them in. The order repair takes them out.
    pol = load_shipped_policy()
    tr = simulate(pol, "fixed_target", 20, 3, 6)
    m = run_metrics(tr)
    assert m.converged.all() and m.collisions.sum() == 0
    assert tr.e_f[-1, 4] < 0.1
    # The same weights and order guard without the repair stay caught.
    repair = features.order_repair
    try:
        features.order_repair = lambda obs, mean, errors=None: mean
        caught = simulate(pol, "fixed_target", 20, 3, 6)
    finally:
        features.order_repair = repair
    assert caught.e_f[-1, 4] > 0.4


def test_shipped_policy_is_deployed_with_the_damping_that_beats_pso_on_the_switching_target() -> (
    None
):
    from uav_env.eval.experiments import run_metrics

    # Seed 14 (not the calibration's seed 10): with the learned damping the policy is faster
    # than PSO but settles less smoothly; with the deployed ×1.7 it is better on both.
    pol = load_shipped_policy()
    assert pol.policy.gains == {"target_error": 1.25, "velocity": 1.7}
    pso = run_metrics(simulate("pso", "switching_target", 20, 14))
    deployed = run_metrics(simulate(pol, "switching_target", 20, 14))
    pol.policy.set_gains({"target_error": 1.25})
    learned = run_metrics(simulate(pol, "switching_target", 20, 14))
    for m in (pso, deployed, learned):
        assert m.converged.all() and m.collisions.sum() == 0
    assert deployed.t_c.mean() < pso.t_c.mean()
    assert deployed.oscillation.mean() < pso.oscillation.mean()
    assert learned.t_c.mean() < deployed.t_c.mean()
    assert learned.oscillation.mean() > pso.oscillation.mean() + 1e-3


def test_shipped_policy_settles_the_fixed_target_smoother_than_pso_with_its_radial_gain() -> None:
    from uav_env.eval.experiments import run_metrics

    # Seeds 9 and 15, where the fixed target's oscillation after t_c was above PSO's without
    # the radial gain: ×1.25 brings each drone onto the ring before the triangle closes, so
    # fewer runs start their settled part at the band's edge.
    pol = load_shipped_policy()
    assert pol.policy.gains == {"target_error": 1.25, "velocity": 1.7}
    for seed in (9, 15):
        pso = run_metrics(simulate("pso", "fixed_target", 20, seed))
        pol.policy.set_gains({"target_error": 1.25, "velocity": 1.7})
        stiff = run_metrics(simulate(pol, "fixed_target", 20, seed))
        pol.policy.set_gains({"velocity": 1.7})
        learned = run_metrics(simulate(pol, "fixed_target", 20, seed))
        for m in (pso, stiff, learned):
            assert m.converged.all() and m.collisions.sum() == 0
        assert stiff.oscillation.mean() < pso.oscillation.mean() < learned.oscillation.mean()
        # What it costs: t_c within 2 % of PSO's.
        assert stiff.t_c.mean() < 1.02 * pso.t_c.mean()


def test_shipped_policy_flies_a_jumped_triangle_over_as_one() -> None:
    from uav_env.eval.experiments import run_metrics

    # Seed 31 (no table or choice used it): on each 3 m jump of the switching target the
    # learned radial error sends every drone to its nearest point of the new ring and the
    # triangle closes up on the way; with the fleet radial the three fly over together.
    pol = load_shipped_policy()
    assert pol.policy.fleet_radial == (1.0, 0.2, 0.6, 0.3)
    pso = run_metrics(simulate("pso", "switching_target", 20, 31))
    fleet = simulate(pol, "switching_target", 20, 31)
    pol.policy.set_fleet_radial(None)
    own = simulate(pol, "switching_target", 20, 31)
    shrink = {}
    for name, tr in (("fleet", fleet), ("own", own)):
        m = run_metrics(tr)
        assert m.converged.all() and m.collisions.sum() == 0
        shrink[name] = float((tr.d_i - tr.desired_d_i)[tr.time > 1.0].min(axis=0).mean())
    assert shrink["own"] < -0.7 < -0.6 < shrink["fleet"]
    m = run_metrics(fleet)
    assert m.t_c.mean() < pso.t_c.mean() - 0.15 < run_metrics(own).t_c.mean()
    assert m.oscillation.mean() <= pso.oscillation.mean()


def test_calibration_finds_the_shipped_damping_and_leaves_the_policy_as_it_was() -> None:
    from uav_env.eval.evaluate import calibrate_gain

    pol = load_shipped_policy()
    # Seed 14 (not the calibration's seed 10): 20 runs, one block; the radial gain is kept.
    cal = calibrate_gain(pol, "velocity", (1.0, 1.7), seed=14, runs=20)
    assert cal.factor == 1.7
    assert [r["blocks_both_better"] for r in cal.rows] == [0, 1]
    assert cal.rows[0]["delta_osc"][0] > 0.0 > cal.rows[1]["delta_osc"][0]
    assert pol.policy.gains == {"target_error": 1.25, "velocity": 1.7}
    with pytest.raises(ConfigError, match="not a vector"):
        calibrate_gain(pol, "thrust")
    with pytest.raises(ConfigError, match="finite numbers"):
        calibrate_gain(pol, "velocity", (float("nan"),))
    with pytest.raises(ConfigError, match="multiple of block"):
        calibrate_gain(pol, "velocity", runs=30, block=20)
    with pytest.raises(ConfigError, match="needs a policy whose network has gains"):
        calibrate_gain(load_shipped_policy("fixed_target_n3"))


def test_shipped_policy_keeps_off_near_neighbours_after_the_clip() -> None:
    from stable_baselines3.common.policies import ActorCriticPolicy

    # Seed 1, run 11 of the n = 6 member failure: two survivors 0.85 m apart fly at each
    # other when only the unclipped mean is guarded, and come within 0.31 m. That start was
    # found before the fleet radial, which flies it otherwise: without it, as then.
    pol = load_shipped_policy()
    pol.policy.set_fleet_radial(None)
    closest = {}
    for deployed in (True, False):
        if not deployed:
            pol.policy._predict = lambda o, deterministic=False: ActorCriticPolicy._predict(
                pol.policy, o, deterministic
            )
        b = uav_env.FleetBatch(20, "member_failure", 6, 1, autoreset="disabled")
        near, collisions = np.inf, 0.0
        for _ in range(60):
            b.step(pol(b.obs))
            collisions += float(b.metrics[11, 3])
            p, live = b.position[11], b.alive[11]
            d = np.linalg.norm(p[:, None] - p[None], axis=-1)
            d[~(live[:, None] & live[None])] = np.inf
            np.fill_diagonal(d, np.inf)
            near = min(near, float(d.min()))
        closest[deployed] = (near, collisions)
    assert closest[False][0] < 0.35 and closest[False][1] > 0  # the failure is there to fix
    assert closest[True][0] > 0.6 and closest[True][1] == 0.0


def test_paper_flies_the_shipped_policy_at_any_n(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from uav_env.eval.cli import main

    args = ["--scenarios", "fixed_target", "--runs", "2", "--no-figures", "--quiet"]
    out = str(tmp_path / "p")
    assert main(["paper", "--n-agents", "5", "--planners", "pso", "ppo", "--out", out, *args]) == 0
    text = (tmp_path / "p" / "report.md").read_text()
    assert "5 agents" in text and "| ppo |" in text
    capsys.readouterr()
    # An unknown policy asked for by name is an error (naming the valid ones), not a skip.
    assert main(["paper", "--planners", "pso", "ppo", "--policy", "nope", "--out", out, *args]) == 2
    err = capsys.readouterr().err
    assert "--policy: no shipped policy 'nope'" in err and "'general'" in err
    assert "| ppo |" in (tmp_path / "p" / "report.md").read_text()  # the first run's, untouched


def _train_tiny(out: Path, seed: int) -> dict[str, np.ndarray]:
    """Two PPO updates of the general recipe on a small mixture, every shaping term on."""
    mod = _script("train_general")
    args = [
        "--seed",
        str(seed),
        "--scenarios",
        "fixed_target",
        "member_failure",
        "--n-list",
        "2",
        "4",
        "--slots-per-part",
        "8",
        "--n-steps",
        "16",
        "--batch-size",
        "128",
        "--n-epochs",
        "2",
        "--timesteps",
        "600",
        "--precise-bonus",
        "0.05",
        "--proximity-penalty",
        "0.5",
        "--fleet-band-bonus",
        "0.1",
        "--band-speed-penalty",
        "0.1",
        *_offline(out),
    ]
    assert mod.main(args) == 0
    pol = load_policy(out / "final_model.zip")
    return {k: v.detach().clone().numpy() for k, v in pol.policy.state_dict().items()}


def test_train_general_is_repeatable_bit_for_bit(tmp_path: Path) -> None:
    # The shipped policy's metadata records its command: the same command must give the same
    # weights (seeded env streams, seeded torch, one torch thread).
    a = _train_tiny(tmp_path / "a", seed=3)
    b = _train_tiny(tmp_path / "b", seed=3)
    c = _train_tiny(tmp_path / "c", seed=4)
    assert a.keys() == b.keys()
    assert all(np.array_equal(a[k], b[k]) for k in a)
    assert any(not np.array_equal(a[k], c[k]) for k in a)


@pytest.mark.parametrize(
    ("flag", "value"),
    [("--proximity-margin", "0"), ("--precise-tol", "-0.1"), ("--band-bonus", "nan")],
)
def test_train_general_refuses_bad_shaping(
    flag: str, value: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    mod = _script("train_general")
    with pytest.raises(SystemExit):
        mod.main([flag, value, *_offline(tmp_path / "x")])
    assert flag in capsys.readouterr().err
    assert not (tmp_path / "x").exists()


def test_fleet_band_bonus_pays_every_live_agent_of_a_fleet_inside_the_band() -> None:
    mod = _script("train_general")
    from uav_env.envs.sb3 import MixedVecEnv, vec_env

    def mixture() -> MixedVecEnv:
        # Two parts (fleets of 3 and of 2), so fleet indices run across parts.
        return MixedVecEnv(
            [
                vec_env(3, "member_failure", 3, 7, 1, geometry={"neighbour_slots": 2}),
                vec_env(2, "fixed_target", 2, 8, 1, geometry={"neighbour_slots": 2}),
            ]
        )

    fleets = np.array([0, 0, 0, 1, 1, 1, 2, 2, 2, 3, 3, 4, 4])
    plain, shaped = mixture(), mixture()
    wrapped = mod.BandBonus(shaped, 0.0, fleet_bonus=0.5, fleets=fleets)
    plain.reset()
    wrapped.reset()
    batches = [p._batch for p in plain.parts]
    paid = 0
    for _ in range(120):  # PSO flies every fleet into the band, and one member fails at 3 s
        act = np.concatenate([b.expert_actions("pso").reshape(-1, 2) for b in batches])
        _, r0, _, infos = plain.step(act)
        obs, r1, _, _ = wrapped.step(act)
        active = np.array([i.get("active", True) for i in infos])
        band = mod.in_band(obs)
        inside = np.array([np.all(band[(fleets == f) & active]) for f in fleets])
        np.testing.assert_allclose(r1 - r0, 0.5 * (inside & active), atol=1e-5)
        paid += int((inside & active).sum())
    assert paid > 0
    with pytest.raises(ValueError, match="fleet index of every slot"):
        mod.BandBonus(mixture(), 0.0, fleet_bonus=0.5)


@pytest.mark.parametrize(
    ("flags", "message"),
    [
        (["--basis-init", "1", "2"], "one coefficient per --basis vector"),
        (["--head", "free", "--squash"], "need --head basis"),
        (["--basis-init", "nan", "1.25", "0", "0", "0", "0", "1", "1"], "--basis-init: 'nan'"),
        (["--basis", "pull", "--basis-init", "1", "2"], "one coefficient per --basis vector"),
        (["--guard", "-1"], "argument --guard: '-1': expected a finite number ≥ 0"),
        (["--guard", "nan"], "argument --guard: 'nan'"),
        (["--head", "free", "--guard", "1"], "need --head basis"),
        (["--head", "free", "--order-guard"], "need --head basis"),
        (["--head", "free", "--deploy-gain", "velocity=2"], "need --head basis"),
        (["--deploy-gain", "thrust=2"], "not --basis vectors"),
        (["--deploy-gain", "velocity=-1"], "VECTOR=FACTOR"),
        (["--deploy-gain", "velocity"], "VECTOR=FACTOR"),
        (["--deploy-gain", "velocity=fast"], "VECTOR=FACTOR"),
        (["--deploy-pull-boost", "0.5", "0.6", "0.3"], "gain must be a finite factor ≥ 1"),
        (["--deploy-pull-boost", "2", "0.6", "0"], "ramp must be a finite distance > 0"),
        (["--head", "free", "--deploy-pull-boost", "2", "0.6", "0.3"], "need --head basis"),
        (["--deploy-fleet-radial", "1", "0.2", "0.6", "-1"], "intact must be a finite"),
        (["--deploy-fleet-radial", "1", "0.6", "0.6", "0.3"], "must exceed its onset"),
        (["--head", "free", "--deploy-fleet-radial", "1", "0.2", "0.6", "0.3"], "need --head"),
        (["--calibrate", "thrust"], "not a --basis vector"),
        (["--head", "free", "--calibrate", "velocity"], "not a --basis vector"),
        (["--calibrate", "velocity", "--calibrate-seed", "-1"], "argument --calibrate-seed"),
        (["--calibrate", "velocity", "--calibrate-runs", "30"], "positive multiple"),
        (["--calibrate", "velocity", "--calibrate-factors", "-1"], "argument --calibrate-factors"),
        (["--calibrate", "velocity", "--calibrate-runs", "0"], "argument --calibrate-runs"),
    ],
)
def test_train_general_refuses_a_bad_basis(
    flags: list[str], message: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    mod = _script("train_general")
    # A usage error (exit 2, the message on stderr), before the out directory is made.
    with pytest.raises(SystemExit) as e:
        mod.main([*_offline(tmp_path / "x"), *flags])
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err
    assert not (tmp_path / "x").exists()
    with pytest.raises(SystemExit):
        mod.main(["--head", "wide", *_offline(tmp_path / "y")])
    assert "invalid choice: 'wide'" in capsys.readouterr().err


def test_oscillation_legs_splits_every_converged_leg(capsys: pytest.CaptureFixture[str]) -> None:
    mod = _script("oscillation_legs")
    runs = 3
    assert mod.main(["--scenario", "switching_target", "--runs", str(runs), "--seed", "1"]) == 0
    lines = [x for x in capsys.readouterr().out.splitlines() if x.startswith("| p")]
    assert [x.split(" | ")[1] for x in lines[1:]] == [
        "radius last",
        "formation last",
        "radius last",
        "formation last",
    ]
    # Each planner's two kinds share out all its converged legs (four per run here).
    for pair in (lines[1:3], lines[3:5]):
        counts = [x.split(" | ")[2] for x in pair]
        parts = [tuple(int(v) for v in c.split(" / ")) for c in counts]
        assert parts[0][1] == parts[1][1] == 4 * runs
        assert parts[0][0] + parts[1][0] == 4 * runs
    with pytest.raises(SystemExit):
        mod.main(["--runs", "0"])


def test_seed_bars_judge_each_bar_and_fly_a_seed(capsys: pytest.CaptureFixture[str]) -> None:
    mod = _script("seed_bars")
    S = mod.Summary
    keys = [(s, 3) for s in mod.SCENARIOS] + [("fixed_target", 6), ("fixed_target", 10)]
    pso = {k: S(20, 0.0, 6.0, 0.006) for k in keys}
    pso["member_failure", 3] = S(5, 0.0, 5.0, 0.003)
    # Every bar met: faster on three scenarios, 1.09× and no better on two; oscillation
    # worse only with the failure.
    good = {k: S(20, 0.0, 5.5, 0.005) for k in keys}
    good["fixed_target", 3] = S(20, 0.0, 6.5, 0.006)
    good["member_failure", 3] = S(20, 0.0, 5.45, 0.004)
    assert mod.bars(good, pso) == dict.fromkeys(mod.BARS, True)

    def only_misses(change: dict, bar: str) -> None:
        got = mod.bars({**good, **change}, pso)
        assert got == {b: b != bar for b in mod.BARS}, (change, got)

    only_misses({("disturbance", 3): S(18, 0.0, 5.5, 0.005)}, "conv")
    only_misses({("member_failure", 3): S(4, 0.0, 5.45, 0.004)}, "conv")
    only_misses({("moving_target", 3): S(20, 2.0, 5.5, 0.005)}, "conv")
    only_misses({("member_failure", 3): S(20, 0.0, 5.6, 0.004)}, "tc1.1")  # 1.12×
    only_misses({("switching_target", 3): S(20, 0.0, 6.0, 0.005)}, "tc3")  # a tie is no win
    only_misses({("disturbance", 3): S(20, 0.0, 5.5, 0.0061)}, "osc4")
    only_misses({("fixed_target", 10): S(19, 0.0, 5.5, 0.005)}, "n6/10")
    only_misses({("fixed_target", 6): S(20, 1.0, 5.5, 0.005)}, "n6/10")
    # A PSO that never converges loses the t_c comparisons to a policy that does.
    never = {**pso, ("fixed_target", 3): S(0, 0.0, math.nan, math.nan)}
    assert mod.bars(good, never)["tc3"] and mod.bars(good, never)["tc1.1"]

    assert mod.main(["--seeds", "0", "--runs", "2"]) == 0
    out = capsys.readouterr().out
    seed_line = next(x for x in out.splitlines() if x.startswith("seed 0: "))
    assert "t_c / PSO's: fixe " in seed_line and "memb " in seed_line
    assert "every bar on " in out and "/1 seeds; per bar: conv " in out
    for bad in (["--runs", "0"], ["--seeds", "3,3"], ["--survivor-gain", "pull=-2"]):
        with pytest.raises(SystemExit):
            mod.main(bad)


def test_gain_probe_flies_the_probed_policy_and_refuses_bad_flags(
    capsys: pytest.CaptureFixture[str],
) -> None:
    mod = _script("gain_probe")
    argv = ["--scenarios", "switching_target", "--seeds", "0", "--runs", "2"]
    assert mod.main([*argv, "--pull-boost", "2", "0.6", "0.3", "--legs"]) == 0
    out = capsys.readouterr().out
    assert "pull boost (2.0, 0.6, 0.3)" in out
    # The shipped fleet radial is kept unless the flag says otherwise.
    assert "fleet radial (1.0, 0.2, 0.6, 0.3)" in out
    rows = [x for x in out.splitlines() if x.startswith("| ppo |") or x.startswith("| pso |")]
    assert len(rows) == 2 and "2/2" in rows[1]
    # Every converged leg is counted, four per run for both planners.
    assert out.count("switching_target pso: 8 legs") == 1
    assert out.count("switching_target ppo: 8 legs") == 1
    # The split with equal factors is the velocity vector scaled, whichever split.
    import torch

    from uav_env.learn.features import _Errors

    # Seeded: on 3 draws in 200 the random "valid" entries sum to about −1, v̄ = v + Σ/(live + 1)
    # is in the hundreds and float32 rounding in A·v̄ + B·(v − v̄) exceeds assert_close's 1e-5.
    torch.manual_seed(0)
    rows_ = torch.randn(5, int(mod.features.OWN_DIM + 2 * mod.features.SLOT_DIM))
    x = _Errors(rows_)
    v = torch.randn(5, 3)
    for kind in ("radial", "common"):
        torch.testing.assert_close(mod.split_velocity(x, v, kind, 1.5, 1.5), 1.5 * v)
    # A survivor gain scales its vector only in the rows that see a failed member.
    slot = {k: (s.start, s.stop) for k, s in mod.features._SLOT.items()}
    own = int(mod.features.OWN_DIM)
    rows_[:, own + slot["valid"][0]] = 1.0  # slot 0 of every row holds a valid neighbour
    rows_[:, own + mod.features.SLOT_DIM + slot["valid"][0]] = 0.0  # and slot 1 none
    rows_[:, own + slot["alive"][0]] = torch.tensor([1.0, 0.0, 1.0, 0.0, 1.0])
    args = mod.argparse.Namespace(
        split=None, radial_near=None, survivor_gain=[("target_error", 3.0)]
    )
    names = list(mod.features.DEFAULT_BASIS)
    plain = mod.features.error_basis(rows_, names)
    with mod.probed(args):
        probed = mod.features.error_basis(rows_, names)
    i = names.index("target_error")
    factor = torch.tensor([1.0, 3.0, 1.0, 3.0, 1.0])[:, None]
    assert plain[:, i].abs().amin() > 0  # the check below could fail
    torch.testing.assert_close(probed[:, i], factor * plain[:, i])
    rest = [k for k in range(len(names)) if k != i]
    torch.testing.assert_close(probed[:, rest], plain[:, rest])
    for bad in (
        ["--split", "sideways", "1", "1"],
        ["--split", "radial", "x", "1"],
        ["--pull-boost", "0.5", "0.6", "0.3"],
        ["--fleet-radial", "2", "0.2", "0.6", "0.3"],
        ["--fleet-radial", "1", "0.6", "0.2", "0.3"],
        ["--survivor-gain", "sideways=2"],
        ["--survivor-gain", "pull=-1"],
        ["--survivor-gain", "pull=nan"],
        ["--runs", "0"],
    ):
        with pytest.raises(SystemExit):
            mod.main([*argv, *bad])


def test_policies_refuse_bad_names_observations_and_statistics() -> None:
    from uav_env.errors import InputTypeError, NonFiniteError
    from uav_env.learn.policies import OBS_LIMIT

    with pytest.raises(InputTypeError, match=r"must be a str, one of 'general', "):
        load_shipped_policy(["general"])  # type: ignore[arg-type]
    pol = load_shipped_policy()
    env = uav_env.parallel_env("fixed_target", 3, seed=0)
    obs, _ = env.reset(seed=0)
    o = np.stack(list(obs.values()))
    good = pol(o)
    for value, kind in [
        (np.nan, "NaN or inf"),
        (np.inf, "NaN or inf"),
        (1e20, "a value beyond"),  # once NaN actions: float32 features overflow
        (1e10, "a value beyond"),
    ]:
        x = np.stack([o, o])
        x[1, 2, 0] = value
        with pytest.raises(NonFiniteError, match=rf"{kind}.*row \(1, 2\).*column 0"):
            pol(x)
        with pytest.raises(NonFiniteError, match=kind):  # the SB3 model itself, too
            pol.model.predict(pol.adapt(x[1]), deterministic=True)
    # Every finite observation within the limit gives finite actions.
    rng = np.random.default_rng(0)
    x = np.repeat(o[None], 8, axis=0)
    x[:4] = OBS_LIMIT * np.sign(rng.standard_normal(x[:4].shape))
    x[4:] += rng.uniform(-OBS_LIMIT, OBS_LIMIT, x[4:].shape).astype(np.float32)
    assert np.isfinite(pol(x.astype(np.float32))).all()
    np.testing.assert_array_equal(pol(o), good)
    p = SB3Policy(pol.model)
    dim = p.observation_dim
    for mean, var, err, match in [
        (np.zeros(dim), -np.ones(dim), ConfigError, "variances >= 0"),
        (np.zeros(dim), np.full(dim, np.nan), NonFiniteError, "obs_var holds nan"),
        (np.full(dim, np.inf), None, NonFiniteError, "obs_mean holds inf"),
        (np.zeros(dim - 1), None, ShapeError, rf"expected \({dim},\)"),
        (["a"] * dim, None, InputTypeError, "must be numeric"),
    ]:
        with pytest.raises(err, match=match):
            p.set_normalization(mean, var)
    assert p.obs_mean is None  # the refused statistics were not taken
    with pytest.raises(ConfigError, match=r"clip_obs = -1\.0 must be"):
        SB3Policy(pol.model, clip_obs=-1.0)
