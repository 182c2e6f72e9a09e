"""The fleet's state as a value: snapshot/restore of a FleetBatch or one fleet, and every env
facade pickling and deep-copying mid-episode with an exact continuation."""

from __future__ import annotations

import copy
import hashlib
import pickle

import gymnasium
import numpy as np
import pytest

import uav_env
from uav_env import FleetBatch, StateError


def _actions(rng: np.random.Generator, b: FleetBatch, steps: int) -> list[np.ndarray]:
    # Slightly beyond [-1, 1] so clipping is exercised too.
    shape = (b.num_fleets, b.n_agents, b.action_dim)
    return [rng.uniform(-1.2, 1.2, shape).astype(np.float32) for _ in range(steps)]


def _digest(b: FleetBatch, actions: list[np.ndarray]) -> str:
    h = hashlib.sha256()
    for a in actions:
        obs, rew, term, trunc = b.step(a)
        for x in (obs, rew, term, trunc, b.done, b.position):
            h.update(np.ascontiguousarray(x).tobytes())
    return h.hexdigest()


def test_restore_after_137_steps_continues_bit_identically_for_any_thread_count() -> None:
    rng = np.random.default_rng(0)
    b = FleetBatch(16, "disturbance", seed=3, num_threads=2)
    before = _actions(rng, b, 137)
    episodes_before = 0
    for a in before:
        b.step(a)
        episodes_before += int(b.done.sum())
    state = b.get_state()
    after = _actions(rng, b, 500)
    reference = _digest(b, after)
    assert episodes_before + 1 > 0
    for threads in (1, 2, 8):
        c = FleetBatch(16, "disturbance", seed=99, num_threads=threads)
        c.set_state(state)
        assert c.seed == 3
        assert _digest(c, after) == reference, f"{threads} threads"
    # And back into the original, mid-way through its own future.
    b.set_state(state)
    assert _digest(b, after) == reference


def test_the_continuation_crosses_autoresets_and_gusts() -> None:
    # 637 steps of a 300-step episode: the continuation holds at least one autoreset per
    # fleet, and the disturbance streams (gusts, kicks) are part of the state.
    b = FleetBatch(4, "disturbance", seed=1, num_threads=1, autoreset="same_step")
    rng = np.random.default_rng(1)
    for a in _actions(rng, b, 137):
        b.step(a)
    s = b.get_state()
    acts = _actions(rng, b, 500)
    ends = 0
    for a in acts:
        b.step(a)
        ends += int(b.done.sum())
    assert ends >= 4
    final = b.final_obs.copy()
    b.set_state(s)
    for a in acts:
        b.step(a)
    np.testing.assert_array_equal(b.final_obs, final)


def _same_step_restores() -> dict:
    def fresh(b: FleetBatch) -> FleetBatch:
        c = FleetBatch(4, "disturbance", seed=99, num_threads=2, **_SHORT)
        c.set_state(b.get_state())
        return c

    def one_fleet(b: FleetBatch) -> FleetBatch:
        c = FleetBatch(4, "disturbance", seed=99, num_threads=1, **_SHORT)
        for i in range(4):
            c.set_fleet_state(i, b.get_fleet_state(i))
        return c

    return {"set_state": fresh, "set_fleet_state": one_fleet, **COPIERS}


_SHORT = {"autoreset": "same_step", "sim": {"episode_time": 2.0}}


@pytest.mark.parametrize("how", ["set_state", "set_fleet_state", "pickle", "deepcopy"])
def test_a_restored_same_step_batch_keeps_the_last_endings_final_rows(how: str) -> None:
    # Between two endings a fleet's final_obs/final_infos() row still shows its last ending
    # (the buffers are only written when a fleet ends). A restore rewrote those rows only for
    # fleets that had just ended, so a copy taken mid-episode showed zeros there until its
    # next ending: the copy's outputs differed from the original's.
    b = FleetBatch(4, "disturbance", seed=1, num_threads=1, **_SHORT)
    rng = np.random.default_rng(1)
    for a in _actions(rng, b, 27):  # one ending at step 20, then mid-way through episode 2
        b.step(a)
    assert not b.done.any()
    c = _same_step_restores()[how](b)
    for step in range(25):  # through the next ending (step 40)
        np.testing.assert_array_equal(c.final_obs, b.final_obs, err_msg=f"step {step}")
        ours = c.final_infos()
        for k, v in b.final_infos().items():
            np.testing.assert_array_equal(ours[k], v, err_msg=f"{k} at step {step}")
        a = _actions(rng, b, 1)[0]
        b.step(a)
        c.step(a)


def test_restored_outputs_equal_the_snapshot_moment() -> None:
    b = FleetBatch(3, "member_failure", seed=2, num_threads=1)
    for a in _actions(np.random.default_rng(2), b, 40):
        b.step(a)
    s = b.get_state()
    seen = {k: getattr(b, k).copy() for k in ("obs", "position", "status", "metrics", "time")}
    pso = b.expert_actions("pso")
    b.step(np.zeros((3, 3, 2), np.float32))
    b.set_state(s)
    for k, v in seen.items():
        np.testing.assert_array_equal(getattr(b, k), v, err_msg=k)
    np.testing.assert_array_equal(b.expert_actions("pso"), pso)


def test_a_cloned_fleet_replays_its_source() -> None:
    b = FleetBatch(4, "disturbance", seed=5, num_threads=1)
    rng = np.random.default_rng(5)
    for a in _actions(rng, b, 25):
        b.step(a)
    b.set_fleet_state(2, b.get_fleet_state(0))
    for a in _actions(rng, b, 300):
        a[2] = a[0]
        obs, rew, _, _ = b.step(a)
        np.testing.assert_array_equal(obs[2], obs[0])
        np.testing.assert_array_equal(rew[2], rew[0])
    assert not np.array_equal(b.position[1], b.position[0])


@pytest.mark.parametrize(
    ("other", "message"),
    [
        ({"n_agents": 5}, "n_agents = 5"),
        ({"scenario": "member_failure"}, "`failures` section differs"),
        ({"pso": {"particles": 10}}, "`pso` section differs"),
        ({"num_fleets": 3}, "holds 3 fleets"),
    ],
)
def test_a_state_from_another_configuration_is_rejected(other: dict, message: str) -> None:
    b = FleetBatch(2, "fixed_target", seed=0, num_threads=1)
    b.step(np.full((2, 3, 2), 0.3, np.float32))
    mine = b.get_state()
    kwargs = {"num_fleets": 2, "scenario": "fixed_target", "seed": 0, "num_threads": 1, **other}
    foreign = FleetBatch(**kwargs).get_state()
    with pytest.raises(StateError, match=message):
        b.set_state(foreign)
    assert b.get_state() == mine, "a rejected state changed the batch"


def test_broken_states_are_rejected() -> None:
    b = FleetBatch(2, seed=0, num_threads=1)
    s = b.get_state()
    for bad, message in [
        (b"", "not a uav_env state"),
        (s[: len(s) // 3], "not a uav_env state"),
        (b"\xa1\x01\x02", "not a uav_env state"),
    ]:
        with pytest.raises(StateError, match=message):
            b.set_state(bad)
    with pytest.raises(uav_env.InputTypeError, match="bytes"):
        b.set_state("a string")  # type: ignore[arg-type]
    with pytest.raises(StateError, match="out of range"):
        b.get_fleet_state(2)
    with pytest.raises(StateError, match="one fleet"):
        b.set_fleet_state(0, s)
    assert b.get_state() == s


def test_any_corrupted_byte_is_refused_and_the_batch_continues_unchanged() -> None:
    # Every byte of a snapshot is covered: a changed value that still decodes (a NaN
    # position, a flipped mantissa bit) must not reach an observation.
    rng = np.random.default_rng(4)
    b = FleetBatch(2, scenario="disturbance", seed=3, num_threads=1)
    twin = FleetBatch(2, scenario="disturbance", seed=3, num_threads=1)
    warm = _actions(rng, b, 25)
    for a in warm:
        b.step(a)
        twin.step(a)
    restores = [
        (b.get_state(), b.set_state),
        (b.get_fleet_state(1), lambda x: b.set_fleet_state(0, x)),
    ]
    for state, restore in restores:
        for k in rng.choice(len(state), size=30, replace=False):
            bad = bytearray(state)
            bad[k] ^= 1 << int(rng.integers(8))
            with pytest.raises(StateError):
                restore(bytes(bad))
    rest = _actions(rng, b, 30)
    assert _digest(b, rest) == _digest(twin, rest)


def _continues(make, step, copier, steps: int = 60, warm: int = 30) -> None:
    """`copier(env)` mid-episode, then the same actions on both: the same results."""
    env = make()
    rng = np.random.default_rng(11)
    for _ in range(warm):
        step(env, rng)
    twin = copier(env)
    rng_a = np.random.default_rng(12)
    rng_b = np.random.default_rng(12)
    for _ in range(steps):
        ra, rb = step(env, rng_a), step(twin, rng_b)
        _assert_same(ra, rb)


def _assert_same(a, b) -> None:
    if isinstance(a, dict):
        assert a.keys() == b.keys()
        for k in a:
            _assert_same(a[k], b[k])
    elif isinstance(a, (tuple, list)):
        assert len(a) == len(b)
        for x, y in zip(a, b, strict=True):
            _assert_same(x, y)
    else:
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


COPIERS = {"deepcopy": copy.deepcopy, "pickle": lambda e: pickle.loads(pickle.dumps(e))}


@pytest.mark.parametrize("how", COPIERS)
def test_fleet_batch_copies_continue(how: str) -> None:
    def make() -> FleetBatch:
        return FleetBatch(3, "disturbance", seed=4, num_threads=1, sim={"heading": 0.5})

    def step(b: FleetBatch, rng: np.random.Generator):
        b.step(rng.uniform(-1, 1, (3, 3, 2)).astype(np.float32))
        return b.obs.copy(), b.reward.copy(), b.done.copy(), b.expert_actions("pso")

    _continues(make, step, COPIERS[how])


@pytest.mark.parametrize("how", COPIERS)
def test_parallel_env_copies_continue(how: str) -> None:
    def make():
        e = uav_env.parallel_env("member_failure", seed=0)
        e.reset(seed=0)
        return e

    def step(e, rng):
        if not e.agents:
            return e.reset()
        acts = {a: rng.uniform(-1, 1, 2).astype(np.float32) for a in e.agents}
        return e.step(acts)

    _continues(make, step, COPIERS[how])


@pytest.mark.parametrize("how", COPIERS)
def test_aec_env_copies_continue(how: str) -> None:
    def make():
        e = uav_env.env("member_failure", seed=0)
        e.reset(seed=0)
        return e

    def step(e, rng):
        a = e.agent_selection
        obs, rew, term, trunc, info = e.last()
        act = None if term or trunc else rng.uniform(-1, 1, 2).astype(np.float32)
        e.step(act)
        if not e.agents:
            e.reset()
        return a, obs, rew, term, trunc, e.agent_selection

    _continues(make, step, COPIERS[how], steps=150, warm=50)


@pytest.mark.parametrize("how", COPIERS)
def test_gym_envs_copy_continue(how: str) -> None:
    def make():
        e = gymnasium.make("uav_env/Disturbance-v0").unwrapped
        e.reset(seed=0)
        return e

    def step(e, rng):
        out = e.step(rng.uniform(-1, 1, e.action_space.shape).astype(np.float32))
        if out[2] or out[3]:
            e.reset()
        return out[:4], e.action_space.sample()

    _continues(make, step, COPIERS[how])

    def make_vec():
        v = gymnasium.make_vec(
            "uav_env/Disturbance-v0", num_envs=3, vectorization_mode="vector_entry_point"
        )
        v.reset(seed=0)
        return v

    def step_vec(v, rng):
        return v.step(rng.uniform(-1, 1, v.action_space.shape).astype(np.float32))[:4]

    _continues(make_vec, step_vec, COPIERS[how])


@pytest.mark.parametrize("how", COPIERS)
def test_sb3_vec_env_copies_continue(how: str) -> None:
    pytest.importorskip("stable_baselines3", reason="the [sb3] extra is not installed")

    def make():
        v = uav_env.vec_env(2, "disturbance", seed=0)
        v.seed(7)
        v.reset()
        return v

    def step(v, rng):
        obs, rew, done, infos = v.step(rng.uniform(-1, 1, (v.num_envs, 2)).astype(np.float32))
        return obs, rew, done, [i.get("terminal_observation", 0) for i in infos]

    _continues(make, step, COPIERS[how], steps=320)
