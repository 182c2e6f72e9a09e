"""Ray RLlib integration: the multi-agent envs, and PPO train → checkpoint → restore → eval.

Skipped when Ray RLlib is not installed (``pip install -e .[rllib]``).
"""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("ray.rllib", reason="Ray RLlib not installed (pip install -e '.[rllib]')")

import ray
from ray.rllib.utils.pre_checks.env import check_multiagent_environments

from uav_env.envs.rllib import (
    FleetMultiAgentEnv,
    PettingZooFleetEnv,
    is_checkpoint,
    load_policy,
    module_ids,
    policy_mapping_fn,
    ppo_config,
    save_checkpoint,
)

FAIL_CONFIG = {"scenario": "member_failure", "n_agents": 3, "episode_time": 5.0}


def run_episode(env, seed: int) -> list[tuple]:
    """Zero actions until `__all__`; every step's (obs keys, terminateds, truncateds)."""
    obs, _ = env.reset(seed=seed)
    steps = [(set(obs), {}, {})]
    while True:
        acts = {a: np.zeros(2, np.float32) for a in steps[-1][0] if a in env.agents}
        obs, rew, term, trunc, _ = env.step(acts)
        assert set(rew) == set(obs) == set(term) - {"__all__"} == set(trunc) - {"__all__"}
        steps.append((set(obs), term, trunc))
        if term["__all__"] or trunc["__all__"]:
            return steps


@pytest.mark.parametrize("backend", ["fleet", "pettingzoo"])
def test_failed_member_terminates_once_and_leaves(backend: str) -> None:
    env = (
        FleetMultiAgentEnv({**FAIL_CONFIG, "num_fleets": 2})
        if backend == "fleet"
        else PettingZooFleetEnv(FAIL_CONFIG)
    )
    check_multiagent_environments(env)
    steps = run_episode(env, seed=3)
    failed = [a for a in env.possible_agents if a.endswith("uav_0")]
    ended = {}
    for k, (ids, term, trunc) in enumerate(steps[1:], 1):
        for a in ids:
            assert a not in ended, f"{a} appears after it ended at step {ended.get(a)}"
            if term[a] or trunc[a]:
                ended[a] = k
    # Member 0 fails at 3 s (τ = 0.1 s: step 30) and is terminated; the others are truncated
    # at the 5 s limit, where the episode ends.
    last = len(steps) - 1
    assert last == 50
    for a in env.possible_agents:
        assert a in ended
        if a in failed:
            assert ended[a] < last and steps[ended[a]][1][a] and not steps[ended[a]][2][a]
        else:
            assert ended[a] == last and steps[last][2][a] and not steps[last][1][a]
    assert steps[last][2]["__all__"] and not steps[last][1]["__all__"]


def test_fleet_env_matches_pettingzoo_env() -> None:
    """Fleet e of the native env flies like fleet 0 of a one-fleet env: same seed, e = 0."""
    a = FleetMultiAgentEnv({**FAIL_CONFIG, "num_fleets": 3, "seed": 5})
    b = PettingZooFleetEnv({**FAIL_CONFIG, "seed": 5})
    oa, _ = a.reset(seed=5)
    ob, _ = b.reset(seed=5)
    rng = np.random.default_rng(0)
    for _ in range(40):
        assert {k[3:] for k in oa if k.startswith("f0_")} == set(ob)
        for k, v in ob.items():
            np.testing.assert_array_equal(oa[f"f0_{k}"], v)
        act = {f"uav_{i}": rng.uniform(-1, 1, 2).astype(np.float32) for i in range(3)}
        act = {k: v for k, v in act.items() if k in b.par_env.agents}
        full = {x: np.zeros(2, np.float32) for x in a.agents}
        full.update({f"f0_{k}": v for k, v in act.items()})
        oa, ra, *_ = a.step(full)
        ob, rb, *_ = b.step(act)
        assert {k[3:]: v for k, v in ra.items() if k.startswith("f0_")} == rb


def test_policy_mapping() -> None:
    assert policy_mapping_fn("shared")("f3_uav_2") == "shared"
    assert policy_mapping_fn("per_agent")("f3_uav_2") == "uav_2"
    assert policy_mapping_fn("per_agent")("uav_1") == "uav_1"
    assert module_ids("per_agent", 3) == ["uav_0", "uav_1", "uav_2"]


@pytest.fixture(scope="module")
def local_ray():
    """A local Ray on 2 CPUs, shut down whatever happens in the tests."""
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        yield
    finally:
        ray.shutdown()


def test_ppo_train_checkpoint_restore_evaluate(local_ray, tmp_path) -> None:
    config = ppo_config(
        "fixed_target",
        n_agents=3,
        num_fleets=4,
        num_env_runners=1,
        train_batch_size=3600,  # agent steps: 300 env steps (one episode) of 4 fleets × 3
        minibatch_size=1200,
        num_epochs=1,
        seed=0,
    )
    algo = config.build_algo()
    try:
        for _ in range(2):
            result = algo.train()
        runners = result["env_runners"]
        assert result["training_iteration"] == 2
        assert runners["num_env_steps_sampled_lifetime"] >= 2 * 300
        ckpt = save_checkpoint(algo, tmp_path / "ckpt", iterations=2)
        weights = algo.get_module("shared").get_state()
    finally:
        algo.stop()
    assert is_checkpoint(ckpt)

    restored = config.build_algo()
    try:
        restored.restore_from_path(str(ckpt))
        assert restored.iteration == 2
        got = restored.get_module("shared").get_state()
        for k, v in weights.items():
            np.testing.assert_array_equal(np.asarray(got[k]), np.asarray(v))
    finally:
        restored.stop()

    policy = load_policy(ckpt, name="rllib_ppo")
    assert policy.name == "rllib_ppo"
    act = policy(np.zeros((2, 3, policy.observation_dim), np.float32))
    assert act.shape == (2, 3, 2) and np.all(np.abs(act) <= 1)
    try:  # `uav-env eval`'s code path when this build has it; simulate() is what it calls
        from uav_env.eval.evaluate import evaluate
    except ImportError:
        evaluate = None
    if evaluate is not None:
        ev = evaluate({"pso": "pso", "rllib": policy}, ["fixed_target"], runs=1, figures=False)
        tr = ev.traces["fixed_target"][1]
    else:
        from uav_env.eval.experiments import simulate

        tr = simulate(policy, "fixed_target", runs=1, seed=0, name=policy.name)
    assert tr.planner == "rllib_ppo" or tr.planner == "rllib"
    assert np.isfinite(tr.d_t[-1]).all()


def test_per_agent_policies(local_ray, tmp_path) -> None:
    """One module per fleet member, sampled in the driver; the loaded policy routes member i
    of every fleet to module uav_i."""
    config = ppo_config(
        n_agents=2,
        num_fleets=2,
        policies="per_agent",
        num_env_runners=0,
        train_batch_size=1200,
        minibatch_size=600,
        num_epochs=1,
        episode_time=10.0,
    )
    algo = config.build_algo()
    try:
        algo.train()
        ckpt = save_checkpoint(algo, tmp_path / "ckpt")
    finally:
        algo.stop()
    policy = load_policy(ckpt)
    assert sorted(policy.modules) == ["uav_0", "uav_1"] and not policy.shared
    obs = np.random.default_rng(0).normal(size=(3, 2, policy.observation_dim))
    act = policy(obs)
    np.testing.assert_allclose(
        act[:, 1], policy._act(policy.modules["uav_1"], obs[:, 1].astype(np.float32))
    )
