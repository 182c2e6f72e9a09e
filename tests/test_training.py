"""Training side: PPO/SAC/BC scripts train, save, reload and evaluate; policy loading."""

from __future__ import annotations

import json
import math
import sys
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import pytest

pytest.importorskip("stable_baselines3")

import torch
from _examples import load_example

from uav_env.eval.evaluate import evaluate, final_errors, summary_row
from uav_env.eval.experiments import simulate
from uav_env.learn.policies import (
    SB3Policy,
    load_policy,
    load_shipped_policy,
    shipped_policy_info,
    shipped_policy_path,
)


@pytest.fixture(autouse=True)
def _quiet() -> None:
    warnings.filterwarnings("ignore", message=".*infinity.*")
    torch.set_num_threads(1)


def _script(name: str):
    """Import examples/<name>.py (scripts import each other, e.g. train_ppo)."""
    return load_example(name)


SMALL = [
    "--num-fleets",
    "4",
    "--n-steps",
    "128",
    "--batch-size",
    "768",
    "--n-epochs",
    "2",
    "--eval-runs",
    "2",
    "--checkpoint-freq",
    "1536",
    "--no-progress",
]


@pytest.mark.parametrize(
    ("scenario", "extractor", "mix"),
    [("fixed_target", "formation", []), ("member_failure", "mlp", ["fixed_target"])],
)
def test_ppo_trains_saves_reloads_evaluates(
    tmp_path: Path, scenario: str, extractor: str, mix: list[str]
) -> None:
    train_ppo = _script("train_ppo")
    out = tmp_path / "ppo"
    train_ppo.main(
        [
            "--scenario",
            scenario,
            "--mix-scenarios",
            *mix,
            "--extractor",
            extractor,
            "--timesteps",
            "3072",
            "--eval-freq",
            "1536",
            "--seed",
            "1",
            "--out",
            str(out),
            *SMALL,
        ]
    )
    for f in ("final_model.zip", "vecnormalize.pkl", "best_model.zip", "run.json"):
        assert (out / f).is_file(), f
    assert list((out / "checkpoints").glob("*.zip"))
    assert list((out / "tb").iterdir())
    run = json.loads((out / "run.json").read_text())
    assert run["seed"] == 1 and run["timesteps"] >= 3072 and run["history"]
    assert run["mix_scenarios"] == mix
    assert 0.0 < run["env_time_fraction"] < 1.0
    assert run["reward_config"] == {"cost": {"phi": "abs"}, "action_penalty": 0.02}
    pol = load_policy(out / "final_model.zip")
    # The MLP reads normalised observations (statistics found in vecnormalize.pkl next to the
    # model); the formation features read raw SI units.
    assert (pol.obs_mean is not None) == (extractor == "mlp")
    if extractor == "formation":
        assert type(pol.model.policy.features_extractor).__name__ == "FormationFeatures"
    ev = evaluate({"pso": "pso", "ppo": pol}, [scenario], runs=2, seed=0)
    assert [tr.planner for tr in ev.traces[scenario]] == ["pso", "ppo"]
    assert "| ppo |" in ev.markdown
    assert np.isfinite(final_errors(ev.traces[scenario][1])["d_t_err"])


def test_same_seed_trains_the_same_policy(tmp_path: Path) -> None:
    """The shipped policy is reproducible from its recorded command: a seed fixes the run."""
    from stable_baselines3 import PPO

    train_ppo = _script("train_ppo")

    def trained(seed: int, out: str) -> torch.Tensor:
        args = ["--timesteps", "3072", "--eval-freq", "0", "--seed", str(seed), *SMALL]
        train_ppo.main([*args, "--out", str(tmp_path / out)])
        model = PPO.load(tmp_path / out / "final_model.zip", device="cpu")
        return torch.nn.utils.parameters_to_vector(model.policy.parameters())

    first = trained(4, "a")
    assert torch.equal(first, trained(4, "b"))
    assert not torch.equal(first, trained(5, "c"))


def test_formation_features_are_exact_and_slot_symmetric() -> None:
    from uav_env import FleetBatch
    from uav_env.learn.features import OWN_DIM, SLOT_DIM, FormationFeatures, slot_count

    b = FleetBatch(4, "fixed_target", n_agents=4, seed=3, num_threads=1)
    obs = b.reset(seed=3)
    for _ in range(5):
        obs, *_ = b.step(np.full((4, 4, 2), 0.3, np.float32))
    rows = torch.as_tensor(obs.reshape(-1, b.obs_dim))
    space = __import__("gymnasium").spaces.Box(-np.inf, np.inf, (b.obs_dim,), np.float32)
    ext = FormationFeatures(space)
    with torch.no_grad():
        f = ext(rows).numpy()
        # e_T·u_T and e_T against a direct computation from the observation.
        r = obs.reshape(-1, b.obs_dim)[:, 0:3].astype(np.float64)
        d = np.linalg.norm(r, axis=1)
        e = d - obs.reshape(-1, b.obs_dim)[:, 16]
        np.testing.assert_allclose(f[:, 3], e, atol=1e-5)
        np.testing.assert_allclose(f[:, 0:3], e[:, None] * r / d[:, None], atol=1e-5)
        # Any order of the neighbour slots gives the same features.
        k = slot_count(b.obs_dim)
        assert k == 3
        slots = rows[:, OWN_DIM:].reshape(-1, k, SLOT_DIM)
        perm = torch.cat([rows[:, :OWN_DIM], slots[:, [2, 0, 1]].reshape(len(rows), -1)], 1)
        np.testing.assert_allclose(ext(perm).numpy(), f, atol=1e-5)
        # A failed neighbour (alive = 0) contributes nothing, wherever it is.
        dead = slots.clone()
        dead[:, 2, 7] = 0.0
        moved = dead.clone()
        moved[:, 2, 0:6] += 1.5
        a = ext(torch.cat([rows[:, :OWN_DIM], dead.reshape(len(rows), -1)], 1))
        c = ext(torch.cat([rows[:, :OWN_DIM], moved.reshape(len(rows), -1)], 1))
        np.testing.assert_allclose(a.numpy(), c.numpy(), atol=1e-6)
    with pytest.raises(ValueError, match="not a uav_env per-agent observation"):
        slot_count(OWN_DIM + 5)


def test_bc_then_ppo(tmp_path: Path) -> None:
    bc = _script("bc_from_pso")
    out = tmp_path / "bc"
    bc.main(
        [
            "--timesteps",
            "1536",
            "--dagger-rounds",
            "1",
            "--round-steps",
            "20",
            "--bc-epochs",
            "2",
            "--critic-steps",
            "1536",
            "--eval-freq",
            "0",
            "--out",
            str(out),
            *SMALL,
        ]
    )
    run = json.loads((out / "run.json").read_text())
    assert [r["round"] for r in run["bc"]] == [0, 1]
    assert run["bc_round_kept"] in (0, 1)
    pol = load_policy(out / "bc_model.zip", out / "bc_vecnormalize.pkl")
    a = pol(np.zeros((2, 3, pol.observation_dim), np.float32))
    assert a.shape == (2, 3, 2) and np.all(np.abs(a) <= 1)
    assert (out / "final_model.zip").is_file()


def test_sac_trains_and_reloads(tmp_path: Path) -> None:
    sac = _script("train_sac")
    out = tmp_path / "sac"
    sac.main(
        [
            "--timesteps",
            "600",
            "--num-fleets",
            "2",
            "--learning-starts",
            "200",
            "--batch-size",
            "64",
            "--eval-freq",
            "0",
            "--checkpoint-freq",
            "0",
            "--no-progress",
            "--out",
            str(out),
        ]
    )
    pol = load_policy(out / "final_model.zip")
    assert type(pol.model).__name__ == "SAC"
    tr = simulate(pol, "fixed_target", runs=1, seed=0)
    assert tr.d_t.shape[1] == 1


def test_normalisation_matches_vecnormalize(tmp_path: Path) -> None:
    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import VecNormalize

    from uav_env.envs.sb3 import vec_env

    env = VecNormalize(vec_env(2, "fixed_target", 3, seed=0, num_threads=1))
    obs = env.reset()
    for _ in range(5):
        obs, *_ = env.step(np.zeros((6, 2), np.float32))
    model = PPO("MlpPolicy", env, n_steps=8, batch_size=16, seed=0, device="cpu")
    pol = SB3Policy.from_vec_normalize(model, env)
    raw = env.get_original_obs()
    np.testing.assert_allclose(pol.normalize(raw), obs, rtol=1e-5, atol=1e-5)
    want, _ = model.predict(obs, deterministic=True)
    np.testing.assert_allclose(pol(raw), want, atol=1e-6)
    act, state = pol.predict(raw)
    assert act.shape == (6, 2) and state is None


def test_shipped_policy_against_pso() -> None:
    assert shipped_policy_path().is_file()
    assert shipped_policy_path().stat().st_size < 1_000_000
    info = shipped_policy_info()
    assert {"command", "seed", "metrics"} <= set(info)
    pol = load_shipped_policy()
    rows = {}
    for name, p in (("pso", "pso"), ("ppo", pol)):
        tr = simulate(p, "fixed_target", runs=4, seed=0, name=name)
        rows[name] = final_errors(tr)
        assert summary_row(tr)["planner"] == name
    # Loose bounds (4 runs): the shipped policy reaches the ring without collisions.
    assert rows["ppo"]["d_t_err"] < 0.05 and rows["ppo"]["d_i_err"] < 0.1
    assert rows["ppo"]["collisions"] == 0


def test_clear_error_without_sb3(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "stable_baselines3", None)
    with pytest.raises(ImportError, match=r"pip install"):
        load_policy(shipped_policy_path())


def test_eval_cli(tmp_path: Path) -> None:
    from uav_env.eval.evaluate import main

    assert (
        main(
            [
                "--experts",
                "pso",
                "apf",
                "--shipped",
                "--scenarios",
                "fixed_target",
                "--runs",
                "2",
                "--out",
                str(tmp_path),
                "--quiet",
            ]
        )
        == 0
    )
    text = (tmp_path / "report.md").read_text()
    assert "| ppo |" in text and "| pso |" in text
    assert (tmp_path / "fixed_target_distances.png").is_file()


def test_cli_eval_and_paper_with_the_shipped_policy(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from uav_env.eval.cli import main

    args = ["--scenarios", "fixed_target", "--runs", "2", "--no-figures", "--quiet"]
    assert main(["eval", "--experts", "pso", "--shipped", "--out", str(tmp_path / "e"), *args]) == 0
    assert "| ppo |" in (tmp_path / "e" / "report.md").read_text()
    assert main(["paper", "--planners", "pso", "ppo", "--out", str(tmp_path / "p"), *args]) == 0
    text = (tmp_path / "p" / "report.md").read_text()
    assert "| pso |" in text and "| ppo |" in text
    capsys.readouterr()


def _rows(pos: np.ndarray, d_p: float, vel: np.ndarray | None = None) -> torch.Tensor:
    """Raw observation rows of agents at `pos` (n, 3) around a target at the origin on a
    ring of radius `d_p`, every other agent a valid neighbour with the regular n-gon's chord
    as its desired distance (SPEC §10), velocities `vel` (n, 3) or none."""
    from uav_env.learn.features import _OWN, _SLOT, OWN_DIM, SLOT_DIM

    n = len(pos)
    vel = np.zeros_like(pos) if vel is None else vel
    out = np.zeros((n, OWN_DIM + SLOT_DIM * (n - 1)), np.float32)
    for i in range(n):
        out[i, _OWN["target_offset"]] = -pos[i]
        out[i, _OWN["velocity"]] = vel[i]
        out[i, _OWN["target_distance"]] = d_p
        for k, j in enumerate(j for j in range(n) if j != i):
            slot = out[i, OWN_DIM + k * SLOT_DIM : OWN_DIM + (k + 1) * SLOT_DIM]
            slot[_SLOT["rel_pos"]] = pos[j] - pos[i]
            slot[_SLOT["rel_vel"]] = vel[j] - vel[i]
            slot[_SLOT["desired"]] = 2 * d_p * np.sin(np.pi * abs(i - j) / n)
            slot[_SLOT["alive"]] = slot[_SLOT["valid"]] = 1.0
    return torch.as_tensor(out)


def _ring(angles_deg: list[float], radius: float) -> np.ndarray:
    a = np.radians(angles_deg)
    return radius * np.stack([np.cos(a), np.sin(a), np.zeros(len(a))], 1)


def test_error_basis_policy_is_still_in_the_formation_whatever_its_weights() -> None:
    import gymnasium as gym

    from uav_env.learn.features import (
        _SLOT,
        BASIS,
        OWN_DIM,
        SLOT_DIM,
        ErrorBasisPolicy,
        FormationFeatures,
        error_basis,
    )

    # A square around the target (d_p = 1.9 m, the 4-gon's chords), at rest: the formation.
    square = _ring([0.0, 90.0, 180.0, 270.0], 1.9)
    rest = _rows(square, 1.9)
    # The same fleet scattered and moving.
    rng = np.random.default_rng(0)
    obs = _rows(
        square * 1.7 + rng.normal(0, 0.5, (4, 3)) * [1, 1, 0], 1.9, rng.normal(0, 0.3, (4, 3))
    )
    space = gym.spaces.Box(-np.inf, np.inf, (obs.shape[1],), np.float32)
    act = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
    names = list(BASIS)  # every vector, the saturated ones too
    policy = ErrorBasisPolicy(
        space,
        act,
        lambda _: 3e-4,
        basis=names,
        features_extractor_class=FormationFeatures,
        share_features_extractor=False,
    )
    torch.manual_seed(0)
    with torch.no_grad():  # weights far from their small initial ones
        for p in policy.parameters():
            p.normal_(0.0, 1.0)
    assert float(error_basis(rest, names).abs().max()) < 1e-4
    with torch.no_grad():
        still = policy.get_distribution(rest).distribution.mean
        assert float(still.abs().max()) < 1e-3
        moving = policy.get_distribution(obs).distribution.mean
        assert float(moving.abs().max()) > 0.1
        # The mean is Σ_k c_k·b_k over the horizontal components.
        coeff = policy.action_net(
            policy.mlp_extractor.forward_actor(policy.pi_features_extractor(obs))
        )
        assert coeff.shape[1] == len(names)
        basis = error_basis(obs, names)[..., :2]
        np.testing.assert_allclose(
            moving.numpy(), torch.einsum("bk,bkd->bd", coeff, basis).numpy(), rtol=1e-5
        )
        # The saturated vectors are unit length where the error is large, and the
        # tangential ones are across the line to the target.
        v = error_basis(obs, ["target_direction", "pull_tangential", "target_error"])
        np.testing.assert_allclose(torch.linalg.vector_norm(v[:, 0], dim=1), 1.0, rtol=1e-5)
        np.testing.assert_allclose((v[:, 1] * v[:, 2]).sum(1), 0.0, atol=1e-4)
        # A failed neighbour (alive = 0) moves nothing, wherever it is.
        slots = obs[:, OWN_DIM:].reshape(len(obs), -1, SLOT_DIM).clone()
        slots[:, 2, _SLOT["alive"]] = 0.0
        far = slots.clone()
        far[:, 2, _SLOT["rel_pos"]] += 2.0
        own = obs[:, :OWN_DIM]
        a = error_basis(torch.cat([own, slots.reshape(len(obs), -1)], 1), names)
        c = error_basis(torch.cat([own, far.reshape(len(obs), -1)], 1), names)
        np.testing.assert_array_equal(a.numpy(), c.numpy())
    with pytest.raises(ValueError, match="coefficients"):
        ErrorBasisPolicy(space, act, lambda _: 3e-4, basis_init=[1.0])
    with pytest.raises(ValueError, match="must be finite"):
        ErrorBasisPolicy(space, act, lambda _: 3e-4, basis_init=[float("inf")] * 7)
    with pytest.raises(ValueError, match="unknown basis vectors"):
        ErrorBasisPolicy(space, act, lambda _: 3e-4, basis=["target_error", "thrust"])


def test_ring_angle_vector_is_the_angle_error_along_the_ring() -> None:
    import math

    from uav_env.learn.features import error_basis

    # Three agents around the target at 0°, 100° and 240°; the triangle wants 120° apart.
    err = 1.9 * math.radians(20.0)
    for radius in (1.9, 3.8):  # on the ring and twice as far out: the same angles
        v = error_basis(_rows(_ring([0.0, 100.0, 240.0], radius), 1.9), ["ring_angle"])[:, 0]
        # Agent 0: its 100° neighbour is 20° too close, its 240° one right: away from the
        # first, clockwise. Agent 1: too close to 0 and too far from 2, both anticlockwise.
        np.testing.assert_allclose(v[0].numpy(), [0.0, -err, 0.0], atol=1e-5)
        t1 = np.array([-math.sin(math.radians(100)), math.cos(math.radians(100)), 0.0])
        np.testing.assert_allclose(v[1].numpy(), 2 * err * t1, atol=1e-5)
    # The single-neighbour form: zero with two neighbours; with the 240° one failed
    # (alive = 0), agent 0 spreads away from the 100° one alone, by the same 20°.
    from uav_env.learn.features import _SLOT, OWN_DIM, SLOT_DIM

    rows = _rows(_ring([0.0, 100.0, 240.0], 1.9), 1.9)
    assert float(error_basis(rows, ["ring_angle_single"]).abs().max()) == 0.0
    rows[0, OWN_DIM + SLOT_DIM + _SLOT["alive"].start] = 0.0
    v = error_basis(rows, ["ring_angle_single", "ring_angle"])
    np.testing.assert_allclose(v[0, 0].numpy(), [0.0, -err, 0.0], atol=1e-5)
    np.testing.assert_allclose(v[0, 0].numpy(), v[0, 1].numpy())
    # The survivors' form: zero for an intact fleet, even with a neighbour out of range
    # (valid = 0, an empty slot); with the failed neighbour in view, the same spread.
    intact = _rows(_ring([0.0, 100.0, 240.0], 1.9), 1.9)
    out_of_range = intact.clone()
    out_of_range[0, OWN_DIM + SLOT_DIM : OWN_DIM + 2 * SLOT_DIM] = 0.0
    assert float(error_basis(intact, ["ring_angle_failure"]).abs().max()) == 0.0
    assert float(error_basis(out_of_range, ["ring_angle_failure"]).abs().max()) == 0.0
    assert float(error_basis(out_of_range, ["ring_angle_single"])[0].abs().max()) > 0.5
    v = error_basis(rows, ["ring_angle_failure"])
    np.testing.assert_allclose(v[0, 0].numpy(), [0.0, -err, 0.0], atol=1e-5)
    # In the formation (any n-gon) it is zero.
    for n in (2, 3, 5):
        v = error_basis(_rows(_ring([360.0 * k / n for k in range(n)], 1.9), 1.9), ["ring_angle"])
        assert float(v.abs().max()) < 1e-5


def test_error_basis_squash_keeps_the_direction_inside_the_box() -> None:
    import gymnasium as gym

    from uav_env.learn.features import ErrorBasisPolicy, FormationFeatures

    rng = np.random.default_rng(1)
    obs = _rows(_ring([0.0, 90.0, 180.0, 270.0], 1.9) * 2.5 + rng.normal(0, 0.4, (4, 3)), 1.9)
    space = gym.spaces.Box(-np.inf, np.inf, (obs.shape[1],), np.float32)
    act = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
    kw = {"features_extractor_class": FormationFeatures, "share_features_extractor": False}
    torch.manual_seed(0)
    plain = ErrorBasisPolicy(space, act, lambda _: 3e-4, **kw)
    squashed = ErrorBasisPolicy(space, act, lambda _: 3e-4, squash=True, **kw)
    squashed.load_state_dict(plain.state_dict())
    with torch.no_grad():
        a = plain.get_distribution(obs).distribution.mean
        b = squashed.get_distribution(obs).distribution.mean
    assert float(a.abs().max()) > 1.5  # far out: the plain mean leaves the box
    assert float(b.abs().max()) <= 1.0 + 1e-6
    cos = (a * b).sum(1) / (a.norm(dim=1) * b.norm(dim=1))
    np.testing.assert_allclose(cos.numpy(), 1.0, atol=1e-6)
    inside = a.abs().amax(dim=1) <= 1.0
    np.testing.assert_array_equal(a[inside].numpy(), b[inside].numpy())


def test_error_basis_gains_scale_the_learned_coefficients() -> None:
    import gymnasium as gym

    from uav_env.learn.features import (
        DEFAULT_BASIS,
        ErrorBasisPolicy,
        FormationFeatures,
        error_basis,
    )

    rng = np.random.default_rng(2)
    square = _ring([0.0, 90.0, 180.0, 270.0], 1.9)
    obs = _rows(
        square * 1.6 + rng.normal(0, 0.4, (4, 3)) * [1, 1, 0], 1.9, rng.normal(0, 0.3, (4, 3))
    )
    space = gym.spaces.Box(-np.inf, np.inf, (obs.shape[1],), np.float32)
    act = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
    kw = {"features_extractor_class": FormationFeatures, "share_features_extractor": False}
    torch.manual_seed(0)
    plain = ErrorBasisPolicy(space, act, lambda _: 3e-4, **kw)
    with torch.no_grad():
        for p in plain.parameters():
            p.normal_(0.0, 1.0)
    gained = ErrorBasisPolicy(space, act, lambda _: 3e-4, gains={"velocity": 1.75, "pull": 0}, **kw)
    gained.load_state_dict(plain.state_dict())
    with torch.no_grad():
        a = plain.get_distribution(obs).distribution.mean
        b = gained.get_distribution(obs).distribution.mean
        coeff = plain.action_net(
            plain.mlp_extractor.forward_actor(plain.pi_features_extractor(obs))
        )
        basis = error_basis(obs, DEFAULT_BASIS)[..., :2]
        v, pull = DEFAULT_BASIS.index("velocity"), DEFAULT_BASIS.index("pull")
        # Σ_k g_k·c_k·b_k: 0.75 more of the velocity vector, none of the pull.
        expected = (
            a + 0.75 * coeff[:, v, None] * basis[:, v] - coeff[:, pull, None] * basis[:, pull]
        )
        np.testing.assert_allclose(b.numpy(), expected.numpy(), rtol=1e-4, atol=1e-5)
        assert float((a - b).abs().max()) > 0.05
        # Still exactly still in the formation at rest.
        assert (
            float(gained.get_distribution(_rows(square, 1.9)).distribution.mean.abs().max()) < 1e-3
        )
    # Saved with the policy; none is none.
    assert gained._get_constructor_parameters()["gains"] == {"velocity": 1.75, "pull": 0.0}
    gained.set_gains(None)
    with torch.no_grad():
        np.testing.assert_array_equal(
            gained.get_distribution(obs).distribution.mean.numpy(), a.numpy()
        )
    with pytest.raises(ValueError, match="not in this policy's basis"):
        gained.set_gains({"thrust": 2.0})
    for bad in (-1.0, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="finite factors"):
            ErrorBasisPolicy(space, act, lambda _: 3e-4, gains={"velocity": bad}, **kw)
    assert gained.gains == {}  # a refused setting leaves the policy as it was


def test_error_basis_guard_never_closes_in_on_a_near_neighbour() -> None:
    import gymnasium as gym

    from uav_env.learn.features import ErrorBasisPolicy, FormationFeatures

    # The failure the guard is for (n = 10, seed 0, run 14 of the grid): one drone 1 m
    # straight behind another on the way in, where a radial gain of 8 outweighs proximity.
    pos = np.array([[1.57, 3.27, 0.0], [2.04, 4.17, 0.0], [-3.0, 0.5, 0.0], [0.5, -3.5, 0.0]])
    rng = np.random.default_rng(2)
    obs = _rows(pos * [1, 1, 0] + [0, 0, 1.0], 1.9, rng.normal(0, 0.3, (4, 3)))
    space = gym.spaces.Box(-np.inf, np.inf, (obs.shape[1],), np.float32)
    act = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
    kw = {"features_extractor_class": FormationFeatures, "share_features_extractor": False}
    init = [8.0, 1.25, 4.0, 0.0, 0.0, 0.0, 4.0]
    torch.manual_seed(0)
    plain = ErrorBasisPolicy(space, act, lambda _: 3e-4, basis_init=init, **kw)
    guarded = ErrorBasisPolicy(space, act, lambda _: 3e-4, basis_init=init, guard=1.2, **kw)
    guarded.load_state_dict(plain.state_dict())
    with torch.no_grad():
        a = plain.get_distribution(obs).distribution.mean.numpy()
        b = guarded.get_distribution(obs).distribution.mean.numpy()
    toward = (pos[0] - pos[1])[:2] / np.linalg.norm(pos[0] - pos[1])
    assert a[1] @ toward > 0.5  # unguarded, the rear drone flies at the front one
    np.testing.assert_allclose(b[1] @ toward, 0.0, atol=1e-5)
    np.testing.assert_allclose(b[1], a[1] - (a[1] @ toward) * toward, atol=1e-5)
    # The front drone, heading away from the rear one, and the far drones are untouched.
    assert a[0] @ -toward <= 0
    np.testing.assert_array_equal(a[[0, 2, 3]], b[[0, 2, 3]])
    # A failed front drone (alive = 0, valid = 1) is still kept off: it falls through the
    # fleet's airspace (the n = 6 member-failure collisions of the grid). An invalid slot,
    # whatever it holds, is not a neighbour at all.
    from uav_env.learn.features import _SLOT, OWN_DIM

    alive = OWN_DIM + _SLOT["alive"].start
    for flag, guards in ((alive, True), (OWN_DIM + _SLOT["valid"].start, False)):
        o = obs.clone()
        o[1, flag : flag + 1] = 0.0  # drone 1's slot 0 is drone 0
        with torch.no_grad():
            a = plain.get_distribution(o).distribution.mean.numpy()
            b = guarded.get_distribution(o).distribution.mean.numpy()
        assert abs(a[1] @ toward) > 0.05  # something for the guard to remove
        if guards:
            np.testing.assert_allclose(b[1] @ toward, min(a[1] @ toward, 0.0), atol=1e-5)
        else:
            np.testing.assert_array_equal(b[1], a[1])
    with pytest.raises(ValueError, match="guard must be a distance"):
        ErrorBasisPolicy(space, act, lambda _: 3e-4, guard=-1.0, **kw)


def test_error_basis_guard_holds_for_the_action_the_env_takes() -> None:
    import gymnasium as gym

    from uav_env.learn.features import ErrorBasisPolicy, FormationFeatures

    # Scattered, moving fleets of six with high gains: most means are far outside the box,
    # and many drones have a neighbour within the guard distance.
    rng = np.random.default_rng(5)
    rows, pos = [], []
    for _ in range(40):
        p = rng.uniform(-3.0, 3.0, (6, 3)) * [1, 1, 0] + [0, 0, 1.0]
        rows.append(_rows(p, 1.9, rng.normal(0, 0.4, (6, 3))))
        pos.append(p)
    obs = torch.cat(rows)
    pos = np.concatenate(pos).reshape(40, 6, 3)
    space = gym.spaces.Box(-np.inf, np.inf, (obs.shape[1],), np.float32)
    act = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
    kw = {"features_extractor_class": FormationFeatures, "share_features_extractor": False}
    torch.manual_seed(3)
    init = [8.0, 1.25, 4.0, -1.0, 0.0, 0.0, 4.0]
    policy = ErrorBasisPolicy(space, act, lambda _: 3e-4, basis_init=init, guard=1.0, **kw)
    with torch.no_grad():
        mean = policy.get_distribution(obs).distribution.mean.numpy().reshape(40, 6, 2)
        action = policy._predict(obs, deterministic=True).numpy().reshape(40, 6, 2)
    predicted, _ = policy.predict(obs.numpy(), deterministic=True)
    np.testing.assert_array_equal(predicted.reshape(40, 6, 2), action)
    assert np.abs(mean).max() > 5.0 and np.abs(action).max() <= 1.0 + 1e-6
    rel = pos[:, None, :, :2] - pos[:, :, None, :2]  # (E, i, j, 2): x_j − x_i
    dist = np.linalg.norm(rel, axis=-1) + 10.0 * np.eye(6)
    near = dist < 1.0
    u = rel / dist[..., None]
    assert near.sum() >= 20
    # The guarded mean, clipped per axis as the env clips it, steps towards near neighbours
    # again; the action the policy gives never does.
    clipped = np.einsum("eid,eijd->eij", np.clip(mean, -1.0, 1.0), u)[near]
    assert clipped.max() > 0.05
    assert np.einsum("eid,eijd->eij", action, u)[near].max() <= 1e-5
    # Where no neighbour is near, the action is the clipped mean.
    free = ~near.any(axis=2)
    assert free.sum() >= 20
    np.testing.assert_allclose(action[free], np.clip(mean, -1.0, 1.0)[free], atol=1e-6)


@pytest.mark.parametrize("dims", [2, 3])
def test_keep_off_is_the_nearest_action_that_closes_in_on_no_near_neighbour(dims: int) -> None:
    from uav_env.learn.features import keep_off

    rng = np.random.default_rng(dims)
    rows, pos = [], []
    for _ in range(30):
        p = rng.uniform(-1.2, 1.2, (5, 3)) * [1, 1, 0.5] + [0, 0, 1.0]
        rows.append(_rows(p, 1.9))
        pos.append(p)
    obs = torch.cat(rows)
    pos = np.concatenate(pos).reshape(30, 5, 3)
    action = torch.as_tensor(rng.normal(0, 1.0, (150, dims)), dtype=torch.float32)
    out = keep_off(obs, action, 1.0).numpy()
    rel = (pos[:, None] - pos[:, :, None])[..., :dims].reshape(150, 5, dims)
    dist = np.linalg.norm((pos[:, None] - pos[:, :, None]).reshape(150, 5, 3), axis=-1)
    near = (dist < 1.0) & (dist > 0)
    u = rel / np.maximum(np.linalg.norm(rel, axis=-1, keepdims=True), 1e-9)
    toward = np.einsum("bd,bkd->bk", out, u)
    assert near.any(axis=1).sum() > 60
    assert toward[near].max() <= 1e-5
    # Nothing to keep off: unchanged.
    free = ~near.any(axis=1)
    np.testing.assert_array_equal(out[free], action.numpy()[free])
    # Nearest: no admissible action sampled around it is closer to the asked one.
    a = action.numpy()
    gap = np.linalg.norm(out - a, axis=1)
    for _ in range(200):
        trial = out + rng.normal(0, 0.3, out.shape)
        ok = ~((np.einsum("bd,bkd->bk", trial, u) > 1e-9) & near).any(axis=1)
        assert (np.linalg.norm(trial - a, axis=1)[ok] >= gap[ok] - 1e-5).all()


def test_order_repair_sends_a_member_caught_out_of_ring_order_past_the_one_in_its_way() -> None:
    from uav_env.learn.features import order_repair

    d_p = 1.9
    still = torch.zeros(6, 2)
    # The n = 6 ring that the fixed target's seed 3 run 4 settled in: 2 and 3 swapped
    # (agent 2 at 98° between 3 and 4; agent 3 at 69° between 1 and 2), 2 a little inside.
    angles = [-67.0, -7.0, 98.0, 69.0, 173.0, -127.0]
    pos = _ring(angles, d_p)
    pos[2] *= 1.8 / d_p
    pos[3] *= 2.0 / d_p
    out = order_repair(_rows(pos, d_p), still).numpy()
    radial = pos[:, :2] / np.linalg.norm(pos[:, :2], axis=1, keepdims=True)
    tangent = np.stack([-radial[:, 1], radial[:, 0]], axis=1)  # anticlockwise

    def parts(i: int) -> tuple[float, float]:
        return float(out[i] @ radial[i]), float(out[i] @ tangent[i])

    # Agent 2 goes clockwise, to the empty arc between its ring neighbours 1 and 3, inside
    # the ring (it is nearer the target than 3, the first in its way); agent 3 the other
    # way round and outside. Full steps, so the pair passes 1.2 m apart.
    np.testing.assert_allclose(parts(2), (-1.0, -1.0), atol=1e-5)
    np.testing.assert_allclose(parts(3), (1.0, 1.0), atol=1e-5)
    # The others are in order (their own arc holds no one else): untouched.
    np.testing.assert_array_equal(out[[0, 1, 4, 5]], still.numpy()[[0, 1, 4, 5]])
    # A ring in order, with steps asked for: nothing changes.
    ring = _rows(_ring([0.0, 60.0, 120.0, 180.0, 240.0, 300.0], d_p), d_p)
    push = torch.as_tensor(np.random.default_rng(0).normal(0, 1, (6, 2)), dtype=torch.float32)
    np.testing.assert_array_equal(order_repair(ring, push).numpy(), push.numpy())
    # On the way in (agent 2 1.1 m outside the ring) the order is the approach's business.
    far = pos.copy()
    far[2] *= 3.0 / 1.8
    np.testing.assert_array_equal(order_repair(_rows(far, d_p), still).numpy()[2], [0.0, 0.0])
    # A long arc between i's ring neighbours is not a wrong order if no one else is on it:
    # agent 0 at −70° with 1 at −42° and 5 at 85°, the other three between 1 and 5, is where
    # it belongs; the others close the gap.
    sorted_ = _rows(_ring([-70.0, -42.0, -27.0, 0.0, 13.0, 85.0], d_p), d_p)
    np.testing.assert_array_equal(order_repair(sorted_, still).numpy()[0], [0.0, 0.0])
    # Three drones are in ring order whichever way round; a vertical component is kept.
    trio = _rows(_ring([0.0, 10.0, 200.0], d_p), d_p)
    np.testing.assert_array_equal(order_repair(trio, push[:3]).numpy(), push[:3].numpy())
    up = torch.cat([still, torch.full((6, 1), 0.5)], dim=1)
    np.testing.assert_array_equal(order_repair(_rows(pos, d_p), up).numpy()[:, 2], 0.5)


def _basis_policy(obs_dim: int, names: tuple[str, ...], **kwargs: Any) -> Any:
    """An untrained 3-D :class:`ErrorBasisPolicy` on observation rows of `obs_dim`."""
    import gymnasium as gym

    from uav_env.learn.features import ErrorBasisPolicy, FormationFeatures

    return ErrorBasisPolicy(
        gym.spaces.Box(-np.inf, np.inf, (obs_dim,), np.float32),
        gym.spaces.Box(-1.0, 1.0, (3,), np.float32),
        lambda _: 1e-3,
        features_extractor_class=FormationFeatures,
        basis=names,
        **kwargs,
    )


def test_pull_boost_multiplies_only_the_pull_of_a_neighbour_much_too_close() -> None:
    from uav_env.learn.features import error_basis

    d_p = 1.9
    names = ("pull", "pull_tangential", "target_error")
    boost = (2.0, 0.6, 0.3)
    # A triangle at rest on the ring: every vector is zero with the boost as without.
    ring = _rows(_ring([0.0, 120.0, 240.0], d_p), d_p)
    at_rest = error_basis(ring, names, pull_boost=boost).numpy()
    np.testing.assert_allclose(at_rest, 0.0, atol=1e-6)
    np.testing.assert_array_equal(at_rest, error_basis(ring, names).numpy())

    def pulls(gap: float) -> tuple[np.ndarray, np.ndarray]:
        """Agent 0's pull without and with the boost, its one neighbour `gap` m away on the
        ring's tangent (desired: the triangle's chord, 3.29 m)."""
        pos = np.array([[d_p, 0.0, 0.0], [d_p, gap, 0.0]])
        rows = _rows(pos, d_p)
        plain = error_basis(rows[:1], names)[0].numpy()
        return plain, error_basis(rows[:1], names, pull_boost=boost)[0].numpy()

    chord = 2 * d_p * np.sin(np.pi / 2)  # _rows' desired distance for n = 2
    for too_close, factor in ((0.3, 1.0), (0.6, 1.0), (0.75, 1.5), (0.9, 2.0), (1.5, 2.0)):
        plain, boosted = pulls(chord - too_close)
        np.testing.assert_allclose(boosted[:2], factor * plain[:2], rtol=1e-5, atol=1e-7)
        assert np.linalg.norm(plain[0]) > 0.1  # the pull is there to scale
        np.testing.assert_array_equal(boosted[2], plain[2])  # the radial term is untouched
    plain, boosted = pulls(chord + 1.0)  # too far apart: not a compression
    np.testing.assert_array_equal(boosted, plain)
    # Bad values are refused, naming what was expected.
    for bad, what in (
        ((0.5, 0.6, 0.3), "gain"),
        ((2.0, -1.0, 0.3), "onset"),
        ((2.0, 0.6, 0.0), "ramp"),
        ((2.0, 0.6), "three numbers"),
        ((2.0, float("nan"), 0.3), "onset"),
    ):
        with pytest.raises(ValueError, match=what):
            error_basis(ring, names, pull_boost=bad)
    # The policy keeps it, and saves it with its other arguments.
    pol = _basis_policy(int(ring.shape[1]), names, pull_boost=boost)
    assert pol.pull_boost == boost
    assert pol._get_constructor_parameters()["pull_boost"] == list(boost)
    pol.set_pull_boost(None)
    assert pol.pull_boost is None
    with pytest.raises(ValueError, match="gain"):
        pol.set_pull_boost((0.0, 0.6, 0.3))


def test_fleet_radial_moves_a_jumped_formation_together_and_leaves_the_ring_alone() -> None:

    from uav_env.learn.features import (
        _SLOT,
        OWN_DIM,
        SLOT_DIM,
        error_basis,
    )

    d_p = 1.9
    names = ("target_error", "pull", "velocity")
    spec = (1.0, 0.2, 0.6, 0.3)
    ring = _ring([0.0, 120.0, 240.0], d_p)
    # At rest on the ring: zero, as without.
    rest = error_basis(_rows(ring, d_p), names, fleet_radial=spec).numpy()
    np.testing.assert_allclose(rest, 0.0, atol=1e-6)
    # The target has jumped 3 m along x: each drone's own radial error points at its nearest
    # point of the new ring, so the three converge on its near side. Every one of them is far
    # off the ring, so each flies the fleet's mean: the same vector for all three.
    jumped = ring - np.array([3.0, 0.0, 0.0])
    plain = error_basis(_rows(jumped, d_p), names).numpy()
    fleet = error_basis(_rows(jumped, d_p), names, fleet_radial=spec).numpy()
    np.testing.assert_allclose(fleet[:, 0], np.tile(plain[:, 0].mean(0), (3, 1)), atol=1e-5)
    assert np.ptp(plain[:, 0, 1]) > 1.0  # the own vectors did differ: they converge
    np.testing.assert_array_equal(fleet[:, 1:], plain[:, 1:])  # the other vectors untouched
    # Half a weight blends half-way; weight 0 is none.
    half = error_basis(_rows(jumped, d_p), names, fleet_radial=(0.5, 0.2, 0.6, 0.3)).numpy()
    np.testing.assert_allclose(half[:, 0], (plain[:, 0] + fleet[:, 0]) / 2, atol=1e-5)
    zero = error_basis(_rows(jumped, d_p), names, fleet_radial=(0.0, 0.2, 0.6, 0.3)).numpy()
    np.testing.assert_array_equal(zero, plain)

    def radial(pos: np.ndarray, rows: torch.Tensor | None = None) -> tuple[np.ndarray, ...]:
        rows = _rows(pos, d_p) if rows is None else rows
        own = error_basis(rows, names).numpy()[:, 0]
        return own, error_basis(rows, names, fleet_radial=spec).numpy()[:, 0]

    # Once one of them is within onset of the ring, every one flies its own error again...
    # (a 3.9 m jump leaves agent 0 0.1 m outside the new ring, the others 2.7 m off it)
    own, mixed = radial(ring - np.array([3.9, 0.0, 0.0]))
    np.testing.assert_array_equal(mixed, own)
    # ...and half-way through the ramp (a 3.4 m jump: agent 0 0.4 m inside) it is one half.
    own, mixed = radial(ring - np.array([3.4, 0.0, 0.0]))
    np.testing.assert_allclose(mixed, own + 0.5 * (own.mean(0) - own), atol=1e-5)
    # A failed member's error is not the fleet's: with agent 2 dead in its neighbours' slots,
    # agents 0 and 1 fly the mean of their own two.
    rows = _rows(jumped, d_p).clone()
    for i, k in ((0, 1), (1, 1)):  # agent 2 is slot 1 of agents 0 and 1
        rows[i, OWN_DIM + k * SLOT_DIM + _SLOT["alive"].start] = 0.0
    own, mixed = radial(jumped, rows)
    np.testing.assert_allclose(mixed[:2], np.tile(own[:2].mean(0), (2, 1)), atol=1e-5)

    # A broken formation flies as trained: with agent 2 pushed out until a chord is more than
    # 0.6 m off (twice intact) nobody blends; with a chord c between 0.3 and 0.6 m off, they
    # blend by 2 − c / 0.3.
    def pushed(by: float) -> np.ndarray:
        out = jumped.copy()
        out[2] = out[2] + by * (out[2] - (jumped[0] + jumped[1]) / 2) / np.linalg.norm(
            out[2] - (jumped[0] + jumped[1]) / 2
        )
        return out

    def chords(pos: np.ndarray) -> float:
        """Agent 2's largest chord error."""
        d = np.linalg.norm(pos[2] - pos[:2], axis=1)
        return float(np.abs(d - 2 * d_p * np.sin(np.pi / 3)).max())

    far = pushed(0.7)
    assert chords(far) > 0.6
    own, mixed = radial(far)
    np.testing.assert_array_equal(mixed, own)
    part = pushed(0.5)
    c = chords(part)
    assert 0.3 < c < 0.6
    own, mixed = radial(part)
    w = 2.0 - c / 0.3
    np.testing.assert_allclose(mixed, own + w * (own.mean(0) - own), atol=1e-4)
    # Bad values are refused, naming what was expected.
    for bad, what in (
        ((1.5, 0.2, 0.6, 0.3), "weight"),
        ((1.0, -0.1, 0.6, 0.3), "onset"),
        ((1.0, 0.2, 0.2, 0.3), "exceed its onset"),
        ((1.0, 0.2, 0.6), "four numbers"),
        ((float("nan"), 0.2, 0.6, 0.3), "weight"),
        ((1.0, 0.2, float("inf"), 0.3), "full"),
        ((1.0, 0.2, 0.6, 0.0), "intact"),
    ):
        with pytest.raises(ValueError, match=what):
            error_basis(_rows(ring, d_p), names, fleet_radial=bad)
    # The policy keeps it, and saves it with its other arguments.
    pol = _basis_policy(int(rows.shape[1]), names, fleet_radial=spec)
    assert pol.fleet_radial == spec
    assert pol._get_constructor_parameters()["fleet_radial"] == list(spec)
    pol.set_fleet_radial(None)
    assert pol.fleet_radial is None
    with pytest.raises(ValueError, match="weight"):
        pol.set_fleet_radial((-1.0, 0.2, 0.6, 0.3))


@pytest.mark.parametrize(
    ("option", "limits", "low", "high", "spread"),
    [
        # The boost acts on bunched neighbours, the fleet radial on drones far off the ring.
        ("pull_boost", "PULL_BOOST_LIMITS", -3.0, 5.0, 0.6),
        ("fleet_radial", "FLEET_RADIAL_LIMITS", -1.0, 2.0, 3.0),
    ],
)
def test_any_deployment_option_is_refused_or_keeps_the_basis_finite_and_zero_at_rest(
    option: str, limits: str, low: float, high: float, spread: float
) -> None:
    hypothesis = pytest.importorskip("hypothesis")
    from hypothesis import strategies as st

    from uav_env.learn import features
    from uav_env.learn.features import BASIS, error_basis

    bounds = getattr(features, limits)
    d_p = 1.9
    names = tuple(BASIS)
    ring = _rows(_ring([0.0, 72.0, 144.0, 216.0, 288.0], d_p), d_p)
    rng = np.random.default_rng(0)
    away = _rows(rng.normal(0.0, spread, (5, 3)), d_p, rng.normal(0.0, 1.0, (5, 3)))
    plain_rest = error_basis(ring, names).numpy()
    number = st.one_of(
        st.floats(allow_nan=True, allow_infinity=True), st.floats(low, high), st.just(0.0)
    )

    @hypothesis.settings(max_examples=300, derandomize=True, deadline=None, database=None)
    @hypothesis.given(st.tuples(*[number] * len(bounds)))
    def check(spec: tuple[float, ...]) -> None:
        try:
            rest = error_basis(ring, names, **{option: spec}).numpy()
        except ValueError as e:
            assert option in str(e)
            inside = [
                math.isfinite(v) and lo <= v <= hi
                for v, (lo, hi) in zip(spec, bounds.values(), strict=True)
            ]
            # The fleet radial's ramp must also be at least 1 mm wide.
            ramp_ok = option != "fleet_radial" or spec[2] >= spec[1] + 1e-3
            assert not (all(inside) and ramp_ok)
            return
        # Nothing to change in the formation (to float32 rounding: the ring's pair errors).
        np.testing.assert_allclose(rest, plain_rest, rtol=0.0, atol=1e-6)
        out = error_basis(away, names, **{option: spec}).numpy()
        assert np.isfinite(out).all()

    check()


def test_order_guard_keeps_ring_neighbours_from_passing_each_other() -> None:
    from uav_env.learn.features import order_mean

    d_p, r = 1.9, 1.9
    margin = 0.1 / r

    def across(rows: torch.Tensor, mean: torch.Tensor) -> float:
        """Agent 0's step across its radius after the guard, m (it sits on the +x axis)."""
        return float(order_mean(rows, mean)[0, 1]) * 0.4

    push = torch.zeros(6, 2)
    push[0] = torch.tensor([0.0, 1.0])  # agent 0: a full step anticlockwise, 0.4 m
    # A hexagon with agent 1 only 10° ahead of agent 0: 0 may go half-way to 1's ray, less
    # half the 0.1 m margin, and no further.
    ring = _rows(_ring([0.0, 10.0, 120.0, 180.0, 240.0, 300.0], r), d_p)
    limit = r * np.tan(0.5 * (np.radians(10.0) - margin))
    np.testing.assert_allclose(across(ring, push), limit, rtol=1e-4)
    assert limit < 0.2  # so the guard did act on the 0.4 m step
    # Towards agent 5, 60° behind, the same step is far inside the sector: untouched; and so
    # is every radial step.
    back = -push
    np.testing.assert_array_equal(order_mean(ring, back).numpy(), back.numpy())
    radial = torch.zeros(6, 2)
    radial[0] = torch.tensor([-1.0, 0.0])
    np.testing.assert_array_equal(order_mean(ring, radial).numpy(), radial.numpy())
    # Scrambled: another drone (3) on the arc between 0's ring neighbours, so the order there
    # is not the ring's and 0 is free to sort it out.
    scrambled = _rows(_ring([0.0, 10.0, 120.0, -30.0, 240.0, 300.0], r), d_p)
    np.testing.assert_array_equal(order_mean(scrambled, push).numpy(), push.numpy())
    # Closer in angle than the margin: sent back out, even with no step asked for; squeezed
    # between two such neighbours: to the middle.
    close = _rows(_ring([0.0, 2.0, 120.0, 180.0, 240.0, 300.0], r), d_p)
    assert across(close, torch.zeros(6, 2)) < 0.0
    squeezed = _rows(_ring([0.0, 2.0, 120.0, 180.0, 240.0, -2.0], r), d_p)
    np.testing.assert_allclose(across(squeezed, push), 0.0, atol=1e-6)
    # Three drones are in ring order whichever way round: never guarded.
    trio = _rows(_ring([0.0, 10.0, 200.0], r), d_p)
    np.testing.assert_array_equal(order_mean(trio, push[:3]).numpy(), push[:3].numpy())
    # A vertical component is kept.
    push3 = torch.cat([push, torch.full((6, 1), 0.5)], dim=1)
    out3 = order_mean(ring, push3)
    np.testing.assert_array_equal(out3[:, 2].numpy(), push3[:, 2].numpy())
    np.testing.assert_allclose(float(out3[0, 1]) * 0.4, limit, rtol=1e-4)
