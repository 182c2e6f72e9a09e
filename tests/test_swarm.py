"""Swarms (SPEC §10): geometry for any n, fixed neighbour slots, the communication model, and
the planner on fleets larger than the paper's."""

from __future__ import annotations

import hashlib

import numpy as np
import pytest
from pettingzoo.test import parallel_api_test

import uav_env
from uav_env import ConfigError, FleetBatch
from uav_env.eval.experiments import run_metrics, simulate


def test_the_ring_grows_so_that_neighbours_keep_their_spacing() -> None:
    for n, radius in [(3, 1.9), (6, 1.9), (12, 3.6707), (48, 14.525)]:
        b = FleetBatch(1, n_agents=n, num_threads=1)
        c = b.config
        assert c["geometry"]["target_distance"] == pytest.approx(radius, abs=0.01)
        d = b.pair_distances
        ring = [d[i, (i + 1) % n] for i in range(n)]
        assert min(ring) >= 1.9 - 1e-9
        # The starts fit 1 m apart (any seed: they are rejection-sampled to
        # start.min_separation) and the arena holds the ring and the starts.
        assert c["termination"]["arena_half_width"] > radius + 5
        p = b.position[0, :, :2]
        gaps = np.linalg.norm(p[:, None] - p[None], axis=-1) + np.eye(n) * 9
        assert gaps.min() >= 1.0
    # A fleet of 96 builds (the start square grows) and 192 too.
    assert FleetBatch(1, n_agents=192, num_threads=1).position.shape == (1, 192, 3)


def test_an_impossible_geometry_is_refused_with_a_reason() -> None:
    with pytest.raises(ConfigError, match="within two body radii"):
        FleetBatch(1, n_agents=48, geometry={"target_distance": 1.9})
    with pytest.raises(ConfigError, match="leaves the arena"):
        FleetBatch(1, n_agents=3, geometry={"target_distance": 30.0})


def test_starts_are_numbered_around_the_target() -> None:
    b = FleetBatch(4, n_agents=12, seed=3, num_threads=1)
    rel = b.position[..., :2] - b.target_position[:, None, :2]
    ang = np.arctan2(rel[..., 1], rel[..., 0])
    assert (np.diff(ang, axis=1) > 0).all(), "agents 0..n−1 go round the target"


def test_one_observation_size_for_any_fleet_beyond_seven() -> None:
    dims = {n: FleetBatch(1, n_agents=n, num_threads=1).obs_dim for n in (7, 8, 24, 100)}
    assert set(dims.values()) == {20 + 9 * 6}
    assert FleetBatch(1, n_agents=4, num_threads=1).neighbour_slots == 3
    with pytest.raises(
        ConfigError, match=r"neighbour_slots = 65 must be a whole number in \[0, 64\]"
    ):
        FleetBatch(1, n_agents=80, geometry={"neighbour_slots": 65})


def _slots(b: FleetBatch, e: int, i: int) -> list[tuple[np.ndarray, float]]:
    """(rel_pos, desired) of agent i's valid slots."""
    f = b.obs_fields
    out = []
    for k in range(b.neighbour_slots):
        if b.obs[e, i, f[f"neighbour_{k}.valid"]][0] > 0.5:
            out.append(
                (
                    b.obs[e, i, f[f"neighbour_{k}.rel_pos"]],
                    float(b.obs[e, i, f[f"neighbour_{k}.desired"]][0]),
                )
            )
    return out


def test_only_neighbours_within_range_are_observed_and_costed() -> None:
    b = FleetBatch(3, n_agents=9, seed=1, num_threads=1, comm={"range": 2.5})
    rng = np.random.default_rng(0)
    for _ in range(20):
        b.step(rng.uniform(-1, 1, (3, 9, 2)).astype(np.float32))
    d_p = b.config["geometry"]["target_distance"]
    rho, sigma, c = (b.config["cost"][k] for k in ("rho", "sigma", "c"))
    for e in range(3):
        p = b.position[e, :, :2]
        for i in range(9):
            dist = np.linalg.norm(p - p[i], axis=-1)
            near = sorted((dist[j], j) for j in range(9) if j != i and dist[j] <= 2.5)
            seen = _slots(b, e, i)
            assert len(seen) == min(len(near), b.neighbour_slots)
            for (rel, _), (_d, j) in zip(seen, near, strict=False):
                np.testing.assert_allclose(rel[:2], p[j] - p[i], atol=1e-5)
            # Λ_i(0) of eq. 13 over exactly the observed neighbours (φ = e², a_ij at x_i).
            e_t = np.linalg.norm(b.target_position[e, :2] - p[i]) - d_p
            lam = rho * e_t**2 + sum(
                (1 + np.exp((c - np.linalg.norm(r[:2])) / sigma))
                * (np.linalg.norm(r[:2]) - dij) ** 2
                for r, dij in seen
            )
            assert b.cost[e, i] == pytest.approx(float(lam), rel=1e-4, abs=1e-6)


def test_dropout_hides_a_share_of_the_links() -> None:
    b = FleetBatch(16, n_agents=6, seed=2, num_threads=1, comm={"dropout": 0.3})
    ref = FleetBatch(16, n_agents=6, seed=2, num_threads=1)
    heard = total = 0
    for _ in range(30):
        a = np.zeros((16, 6, 2), np.float32)
        b.step(a)
        ref.step(a)
        np.testing.assert_array_equal(b.position, ref.position)  # the physics is the same
        f = b.obs_fields
        valid = [b.obs[..., f[f"neighbour_{k}.valid"]] for k in range(5)]
        valid0 = [ref.obs[..., f[f"neighbour_{k}.valid"]] for k in range(5)]
        heard += sum(v.sum() for v in valid)
        total += sum(v.sum() for v in valid0)
    assert heard / total == pytest.approx(0.7, abs=0.03)
    # Every message lost: only the target term is left.
    lost = FleetBatch(2, n_agents=6, seed=2, num_threads=1, comm={"dropout": 1.0})
    off = lost.obs[..., lost.obs_fields["target_offset"]][..., :2]
    e_t = np.linalg.norm(off, axis=-1) - lost.config["geometry"]["target_distance"]
    np.testing.assert_allclose(lost.cost, 5.0 * e_t**2, rtol=1e-5)


def test_latency_shows_neighbours_as_they_were() -> None:
    k = 3
    b = FleetBatch(1, n_agents=4, seed=4, num_threads=1, comm={"latency": k})
    rng = np.random.default_rng(1)
    past = [b.position[0].copy()]
    for _ in range(12):
        b.step(rng.uniform(-1, 1, (1, 4, 2)).astype(np.float32))
        past.append(b.position[0].copy())
        then = past[max(0, len(past) - 1 - k)]
        now = past[-1]
        for rel, _ in _slots(b, 0, 0):
            # Some neighbour's position k periods ago, relative to agent 0 now.
            errs = np.linalg.norm(then[1:, :2] - now[0, :2] - rel[:2], axis=-1)
            assert errs.min() < 1e-5


def test_range_noise_has_the_configured_spread() -> None:
    b = FleetBatch(32, n_agents=3, seed=5, num_threads=1, comm={"range_noise": 0.1})
    rel = b.obs[..., b.obs_fields["neighbour_0.rel_pos"]][..., :2]
    p = b.position[..., :2]
    # Agent 0's nearest neighbour is one of the two others: the smaller error is the noise.
    err = np.minimum(
        np.linalg.norm(rel[:, 0] - (p[:, 1] - p[:, 0]), axis=-1),
        np.linalg.norm(rel[:, 0] - (p[:, 2] - p[:, 0]), axis=-1),
    )
    valid = b.obs[:, 0, b.obs_fields["neighbour_0.valid"]][:, 0] > 0.5
    assert valid.sum() >= 20
    # |N(0, σ²I₂)| has mean σ·√(π/2).
    assert err[valid].mean() == pytest.approx(0.1 * np.sqrt(np.pi / 2), rel=0.25)


def test_comm_model_is_identical_for_any_thread_count_and_survives_a_snapshot() -> None:
    comm = {"dropout": 0.3, "latency": 2, "range_noise": 0.05}
    digests = set()
    acts = [
        np.random.default_rng(s).uniform(-1, 1, (8, 12, 2)).astype(np.float32) for s in range(60)
    ]
    for threads in (1, 2, 8):
        b = FleetBatch(8, "disturbance", n_agents=12, seed=6, num_threads=threads, comm=comm)
        h = hashlib.sha256()
        for k, a in enumerate(acts):
            if k == 30:
                state = b.get_state()
            b.step(a)
            h.update(b.obs.tobytes())
        digests.add(h.hexdigest())
    assert len(digests) == 1
    c = FleetBatch(8, "disturbance", n_agents=12, seed=0, num_threads=2, comm=comm)
    c.set_state(state)
    h2 = hashlib.sha256()
    for a in acts[30:]:
        c.step(a)
        h2.update(c.obs.tobytes())
    b.set_state(state)
    h3 = hashlib.sha256()
    for a in acts[30:]:
        b.step(a)
        h3.update(b.obs.tobytes())
    assert h2.hexdigest() == h3.hexdigest()


def _settled(tr) -> np.ndarray:
    """Per run: at the end every live agent is inside the dead-band and every agent holds
    (the last step's actions are all zero)."""
    return (tr.dead_band[-1] | ~tr.alive[-1]).all(-1) & (tr.effort[-1] == 0.0)


def test_swarms_settle_and_the_paper_trio_stops_at_once() -> None:
    """SPEC §10 [choice]: settling inside the dead-band is on for n > 3 only."""
    for n, settle in [(1, 0.0), (3, 0.0), (4, 0.03), (24, 0.03)]:
        assert FleetBatch(1, n_agents=n, num_threads=1).config["pso"]["settle"] == settle
    b = FleetBatch(1, n_agents=3, num_threads=1, pso={"settle": 0.05})
    assert b.config["pso"]["settle"] == 0.05
    with pytest.raises(ConfigError, match=r"pso.settle = 2 must be a finite number in \[0, 1\]"):
        FleetBatch(1, n_agents=6, pso={"settle": 2.0})


@pytest.mark.parametrize("n", [6, 12, 24])
def test_pso_swarm_settles_inside_the_dead_band(n: int) -> None:
    """The Swarms bar: 10 seeded runs of the default geometry and episode, every agent inside
    the dead-band and holding at the end, no collision (benches/swarm_convergence.py checks
    more seeds). Measured: settled by 14 s (n = 6, 12) and 25 s (n = 24); E_F ≤ 0.057 m."""
    tr = simulate("pso", "fixed_target", runs=10, seed=0, n_agents=n)
    m = run_metrics(tr)
    assert m.collisions.sum() == 0 and (tr.d_min > 0.5).all()
    assert _settled(tr).all(), m.in_dead_band
    assert (np.abs(m.final_d_t - tr.target_distance) < 0.01).all()
    # Without settling the rings froze with E_F up to 0.12 (n = 6) and 0.09 m (n = 24).
    assert (m.final_e_f < 0.07).all(), m.final_e_f
    assert m.converged.all()


def _in_ring_order(tr) -> np.ndarray:
    """Per run: the agents' final order around the target is 0..n−1 either way round."""
    rel = tr.position[-1, ..., :2] - tr.target[-1, :, None, :2]
    n = rel.shape[1]
    order = np.argsort(np.arctan2(rel[..., 1], rel[..., 0]), axis=-1)
    step = np.diff(np.concatenate([order, order[:, :1]], axis=1), axis=1) % n
    return (step == 1).all(-1) | (step == n - 1).all(-1)


def test_the_order_guard_is_on_for_swarms_only() -> None:
    """SPEC §10 [choice]: `pso.keep_order` defaults to n > 3; the paper's trio is untouched."""
    for n, on in [(1, False), (3, False), (4, True), (24, True)]:
        assert FleetBatch(1, n_agents=n, num_threads=1).config["pso"]["keep_order"] is on
    b = FleetBatch(1, n_agents=6, num_threads=1, pso={"keep_order": False})
    assert b.config["pso"]["keep_order"] is False
    with pytest.raises(ConfigError, match="keep_order"):
        FleetBatch(1, n_agents=6, pso={"keep_order": "yes"})


def test_ring_neighbours_do_not_swap_places_on_the_approach() -> None:
    """The n = 6 tangles: without the order guard two index neighbours pass each other on the
    approach in 3 of these 10 starts (seed 31) and the hexagon settles with E_F ≈ 0.55 m; with
    it (the default) all 10 settle in index order. Measured over seeds 0–39 and 100–139
    (800 runs): 799 settle with it, 720 without (benches/swarm_convergence.py)."""
    off = simulate("pso", "fixed_target", runs=10, seed=31, n_agents=6, pso={"keep_order": False})
    assert (~_in_ring_order(off)).sum() >= 2
    assert run_metrics(off).final_e_f.max() > 0.4
    tr = simulate("pso", "fixed_target", runs=10, seed=31, n_agents=6)
    m = run_metrics(tr)
    assert _in_ring_order(tr).all()
    assert _settled(tr).all(), m.in_dead_band
    assert m.collisions.sum() == 0
    assert (m.final_e_f < 0.05).all(), m.final_e_f


def test_the_guard_lets_a_hexagon_re_form_around_a_switching_target() -> None:
    """After a jump of 3 m the target is outside the n = 6 ring, so the order seen from it is
    not the ring's: agents that are not between their ring neighbours are free to get there.
    Every run converges on every leg (SPEC §7), no collision."""
    tr = simulate("pso", "switching_target", runs=10, seed=0, n_agents=6)
    m = run_metrics(tr)
    assert m.converged.all(), m.t_c
    assert m.collisions.sum() == 0
    assert _in_ring_order(tr).all()


def test_without_settling_a_24_ring_keeps_hopping() -> None:
    """The paper's immediate stop at n = 24 (pso.settle = 0): the ring freezes with
    Λ_i ≈ Λ_min everywhere and some agents never get inside the dead-band."""
    tr = simulate("pso", "fixed_target", runs=4, seed=0, n_agents=24, pso={"settle": 0.0})
    assert not _settled(tr).any()
    assert (tr.dead_band[-1].mean(-1) < 0.95).all()
    assert run_metrics(tr).collisions.sum() == 0


def test_pso_with_lossy_late_messages_still_forms_the_ring() -> None:
    comm = {"dropout": 0.3, "latency": 2}
    tr = simulate("pso", "fixed_target", runs=10, seed=0, n_agents=6, comm=comm)
    m = run_metrics(tr)
    assert m.collisions.sum() == 0
    assert tr.dead_band[-1].all(-1).sum() >= 8
    assert (np.abs(m.final_d_t - tr.target_distance) < 0.05).all()


def test_member_failures_in_a_swarm() -> None:
    fails = [{"agent": 0, "time": 3.0}, {"agent": 4, "time": 8.0}, {"agent": 8, "time": 15.0}]
    tr = simulate("pso", "member_failure", runs=10, seed=0, n_agents=12, failures=fails)
    m = run_metrics(tr)
    assert m.collisions.sum() == 0
    assert (tr.alive[-1].sum(-1) == 9).all()
    assert (tr.position[-1, :, [0, 4, 8], 2] == 0.0).all(), "the failed members landed"
    dist = np.linalg.norm(tr.position[-1, :, :, :2] - tr.target[-1, :, None, :2], axis=-1)
    assert (np.abs(dist[tr.alive[-1]] - tr.target_distance) < 0.15).all()


def test_parallel_api_with_a_swarm_and_lossy_comm() -> None:
    env = uav_env.parallel_env(
        n_agents=24, comm={"dropout": 0.2, "latency": 1, "range_noise": 0.02}
    )
    parallel_api_test(env, num_cycles=300)


def _heard_counts(b: FleetBatch, steps: int) -> np.ndarray:
    """Per step, per fleet and agent: how many neighbours are heard, under zero actions."""
    f = b.obs_fields
    out = []
    for _ in range(steps):
        b.step(np.zeros((b.num_fleets, b.n_agents, 2), np.float32))
        out.append(sum(b.obs[..., f[f"neighbour_{k}.valid"]][..., 0] for k in range(3)))
    return np.array(out)


def test_each_episode_loses_other_links() -> None:
    """Dropout is drawn per link and period; the step count restarts with every episode, so
    the draws must not repeat from one episode to the next (they did: every episode of a fleet
    lost the same links at the same steps). Everyone is within the range, so only dropout
    decides who is heard. The first episode keeps its draws, and a reset with the seed
    restarts them."""
    comm = {"dropout": 0.5, "range": 60.0}
    b = FleetBatch(2, n_agents=4, seed=7, num_threads=1, autoreset="disabled", comm=comm)
    first = _heard_counts(b, 25)
    b.reset_fleets(np.array([True, True]))
    second = _heard_counts(b, 25)
    assert (first != second).mean() > 0.25, "the second episode repeated the first's losses"
    fresh = FleetBatch(2, n_agents=4, seed=7, num_threads=1, autoreset="disabled", comm=comm)
    np.testing.assert_array_equal(_heard_counts(fresh, 25), first)
    b.reset(seed=7)
    np.testing.assert_array_equal(_heard_counts(b, 25), first)


def test_a_neighbour_reported_beyond_the_range_takes_no_slot() -> None:
    """With range noise, a neighbour within l can be reported beyond it: every planner's cost
    (eq. 1, on the reported position) leaves it out, so the observation must not show it as a
    valid slot either (about 1 % of the valid slots here were beyond l, each costed by
    nobody). The reward's Λ_i(0) is then the cost over exactly the observed slots."""
    b = FleetBatch(16, n_agents=9, seed=3, num_threads=1, comm={"range": 2.5, "range_noise": 0.2})
    d_p = b.config["geometry"]["target_distance"]
    rho, sigma, c = (b.config["cost"][k] for k in ("rho", "sigma", "c"))
    rng = np.random.default_rng(2)
    near_edge = 0
    for _ in range(15):
        b.step(rng.uniform(-1, 1, (16, 9, 2)).astype(np.float32))
        for e in range(16):
            for i in range(9):
                seen = _slots(b, e, i)
                dist = [float(np.linalg.norm(r[:2])) for r, _ in seen]
                assert all(d <= 2.5 + 1e-5 for d in dist), dist
                near_edge += sum(d > 2.3 for d in dist)
                p = b.position[e, i, :2]
                e_t = np.linalg.norm(b.target_position[e, :2] - p) - d_p
                lam = rho * e_t**2 + sum(
                    (1 + np.exp((c - d) / sigma)) * (d - dij) ** 2
                    for d, (_, dij) in zip(dist, seen, strict=True)
                )
                assert b.cost[e, i] == pytest.approx(float(lam), rel=1e-4, abs=1e-6)
    assert near_edge > 50, "the test needs neighbours reported near the range"
