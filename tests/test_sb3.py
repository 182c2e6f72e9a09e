"""Stable-Baselines3: env_checker on the gym ids, the per-agent VecEnv contract, PPO, experts."""

from __future__ import annotations

import warnings

import gymnasium as gym
import numpy as np
import pytest

pytest.importorskip("stable_baselines3")

import cloudpickle
from stable_baselines3 import PPO
from stable_baselines3.common.env_checker import check_env
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.vec_env import VecEnv, VecMonitor, VecNormalize

import uav_env
from uav_env.envs.registration import GYM_IDS, register_envs
from uav_env.envs.sb3 import UavSB3VecEnv, vec_env
from uav_env.experts import make_expert

register_envs()


@pytest.fixture(autouse=True)
def _quiet() -> None:
    warnings.filterwarnings("ignore", message=".*infinity.*")


@pytest.mark.parametrize("env_id", list(GYM_IDS))
def test_sb3_check_env(env_id: str) -> None:
    check_env(gym.make(env_id, n_agents=3, seed=0))


def test_shapes_and_reset() -> None:
    v = vec_env(4, "fixed_target", n_agents=3, seed=0)
    assert isinstance(v, VecEnv) and v.num_envs == 12
    assert v.observation_space.shape == (38,) and v.action_space.shape == (2,)
    obs = v.reset()
    assert obs.shape == (12, 38) and obs.dtype == np.float32
    assert v.reset_infos == [{"active": True}] * 12
    obs, rew, done, infos = v.step(np.zeros((12, 2), np.float32))
    assert rew.shape == (12,) and rew.dtype == np.float32 and done.dtype == np.bool_
    assert len(infos) == 12 and all(i == {"active": True} for i in infos)
    # Slot k is agent k % n of fleet k // n.
    np.testing.assert_array_equal(obs.reshape(4, 3, 38), v.batch.obs)


def test_seed_reproduces() -> None:
    v = vec_env(2, "disturbance", n_agents=2)
    v.seed(5)
    a = v.reset()
    b = v.reset()
    v.seed(5)
    c = v.reset()
    np.testing.assert_array_equal(a, c)
    assert not np.array_equal(a, b)


def test_dead_slot_semantics() -> None:
    # uav_0 fails at t = 3 s (step 30); the episode ends at t = 5 s (step 50).
    v = vec_env(2, "member_failure", n_agents=3, seed=0, episode_time=5.0)
    v.reset()
    zero = np.zeros((6, 2), np.float32)
    dead = [0, 3]
    for _ in range(29):
        _, _, done, infos = v.step(zero)
        assert not done.any()
    obs, rew, done, infos = v.step(zero)  # step 30: the failure
    assert done.tolist() == [True, False, False, True, False, False]
    for k in dead:
        assert infos[k]["active"] is True and infos[k]["TimeLimit.truncated"] is False
        np.testing.assert_array_equal(infos[k]["terminal_observation"], obs[k])
    frozen = obs[dead].copy()
    assert v.active.tolist() == [False, True, True, False, True, True]
    for _ in range(19):  # steps 31..49: dead slots frozen, reward 0, not done
        obs, rew, done, infos = v.step(np.ones((6, 2), np.float32))
        np.testing.assert_array_equal(obs[dead], frozen)
        assert (rew[dead] == 0).all() and not done.any()
        assert [infos[k] for k in dead] == [{"active": False}] * 2
        assert (rew[[1, 2, 4, 5]] != 0).all()
    obs, rew, done, infos = v.step(zero)  # step 50: time limit, same-step reset
    assert done.tolist() == [False, True, True, False, True, True]
    final = v.batch.final_obs.reshape(6, -1)
    for k in (1, 2, 4, 5):
        assert infos[k]["TimeLimit.truncated"] is True
        np.testing.assert_array_equal(infos[k]["terminal_observation"], final[k])
    assert [infos[k] for k in dead] == [{"active": False}] * 2
    np.testing.assert_array_equal(obs, v.batch.obs.reshape(6, -1))  # new episode everywhere
    assert v.active.all()


def test_attr_methods_and_images() -> None:
    v = vec_env(2, n_agents=2, seed=0, render_mode="rgb_array")
    v.reset()
    assert v.get_attr("n_agents") == [2] * 4 and v.get_attr("render_mode", [1]) == ["rgb_array"]
    assert v.has_attr("num_fleets") and not v.has_attr("no_such_attr")
    assert v.env_method("get_images", indices=[0, 1])[0][0].shape == (480, 480, 3)
    assert v.env_is_wrapped(gym.Wrapper) == [False] * 4
    v.set_attr("custom", 3)
    assert v.get_attr("custom", 2) == [3]
    images = v.get_images()
    assert len(images) == 4 and images[0] is images[1] and images[0].shape == (480, 480, 3)
    assert v.render().shape[2] == 3
    clone = cloudpickle.loads(cloudpickle.dumps(v))
    assert isinstance(clone, UavSB3VecEnv) and clone.num_envs == 4


def test_vecnormalize_vecmonitor_ppo() -> None:
    venv = VecNormalize(VecMonitor(vec_env(4, "member_failure", n_agents=3, seed=0)))
    model = PPO(
        "MlpPolicy",
        venv,
        n_steps=64,
        batch_size=256,
        n_epochs=2,
        policy_kwargs={"net_arch": [32, 32]},
        seed=0,
        device="cpu",
    )
    model.learn(5_000)
    assert model.num_timesteps >= 5_000
    mean, _ = evaluate_policy(model, venv, n_eval_episodes=4, warn=False)
    assert np.isfinite(mean)


def test_off_policy_replay_buffer_and_vec_monitor_episodes() -> None:
    """What SAC's ReplayBuffer stores (no gradient step: learning_starts is never reached):
    a done slot's next observation is its terminal one, a timeout only at the time limit;
    VecMonitor reports one episode per slot and agent, the failed agents' at their failure."""
    from stable_baselines3 import SAC

    # uav_0 fails at step 30; the time limit is step 50.
    venv = VecMonitor(vec_env(2, "member_failure", n_agents=3, seed=0, episode_time=5.0))
    model = SAC("MlpPolicy", venv, learning_starts=10**6, buffer_size=600, seed=0, device="cpu")
    model.learn(55 * 6)
    rb = model.replay_buffer
    assert rb.pos == 55
    dead, alive = [0, 3], [1, 2, 4, 5]
    assert np.argwhere(rb.dones[:55]).tolist() == [[29, 0], [29, 3]] + [[49, k] for k in alive]
    assert np.argwhere(rb.timeouts[:55]).tolist() == [[49, k] for k in alive]
    # The failure step's next observation is the terminal one, then frozen until the reset.
    for t in range(30, 50):
        np.testing.assert_array_equal(rb.observations[t, dead], rb.next_observations[29, dead])
    assert (rb.rewards[30:50, dead] == 0).all()
    assert not np.array_equal(rb.next_observations[49, alive], rb.observations[50, alive])
    lengths = sorted(int(e["l"]) for e in model.ep_info_buffer)
    assert lengths == [30, 30, 50, 50, 50, 50]


@pytest.mark.parametrize("name", uav_env.EXPERTS)
def test_evaluate_policy_with_experts(name: str) -> None:
    venv = VecMonitor(vec_env(2, "fixed_target", n_agents=3, seed=0, episode_time=5.0))
    obs = venv.reset()
    try:
        expert = make_expert(name, venv)
        expert.act(obs)
    except uav_env.ConfigError as err:
        if "not implemented" in str(err):
            pytest.skip(f"expert {name!r} not implemented yet")
        raise
    mean, _ = evaluate_policy(expert, venv, n_eval_episodes=6)
    assert np.isfinite(mean)


def test_evaluate_policy_with_an_expert_on_the_gymnasium_env() -> None:
    # SB3 wraps the centralised env in a DummyVecEnv: observations (1, n·O), actions (1, n·A).
    from stable_baselines3.common.monitor import Monitor

    env = gym.make("uav_env/FixedTarget-v0", n_agents=4, episode_time=5.0)
    mean, _ = evaluate_policy(make_expert("pso", env), Monitor(env), n_eval_episodes=2)
    assert np.isfinite(mean)


def test_experts_find_the_batch_behind_a_mixture_and_a_dummy_vec_env() -> None:
    from stable_baselines3.common.vec_env import DummyVecEnv

    from uav_env.envs.sb3 import MixedVecEnv, mixed_vec_env

    mix = mixed_vec_env(["fixed_target", "member_failure"], 2, seed=0, num_threads=1)
    obs = mix.reset()
    # APF draws nothing: on the parts' shared configuration it is the parts' own expert.
    np.testing.assert_array_equal(make_expert("apf", mix).act(obs), mix.expert_actions("apf"))
    pso = make_expert("pso", mix)
    mean, _ = evaluate_policy(pso, VecMonitor(mix), n_eval_episodes=4)
    assert np.isfinite(mean)
    with pytest.raises(uav_env.ConfigError, match="part 1 differs from part 0"):
        make_expert("apf", MixedVecEnv([vec_env(1, seed=0), vec_env(1, seed=0, cost={"rho": 9.0})]))
    dummy = DummyVecEnv([lambda: gym.make("uav_env/FixedTarget-v0", n_agents=2)] * 2)
    assert make_expert("apf", dummy).act(dummy.reset()).shape == (2, 4)


def test_shared_infos_are_read_only_and_done_infos_writable() -> None:
    v = uav_env.vec_env(2, "fixed_target", n_agents=3, seed=0, episode_time=0.3)
    v.reset()
    a = np.zeros((6, 2), np.float32)
    _, _, dones, infos = v.step(a)
    assert not dones.any() and all(i["active"] for i in infos)
    with pytest.raises(TypeError, match="read-only"):
        infos[0]["extra"] = 1
    assert dict(infos[0]) == {"active": True}
    for _ in range(2):
        _, _, dones, infos = v.step(a)
    assert dones.all()
    infos[0]["episode"] = {"r": 0.0}  # what VecMonitor does to a done slot's info
    assert "terminal_observation" in infos[1] and infos[1]["TimeLimit.truncated"]


def test_mixed_vec_env_is_its_parts_side_by_side() -> None:
    from uav_env.envs.sb3 import MixedVecEnv, _part_seed, mixed_vec_env

    mix = mixed_vec_env(["fixed_target", "member_failure"], 3, n_agents=3, seed=11, num_threads=1)
    assert mix.num_envs == 9 and [p.num_fleets for p in mix.parts] == [2, 1]
    alone = [
        vec_env(2, "fixed_target", 3, seed=_part_seed(11, 0), num_threads=1),
        vec_env(1, "member_failure", 3, seed=_part_seed(11, 1), num_threads=1),
    ]
    obs = mix.reset()
    np.testing.assert_array_equal(obs, np.concatenate([p.reset() for p in alone]))
    rng = np.random.default_rng(0)
    for _ in range(60):  # past the failure at 3 s
        a = rng.uniform(-1, 1, (9, 2)).astype(np.float32)
        o, r, d, infos = mix.step(a)
        parts = [alone[0].step(a[:6]), alone[1].step(a[6:])]
        np.testing.assert_array_equal(o, np.concatenate([p[0] for p in parts]))
        np.testing.assert_array_equal(r, np.concatenate([p[1] for p in parts]))
        assert len(infos) == 9
    assert not mix.active[6]  # member 0 of the member_failure fleet has failed
    assert mix.expert_actions("pso").shape == (9, 2)
    assert mix.get_attr("n_agents", [0, 8]) == [3, 3]
    assert mix.env_method("expert_actions", "apf", indices=[7])[0].shape == (3, 2)
    mix.seed(11)
    np.testing.assert_array_equal(mix.reset(), obs)
    with pytest.raises(uav_env.ShapeError, match=r"expected \(9, 2\)"):
        mix.step(np.zeros((6, 2), np.float32))
    with pytest.raises(uav_env.ShapeError, match="same spaces"):
        MixedVecEnv([vec_env(1, n_agents=3, seed=0), vec_env(1, n_agents=4, seed=0)])
    with pytest.raises(uav_env.ConfigError, match="fewer than the 2 scenarios"):
        mixed_vec_env(["fixed_target", "disturbance"], 1, seed=0)


def test_mixed_vec_env_refuses_a_bad_step_in_every_part() -> None:
    from uav_env.envs.sb3 import mixed_vec_env

    def mix() -> object:
        return mixed_vec_env(["fixed_target", "disturbance"], 2, seed=0, num_threads=1)

    m, twin = mix(), mix()
    m.reset()
    twin.reset()
    bad = np.zeros((6, 2), np.float32)
    bad[4, 0] = np.nan  # slot 1 of part 1: flat index 8 of the whole array
    with pytest.raises(uav_env.NonFiniteError, match=r"flat index 8: slot 4, column 0"):
        m.step(bad)
    with pytest.raises(uav_env.InputTypeError, match="must be numeric"):
        m.step(np.full((6, 2), "a"))
    # No part kept the actions of the refused step: none has a step to wait for.
    with pytest.raises(uav_env.StateError, match="step_async"):
        m.step_wait()
    assert [p.batch.time.tolist() for p in m.parts] == [[0.0], [0.0]]
    rng = np.random.default_rng(1)
    for _ in range(3):
        a = rng.uniform(-1, 1, (6, 2)).astype(np.float32)
        for x, y in zip(m.step(a)[:3], twin.step(a)[:3], strict=True):
            np.testing.assert_array_equal(x, y)
    fresh = mix()
    with pytest.raises(uav_env.StateError, match="call reset"):
        fresh.step(np.zeros((6, 2), np.float32))


@pytest.mark.parametrize(
    ("args", "err", "match"),
    [
        ((["fixed_target"], "3"), uav_env.InputTypeError, r"num_fleets must be an int, got '3'"),
        ((["fixed_target"], 2.0), uav_env.InputTypeError, "num_fleets must be an int"),
        ((["fixed_target"], 0), uav_env.ConfigError, r"num_fleets = 0 must be in \[1,"),
        (("fixed_target", 3), uav_env.InputTypeError, "scenarios must be a list"),
    ],
)
def test_mixed_vec_env_checks_its_arguments(args: tuple, err: type, match: str) -> None:
    from uav_env.envs.sb3 import mixed_vec_env

    with pytest.raises(err, match=match):
        mixed_vec_env(*args, seed=0)
