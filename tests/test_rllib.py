"""Ray RLlib integration: the multi-agent envs, and PPO train → checkpoint → restore → eval.

Skipped when Ray RLlib is not installed (``pip install -e .[rllib]``).
"""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("ray.rllib", reason="Ray RLlib not installed (pip install -e '.[rllib]')")

import ray
from ray.rllib.utils.pre_checks.env import check_multiagent_environments

import uav_env
from uav_env.batch import METRIC_NAMES
from uav_env.envs.rllib import (
    FleetMultiAgentEnv,
    PettingZooFleetEnv,
    RLlibPolicy,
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


def test_pettingzoo_env_lists_its_agents_in_order_and_live() -> None:
    # RLlib's wrapper took both lists from a set (an order that changes with PYTHONHASHSEED)
    # and never updated `agents`.
    env = PettingZooFleetEnv(FAIL_CONFIG)
    assert env.possible_agents == ["uav_0", "uav_1", "uav_2"]
    env.reset(seed=0)
    assert env.agents == env.possible_agents
    for _ in range(30):  # member 0 fails at step 30
        env.step({a: np.zeros(2, np.float32) for a in env.agents})
    assert env.agents == ["uav_1", "uav_2"] == env.par_env.agents
    env.reset()
    assert env.agents == env.possible_agents


@pytest.mark.parametrize("backend", ["fleet", "pettingzoo"])
def test_every_env_of_every_runner_flies_its_own_fleets(backend: str) -> None:
    """RLlib resets sub-env j of runner w with seed + w + j: runner 1's sub-env 1 flew runner
    2's sub-env 0. And with seed=None every env started from its checker's reset(seed=42)."""
    from ray.rllib.env.env_context import EnvContext
    from ray.rllib.env.multi_agent_env_runner import MultiAgentEnvRunner

    for seed in (7, None):
        cfg = ppo_config(
            n_agents=2,
            num_fleets=2,
            backend=backend,
            num_env_runners=2,
            num_envs_per_env_runner=2,
            seed=seed,
            train_batch_size=64,
            minibatch_size=32,
        )
        assert cfg.seed is not None
        firsts = []
        for w in (1, 2):
            runner = MultiAgentEnvRunner(config=cfg, worker_index=w)
            try:
                for ep in runner.sample(num_timesteps=2, random_actions=True):
                    first = ep.get_observations(0)
                    firsts.append(np.stack([first[a] for a in sorted(first)]))
            finally:
                runner.stop()
        assert len(firsts) == 4
        for i in range(4):
            for j in range(i):
                assert not np.array_equal(firsts[i], firsts[j]), (seed, i, j)
    # The local runner (num_env_runners=0, the default) resets with RLlib's seed as it is.
    cls = FleetMultiAgentEnv if backend == "fleet" else PettingZooFleetEnv
    c = {"n_agents": 2, **({"num_fleets": 2} if backend == "fleet" else {})}
    local, plain = cls(EnvContext(c, worker_index=0)), cls(c)
    for x, y in zip(local.reset(seed=5)[0].values(), plain.reset(seed=5)[0].values(), strict=True):
        np.testing.assert_array_equal(x, y)


def test_experts_act_on_both_backends() -> None:
    from uav_env.experts import PSOExpert

    for env in (FleetMultiAgentEnv({"num_fleets": 2, "seed": 0}), PettingZooFleetEnv({})):
        obs, _ = env.reset(seed=0)
        acts = PSOExpert(env).act(obs)
        assert set(acts) == set(obs) and all(a.shape == (2,) for a in acts.values())
        env.step(acts)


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


# --- bad input: refused whole, with the uav_env error naming it ---------------------------

BAD_ENV_CONFIGS = [
    ({"n_agents": 2.7}, uav_env.InputTypeError, "n_agents must be an int"),
    ({"n_agents": "3"}, uav_env.InputTypeError, "n_agents must be an int"),
    ({"n_agents": 0}, uav_env.ConfigError, "n_agents = 0"),
    ({"num_fleets": "abc"}, uav_env.InputTypeError, "num_fleets must be an int"),
    ({"num_fleets": 1.5}, uav_env.InputTypeError, "num_fleets must be an int"),
    ({"num_threads": 0}, uav_env.ConfigError, "num_threads = 0"),
    ({"num_threads": 1.5}, uav_env.InputTypeError, "num_threads must be an int"),
    ({"seed": -1}, uav_env.ConfigError, "seed = -1"),
    ({"scenario": 3}, uav_env.InputTypeError, "scenario must be a str"),
    ({"scenario": "bogus"}, uav_env.UnknownScenarioError, "bogus"),
    ({"bogus": 1}, uav_env.UnknownArgumentError, "'bogus'"),
]


@pytest.mark.parametrize("cls", [FleetMultiAgentEnv, PettingZooFleetEnv])
@pytest.mark.parametrize(("config", "error", "match"), BAD_ENV_CONFIGS, ids=str)
def test_both_backends_check_env_config_alike(cls, config, error, match) -> None:
    with pytest.raises(error, match=match):
        cls(config)


def test_env_config_must_be_a_dict_and_threads_are_passed_on() -> None:
    for cls in (FleetMultiAgentEnv, PettingZooFleetEnv):
        with pytest.raises(uav_env.InputTypeError, match="env_config must be a dict"):
            cls([("n_agents", 2)])
    assert FleetMultiAgentEnv({"num_fleets": 4, "num_threads": 2}).batch.num_threads == 2
    # One fleet never runs a thread pool: more threads are refused, not dropped.
    with pytest.raises(uav_env.ConfigError, match="num_threads = 2: the PettingZoo backend"):
        PettingZooFleetEnv({"num_threads": 2})
    with pytest.raises(uav_env.ConfigError, match="num_fleets = 2"):
        PettingZooFleetEnv({"num_fleets": 2})
    assert PettingZooFleetEnv({"num_threads": 1, "num_fleets": 1}).par_env.batch.num_fleets == 1


def test_fleet_env_step_needs_a_live_episode() -> None:
    env = FleetMultiAgentEnv({"n_agents": 2, "num_fleets": 2, "episode_time": 0.3})
    with pytest.raises(uav_env.StateError, match="call reset"):
        env.step({})
    env.reset(seed=0)
    for _ in range(3):
        *_, trunc, _ = env.step({a: np.zeros(2, np.float32) for a in env.agents})
    assert trunc["__all__"] and not env.agents
    with pytest.raises(uav_env.StateError, match="call reset"):
        env.step({a: np.zeros(2, np.float32) for a in env.possible_agents})


def test_fleet_env_refused_actions_leave_it_unchanged() -> None:
    """Every refused step leaves the env as it was: it then flies like a twin that never saw
    the bad calls. Keys that are not live agents are refused, finished ones included."""
    cfg = {**FAIL_CONFIG, "num_fleets": 2, "seed": 7}
    env, twin = FleetMultiAgentEnv(cfg), FleetMultiAgentEnv(cfg)
    env.reset(seed=7)
    twin.reset(seed=7)
    rng = np.random.default_rng(0)

    def acts(e):
        return {a: rng.uniform(-1, 1, 2).astype(np.float32) for a in e.agents}

    def bad_calls(good: dict) -> None:
        some = next(iter(good))
        cases = [
            ({**good, "bogus": np.zeros(2)}, uav_env.UnknownAgentError, "unknown agent.*'bogus'"),
            ({**good, 7: np.zeros(2)}, uav_env.UnknownAgentError, "unknown agent"),
            ({k: v for k, v in good.items() if k != some}, uav_env.UnknownAgentError, some),
            ({**good, some: np.array([np.nan, 0.0])}, uav_env.NonFiniteError, f"{some}.*NaN"),
            ({**good, some: np.zeros(3)}, uav_env.ShapeError, f"{some}.*shape"),
            ({**good, some: "up"}, uav_env.InputTypeError, f"{some}.*numeric"),
        ]
        if len(env.agents) < len(env.possible_agents):  # member 0 has failed
            cases.append(
                (
                    {**good, "f0_uav_0": np.zeros(2)},
                    uav_env.UnknownAgentError,
                    "'f0_uav_0'.* already finished",
                )
            )
        for bad, error, match in cases:
            with pytest.raises(error, match=match):
                env.step(bad)

    for k in range(34):  # member 0 fails at step 30 and leaves
        good = acts(env)
        if k in (0, 31, 33):
            bad_calls(good)
        out, ref = env.step(good), twin.step(good)
        assert env.agents == twin.agents
        for a, b in zip(out, ref, strict=True):
            assert a.keys() == b.keys()
            for key in a:
                np.testing.assert_array_equal(a[key], b[key])
    assert "f0_uav_0" not in env.agents
    assert env.batch.get_state() == twin.batch.get_state()


@pytest.mark.parametrize(
    ("kwargs", "error", "match"),
    [
        ({"num_fleets": 0}, uav_env.ConfigError, "num_fleets = 0"),
        ({"num_fleets": 2.5}, uav_env.InputTypeError, "num_fleets must be an int"),
        ({"n_agents": 0}, uav_env.ConfigError, "n_agents = 0"),
        ({"n_agents": -1}, uav_env.ConfigError, "n_agents = -1"),
        ({"n_agents": "3", "policies": "per_agent"}, uav_env.InputTypeError, "n_agents"),
        ({"minibatch_size": "a"}, uav_env.InputTypeError, "minibatch_size must be an int"),
        ({"train_batch_size": 0}, uav_env.ConfigError, "train_batch_size = 0"),
        ({"train_batch_size": -5}, uav_env.ConfigError, "train_batch_size = -5"),
        ({"train_batch_size": 100, "minibatch_size": 200}, uav_env.ConfigError, "<= train"),
        ({"scenario": "bogus"}, uav_env.UnknownScenarioError, "bogus"),
        ({"bogus": 1}, uav_env.UnknownArgumentError, "ppo_config.*'bogus'"),
        ({"cost": {"rho": -1.0}}, uav_env.ConfigError, "cost.rho"),
        ({"num_threads": 0}, uav_env.ConfigError, "num_threads = 0"),
        ({"backend": "pettingzoo", "num_threads": 2}, uav_env.ConfigError, "num_threads = 2"),
        ({"backend": "gym"}, uav_env.ConfigError, "backend = 'gym'"),
        ({"policies": "each"}, uav_env.ConfigError, "policies = 'each'"),
        ({"num_epochs": 0}, uav_env.ConfigError, "num_epochs = 0"),
        ({"lr": float("nan")}, uav_env.ConfigError, "lr = nan"),
        ({"gamma": 1.5}, uav_env.ConfigError, "gamma = 1.5"),
        ({"seed": 1.5}, uav_env.InputTypeError, "seed"),
        ({"hidden": (64, 0)}, uav_env.ConfigError, r"hidden\[1\] = 0"),
        ({"rollout_fragment_length": "all"}, uav_env.ConfigError, "rollout_fragment_length"),
        ({"num_env_runners": -1}, uav_env.ConfigError, "num_env_runners = -1"),
    ],
    ids=str,
)
def test_ppo_config_refuses_bad_arguments_up_front(kwargs, error, match) -> None:
    with pytest.raises(error, match=match):
        ppo_config(**kwargs)


def test_ppo_config_keeps_good_arguments() -> None:
    cfg = ppo_config(n_agents=2, num_fleets=3, num_threads=2, episode_time=5.0)
    assert cfg.env_config == {
        "scenario": "fixed_target",
        "n_agents": 2,
        "num_fleets": 3,
        "num_threads": 2,
        "episode_time": 5.0,
    }
    assert cfg.train_batch_size_per_learner == -(-8192 // 6)


def _tiny_policy() -> tuple:
    import torch
    from ray.rllib.algorithms.ppo.torch.default_ppo_torch_rl_module import (
        DefaultPPOTorchRLModule,
    )

    env = FleetMultiAgentEnv({"n_agents": 2, "num_fleets": 1})
    module = DefaultPPOTorchRLModule(
        observation_space=env.observation_spaces["f0_uav_0"],
        action_space=env.action_spaces["f0_uav_0"],
        model_config={"fcnet_hiddens": [8]},
    )
    module.eval()
    return RLlibPolicy({"shared": module}), module, torch


def test_rllib_policy_refuses_non_finite_observations_and_actions() -> None:
    policy, module, torch = _tiny_policy()
    obs = np.zeros((2, 2, policy.observation_dim), np.float32)
    assert np.isfinite(policy(obs)).all()
    for value, kind in ((np.nan, "NaN or inf"), (np.inf, "NaN or inf"), (1e7, "beyond")):
        bad = obs.copy()
        bad[1, 0, 3] = value
        with pytest.raises(uav_env.NonFiniteError, match=rf"{kind}.*row \(1, 0\).*column 3"):
            policy(bad)
    with torch.no_grad():
        for p in module.parameters():
            p.fill_(float("nan"))
    with pytest.raises(uav_env.NonFiniteError, match="returned NaN or inf actions"):
        policy(obs)


def test_finished_fleets_carry_every_metric_and_none_of_an_aborted_episode() -> None:
    # The records the callbacks log: every metric (E_F, the formation condition for n > 3,
    # was left out), and none from an episode RLlib reset before its end (they were logged
    # with the next episode's).
    env = FleetMultiAgentEnv({**FAIL_CONFIG, "num_fleets": 2, "seed": 3})
    env.reset(seed=3)
    while env.agents:
        _, _, _, _, infos = env.step({a: np.zeros(2, np.float32) for a in env.agents})
    recs = env.pop_finished_fleets()
    assert len(recs) == 2 and all(set(r) == set(METRIC_NAMES) for r in recs)
    assert all(np.isfinite(r["e_f"]) for r in recs)
    assert set(next(iter(infos.values()))) == set(METRIC_NAMES)
    env.reset()
    while env.agents:  # the episode ends, but RLlib resets before reading it
        env.step({a: np.zeros(2, np.float32) for a in env.agents})
    env.reset()
    assert env.pop_finished_fleets() == []
