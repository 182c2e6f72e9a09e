"""The paper's planner and baselines in closed loop: the reproduction acceptance of SPEC §9."""

from __future__ import annotations

import numpy as np
import pytest

import uav_env
from uav_env.eval.experiments import leg_metrics, run_metrics, simulate
from uav_env.experts import APFExpert, MPCExpert, PSOExpert, make_expert

D_P = 1.9
D_IJ = 2 * 1.9 * np.cos(np.pi / 6)


@pytest.fixture(scope="module")
def pso_fixed() -> uav_env.eval.experiments.Trace:
    return simulate("pso", "fixed_target", runs=20, seed=0)


def test_pso_reproduces_the_paper_formation(pso_fixed) -> None:
    tr = pso_fixed
    m = run_metrics(tr)
    # Every agent of every run ends inside the dead-band (Λ_i < Λ_min).
    assert (tr.cost[-1] < tr.lambda_min).all()
    assert (np.abs(tr.d_t[-1] - D_P) <= 0.1).all(), tr.d_t[-1]
    assert (np.abs(tr.d_i[-1] - D_IJ) <= 0.2).all(), tr.d_i[-1]
    assert (tr.d_min > 0.5).all(), "some pair came closer than c = 0.5 m"
    assert m.collisions.sum() == 0
    # SPEC §9's independent prototype: t_c = 6.3 ± 1.0 s (worst 7.9), D_T = 1.895 ± 0.007,
    # D_I = 3.268 ± 0.015. Ours must be in the same place.
    assert m.converged.all()
    assert 4.5 < m.t_c.mean() < 8.0 and m.t_c.max() < 10.0, m.t_c
    assert abs(m.final_d_t.mean() - 1.895) < 0.02
    assert abs(m.final_d_i.mean() - 3.268) < 0.04


def test_pso_agents_stop_at_the_ring(pso_fixed) -> None:
    tr = pso_fixed
    # After convergence nobody moves: the last 5 s of positions are still.
    late = tr.position[-50:]
    assert np.abs(late - late[-1]).max() < 0.01


def test_member_failure_survivors_reach_the_ring() -> None:
    tr = simulate("pso", "member_failure", runs=20, seed=0)
    n_end = tr.alive[-1].sum(-1)
    assert (n_end == 2).all()
    dist = np.linalg.norm(tr.position[-1, :, :, :2] - tr.target[-1, :, None, :2], axis=-1)
    survivors = dist[tr.alive[-1]]
    assert (np.abs(survivors - D_P) <= 0.15).all(), survivors
    assert run_metrics(tr).collisions.sum() == 0
    # The failed member landed (on the floor, status landed).
    assert (tr.position[-1, :, 0, 2] == 0.0).all()


def test_switching_target_reforms_after_every_switch() -> None:
    tr = simulate("pso", "switching_target", runs=8, seed=1)
    for leg in np.unique(tr.legs):
        end = np.flatnonzero(tr.legs == leg)[-1]
        assert (np.abs(tr.d_t[end] - D_P) <= 0.1).all(), (leg, tr.d_t[end])
        assert (np.abs(tr.d_i[end] - D_IJ) <= 0.2).all(), (leg, tr.d_i[end])
    assert len(np.unique(tr.legs)) == 4
    assert (tr.d_min > 0.5).all()


def test_leg_metrics_make_up_the_convergence_time_and_the_oscillation(pso_fixed) -> None:
    tr = simulate("pso", "switching_target", runs=8, seed=1)
    m, legs = run_metrics(tr), leg_metrics(tr)
    assert legs.t_c.shape == (8, 4) and m.converged.all()
    np.testing.assert_allclose(legs.t_c.mean(axis=1), m.t_c, rtol=1e-12)
    # A run's oscillation is the std of its legs' settled samples put together.
    n, mu, var = legs.samples, legs.mean, legs.std**2
    total = n.sum(axis=1)
    mean = (n * mu).sum(axis=1) / total
    pooled = np.sqrt((n * (var + mu**2)).sum(axis=1) / total - mean**2)
    np.testing.assert_allclose(pooled, m.oscillation, rtol=1e-9)
    # Each leg converges when the last of its two conditions enters the band (after a
    # switch both are out); a radius entering last is still near the band's edge.
    assert (legs.radius_last | legs.formation_last)[:, 1:].all()
    assert (np.abs(legs.d_t_at_t_c) <= 0.1 + 1e-12).all()
    assert (legs.d_t_at_t_c[legs.radius_last] > 0.03).all()
    # One leg: the leg's figures are the run's.
    one = leg_metrics(pso_fixed)
    fixed = run_metrics(pso_fixed)
    np.testing.assert_allclose(one.std[:, 0], fixed.oscillation, rtol=1e-9)
    np.testing.assert_allclose(one.t_c[:, 0], fixed.t_c, rtol=1e-12)


@pytest.mark.parametrize("n", [3, 4])
def test_paper_report_states_its_criterion_and_tabulates_the_runs(tmp_path, n: int) -> None:
    # Beyond three agents t_c is judged on E_F (SPEC §10); the report said D_I for every n.
    from uav_env.eval.cli import main
    from uav_env.eval.experiments import markdown_table, summarise

    args = ["paper", "--runs", "2", "--n-agents", str(n), "--scenarios", "fixed_target"]
    assert (
        main([*args, "--planners", "pso", "--no-figures", "--quiet", "--out", str(tmp_path)]) == 0
    )
    text = (tmp_path / "report.md").read_text()
    criterion = text.split("t_c is the time after which", 1)[1].split("hold to the end", 1)[0]
    assert ("E_F" in criterion) == (n > 3) and ("D_I" in criterion) == (n <= 3), criterion
    row = markdown_table([summarise(simulate("pso", "fixed_target", runs=2, n_agents=n))])
    assert row.splitlines()[-1] in text.splitlines()


def test_paired_difference_interval_covers_the_true_mean() -> None:
    from uav_env.eval.evaluate import CONFIDENCE, paired_difference

    rng = np.random.default_rng(3)
    # Exact differences: the interval is the point itself; runs with a NaN on either side
    # (a planner that did not converge there) are left out.
    a = np.array([1.0, 2.0, np.nan, 4.0, 5.0])
    b = np.array([0.0, 1.0, 0.0, np.nan, 4.0])
    assert paired_difference(a, b, rng) == (1.0, 1.0, 1.0, 3)
    assert paired_difference(a[2:4], b[2:4], rng)[3] == 0
    # 120 draws of 40 noisy differences around 0.3: the 95 % interval holds 0.3 about 95 %
    # of the time, narrows as 1/√runs, and a difference of 0.3 ± 1 over 40 runs is not
    # always told from zero.
    hits, widths, zero_out = 0, [], 0
    for _ in range(120):
        d = 0.3 + rng.standard_normal(40)
        mean, lo, hi, k = paired_difference(d, np.zeros(40), rng)
        assert k == 40 and lo < mean < hi
        hits += lo <= 0.3 <= hi
        widths.append(hi - lo)
        zero_out += not lo <= 0 <= hi
    assert 0.85 <= hits / 120 <= 1.0, hits
    expected = 2 * 1.96 / np.sqrt(40)  # the normal interval's width for a unit std
    assert abs(np.mean(widths) / expected - 1) < 0.15, np.mean(widths)
    assert 0.2 < zero_out / 120 < 0.9, zero_out
    assert CONFIDENCE == 0.95


def test_evaluation_over_seeds_compares_on_the_same_starts(tmp_path) -> None:
    from uav_env.eval.evaluate import evaluate_seeds

    ev = evaluate_seeds(
        {"pso": "pso", "apf": "apf"},
        ["fixed_target"],
        seeds=[0, 4],
        runs=4,
        out=tmp_path,
        num_threads=1,
    )
    pso0, pso4 = ev.metrics[("fixed_target", "pso", 0)], ev.metrics[("fixed_target", "pso", 4)]
    # Each seed is its own set of starts, and a seed's first runs are the same starts
    # whatever the number of runs.
    assert not np.allclose(pso0.t_c, pso4.t_c)
    np.testing.assert_array_equal(
        run_metrics(simulate("pso", "fixed_target", 2, 4)).t_c, pso4.t_c[:2]
    )
    pso, apf = ev.rows["fixed_target"]
    assert pso["planner"] == "pso" and pso["Δ t_c (s)"] == "—"
    assert apf["converged"] == "8/8" and pso["converged"] == "8/8"
    # APF converges about twice as slowly as PSO (SPEC §9) on every seed and every run, so
    # its paired difference and the whole interval are positive.
    assert apf["seeds t_c <"] == "0/2" and apf["seeds converged ≥"] == "2/2"
    mean, interval, runs = apf["Δ t_c (s)"].replace("[", "|").replace("] (", "|").split("|")
    lo, hi = (float(x) for x in interval.split(","))
    assert runs == "8)" and 0 < lo <= float(mean) <= hi
    assert "| apf | 8/8 |" in (tmp_path / "seeds.md").read_text()
    # A comparison's interval is its own: another planner in the run (drawn first) leaves it
    # as it was (one shared stream gave [+1.14, +5.21] alone and [+1.14, +5.32] here).
    more = evaluate_seeds(
        {"pso": "pso", "apf0": "apf", "apf": "apf"},
        ["fixed_target"],
        seeds=[0, 4],
        runs=4,
        num_threads=1,
    )
    assert more.rows["fixed_target"][2] == apf


def test_evaluation_over_seeds_refuses_bad_input(tmp_path, capsys) -> None:
    from uav_env.errors import ConfigError
    from uav_env.eval.cli import main
    from uav_env.eval.evaluate import evaluate_seeds

    with pytest.raises(ConfigError, match="reference 'mpc' is not one of the planners"):
        evaluate_seeds({"pso": "pso"}, ["fixed_target"], [0], runs=1, reference="mpc")
    for seeds in ([], [1, 1], [-1]):
        with pytest.raises(ConfigError, match="distinct non-negative integers"):
            evaluate_seeds({"pso": "pso"}, ["fixed_target"], seeds, runs=1)
    with pytest.raises(ConfigError, match="runs must be at least 1"):
        evaluate_seeds({"pso": "pso"}, ["fixed_target"], [0], runs=0)
    args = ["eval", "--experts", "pso", "--runs", "1", "--quiet", "--out", str(tmp_path)]
    assert main([*args, "--seeds", "0", "1", "--grid"]) == 2
    assert "--seeds and --grid cannot be combined" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main([*args, "--seeds", "0", "--seed", "1"])
    assert "not allowed with argument" in capsys.readouterr().err
    assert main([*args, "--seeds", "2", "3", "--scenarios", "member_failure"]) == 0
    assert "## member_failure" in (tmp_path / "seeds.md").read_text()


@pytest.mark.parametrize("scenario", ["disturbance", "moving_target"])
def test_tracking_error_is_bounded_under_disturbances(scenario: str) -> None:
    tr = simulate("pso", scenario, runs=10, seed=2)
    m = run_metrics(tr)
    half = len(tr.time) // 2
    # Documented in the README: mean |D_T − d_p| over the second half ≈ 0.03 m, worst sample
    # a few tenths after a kick.
    assert m.tracking.mean() < 0.06, m.tracking
    assert np.abs(tr.d_t[half:] - D_P).max() < 0.5
    assert (tr.d_min > 0.5).all()


@pytest.mark.parametrize("planner", ["apf", "mpc"])
def test_baselines_reach_the_ring(planner: str) -> None:
    tr = simulate(planner, "fixed_target", runs=6, seed=0)
    assert (np.abs(tr.d_t[-1] - D_P) <= 0.1).all(), tr.d_t[-1]
    assert (np.abs(tr.d_i[-1] - D_IJ) <= 0.2).all(), tr.d_i[-1]
    assert (tr.d_min > 0.5).all()


def test_expert_from_observations_matches_the_batch() -> None:
    b = uav_env.FleetBatch(4, seed=3, num_threads=1)
    e = PSOExpert(b, seed=3)
    for _ in range(5):
        assert np.array_equal(e.act(b.obs), b.expert_actions("pso"))
        b.step(b.expert_actions("apf"))


def test_expert_on_arrays_with_the_active_mask_matches_the_batch_across_episodes() -> None:
    # expert_actions plans for active agents only. An array holds every agent's row and each
    # row drew from its stream, so a member that had failed kept drawing and, from its fleet's
    # next episode, planned unlike expert_actions (step 31 here); with alive= it draws no more.
    kw = {"sim": {"episode_time": 3.0}, "failures": [{"agent": 0, "time": 1.0}]}
    b = uav_env.FleetBatch(4, "member_failure", seed=4, num_threads=1, **kw)
    masked, unmasked = PSOExpert(b, num_threads=2), PSOExpert(b)
    drifted = False
    for _ in range(70):  # two autoresets
        ref = b.expert_actions("pso")
        np.testing.assert_array_equal(masked.act(b.obs, alive=b.alive), ref)
        drifted |= not np.array_equal(unmasked.act(b.obs)[b.alive], ref[b.alive])
        b.step(ref)
    assert drifted, "the failed member's rows no longer draw: drop the alive= advice"
    # Gymnasium's side-by-side rows take the mask per agent.
    g = uav_env.FleetBatch(1, "member_failure", seed=4, num_threads=1, **kw)
    e = PSOExpert(g)
    for _ in range(35):
        a = e.act(g.obs.reshape(-1), alive=g.alive[0])
        np.testing.assert_array_equal(a, g.expert_actions("pso").reshape(-1))
        g.step(a.reshape(1, 3, 2))
    with pytest.raises(uav_env.ShapeError, match="alive has shape"):
        e.act(g.obs, alive=g.alive[0])
    with pytest.raises(uav_env.InputTypeError, match="dict"):
        e.act({"uav_0": g.obs[0, 0]}, alive=np.ones(1, bool))


def test_expert_on_agent_dicts_keeps_each_agents_stream_after_a_failure() -> None:
    # PettingZoo drops a failed agent from the observation dict; the survivors must keep
    # planning from their own streams (as the env's expert_actions does), not shift a row up
    # into the failed agent's.
    env = uav_env.parallel_env(scenario="member_failure", seed=0)
    obs, _ = env.reset(seed=0)
    e = PSOExpert(env, seed=0)
    after = 0
    for _ in range(60):
        a, ref = e.act(obs), env.expert_actions("pso")
        for k in ref:
            np.testing.assert_array_equal(a[k], ref[k], err_msg=f"{k} with agents {list(obs)}")
        after += len(ref) < 3
        obs = env.step(a)[0]
    assert after > 20, "the failure did not happen within the test's steps"
    # The same from rows given out of order or without the first fleet's agents (RLlib ids).
    b = uav_env.FleetBatch(2, seed=4, num_threads=1)
    full = PSOExpert(b, seed=4).act(b.obs)
    part = PSOExpert(b, seed=4).act({"f1_uav_2": b.obs[1, 2], "f0_uav_1": b.obs[0, 1]})
    np.testing.assert_array_equal(part["f1_uav_2"], full[1, 2])
    np.testing.assert_array_equal(part["f0_uav_1"], full[0, 1])


def test_expert_built_from_an_env_draws_the_envs_planner_streams() -> None:
    # PSOExpert(env) takes the env's seed: its actions are expert_actions' bit for bit (with a
    # fixed seed 0 they drifted from them by ~1e-6 m within 7 steps on seed 5).
    for scenario in ("fixed_target", "member_failure"):
        a, b = (uav_env.parallel_env(scenario, 3) for _ in range(2))
        obs, _ = a.reset(seed=5)
        b.reset(seed=5)
        ex = PSOExpert(a)
        for _ in range(40):
            obs = a.step(ex.act(obs))[0]
            acts = b._batch.expert_actions("pso")[0]
            b.step({k: acts[b.agent_name_mapping[k]] for k in b.agents})
            np.testing.assert_array_equal(a._batch.position, b._batch.position)
    assert PSOExpert(a, seed=0)._seed == 0 and PSOExpert()._seed == 0


def test_expert_in_an_aec_loop_plans_each_agent_from_its_own_stream() -> None:
    # PettingZoo AEC hands one agent's (O,) observation at a time: with agent=..., the expert
    # plans the cycle exactly as on the parallel env's dict; without it every agent drew
    # from stream 0.
    def aec_positions(with_agent: bool) -> np.ndarray:
        aec = uav_env.env("member_failure", 3, seed=5)
        aec.reset(seed=5)
        ex = PSOExpert(aec)
        batch = aec.unwrapped._batch
        while batch.time[0] < 3.6 - 1e-9:  # 36 cycles: the member fails at 3 s
            obs, _, term, trunc, _ = aec.last()
            agent = aec.agent_selection if with_agent else None
            aec.step(None if term or trunc else ex.act(obs, agent=agent))
        return batch.position.copy()

    par = uav_env.parallel_env("member_failure", 3, seed=5)
    obs, _ = par.reset(seed=5)
    ex = PSOExpert(par)
    for _ in range(36):
        obs = par.step(ex.act(obs))[0]
    np.testing.assert_array_equal(aec_positions(True), par._batch.position)
    assert not np.array_equal(aec_positions(False), par._batch.position)
    with pytest.raises(uav_env.UnknownAgentError, match="uav_i"):
        ex.act(np.zeros(ex.observation_dim, np.float32), agent="uav_7")
    with pytest.raises(uav_env.ShapeError, match="agent's"):
        ex.act(np.zeros((2, ex.observation_dim), np.float32), agent="uav_0")


def test_expert_acts_on_the_gymnasium_envs_centralised_observations() -> None:
    import gymnasium as gym

    env = gym.make("uav_env/MemberFailure-v0", n_agents=4)
    obs, _ = env.reset(seed=2)
    e = PSOExpert(env, seed=2)
    for _ in range(5):
        a, state = e.predict(obs)
        assert state is None and a.shape == (8,) and a.dtype == np.float32
        np.testing.assert_array_equal(a, env.unwrapped.expert_actions("pso"))
        obs = env.step(a)[0]
    venv = gym.make_vec(
        "uav_env/FixedTarget-v0", num_envs=3, vectorization_mode="vector_entry_point"
    )
    obs, _ = venv.reset(seed=1)
    e = APFExpert(venv)
    np.testing.assert_array_equal(e.act(obs), venv.expert_actions("apf"))


def test_expert_act_accepts_dicts_rows_and_single_observations() -> None:
    env = uav_env.FleetBatch(1, seed=0)
    e = APFExpert(env)
    obs = env.obs[0]
    rows = e.act(obs)
    assert rows.shape == (3, 2) and rows.dtype == np.float32
    d = e.act({f"uav_{i}": obs[i] for i in range(3)})
    assert set(d) == {"uav_0", "uav_1", "uav_2"}
    assert np.array_equal(np.stack(list(d.values())), rows)
    assert np.array_equal(e.act(obs[1]), rows[1])
    act, state = e.predict(obs)
    assert state is None and np.array_equal(act, rows)
    assert (np.abs(rows) <= 1).all()


@pytest.mark.parametrize("cls", [PSOExpert, MPCExpert])
def test_expert_pickles_and_copies_with_its_streams(cls) -> None:
    import copy
    import pickle

    b = uav_env.FleetBatch(2, seed=1, num_threads=1)
    e = cls(b, seed=7, num_threads=1, planner={"pso": {"particles": 20}})
    e.act(b.obs)
    e.act({"uav_2": b.obs[1, 2]})  # streams used out of order
    e.reset(9)
    e.act(b.obs[0])
    copies = [copy.deepcopy(e), pickle.loads(pickle.dumps(e))]
    want = [e.act(b.obs), e.act(b.obs[1])]
    for c in copies:
        assert c.planner_config == e.planner_config and repr(c) == repr(e)
        np.testing.assert_array_equal(c.act(b.obs), want[0])
        np.testing.assert_array_equal(c.act(b.obs[1]), want[1])
        c.reset()  # the construction seed, as for the original
    e.reset()
    np.testing.assert_array_equal(copies[0].act(b.obs), e.act(b.obs))


def test_expert_bad_input() -> None:
    e = MPCExpert(scenario="fixed_target", n_agents=3)
    with pytest.raises(uav_env.ShapeError, match=r"expected \(B, 38\)"):
        e.act(np.zeros((2, 5), np.float32))
    with pytest.raises(uav_env.NonFiniteError):
        e.act(np.full((1, 38), np.nan, np.float32))
    with pytest.raises(uav_env.ConfigError, match="valid experts are"):
        make_expert("lqr")
    with pytest.raises(uav_env.InputTypeError, match="cannot find a uav_env FleetBatch"):
        PSOExpert(object())
    with pytest.raises(uav_env.ConfigError, match="thrust_rates"):
        PSOExpert(scenario="fixed_target", action_mode="thrust_rates")


@pytest.mark.parametrize(
    ("planner", "message"),
    [
        ({"pso": {"inertia": 1.2}}, "convergence region"),
        ({"pso": {"b1": 4.0, "b2": 4.0}}, "convergence region"),
        ({"pso": {"particles": 0}}, "particles"),
        ({"pso": {"swarm": 3}}, "unknown field `swarm`"),
    ],
)
def test_planner_parameters_are_validated(planner: dict, message: str) -> None:
    with pytest.raises(uav_env.ConfigError, match=message):
        PSOExpert(scenario="fixed_target", planner=planner)
    b = uav_env.FleetBatch(1, seed=0)
    with pytest.raises(uav_env.ConfigError, match=message):
        b.set_planner_config(**planner)


def test_divergent_pso_needs_an_explicit_override() -> None:
    e = PSOExpert(
        scenario="fixed_target", planner={"pso": {"inertia": 1.2, "allow_divergent": True}}
    )
    assert e.planner_config["pso"]["inertia"] == 1.2


def test_deterministic_pso_variant_runs_and_converges() -> None:
    b = uav_env.FleetBatch(4, seed=5, num_threads=1, autoreset="disabled")
    b.set_planner_config(pso={"deterministic": True})
    for _ in range(b.max_steps):
        b.step(b.expert_actions("pso"))
    assert (np.abs(b.metrics[:, 0] - D_P) <= 0.15).all()


@pytest.mark.parametrize("att_bandwidth", [[20.0, 20.0, 10.0], [20.0, 20.0, 0.5]])
def test_pso_forms_the_same_triangle_at_any_initial_yaw(att_bandwidth, pso_fixed) -> None:
    # SPEC §3: the attitude error q_d* ⊗ q is in the body frame, so drones that start facing
    # any way (and, with a 0.5 rad/s yaw loop, keep facing it for seconds) fly the same
    # formation as at yaw 0: the figures of test_pso_reproduces_the_paper_formation, the tilt
    # within its 20° limit, and paths as short.
    tr = simulate(
        "pso",
        "fixed_target",
        runs=20,
        seed=0,
        start={"random_yaw": True},
        gains={"att_bandwidth": att_bandwidth},
    )
    m, m0 = run_metrics(tr), run_metrics(pso_fixed)
    assert m.converged.all() and m.collisions.sum() == 0
    assert (tr.cost[-1] < tr.lambda_min).all()
    assert (tr.d_min > 0.5).all()
    assert abs(m.t_c.mean() - m0.t_c.mean()) < 1.0, (m.t_c.mean(), m0.t_c.mean())
    assert abs(m.final_d_t.mean() - 1.895) < 0.02
    assert abs(m.final_d_i.mean() - 3.268) < 0.04
    assert m.path_length.mean() < 1.1 * m0.path_length.mean(), (m.path_length, m0.path_length)


def test_one_cost_serves_reward_metrics_and_every_planner() -> None:
    # cost.rho changed once, at construction: the reward, the cost output and all three
    # planners use it.
    base = uav_env.FleetBatch(4, seed=0, num_threads=1)
    b = uav_env.FleetBatch(4, seed=0, num_threads=1, cost={"rho": 9.0})
    assert b.config["cost"]["rho"] == 9.0 and b.planner_config["cost"]["rho"] == 9.0
    f = b.obs_fields
    e_t = np.linalg.norm(b.obs[..., f["target_offset"]][..., :2], axis=-1) - D_P
    e_t0 = np.linalg.norm(base.obs[..., f["target_offset"]][..., :2], axis=-1) - D_P
    # Same starts, so Λ_i(0) differs by exactly (9 − 5)·e_T²: the target term's weight.
    np.testing.assert_allclose(b.cost - base.cost, 4.0 * e_t**2, rtol=1e-5)
    np.testing.assert_array_equal(e_t, e_t0)
    a = np.zeros((4, 3, 2), np.float32)
    r, r0 = b.step(a)[1].copy(), base.step(a)[1].copy()
    np.testing.assert_allclose(r, -0.1 * b.cost, rtol=1e-5)
    assert not np.allclose(r, r0)
    for cls in (PSOExpert, APFExpert, MPCExpert):
        ex = cls(b, seed=0)
        assert ex.planner_config["cost"]["rho"] == 9.0, cls
        np.testing.assert_array_equal(ex.act(b.obs), b.expert_actions(cls.name))
    assert not np.array_equal(b.expert_actions("pso"), base.expert_actions("pso"))
    # The planners' copy of the cost is not a second setting.
    with pytest.raises(uav_env.ConfigError, match="one cost serves"):
        b.set_planner_config(cost={"rho": 1.0})
    with pytest.raises(uav_env.ConfigError, match="one cost serves"):
        PSOExpert(b, planner={"cost": {"rho": 1.0}})
    # Planner sections are configuration like any other, and survive into experts.
    b.set_planner_config(pso={"particles": 12})
    assert b.config["pso"]["particles"] == 12
    assert PSOExpert(b).planner_config["pso"]["particles"] == 12
    c = uav_env.FleetBatch(1, pso={"particles": 40}, mpc={"horizon": 5})
    assert c.config["pso"]["particles"] == 40 and c.planner_config["mpc"]["horizon"] == 5
    assert c.planner_config["planar"] is True
    assert uav_env.FleetBatch(1, planning_3d=True).planner_config["planar"] is False


# --- 3-D planning (SPEC §4 [choice]: h_z bounded by the norm cap, the floor clearance) -------


def _held_h(b: uav_env.FleetBatch) -> np.ndarray:
    """The displacement each agent holds (E, n, 3), from the observation's last_h."""
    return b.obs[..., b.obs_fields["last_h"]].astype(np.float64)


def test_3d_action_maps_a_z_to_h_max_and_caps_the_norm() -> None:
    b = uav_env.FleetBatch(1, seed=0, planning_3d=True)
    h_max = b.config["cost"]["h_max"]
    b.step(np.array([[[1, 1, 1], [0, 0, 1], [0.5, -0.5, 0]]], np.float32))
    h = _held_h(b)[0]
    np.testing.assert_allclose(np.linalg.norm(h[0]), h_max, rtol=1e-6)  # (0.4, 0.4, 0.7) capped
    np.testing.assert_allclose(h[1], [0, 0, h_max], atol=1e-7)  # a_z = 1 climbs h_max, not 0.4
    np.testing.assert_allclose(h[2], [0.2, -0.2, 0], atol=1e-7)  # x/y keep ±0.4·a


def test_3d_pso_steps_reach_h_max_and_keep_the_floor_clearance() -> None:
    # The audit's case: fixed_target, seed 0, where 3-D planning landed 6 of 24 drones.
    b = uav_env.FleetBatch(8, seed=0, planning_3d=True, autoreset="disabled")
    h_max, floor = b.config["cost"]["h_max"], b.config["sim"]["min_altitude"]
    assert floor == 0.5
    longest, lowest = 0.0, np.inf
    for _ in range(150):
        b.step(b.expert_actions("pso"))
        live = b.status == 0
        longest = max(longest, float(np.linalg.norm(_held_h(b), axis=-1)[live].max()))
        lowest = min(lowest, float(b.position[..., 2][live].min()))
    assert h_max - 1e-3 < longest <= h_max + 1e-6, longest
    assert (b.status == 0).all(), "a drone touched down"
    # The position loop overshoots the held reference by a few mm at most.
    assert lowest >= floor - 0.02, lowest


def test_floor_clearance_is_validated_and_changes_nothing_in_2d() -> None:
    assert uav_env.resolved_config()["sim"]["min_altitude"] == 0.5
    for bad in (-0.1, float("nan"), float("inf")):
        with pytest.raises(uav_env.ConfigError, match=r"sim\.min_altitude"):
            uav_env.FleetBatch(1, sim={"min_altitude": bad})
    with pytest.raises(uav_env.ConfigError, match=r"above sim\.min_altitude"):
        uav_env.FleetBatch(1, sim={"min_altitude": 12.0})
    # 2-D planning holds the altitude: a clearance even above it changes no trajectory.
    a = uav_env.FleetBatch(2, seed=1, num_threads=1)
    c = uav_env.FleetBatch(2, seed=1, num_threads=1, sim={"min_altitude": 3.0})
    for _ in range(40):
        act = a.expert_actions("pso")
        np.testing.assert_array_equal(act, c.expert_actions("pso"))
        a.step(act)
        c.step(act)
        np.testing.assert_array_equal(a.position, c.position)
    # In 3-D the same clearance lifts every reference: the drones climb.
    d = uav_env.FleetBatch(1, seed=1, planning_3d=True, sim={"min_altitude": 3.0})
    for _ in range(30):
        d.step(np.zeros((1, 3, 3), np.float32))
    assert (d.position[..., 2] > 2.5).all(), d.position[..., 2]


def test_3d_planning_settles_by_default_and_converges() -> None:
    # SPEC §4 [choice]: a 3-D triangle tilts on its sphere and rests against the clearance
    # short of its spacing; stopping on entering the dead-band left 10 of 16 such runs
    # unconverged, settling inside it (the swarms' rule) converges them.
    assert uav_env.resolved_config(planning_3d=True)["pso"]["settle"] == 0.03
    assert uav_env.resolved_config()["pso"]["settle"] == 0.0  # the paper's 2-D stop for n ≤ 3
    kept = uav_env.resolved_config(planning_3d=True, pso={"settle": 0.0})
    assert kept["pso"]["settle"] == 0.0
    m = run_metrics(simulate("pso", "fixed_target", 8, 0, planning_3d=True))
    assert m.converged.all(), m.t_c
    assert (m.collisions == 0).all()
