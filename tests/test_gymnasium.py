"""Gymnasium: registered ids, env_checker, and the native VectorEnv's autoreset modes."""

from __future__ import annotations

import pickle
import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from gymnasium.vector import AutoresetMode, SyncVectorEnv

import uav_env
from uav_env.envs.gymnasium import UavGymEnv, UavGymVectorEnv
from uav_env.envs.registration import GYM_IDS, register_envs

register_envs()  # `import uav_env` does this once the package exports it


@pytest.fixture(autouse=True)
def _quiet() -> None:
    warnings.filterwarnings("ignore", message=".*infinity.*")
    warnings.filterwarnings("ignore", message=".*interactive matplotlib backend.*")


def make_vec(env_id: str = "uav_env/FixedTarget-v0", num_envs: int = 3, **kw: object):
    return gym.make_vec(env_id, num_envs=num_envs, vectorization_mode="vector_entry_point", **kw)


@pytest.mark.parametrize("env_id", list(GYM_IDS))
def test_check_env(env_id: str) -> None:
    e = gym.make(env_id, n_agents=3, seed=0)
    assert isinstance(e.unwrapped, UavGymEnv)
    assert e.unwrapped.batch.scenario == GYM_IDS[env_id]
    check_env(e.unwrapped)


def test_centralised_view_matches_pettingzoo() -> None:
    from uav_env.envs.pettingzoo import parallel_env

    g = gym.make("uav_env/MemberFailure-v0", n_agents=3, seed=0)
    p = parallel_env("member_failure", 3, seed=0)
    obs, info = g.reset(seed=2)
    pobs, _ = p.reset(seed=2)
    assert obs.shape == (3 * p.observation_space("uav_0").shape[0],)
    np.testing.assert_array_equal(obs, np.concatenate([pobs[a] for a in p.agents]))
    rng = np.random.default_rng(0)
    total, steps = 0.0, 0
    while True:
        a = rng.uniform(-1, 1, (3, 2)).astype(np.float32)
        obs, r, term, trunc, info = g.step(a.reshape(-1))
        pa = {ag: a[p.agent_name_mapping[ag]] for ag in p.agents}
        _, prew, _, _, _ = p.step(pa) if p.agents else (None, {}, None, None, None)
        assert r == pytest.approx(sum(prew.values()), rel=1e-6)
        assert r == pytest.approx(float(info["agent_reward"].sum()), rel=1e-6)
        total += r
        steps += 1
        if term or trunc:
            break
    assert trunc and not term and steps == 300
    assert info["alive"].tolist() == [False, True, True]
    assert info["position"].shape == (3, 3) and isinstance(info["d_t"], float)


def test_make_vec_is_native() -> None:
    v = make_vec(num_envs=4, seed=0)
    assert isinstance(v.unwrapped, UavGymVectorEnv) and not isinstance(v, SyncVectorEnv)
    assert v.metadata["autoreset_mode"] == AutoresetMode.NEXT_STEP
    assert v.num_envs == 4 and v.observation_space.shape == (4, 3 * 38)
    assert v.action_space.shape == (4, 6)
    obs, infos = v.reset(seed=1)
    assert v.observation_space.contains(obs)
    for key in ("position", "target_position", "cost", "alive", "d_t", "time"):
        assert infos[key].shape[0] == 4 and infos[f"_{key}"].all()
    v2 = pickle.loads(pickle.dumps(v.unwrapped))
    np.testing.assert_array_equal(v2.reset(seed=1)[0], obs)


def test_env0_of_vector_equals_single_env() -> None:
    """A single env is a batch of one: vector env 0 follows gym.make's trajectory."""
    v = make_vec(num_envs=3, seed=0, episode_time=2.0)
    g = gym.make("uav_env/FixedTarget-v0", seed=0, episode_time=2.0)
    vo, _ = v.reset(seed=8)
    go, _ = g.reset(seed=8)
    rng = np.random.default_rng(1)
    for _ in range(20):
        a = rng.uniform(-1, 1, (3, 6)).astype(np.float32)
        vo, vr, vterm, vtrunc, _ = v.step(a)
        go, gr, gterm, gtrunc, _ = g.step(a[0])
        np.testing.assert_array_equal(vo[0], go)
        assert vr[0] == pytest.approx(gr) and vtrunc[0] == gtrunc and vterm[0] == gterm
    assert gtrunc


def test_a_seeded_reset_restarts_the_action_sampler() -> None:
    # uav_env's own random policies sample the action space (replay.record(env, "random"),
    # record_episode(env, None)): without the sampler restarting with the seed, the same seed
    # flew a different episode on every run (the PettingZoo env already seeded its spaces).
    from uav_env.replay import Replay

    runs = [Replay.record(gym.make("uav_env/Disturbance-v0"), "random", 15, seed=3) for _ in "ab"]
    assert runs[0].differences(runs[1]) == []
    # The first reset() starts from the constructor's seed, as reset(seed=seed) would.
    first = [UavGymEnv(seed=6) for _ in "ab"]
    for e in first:
        e.reset()
    np.testing.assert_array_equal(*(e.action_space.sample() for e in first))
    v = make_vec(num_envs=2)
    samples = []
    for _ in "ab":
        v.reset(seed=4)
        samples.append(v.action_space.sample())
    np.testing.assert_array_equal(*samples)


def _run(mode: AutoresetMode, steps: int) -> list[tuple]:
    v = make_vec(num_envs=2, seed=0, episode_time=1.0, autoreset_mode=mode)  # 10 steps/episode
    out = [v.reset(seed=3)]
    a = np.full((2, 6), 0.3, np.float32)
    for _ in range(steps):
        out.append(v.step(a))
    return out


def test_next_step_autoreset() -> None:
    out = _run(AutoresetMode.NEXT_STEP, 22)
    first_obs = out[0][0]
    _, r, term, trunc, info = out[10]
    assert trunc.all() and not term.any() and info["time"] == pytest.approx([1.0, 1.0])
    obs, r, term, trunc, info = out[11]  # the reset step
    assert (r == 0).all() and not term.any() and not trunc.any()
    assert info["time"].tolist() == [0.0, 0.0]
    assert not np.array_equal(obs, first_obs)  # a new episode, streams continued
    assert out[21][3].all() and (out[21][1] != 0).all()  # episode 2 ends at step 21


def test_same_step_autoreset_matches_next_step() -> None:
    nxt = _run(AutoresetMode.NEXT_STEP, 21)
    same = _run(AutoresetMode.SAME_STEP, 20)
    assert len(same) == 21
    v = make_vec(num_envs=2, autoreset_mode="same_step")
    assert v.metadata["autoreset_mode"] == AutoresetMode.SAME_STEP
    obs, r, term, trunc, info = same[10]
    assert trunc.all() and info["_final_obs"].all()
    np.testing.assert_array_equal(np.stack(info["final_obs"]), nxt[10][0])
    np.testing.assert_array_equal(r, nxt[10][1])
    np.testing.assert_array_equal(obs, nxt[11][0])  # the reset observation, one step early
    # final_info is the ending step's info, every key of it (velocities and target included)
    # with its `_key` mask.
    final, ending = info["final_info"], nxt[10][4]
    assert info["_final_info"].all()
    assert final.keys() == ending.keys()
    for k, value in final.items():
        np.testing.assert_array_equal(value, ending[k], err_msg=k)
    for k in range(1, 10):
        assert "final_obs" not in same[k][4]
        np.testing.assert_array_equal(same[k][0], nxt[k][0])
    # Episode 2: same-step is one step ahead of next-step (no separate reset step).
    np.testing.assert_array_equal(same[19][0], nxt[20][0])
    np.testing.assert_array_equal(np.stack(same[20][4]["final_obs"]), nxt[21][0])


def test_partial_reset() -> None:
    v = make_vec(num_envs=3, seed=0)
    v.reset(seed=0)
    a = np.zeros((3, 6), np.float32)
    for _ in range(5):
        obs, *_ = v.step(a)
    mask = np.array([False, True, False])
    obs2, infos = v.reset(options={"reset_mask": mask})
    np.testing.assert_array_equal(obs2[[0, 2]], obs[[0, 2]])
    assert not np.array_equal(obs2[1], obs[1])
    assert infos["time"].tolist() == [0.5, 0.0, 0.5] and infos["_time"].tolist() == mask.tolist()
    _, _, _, _, info = v.step(a)
    assert info["time"] == pytest.approx([0.6, 0.1, 0.6])


def test_partial_reset_of_ended_env_next_step() -> None:
    v = make_vec(num_envs=2, seed=0, episode_time=0.5)
    v.reset(seed=0)
    a = np.zeros((2, 6), np.float32)
    for _ in range(5):
        *_, trunc, _ = v.step(a)
    assert trunc.all()
    v.reset(options={"reset_mask": np.array([True, False])})
    _, r, _, _, info = v.step(a)  # env 0 steps normally, env 1 performs its autoreset
    assert info["time"].tolist() == [pytest.approx(0.1), 0.0] and r[1] == 0 and r[0] != 0


def test_disabled_autoreset() -> None:
    v = make_vec(num_envs=2, seed=0, episode_time=0.3, autoreset_mode=AutoresetMode.DISABLED)
    v.reset(seed=0)
    a = np.zeros((2, 6), np.float32)
    for _ in range(3):
        *_, trunc, _ = v.step(a)
    assert trunc.all()
    with pytest.raises(Exception, match="reset_mask"):
        v.step(a)
    v.reset(options={"reset_mask": np.array([True, True])})
    _, _, _, trunc, info = v.step(a)
    assert not trunc.any() and info["time"] == pytest.approx([0.1, 0.1])


def test_vector_render() -> None:
    v = make_vec(num_envs=2, seed=0, render_mode="rgb_array")
    v.reset()
    frames = v.render()
    assert len(frames) == 2 and frames[0].shape == (480, 480, 3) and frames[0].dtype == np.uint8


def test_public_exports_and_registration_on_import() -> None:
    import os
    import subprocess
    import sys
    from pathlib import Path

    import uav_env

    assert uav_env.parallel_env is not None and uav_env.UavGymVectorEnv is UavGymVectorEnv
    code = "import uav_env, gymnasium as g; print(sorted(i for i in g.registry if 'uav_env' in i))"
    # The child imports the uav_env under test, not whichever the current directory holds.
    env = {**os.environ, "PYTHONPATH": str(Path(uav_env.__file__).resolve().parents[1])}
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True, env=env
    )
    assert out.stdout.strip() == str(sorted(GYM_IDS))


@pytest.mark.parametrize(("k", "config", "length"), [(4, {}, 4), (8, {"episode_time": 0.5}, 5)])
def test_make_vec_max_episode_steps_is_a_time_limit(k: int, config: dict, length: int) -> None:
    """make_vec hands max_episode_steps to the vector entry point (it raised
    UnknownArgumentError); env 0 then follows the "sync" mode's TimeLimit-wrapped env 0,
    which only shortens an episode."""
    kw = {"num_envs": 2, "seed": 0, "max_episode_steps": k, **config}
    native = make_vec("uav_env/MemberFailure-v0", **kw)
    sync = gym.make_vec("uav_env/MemberFailure-v0", vectorization_mode="sync", **kw)
    assert native.unwrapped.batch.max_steps == length
    np.testing.assert_array_equal(native.reset(seed=3)[0][0], sync.reset(seed=3)[0][0])
    rng = np.random.default_rng(0)
    ends = []
    for t in range(2 * length + 2):
        a = rng.uniform(-1, 1, native.action_space.shape).astype(np.float32)
        obs, rew, term, trunc, _ = native.step(a)
        s_obs, s_rew, s_term, s_trunc, _ = sync.step(a)
        np.testing.assert_array_equal(obs[0], s_obs[0])
        assert rew[0] == pytest.approx(s_rew[0])
        assert (term[0], trunc[0]) == (s_term[0], s_trunc[0])
        if trunc[0]:
            ends.append(t)
    assert ends == [length - 1, 2 * length]  # NEXT_STEP: a reset step between episodes
    clone = pickle.loads(pickle.dumps(native.unwrapped))
    assert clone.batch.max_steps == length
    with pytest.raises(uav_env.ConfigError, match="max_episode_steps = 0"):
        make_vec(max_episode_steps=0)


def test_same_step_final_info_has_masks_as_sync() -> None:
    # SyncVectorEnv's final_info is a vector info dict: each key has its `_key` mask. The
    # native one had none, so final_info[k][final_info["_k"]] raised KeyError.
    kw = {"episode_time": 0.3, "seed": 0}
    nat = make_vec(num_envs=1, autoreset_mode=AutoresetMode.SAME_STEP, **kw)
    syn = gym.make_vec(
        "uav_env/FixedTarget-v0",
        num_envs=1,
        vectorization_mode="sync",
        vector_kwargs={"autoreset_mode": AutoresetMode.SAME_STEP},
        **kw,
    )
    infos = []
    for v in (nat, syn):
        v.reset(seed=1)
        for _ in range(3):
            *_, info = v.step(np.zeros((1, 6), np.float32))
        infos.append(info["final_info"])
    assert sorted(infos[0]) == sorted(infos[1])
    for k in infos[1]:
        np.testing.assert_allclose(infos[0][k], infos[1][k], rtol=1e-6)
