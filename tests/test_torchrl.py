"""TorchRL: the native batched FleetEnv, the expert policies, and TorchRL's own wrappers of the
PettingZoo and Gymnasium envs (specs checked by TorchRL's check_env_specs)."""

from __future__ import annotations

import importlib
import pickle
import warnings
from typing import Any

import numpy as np
import pytest

pytest.importorskip("torchrl", reason="TorchRL is the [torchrl] extra: pip install -e '.[torchrl]'")

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictModuleBase
from torchrl.collectors import Collector
from torchrl.envs import EnvBase, GymEnv
from torchrl.envs.libs.pettingzoo import PettingZooWrapper
from torchrl.envs.utils import check_env_specs

import uav_env
from uav_env.torchrl import GROUP, METRICS, ExpertPolicy, FleetEnv


@pytest.fixture(autouse=True)
def _quiet() -> None:
    warnings.filterwarnings("ignore", message=".*infinity.*")
    warnings.filterwarnings("ignore", category=DeprecationWarning)


def _ends(td: TensorDict) -> torch.Tensor:
    """(E, T) bool: the fleet's episode ended on that step."""
    return td["next", "done"][..., 0]


# --- TorchRL's wrappers of our PettingZoo and Gymnasium envs ----------------------------------


@pytest.mark.parametrize("scenario", uav_env.SCENARIOS)
def test_pettingzoo_wrapper(scenario: str) -> None:
    # done_on_any=False: the episode ends when every drone is done (a failed one leaves).
    env = PettingZooWrapper(
        env=uav_env.parallel_env(scenario, 3, seed=0, max_cycles=120),
        use_mask=True,
        done_on_any=False,
    )
    # The random actions come from torch's global generator: seeded, so the episode ends and
    # statuses asserted below do not depend on the draws (nor on the tests run before).
    torch.manual_seed(0)
    check_env_specs(env)
    td = env.rollout(300, break_when_any_done=False)
    assert td.batch_size == (300,) and _ends(td[None]).sum() == 2  # steps 120 and 240
    status = td["next", "uav", "info", "status"]  # the int codes (TorchRL stores floats)
    assert set(status.unique().tolist()) <= set(range(len(uav_env.STATUS_NAMES)))
    if scenario == "member_failure":
        assert status[:, 0].eq(uav_env.STATUS_NAMES.index("failing")).any()


@pytest.mark.parametrize("env_id", sorted(uav_env.GYM_IDS))
def test_gym_env(env_id: str) -> None:
    # Built through the frameskip probe. Seeded, env and torch's generator (the random
    # actions): the episode ends counted below are those of one trajectory, not a fresh draw.
    env = GymEnv(env_id, episode_time=12.0, seed=0)
    torch.manual_seed(0)
    check_env_specs(env)
    td = env.rollout(300, break_when_any_done=False)
    assert td.batch_size == (300,) and td["next", "done"].sum() == 2


# --- the native env --------------------------------------------------------------------------


@pytest.mark.parametrize(("scenario", "n"), [("fixed_target", 3), ("member_failure", 5)])
def test_fleet_env_specs_and_autoreset_rollout(scenario: str, n: int) -> None:
    env = FleetEnv(64, scenario, n, seed=0, num_threads=1, episode_time=12.0)
    torch.manual_seed(0)  # the random actions: the ends and terminations below are one run's
    check_env_specs(env)
    td = env.rollout(300, break_when_any_done=False)
    assert td.batch_size == (64, 300)
    obs = td["next", GROUP, "observation"]
    assert obs.shape == (64, 300, n, env.batch.obs_dim) and obs.dtype == torch.float32
    assert td[GROUP, "action"].shape == (64, 300, n, env.batch.action_dim)
    # Two autoresets (120 steps an episode), all fleets in step.
    ends = _ends(td)
    assert ends.sum(dim=1).eq(2).all() and ends[:, 119].all() and ends[:, 239].all()
    assert td["next", "truncated"][:, 119].all() and not td["next", "terminated"].any()
    # The step after an end starts the new episode: the reset observation, mask all live.
    assert td[GROUP, "mask"][:, 120].all()
    assert not torch.equal(
        td[GROUP, "observation"][:, 120], td["next", GROUP, "observation"][:, 119]
    )
    for m in METRICS:
        assert td["next", "metrics", m].shape == (64, 300, 1)
    assert torch.isfinite(td["next", "metrics", "d_t"]).all()
    if scenario == "member_failure":
        # uav_0 fails at t = 3 s: terminated (and masked) from then until its fleet resets.
        term = td["next", GROUP, "terminated"][:, :, 0, 0]
        assert not term[:, :29].any() and term[:, 29:120].all() and not term[:, 120:149].any()
        assert not td["next", GROUP, "mask"][:, 29:120, 0].any()
        assert td["next", GROUP, "mask"][:, :, 1:].all()
        assert not td["next", "done"][:, 29:119].any()  # the fleet flies on


def _replay_on_batch(
    td: TensorDict, scenario: str, n: int, seed: int, **config: object
) -> dict[str, np.ndarray]:
    """Replays a FleetEnv rollout's actions on a plain FleetBatch (reset where it ended)."""
    e, steps = td.batch_size
    b = uav_env.FleetBatch(e, scenario, n, seed=seed, num_threads=1, autoreset="disabled", **config)
    b.reset(seed)
    actions = td[GROUP, "action"].numpy()
    out: dict[str, list[np.ndarray]] = {k: [] for k in ("obs0", "obs", "rew", "term", "met")}
    for t in range(steps):
        out["obs0"].append(b.obs.copy())
        obs, rew, term, _ = b.step(actions[:, t])
        out["obs"].append(obs.copy())
        out["rew"].append(rew.copy())
        out["term"].append(term.copy())
        out["met"].append(b.metrics.copy())
        if b.done.any():
            b.reset_fleets(b.done.copy())
    return {k: np.stack(v, axis=1) for k, v in out.items()}


def test_trajectories_equal_fleet_batch() -> None:
    config = {"episode_time": 4.0}
    env = FleetEnv(16, "member_failure", 5, seed=7, num_threads=1, **config)
    torch.manual_seed(0)
    td = env.rollout(130, break_when_any_done=False)
    ref = _replay_on_batch(td, "member_failure", 5, 7, **config)
    np.testing.assert_array_equal(td[GROUP, "observation"].numpy(), ref["obs0"])
    np.testing.assert_array_equal(td["next", GROUP, "observation"].numpy(), ref["obs"])
    np.testing.assert_array_equal(td["next", GROUP, "reward"][..., 0].numpy(), ref["rew"])
    np.testing.assert_array_equal(td["next", GROUP, "terminated"][..., 0].numpy(), ref["term"])
    for k, m in enumerate(METRICS):
        np.testing.assert_array_equal(td["next", "metrics", m][..., 0].numpy(), ref["met"][..., k])
    assert _ends(td).sum() == 16 * 3  # steps 40, 80, 120


def test_partial_reset_and_seeding() -> None:
    env = FleetEnv(6, "disturbance", 3, seed=1, num_threads=1)
    ref = uav_env.FleetBatch(6, "disturbance", 3, seed=99, num_threads=1, autoreset="disabled")
    td = env.reset()
    np.testing.assert_array_equal(td[GROUP, "observation"].numpy(), ref.reset(1))
    act = torch.full((6, 3, 2), 0.3)
    td[GROUP, "action"] = act
    nxt = env.step(td)["next"]
    ref.step(act.numpy())
    mask = torch.tensor([True, False, False, True, False, False])
    nxt["_reset"] = mask[:, None]
    out = env.reset(nxt)
    ref_obs = ref.reset_fleets(mask.numpy())
    np.testing.assert_array_equal(out[GROUP, "observation"].numpy(), ref_obs)
    # set_seed takes effect at the next full reset and restarts every fleet's streams.
    env.set_seed(5)
    np.testing.assert_array_equal(env.reset()[GROUP, "observation"].numpy(), ref.reset(5))
    twin = FleetEnv(6, "disturbance", 3, seed=5, num_threads=1)
    np.testing.assert_array_equal(twin.reset()[GROUP, "observation"].numpy(), ref.reset(5))


def test_same_seed_same_rollout() -> None:
    rolls = []
    for _ in range(2):
        env = FleetEnv(8, "moving_target", 3, seed=3, episode_time=5.0, info=True, state=True)
        torch.manual_seed(1)
        rolls.append(env.rollout(120, break_when_any_done=False))
    assert (rolls[0] == rolls[1]).all()
    info = rolls[0]["next", GROUP, "info"]
    assert info["position"].shape == (8, 120, 3, 3) and info["status"].dtype == torch.uint8
    assert rolls[0]["next", "state"].shape == (8, 120, 3 * 14 + 6)


def test_bad_use_raises_uav_env_errors() -> None:
    with pytest.raises(TypeError, match=r"FleetEnv\(\) got an unexpected keyword argument 'x'"):
        FleetEnv(2, x=1)
    env = FleetEnv(2, seed=0, episode_time=0.2)
    with pytest.raises(uav_env.StateError, match="call reset"):
        env.rand_step(env.full_action_spec.zero().update(env.full_done_spec.zero()))
    td = env.reset()
    bad = td.clone()
    bad[GROUP] = bad[GROUP].clone()
    with pytest.raises(uav_env.ShapeError, match=r"expected \(2, 3, 2\)"):
        env._step(TensorDict({GROUP: {"action": torch.zeros(2, 3, 3)}}, batch_size=[2]))
    td[GROUP, "action"] = torch.full((2, 3, 2), float("nan"))
    with pytest.raises(uav_env.NonFiniteError):
        env.step(td)
    for _ in range(2):
        td = env.rand_step(td)["next"].clone()
    assert td["done"].all()
    with pytest.raises(uav_env.StateError, match=r"fleets \[0, 1\] ended"):
        env.rand_step(td)


def test_pickles_by_constructor() -> None:
    env = FleetEnv(4, "switching_target", 2, seed=11, episode_time=3.0)
    clone = pickle.loads(pickle.dumps(env))
    assert isinstance(clone, FleetEnv) and clone.batch.config == env.batch.config
    torch.testing.assert_close(
        clone.reset()[GROUP, "observation"], env.reset()[GROUP, "observation"]
    )


# --- FleetEnv.rollout's fast path against TorchRL's own loop ---------------------------------

# Tilt crashes end the fleets' episodes at different steps (partial resets), the time limit
# ends them all at once (full resets), within a 150-step rollout.
_CRASHY = {
    "episode_time": 6.0,
    "start": {"half_width": 1.5, "min_separation": 0.5},
    "termination": {"crash_tilt_deg": 10.0},
}


def _assert_same_td(a: TensorDictBase, b: TensorDictBase, path: tuple = ()) -> None:
    """Same structure (key order, batch sizes, names), dtypes, layout and values (NaN too)."""
    assert type(a) is type(b), path
    assert a.batch_size == b.batch_size and a.names == b.names and a.device == b.device, path
    assert list(a.keys()) == list(b.keys()), path
    for k in a.keys():
        x, y = a.get(k), b.get(k)
        if isinstance(x, TensorDictBase):
            _assert_same_td(x, y, (*path, k))
            continue
        where = (*path, k)
        assert (x.dtype, x.shape, x.is_contiguous(), x.requires_grad) == (
            y.dtype,
            y.shape,
            y.is_contiguous(),
            y.requires_grad,
        ), where
        torch.testing.assert_close(x, y, rtol=0, atol=0, equal_nan=True, msg=str(where))


def _random_action(td: TensorDictBase) -> torch.Tensor:
    return torch.rand(*td.batch_size, 3, 2) * 2 - 1


def _prev_action_policy(td: TensorDictBase) -> TensorDictBase:
    # Reads the carried action (absent at step 0, zero-padded after a partial reset).
    a = _random_action(td)
    prev = td.get((GROUP, "action"), None)
    td[GROUP, "action"] = a if prev is None else (a + 0.5 * prev).clamp(-1, 1)
    return td


def _mlp_policy(env: FleetEnv, grad: bool = False) -> TensorDictModule:
    # High gains: bang-bang actions that tilt the drones over.
    torch.manual_seed(5)
    net = torch.nn.Sequential(torch.nn.Linear(env.batch.obs_dim, 2), torch.nn.Tanh())
    with torch.no_grad():
        net[0].weight.mul_(50.0)
    net.requires_grad_(grad)
    return TensorDictModule(net, in_keys=[(GROUP, "observation")], out_keys=[(GROUP, "action")])


def _in_place_policy(td: TensorDictBase) -> TensorDictBase:
    # TorchRL hands the last step's "next" tensors on to the next root: edits show in both.
    td[GROUP, "observation"].mul_(0.5)
    td[GROUP, "action"] = _random_action(td)
    return td


def _extra_key_policy(from_step: int) -> Any:
    calls = [0]

    def policy(td: TensorDictBase) -> TensorDictBase:
        td[GROUP, "action"] = _random_action(td)
        if calls[0] >= from_step:
            td[GROUP, "loc"] = td[GROUP, "action"] * 0.5
        calls[0] += 1
        return td

    return policy


_POLICIES = {
    "random": lambda env: None,
    "apf": lambda env: ExpertPolicy(env, "apf"),
    "mlp": _mlp_policy,
    "prev_action": lambda env: _prev_action_policy,
    "in_place": lambda env: _in_place_policy,
}


def _both_rollouts(
    make_policy: Any,
    steps: int,
    n_fleets: int = 16,
    config: Any = None,
    threads: int = 1,
    n: int = 3,
    **kwargs: Any,
) -> tuple[Any, Any]:
    """FleetEnv.rollout and EnvBase.rollout on twin envs, from the same torch seed: each
    result, the env's batch state and torch's generator state after."""
    out = []
    for rollout in (FleetEnv.rollout, EnvBase.rollout):
        env = FleetEnv(
            n_fleets, "fixed_target", n, seed=0, num_threads=threads, **(config or _CRASHY)
        )
        policy = make_policy(env)
        torch.manual_seed(0)
        td = rollout(env, steps, policy, **kwargs)
        out.append((td, env.batch.get_state(), env._ended.copy(), torch.get_rng_state()))
    return out[0], out[1]


def _assert_same_rollout(fast: Any, generic: Any) -> None:
    _assert_same_td(fast[0], generic[0])
    assert fast[1] == generic[1]  # the batch ended in the same state
    np.testing.assert_array_equal(fast[2], generic[2])  # the same fleets await a reset
    assert torch.equal(fast[3], generic[3])  # the same draws from torch's generator


@pytest.mark.parametrize("policy", sorted(_POLICIES))
@pytest.mark.parametrize("break_when_any_done", [False, True])
def test_fast_rollout_equals_torchrl_rollout(
    policy: str, break_when_any_done: bool, monkeypatch: pytest.MonkeyPatch
) -> None:
    fast, generic = _both_rollouts(_POLICIES[policy], 150, break_when_any_done=break_when_any_done)
    _assert_same_rollout(fast, generic)
    td = fast[0]
    ends = _ends(td)
    if break_when_any_done:
        assert ends[:, -1].any() and not ends[:, :-1].any() and td.batch_size[1] < 150
    else:
        # Partial resets (some fleets at a step) and full ones were both exercised.
        per_step = ends.sum(dim=0)
        assert ((per_step > 0) & (per_step < 16)).any() and td.batch_size == (16, 150)
    # The fast path ran: TorchRL's per-step loop was not called.
    env = FleetEnv(4, "fixed_target", 3, seed=0, num_threads=1, **_CRASHY)

    def boom(*args: Any, **kwargs: Any) -> None:
        raise AssertionError("TorchRL's loop ran")

    monkeypatch.setattr(EnvBase, "_rollout_nonstop", boom)
    monkeypatch.setattr(EnvBase, "_rollout_stop_early", boom)
    env.rollout(20, _POLICIES[policy](env), break_when_any_done=break_when_any_done)


def test_fast_rollout_info_state_and_both_stackings(monkeypatch: pytest.MonkeyPatch) -> None:
    # Two threads: the trajectory's final copies are split between two threads.
    config = {**_CRASHY, "info": True, "state": True}
    for contiguous, threads in ((True, 1), (False, 2), (None, 2)):
        fast, generic = _both_rollouts(
            _POLICIES["random"],
            150,
            n_fleets=17,
            config=config,
            threads=threads,
            break_when_any_done=False,
            return_contiguous=contiguous,
        )
        _assert_same_rollout(fast, generic)
    assert fast[0]["next", GROUP, "info", "status"].dtype == torch.uint8
    assert fast[0]["state"].shape == (17, 150, 3 * 14 + 6)
    # One drone: observation rows too narrow for the workers to write them into the
    # trajectories (the copies run in Python, split between two threads).
    fast, generic = _both_rollouts(
        _POLICIES["random"], 120, threads=2, n=1, break_when_any_done=False
    )
    _assert_same_rollout(fast, generic)
    assert fast[0][GROUP, "observation"].shape == (16, 120, 1, 20)
    # One step, and one fleet.
    for steps, fleets in ((1, 16), (40, 1)):
        fast, generic = _both_rollouts(
            _POLICIES["apf"], steps, n_fleets=fleets, break_when_any_done=False
        )
        _assert_same_rollout(fast, generic)
        assert fast[0].batch_size == (fleets, steps)
    # break_when_any_done: the arrays are sized for the time limit, and grow past it if need be.
    fast, generic = _both_rollouts(
        _POLICIES["random"], 200, config={"episode_time": 6.0}, break_when_any_done=True
    )
    _assert_same_rollout(fast, generic)
    assert fast[0].batch_size == (16, 60)
    monkeypatch.setattr(FleetEnv, "max_steps", property(lambda self: 7))
    fast, generic = _both_rollouts(
        _POLICIES["random"], 200, config={"episode_time": 6.0}, break_when_any_done=True
    )
    _assert_same_rollout(fast, generic)
    assert fast[0].batch_size == (16, 60)


def test_fast_rollout_hands_over_to_torchrl() -> None:
    # A policy writing other keys (from the first step or a later one), an action with a
    # gradient, and arguments without a fast path: TorchRL's loop, with the same result.
    for from_step in (0, 5):
        fast, generic = _both_rollouts(
            lambda env, s=from_step: _extra_key_policy(s), 150, break_when_any_done=False
        )
        _assert_same_rollout(fast, generic)
        if from_step == 0:
            assert fast[0][GROUP, "loc"].shape == (16, 150, 3, 2)
    with pytest.raises(RuntimeError, match="exclusive"):
        _both_rollouts(lambda env: _extra_key_policy(5), 20, return_contiguous=True)
    fast, generic = _both_rollouts(
        lambda env: _mlp_policy(env, grad=True), 60, break_when_any_done=False
    )
    _assert_same_rollout(fast, generic)
    assert fast[0][GROUP, "action"].requires_grad
    fast, generic = _both_rollouts(_POLICIES["random"], 40, set_truncated=True)
    _assert_same_rollout(fast, generic)
    assert fast[0]["next", "truncated"][:, -1].all()
    seen = []
    fast, generic = _both_rollouts(
        _POLICIES["random"],
        30,
        callback=lambda env, td: seen.append(td["done"].clone()),
        break_when_any_done=False,
    )
    _assert_same_rollout(fast, generic)
    assert len(seen) == 2 * 29


def test_partial_steps_step_only_the_masked_fleets() -> None:
    # rollout(break_when_all_done=True): TorchRL keeps stepping the fleets still flying with a
    # "_step" mask, which a batch-locked env must honour. Each fleet flies exactly its first
    # episode (the same draws as a non-stop rollout's, whose other fleets do not interact),
    # then holds its last step; its state does not advance.
    env = FleetEnv(8, "fixed_target", 3, seed=0, num_threads=1, **_CRASHY)
    torch.manual_seed(0)
    td = env.rollout(100, break_when_all_done=True)
    ends = _ends(td).int().argmax(dim=1)
    assert len(set(ends.tolist())) > 1 and _ends(td)[torch.arange(8), ends].all()
    assert td.batch_size == (8, int(ends.max()) + 1) and (GROUP, "_neg_step") not in td.keys(True)
    twin = FleetEnv(8, "fixed_target", 3, seed=0, num_threads=1, **_CRASHY)
    torch.manual_seed(0)
    ref = twin.rollout(td.batch_size[1], break_when_any_done=False)
    plan_dt = env.batch.config["sim"]["plan_dt"]
    for f, t in enumerate(ends.tolist()):
        for k in ref.keys(True, True):
            mine = td[k][f]
            torch.testing.assert_close(mine[: t + 1], ref[k][f, : t + 1], equal_nan=True, msg=k)
            held = mine[t : t + 1].expand_as(mine[t:])
            torch.testing.assert_close(mine[t:], held, equal_nan=True, msg=k)
        assert env.batch.time[f] == pytest.approx((t + 1) * plan_dt)
    # A step with a "_step" mask leaves the other fleets as they were, rows and state (and
    # does not read their actions).
    env = FleetEnv(2, seed=0, num_threads=1)
    td = env.reset()
    td[GROUP, "action"] = torch.full((2, 3, 2), 0.3)
    last = env.step(td)["next"].clone()
    before = env.batch.get_fleet_state(1)
    td = last.clone()
    td[GROUP, "action"] = torch.tensor([-0.3, float("nan")])[:, None, None].expand(2, 3, 2)
    td["_step"] = torch.tensor([[True], [False]])
    out = env.step(td)["next"]
    assert env.batch.get_fleet_state(1) == before
    _assert_same_td(out[1:], last[1:])
    assert not torch.equal(out[GROUP, "observation"][0], last[GROUP, "observation"][0])


# --- the experts as policies -----------------------------------------------------------------


def test_rollouts_reuse_only_buffers_nobody_holds() -> None:
    # Large trajectory buffers are pooled between rollouts: one still held (or any view of
    # it) must never be written by a later rollout, and a dropped one is reused.
    from uav_env.envs import torchrl as tr

    # The random actions come from torch's global generator: seeded, so the env states
    # compared at the end do not depend on the draws of the tests run before.
    torch.manual_seed(0)
    env = FleetEnv(256, n_agents=3, seed=0, num_threads=1)
    first = env.rollout(40, break_when_any_done=False)
    kept = first.clone()
    obs_view = first[GROUP, "observation"][:, 5]
    kept_view = obs_view.clone()
    for _ in range(3):
        env.rollout(40, break_when_any_done=False)
    for k in kept.keys(True, True):
        torch.testing.assert_close(first[k], kept[k], rtol=0, atol=0, equal_nan=True)
    assert torch.equal(obs_view, kept_view)
    del first, kept
    ptrs = {b.ctypes.data for b in tr._POOL}
    torch.manual_seed(7)  # the random actions come from torch's global generator
    again = env.rollout(40, break_when_any_done=False)
    assert again[GROUP, "observation"].numpy().ctypes.data in ptrs
    twin = FleetEnv(256, n_agents=3, seed=0, num_threads=1)
    for _ in range(4):  # `again` is env's fifth rollout
        twin.rollout(40, break_when_any_done=False)
    torch.manual_seed(7)
    ref = twin.rollout(40, break_when_any_done=False)
    for k in ref.keys(True, True):
        torch.testing.assert_close(again[k], ref[k], rtol=0, atol=0, equal_nan=True)


def test_expert_policy_flies_the_formation() -> None:
    env = FleetEnv(4, "fixed_target", 3, seed=0, num_threads=1)
    pol = ExpertPolicy(env, "pso")
    assert isinstance(pol, TensorDictModuleBase)
    assert pol.in_keys == [(GROUP, "observation")] and pol.out_keys == [(GROUP, "action")]
    td = env.rollout(300, policy=pol, break_when_any_done=False)
    d_p = env.batch.config["geometry"]["target_distance"]
    final = td["next", "metrics", "d_t"][:, -1, 0]
    assert (final - d_p).abs().max() < 0.1, final
    # The same actions as the expert called on the observations directly.
    direct = uav_env.experts.PSOExpert(env.batch, seed=0)
    obs = td[GROUP, "observation"][:, 0].numpy()
    np.testing.assert_array_equal(td[GROUP, "action"][:, 0].numpy(), direct.act(obs))


def test_expert_policy_in_a_collector() -> None:
    env = FleetEnv(8, "member_failure", 3, seed=0, num_threads=1, episode_time=3.0)
    collector = Collector(
        env, ExpertPolicy(env, "apf"), frames_per_batch=8 * 40, total_frames=8 * 80
    )
    batches = list(collector)
    collector.shutdown()
    assert len(batches) == 2 and all(b.batch_size == (8, 40) for b in batches)
    assert batches[1]["next", "done"].any()  # the 30-step episodes reset inside the collector


def test_short_import_path() -> None:
    short = importlib.import_module("uav_env.torchrl")
    assert short is importlib.import_module("uav_env.envs.torchrl") and short.FleetEnv is FleetEnv
    assert uav_env.torchrl is short


def test_formation_features_are_the_cost_errors_and_slot_symmetric() -> None:
    from uav_env.torchrl import FORMATION_FEATURES, FormationObservation, formation_features

    b = uav_env.FleetBatch(5, "fixed_target", 3, seed=2)
    obs = torch.from_numpy(b.reset(2).copy())
    f = formation_features(obs)
    assert f.shape == (5, 3, FORMATION_FEATURES)
    fields = b.obs_fields
    r = obs[..., fields["target_offset"]]
    e_t = r.norm(dim=-1) - obs[..., fields["target_distance"]][..., 0]
    torch.testing.assert_close(f[..., 3], e_t)  # e_T, after e_T·u_T
    # The neighbour slots swap order on the ring: the features must not change.
    own, slot = 20, 9
    swapped = obs.clone()
    swapped[..., own : own + slot] = obs[..., own + slot : own + 2 * slot]
    swapped[..., own + slot : own + 2 * slot] = obs[..., own : own + slot]
    torch.testing.assert_close(formation_features(swapped), f)
    assert not torch.equal(swapped, obs)
    # As a transform of the env.
    from torchrl.envs import TransformedEnv

    env = TransformedEnv(FleetEnv(4, seed=0), FormationObservation())
    check_env_specs(env)
    td = env.rollout(3)
    torch.testing.assert_close(
        td["next", GROUP, "formation"], formation_features(td["next", GROUP, "observation"])
    )


def test_bad_reset_mask_changes_nothing() -> None:
    env, twin = FleetEnv(2, seed=0, num_threads=1), FleetEnv(2, seed=0, num_threads=1)
    act = TensorDict({GROUP: {"action": torch.full((2, 3, 2), 0.3)}}, batch_size=[2])
    for e in (env, twin):
        e.reset()
        e.step(act.clone())
    t = env.batch.time.copy()
    for mask, err, match in [
        (torch.ones(2, 1), uav_env.InputTypeError, r"bool tensor .* got dtype torch.float32"),
        (torch.ones(2, 1, dtype=torch.int64), uav_env.InputTypeError, "dtype torch.int64"),
        (torch.ones(2, 3, dtype=torch.bool), uav_env.ShapeError, r"\(2, 3\), expected \(2, 1\)"),
    ]:
        with pytest.raises(err, match=match):
            env.reset(TensorDict({"_reset": mask}, [2]))
    np.testing.assert_array_equal(env.batch.time, t)  # nothing was reset
    a, b = env.step(act.clone()), twin.step(act.clone())
    _assert_same_td(a["next"], b["next"])


def test_action_dtypes_convert_or_raise() -> None:
    env, twin = FleetEnv(2, seed=0, num_threads=1), FleetEnv(2, seed=0, num_threads=1)
    env.reset()
    twin.reset()
    value = torch.full((2, 3, 2), 0.375)  # exact in bfloat16 and float16
    for dtype in (torch.bfloat16, torch.float16, torch.float64):
        a = env.step(TensorDict({GROUP: {"action": value.to(dtype)}}, [2]))
        b = twin.step(TensorDict({GROUP: {"action": value}}, [2]))
        _assert_same_td(a["next"], b["next"])
    with pytest.raises(uav_env.InputTypeError, match=r"dtype torch.complex64, expected torch"):
        env.step(TensorDict({GROUP: {"action": value.to(torch.complex64)}}, [2]))
