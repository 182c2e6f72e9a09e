"""FleetBatch: determinism, bad input, robustness and scenario behaviour of the Rust core."""

from __future__ import annotations

import copy
import hashlib
import pickle

import numpy as np
import pytest

import uav_env
from uav_env import FleetBatch


def random_actions(b: FleetBatch, rng: np.random.Generator) -> np.ndarray:
    return rng.uniform(-1, 1, (b.num_fleets, b.n_agents, b.action_dim)).astype(np.float32)


def run_digest(num_threads: int, steps: int = 1000) -> tuple[str, int]:
    """Hash of every observation over `steps` steps with autoresets, and the episode count."""
    b = FleetBatch(
        8,
        scenario="disturbance",
        n_agents=3,
        seed=2024,
        num_threads=num_threads,
        episode_time=5.0,  # 50 steps: 20 episodes per fleet in 1000 steps
    )
    rng = np.random.default_rng(7)
    h = hashlib.sha256(b.reset(seed=2024).tobytes())
    episodes = 0
    for _ in range(steps):
        obs, rew, term, trunc = b.step(random_actions(b, rng))
        h.update(obs.tobytes())
        h.update(rew.tobytes())
        episodes += int(b.done.sum())
    return h.hexdigest(), episodes


def test_bit_identical_for_any_thread_count() -> None:
    digests = {t: run_digest(t) for t in (1, 2, 8)}
    (d1, e1), (d2, _), (d8, _) = digests[1], digests[2], digests[8]
    assert e1 >= 8 * 19, f"expected autoresets, saw {e1} episode ends"
    assert d1 == d2 == d8


def test_seed_controls_everything(rng: np.random.Generator) -> None:
    a = FleetBatch(4, scenario="disturbance", seed=1, num_threads=1)
    b = FleetBatch(4, scenario="disturbance", seed=1, num_threads=2)
    c = FleetBatch(4, scenario="disturbance", seed=2, num_threads=1)
    assert np.array_equal(a.obs, b.obs)
    assert not np.array_equal(a.obs, c.obs)
    acts = random_actions(a, rng)
    for _ in range(20):
        oa = a.step(acts)[0].copy()
        ob = b.step(acts)[0].copy()
        assert np.array_equal(oa, ob)
    # Reseeding restarts the streams: the first observation repeats.
    first = FleetBatch(4, scenario="disturbance", seed=1).obs.copy()
    assert np.array_equal(a.reset(seed=1), first)


def test_fleets_are_independent_of_batch_size() -> None:
    small = FleetBatch(2, scenario="disturbance", seed=5, num_threads=1)
    big = FleetBatch(16, scenario="disturbance", seed=5, num_threads=2)
    acts = np.zeros((16, 3, 2), np.float32)
    for _ in range(30):
        small.step(acts[:2])
        big.step(acts)
    assert np.array_equal(small.obs, big.obs[:2])


# Configurations off the default path, each with 3 s episodes (two autoresets in 70 steps) and
# the policy it is flown with: PSO draws from the planner streams, which copies must carry; the
# thrust_rates mode takes no expert; APF keeps the 192-drone swarm fast.
_OFF_DEFAULT = {
    "comm": (
        {"n_agents": 6, "comm": {"range": 4.0, "dropout": 0.2, "latency": 2, "range_noise": 0.1}},
        "pso",
    ),
    "planning_3d_f64": ({"sim": {"planning_3d": True, "precision": "f64"}}, "pso"),
    "randomised_gusts": (
        {
            "scenario": "disturbance",
            "randomize": {"mass": 0.3, "inertia": 0.3, "thrust": 0.2},
            "disturbance": {"impulse_rate": 1.0, "gust_rate": 0.5, "wind_std": 1.0},
        },
        "pso",
    ),
    "failures_same_step": (
        {
            "scenario": "member_failure",
            "n_agents": 5,
            "autoreset": "same_step",
            "failures": [
                {"agent": 0, "time": 1.0},
                {"agent": 3, "time": 2.5},
                {"agent": 4, "time": 0.0},
            ],
        },
        "pso",
    ),
    "random_walk_target": (
        {
            "scenario": "moving_target",
            "target": {"kind": "random_walk", "speed": 0.5, "tau": 2.0, "radius": 3.0},
        },
        "pso",
    ),
    "thrust_rates_lag_yaw": (
        {"sim": {"action_mode": "thrust_rates", "motor_tau": 0.03}, "start": {"random_yaw": True}},
        "random",
    ),
    "swarm_192": ({"n_agents": 192, "comm": {"dropout": 0.2, "range_noise": 0.1}}, "apf"),
}


def _fleet_digests(
    config: dict, policy: str, fleets: int, threads: int, steps: int, perturb: bool = False
) -> tuple[list[list[str]], list[str]]:
    """Per step, a digest of each fleet's actions and outputs; and, with `perturb`, the same
    run read, copied and restored on the way (what must not change it), plus fleet 3 moved
    into a batch of one at step 35 (its digests are the second result)."""
    kw = dict(config)
    scenario, n = kw.pop("scenario", "fixed_target"), kw.pop("n_agents", 3)
    kw["sim"] = {**kw.get("sim", {}), "episode_time": 3.0}

    def make(e: int, seed: int, t: int) -> FleetBatch:
        return FleetBatch(e, scenario, n, seed=seed, num_threads=t, **kw)

    def act(b: FleetBatch, rngs: list[np.random.Generator]) -> np.ndarray:
        if policy != "random":
            return b.expert_actions(policy)
        # One generator per fleet, so a fleet's actions do not depend on the batch size.
        return np.stack([r.uniform(-1.1, 1.1, (n, b.action_dim)) for r in rngs]).astype(np.float32)

    def digest(b: FleetBatch, a: np.ndarray, i: int) -> str:
        h = hashlib.sha256()
        final = b.final_obs[i] if b.done[i] else b""
        for x in (a[i], b.obs[i], b.reward[i], b.terminated[i], b.truncated[i], b.position[i]):
            h.update(np.ascontiguousarray(x).tobytes())
        h.update(final)
        h.update(np.ascontiguousarray(b.metrics[i]).tobytes())
        return h.hexdigest()

    b = make(fleets, 3, threads)
    rngs = [np.random.default_rng([7, f]) for f in range(fleets)]
    out: list[list[str]] = []
    clone: list[str] = []
    one: FleetBatch | None = None
    one_rngs: list[np.random.Generator] = []
    for t in range(steps):
        if perturb:
            # Reads, snapshots and (deterministic) expert calls between steps draw from no
            # stream the trajectory uses.
            for read in (b.infos, b.final_infos, b.global_state, b.get_state):
                read()
            _ = (b.config, b.planner_config, b.metrics, b.dead_band, b.get_fleet_state(0))
            if policy != "random":
                b.expert_actions("apf")
            if t == 25:
                b = pickle.loads(pickle.dumps(b))
            if t == 50:
                c = make(fleets, 99, 2)
                c.set_state(b.get_state())
                b = c
            if t == 35:
                one = make(1, 99, 1)
                one.set_fleet_state(0, b.get_fleet_state(3))
                one_rngs = [copy.deepcopy(rngs[3])]
        if one is not None:
            a1 = act(one, one_rngs)
            one.step(a1)
            clone.append(digest(one, a1, 0))
        a = act(b, rngs)
        b.step(a)
        out.append([digest(b, a, i) for i in range(fleets)])
    return out, clone


@pytest.mark.parametrize("name", list(_OFF_DEFAULT))
def test_off_default_configurations_ignore_threads_copies_calls_and_batch_size(name: str) -> None:
    config, policy = _OFF_DEFAULT[name]
    steps = 40 if name == "swarm_192" else 70
    fleets = 4 if name == "swarm_192" else 6
    ref, _ = _fleet_digests(config, policy, fleets, 1, steps)
    # Three threads (on any core count), copies, restores and extra calls on the way.
    seen, clone = _fleet_digests(config, policy, fleets, 3, steps, perturb=True)
    assert seen == ref
    # Fleet 3 moved into a batch of one replays its source.
    assert clone == [row[3] for row in ref[35:]]
    # Fleets keep their trajectories in a smaller batch (streams are keyed by fleet index).
    small, _ = _fleet_digests(config, policy, 4 if fleets > 4 else 3, 2, steps)
    assert [row[: len(small[0])] for row in ref] == small


def test_float64_and_non_contiguous_actions_are_converted(rng: np.random.Generator) -> None:
    a = FleetBatch(3, seed=3, num_threads=1)
    b = FleetBatch(3, seed=3, num_threads=1)
    acts = random_actions(a, rng)
    wide = np.zeros((3, 3, 4), np.float64)
    wide[..., ::2] = acts  # a strided float64 view holding the same values
    strided = wide[..., ::2]
    assert not strided.flags.c_contiguous
    for _ in range(5):
        oa = a.step(acts)[0].copy()
        ob = b.step(strided)[0].copy()
        assert np.array_equal(oa, ob)


class TestBadInput:
    """Each rejected call raises from the UavEnvError tree and leaves the state untouched."""

    def twin(self) -> tuple[FleetBatch, FleetBatch]:
        return FleetBatch(2, seed=11, num_threads=1), FleetBatch(2, seed=11, num_threads=1)

    def assert_unchanged(self, bad: FleetBatch, good: FleetBatch) -> None:
        acts = np.full((2, 3, 2), 0.3, np.float32)
        ob, rb, _, _ = (x.copy() for x in bad.step(acts))
        og, rg, _, _ = (x.copy() for x in good.step(acts))
        assert np.array_equal(ob, og) and np.array_equal(rb, rg)

    @pytest.mark.parametrize(
        ("actions", "exc", "message"),
        [
            (np.zeros((2, 3)), uav_env.ShapeError, "expected (2, 3, 2)"),
            (np.zeros((3, 3, 2)), uav_env.ShapeError, "has shape (3, 3, 2), expected (2, 3, 2)"),
            (np.zeros((2, 3, 3)), uav_env.ShapeError, "expected (2, 3, 2)"),
            (np.full((2, 3, 2), np.nan), uav_env.NonFiniteError, "NaN or inf"),
            (np.full((2, 3, 2), np.inf), uav_env.NonFiniteError, "expected finite"),
            (np.full((2, 3, 2), "a"), uav_env.InputTypeError, "must be numeric"),
        ],
    )
    def test_bad_actions(self, actions: np.ndarray, exc: type, message: str) -> None:
        bad, good = self.twin()
        bad.step(np.zeros((2, 3, 2), np.float32))
        good.step(np.zeros((2, 3, 2), np.float32))
        with pytest.raises(exc) as info:
            bad.step(actions)
        assert message in str(info.value)
        assert isinstance(info.value, uav_env.UavEnvError)
        self.assert_unchanged(bad, good)

    def test_nan_in_one_element_is_located(self) -> None:
        bad, good = self.twin()
        a = np.zeros((2, 3, 2), np.float32)
        a[1, 2, 0] = np.nan
        with pytest.raises(ValueError, match="flat index 10"):
            bad.step(a)
        self.assert_unchanged(bad, good)

    def test_unknown_scenario_lists_valid_names(self) -> None:
        with pytest.raises(uav_env.UnknownScenarioError) as info:
            FleetBatch(1, scenario="fixed")
        msg = str(info.value)
        assert isinstance(info.value, ValueError)
        for name in uav_env.SCENARIOS:
            assert name in msg

    @pytest.mark.parametrize(
        ("config", "message"),
        [
            ({"sim_dtt": 0.01}, "unexpected keyword argument 'sim_dtt'; did you mean 'sim_dt'"),
            ({"gains": {"zetta": 1.0}}, "unknown field `zetta`"),
            ({"sim_dt": -1.0}, "sim.sim_dt = -1 must be a finite number in [1e-5, 0.02]"),
            ({"plan_dt": 0.1234}, "plan_dt = 0.1234 must be a whole multiple"),
            ({"airframe": "dji"}, "valid airframes are: ardrone2, cf2x"),
            ({"cost": {"rho": "big"}}, "invalid type"),
            ({"cost": {"h_min": 0.9}}, "cost.h_min = 0.9 must be <= cost.h_max"),
            ({"failures": [{"agent": 5, "time": 1.0}]}, "failures[0].agent = 5 does not exist"),
            ({"target": {"kind": "spiral"}}, "unknown variant `spiral`"),
            ({"start_min_separation": 9.0}, "do not fit in the start square"),
            ({"action_mode": "rpm"}, "unknown variant `rpm`"),
            ({"action_penalty": -0.1}, "action_penalty"),
        ],
    )
    def test_bad_config(self, config: dict, message: str) -> None:
        with pytest.raises(uav_env.ConfigError) as info:
            FleetBatch(1, **config)
        assert message in str(info.value)
        assert isinstance(info.value, ValueError)

    @pytest.mark.parametrize(
        ("kwargs", "exc", "message"),
        [
            ({"num_fleets": 0}, uav_env.ConfigError, "num_fleets = 0 must be in [1, 1048576]"),
            ({"num_fleets": 2.5}, uav_env.InputTypeError, "num_fleets must be an int"),
            ({"n_agents": 0}, uav_env.ConfigError, "n_agents = 0 must be in [1, 1024]"),
            ({"num_threads": 0}, uav_env.ConfigError, "num_threads = 0"),
            ({"seed": -1}, uav_env.ConfigError, "seed = -1 must be in [0, 2**64)"),
            ({"seed": "x"}, uav_env.InputTypeError, "seed must be an int"),
            ({"autoreset": "sometimes"}, uav_env.ConfigError, "valid modes are"),
        ],
    )
    def test_bad_constructor_arguments(self, kwargs: dict, exc: type, message: str) -> None:
        with pytest.raises(exc) as info:
            FleetBatch(**kwargs)
        assert message in str(info.value)

    def test_bad_reset_mask(self) -> None:
        bad, good = self.twin()
        with pytest.raises(uav_env.ShapeError, match=r"expected \(2,\)"):
            bad.reset_fleets(np.ones(3, bool))
        with pytest.raises(uav_env.InputTypeError, match="booleans"):
            bad.reset_fleets(np.ones(2))
        self.assert_unchanged(bad, good)

    def test_bad_expert_name(self) -> None:
        bad, good = self.twin()
        with pytest.raises(uav_env.ConfigError, match="valid experts are: pso, apf, mpc"):
            bad.expert_actions("rl")
        self.assert_unchanged(bad, good)


def test_million_agent_steps_of_disturbance_stay_finite(rng: np.random.Generator) -> None:
    b = FleetBatch(1024, scenario="disturbance", seed=9, num_threads=2)
    steps = -(-1_000_000 // (1024 * 3))
    for _ in range(steps):
        obs, rew, term, trunc = b.step(random_actions(b, rng))
        assert np.isfinite(obs).all() and np.isfinite(rew).all()
    assert np.isfinite(b.position).all()
    assert steps * 1024 * 3 >= 1_000_000


@pytest.mark.parametrize("threads", [1, 2])
def test_step_writes_the_observations_into_a_trajectory(
    threads: int, rng: np.random.Generator
) -> None:
    # The rollout path: the workers also write step t's observations to traj[:, t]; what
    # they write is what the step returns, nothing else of the trajectory is touched and
    # the batch steps as it would without.
    e, steps = 9, 6
    b = FleetBatch(e, n_agents=4, seed=3, num_threads=threads)
    twin = FleetBatch(e, n_agents=4, seed=3, num_threads=threads)
    b.reset()
    twin.reset()
    traj = np.full((e, steps, 4, b.obs_dim), np.nan, np.float32)
    for t in range(steps - 1):
        a = random_actions(b, rng)
        obs = b._core.step(a, traj, t)[0]
        want = twin.step(a)[0]
        np.testing.assert_array_equal(obs, want)
        np.testing.assert_array_equal(traj[:, t], want)
    assert np.isnan(traj[:, -1]).all()
    assert b.get_state() == twin.get_state()


def test_trajectory_tap_refuses_bad_buffers_without_stepping() -> None:
    b = FleetBatch(4, n_agents=3, seed=0, num_threads=1)
    b.reset()
    before = b.get_state()
    a = np.zeros((4, 3, b.action_dim), np.float32)
    o = b.obs_dim
    good = np.zeros((4, 5, 3, o), np.float32)
    cases = [
        ((np.zeros((4, 5, 3, o + 1), np.float32), 0), uav_env.ShapeError, r"\(4, T, 3, "),
        ((np.zeros((3, 5, 3, o), np.float32), 0), uav_env.ShapeError, "obs_into"),
        ((good, 5), uav_env.ShapeError, "t < T = 5"),
        ((np.zeros((4, 10, 3, o), np.float32)[:, ::2], 0), RuntimeError, "contiguous"),
        ((b._core.obs[:, None], 0), TypeError, "borrowed"),  # the batch's own buffer
    ]
    for args, err, match in cases:
        with pytest.raises(err, match=match):
            b._core.step(a, *args)
        assert b.get_state() == before


def test_zero_actions_hover_in_place() -> None:
    b = FleetBatch(2, seed=4, num_threads=1)
    p0 = b.position.copy()
    for _ in range(100):
        b.step(np.zeros((2, 3, 2), np.float32))
    assert np.abs(b.position - p0).max() < 1e-3
    assert b.alive.all()


def test_constant_displacement_cruises_at_the_paper_speed() -> None:
    """Holding h = 0.4 m ahead every τ: steady speed K_p·h / (K_v + K_p·τ/2) (SPEC §9)."""
    b = FleetBatch(1, n_agents=1, seed=4, num_threads=1, airframe="ardrone2")
    a = np.array([[[1.0, 0.0]]], np.float32)
    for _ in range(60):
        b.step(a)
    kp, kv, tau, h = 4.0, 3.2, 0.1, 0.4
    expected = kp * h / (kv + kp * tau / 2)
    vx = b.velocity[0, 0, 0]
    # Drag (0.05 N·s/m) slows it slightly; the formula ignores it.
    assert 0.9 * expected < vx <= expected * 1.01, (vx, expected)


def test_member_failure_lands_and_leaves_the_fleet() -> None:
    b = FleetBatch(1, scenario="member_failure", seed=3, num_threads=1, autoreset="disabled")
    a = np.zeros((1, 3, 2), np.float32)
    seen_failing = False
    for _k in range(300):
        _, rew, term, trunc = b.step(a)
        t = b.time[0]
        if t < 3.0 - 1e-9:
            assert not term.any()
        else:
            assert term[0, 0] and not term[0, 1:].any()
            assert rew[0, 0] == 0.0
            seen_failing |= b.status[0, 0] == 1
    assert seen_failing
    assert b.status[0, 0] == 2, "the failed member should have landed softly"
    assert b.position[0, 0, 2] == 0.0
    assert b.alive[0].tolist() == [False, True, True]
    assert trunc[0, 1:].all() and not trunc[0, 0]
    assert b.done[0]


def test_switching_target_moves_every_interval() -> None:
    b = FleetBatch(1, scenario="switching_target", seed=3, num_threads=1, autoreset="disabled")
    a = np.zeros((1, 3, 2), np.float32)
    seen = [tuple(b.target_position[0, :2])]
    switch_times = []
    for _ in range(b.max_steps):
        b.step(a)
        p = tuple(b.target_position[0, :2])
        if seen[-1] != p:
            seen.append(p)
            switch_times.append(round(float(b.time[0]), 6))
    assert seen[:4] == [(1.5, 1.5), (-1.5, 1.5), (-1.5, -1.5), (1.5, -1.5)]
    assert switch_times[:3] == [20.0, 40.0, 60.0]


def test_crash_on_leaving_the_arena_is_terminal_and_penalised() -> None:
    b = FleetBatch(1, n_agents=1, seed=1, num_threads=1, arena_half_width=6.0, autoreset="disabled")
    a = np.array([[[1.0, 0.0]]], np.float32)
    crashed_reward = None
    for _ in range(300):
        _, rew, term, _ = b.step(a)
        if term[0, 0]:
            crashed_reward = rew[0, 0]
            break
    assert b.status[0, 0] == 3
    assert crashed_reward is not None and crashed_reward <= -10.0
    assert b.done[0]


def test_effort_and_speed_terms_of_the_reward(rng: np.random.Generator) -> None:
    """action_penalty·‖a‖ (a clipped to [−1, 1]) and speed_penalty·‖v‖ come off the reward of
    a twin env with the same seed; the dynamics are untouched."""
    kw = {"n_agents": 3, "seed": 5, "num_threads": 1}
    plain, shaped = FleetBatch(4, **kw), FleetBatch(4, action_penalty=0.3, speed_penalty=0.2, **kw)
    plain.reset(seed=5)
    shaped.reset(seed=5)
    for _ in range(40):
        a = rng.uniform(-1.5, 1.5, (4, 3, 2)).astype(np.float32)
        o0, r0, _, _ = plain.step(a)
        o1, r1, _, _ = shaped.step(a)
        np.testing.assert_array_equal(o0, o1)
        effort = np.linalg.norm(np.clip(a, -1, 1), axis=-1)
        speed = np.linalg.norm(o1[..., 3:6].astype(np.float64), axis=-1)
        np.testing.assert_allclose(r1, r0 - 0.3 * effort - 0.2 * speed, atol=2e-5)
    assert (r1 < r0).all()


def test_next_step_autoreset_returns_a_fresh_episode() -> None:
    b = FleetBatch(2, seed=8, num_threads=1, episode_time=1.0)
    a = np.zeros((2, 3, 2), np.float32)
    for _ in range(10):
        _, _, _, trunc = b.step(a)
    assert trunc.all() and b.done.all()
    obs, rew, term, trunc = b.step(a)
    assert not b.done.any() and not trunc.any() and not term.any()
    assert (rew == 0).all() and (b.time == 0).all()


def test_same_step_autoreset_keeps_the_final_observation() -> None:
    b = FleetBatch(1, seed=8, num_threads=1, episode_time=1.0, autoreset="same_step")
    a = np.full((1, 3, 2), 0.5, np.float32)
    for _ in range(9):
        last = b.step(a)[0].copy()
    obs, rew, term, trunc = b.step(a)
    assert b.done[0] and trunc.all()
    assert b.time[0] == 0.0
    assert not np.array_equal(b.final_obs, obs)
    # The final observation continues the trajectory: it is close to the previous one.
    f = b.obs_fields["target_offset"]
    assert np.abs(b.final_obs[0, :, f] - last[0, :, f]).max() < 0.2


def test_same_step_autoreset_keeps_the_ending_infos() -> None:
    # A moving target: the reset puts it back at its start, so its ending position is kept.
    kw = {"seed": 8, "num_threads": 1, "episode_time": 1.0}
    b = FleetBatch(2, "moving_target", autoreset="same_step", **kw)
    twin = FleetBatch(2, "moving_target", autoreset="disabled", **kw)
    a = np.full((2, 3, 2), 0.5, np.float32)
    for _ in range(10):
        b.step(a)
        twin.step(a)
    f = b.final_infos()
    assert b.done.all() and (b.time == 0).all()
    assert f.keys() == b.infos().keys()
    assert np.array_equal(f["position"], twin.position)
    assert np.array_equal(f["velocity"], twin.velocity)
    assert np.array_equal(f["target_position"], twin.target_position)
    assert not np.array_equal(b.target_position, twin.target_position)
    assert np.array_equal(f["cost"], twin.cost)
    assert np.array_equal(f["status"], twin.status)
    assert np.allclose(f["time"], 1.0)
    assert np.array_equal(f["d_t"], twin.metrics[:, 0])


def test_config_type_errors_name_the_field() -> None:
    with pytest.raises(uav_env.ConfigError, match=r"gains\.zeta: invalid type"):
        FleetBatch(1, gains={"zeta": "x"})
    with pytest.raises(uav_env.ConfigError, match=r"disturbance\.impulse_rate = -1"):
        FleetBatch(1, disturbance={"impulse_rate": -1})


def test_obs_layout_is_introspectable() -> None:
    b = FleetBatch(1, n_agents=4, seed=0, start_half_width=1.5)
    f = b.obs_fields
    assert b.obs_dim == 20 + 9 * 3
    assert f["attitude"] == slice(6, 10)
    q = b.obs[0, :, f["attitude"]]
    assert np.allclose(np.linalg.norm(q, axis=-1), 1.0)
    assert np.allclose(b.obs[0, :, f["target_distance"]], 1.9)
    # Nearest first, all valid, relative positions consistent with absolute ones.
    rel0 = b.obs[0, 0, f["neighbour_0.rel_pos"]]
    d = np.linalg.norm(b.position[0, 1:, :2] - b.position[0, 0, :2], axis=1)
    assert np.isclose(np.linalg.norm(rel0[:2]), d.min(), atol=1e-5)
    dists = [np.linalg.norm(b.obs[0, 0, f[f"neighbour_{k}.rel_pos"]]) for k in range(3)]
    valid = [b.obs[0, 0, f[f"neighbour_{k}.valid"]][0] for k in range(3)]
    # Slots beyond the 5 m range are empty; the filled ones are sorted.
    filled = [dd for dd, v in zip(dists, valid, strict=True) if v == 1.0]
    assert filled == sorted(filled)


def test_regular_polygon_geometry_and_warnings() -> None:
    b = FleetBatch(1, n_agents=3, seed=0)
    d = b.pair_distances
    assert np.isclose(d[0, 1], 1.9 * np.sqrt(3))
    assert b.warnings == []
    paper = FleetBatch(
        1, n_agents=3, seed=0, pair_distances=[0, 1.732, 2.464, 1.732, 0, 1.732, 2.464, 1.732, 0]
    )
    assert any("circumradius" in w for w in paper.warnings)


def test_infos_have_documented_shapes() -> None:
    b = FleetBatch(3, n_agents=4, seed=0)
    i = b.infos()
    assert i["position"].shape == (3, 4, 3)
    assert i["target_position"].shape == (3, 3)
    assert i["cost"].shape == (3, 4) and (i["cost"] >= 0).all()
    assert i["alive"].dtype == np.bool_ and i["alive"].all()
    assert i["d_t"].shape == (3,)
    assert b.global_state().shape == (3, 4 * 14 + 6)


def test_domain_randomisation_is_seeded_and_changes_the_dynamics() -> None:
    kw = {"n_agents": 1, "num_threads": 1, "randomize": {"mass": 0.3, "thrust": 0.2}}
    a = np.ones((8, 1, 2), np.float32)
    r1, r2 = FleetBatch(8, seed=1, **kw), FleetBatch(8, seed=1, **kw)
    plain = FleetBatch(8, seed=1, n_agents=1, num_threads=1)
    for _ in range(5):
        r1.step(a)
        r2.step(a)
        plain.step(a)
    assert np.array_equal(r1.velocity, r2.velocity)
    # Same starts (the start draws come first in each stream), different drones.
    speed_r = np.linalg.norm(r1.velocity[:, 0], axis=-1)
    speed_p = np.linalg.norm(plain.velocity[:, 0], axis=-1)
    assert np.ptp(speed_p) < 1e-9 < np.ptp(speed_r)


def test_overshoot_is_measured_past_the_ring_from_the_side_a_fleet_starts() -> None:
    # SPEC §7: the overshoot of D_T past d_p. One drone per fleet: a start inside the ring is
    # common (runs 26 and 39 of these 40). The metric took d_p − min D_T from the first
    # sample with D_T <= d_p, so a drone that started 0.66 m from the target and flew out to
    # 1.85 m (never reaching the ring) "overshot" by 1.24 m: its start.
    from uav_env.eval.experiments import run_metrics, simulate

    tr = simulate("pso", "fixed_target", 40, 0, n_agents=1, num_threads=1, episode_time=15.0)
    m = run_metrics(tr)
    dp = tr.target_distance
    inside = tr.d_t[0] < dp
    assert inside.sum() >= 2 and (~inside).sum() >= 30
    for k in np.flatnonzero(inside):
        d = tr.d_t[:, k]
        assert d[0] < dp - 0.5 and d.max() < dp, k  # from well inside, never out past d_p
        assert m.overshoot[k] == 0.0, (k, m.overshoot[k])
    for k in np.flatnonzero(~inside):
        d = tr.d_t[:, k]
        first = np.flatnonzero(d <= dp)
        expected = dp - d[first[0] :].min() if len(first) else 0.0
        assert m.overshoot[k] == pytest.approx(max(0.0, expected), abs=1e-12), k


def test_motor_lag_still_flies_the_formation() -> None:
    b = FleetBatch(4, seed=2, num_threads=1, autoreset="disabled", motor_tau=0.03)
    for _ in range(b.max_steps):
        b.step(b.expert_actions("pso"))
    assert (np.abs(b.metrics[:, 0] - 1.9) < 0.1).all()
    assert b.alive.all()


def test_thrust_rates_mode_hovers_and_turns() -> None:
    b = FleetBatch(1, n_agents=1, seed=0, num_threads=1, action_mode="thrust_rates")
    assert b.action_dim == 4
    p0 = b.position.copy()
    # Zero collective command is T_max/2 = the ardrone2's weight (thrust/weight 2).
    for _ in range(20):
        b.step(np.zeros((1, 1, 4), np.float32))
    assert np.abs(b.position - p0).max() < 1e-3
    # A yaw-rate command of 0.5·max_rate = 1.5 rad/s for 1 s turns the drone by ≈ 1.5 rad.
    for _ in range(10):
        b.step(np.array([[[0.0, 0.0, 0.0, 0.5]]], np.float32))
    q = b.obs[0, 0, b.obs_fields["attitude"]]
    yaw = 2 * np.arctan2(q[3], q[0])
    assert 1.3 < yaw < 1.6, yaw
    with pytest.raises(uav_env.StateError, match="thrust_rates"):
        b.expert_actions("pso")


def test_the_stubs_declare_every_output_of_the_table() -> None:
    # The outputs are defined once (rust/outputs.rs); the stub must type each of them.
    import pathlib
    import re

    from uav_env import _core

    stub = (pathlib.Path(uav_env.__file__).parent / "_core.pyi").read_text()
    declared = set(re.findall(r"def (\w+)\(self\) -> NDArray\[(np\.\w+)\]", stub))
    dtype = {
        "float32": "np.float32",
        "float64": "np.float64",
        "bool": "np.bool_",
        "uint8": "np.uint8",
    }
    b = FleetBatch(2, n_agents=4, num_threads=1)
    for name, dt, _shape in _core.OUTPUTS:
        assert (name, dtype[dt]) in declared, f"_core.pyi lacks the output {name}: {dt}"
        assert getattr(b._core, name).dtype == np.dtype(dt)
    assert b._core.obs.shape == (2, 4, b.obs_dim)
    assert b._core.final_info.shape == (2, 8 * 4 + 3 + _core.N_METRICS + 1)
    with pytest.raises(AttributeError, match="no attribute 'nope'"):
        _ = b._core.nope
