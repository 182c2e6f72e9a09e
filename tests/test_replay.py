"""Replays: record, save, load, re-simulate bit for bit; broken and foreign files; bad input."""

from __future__ import annotations

import json
import zipfile
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

import uav_env
from uav_env import replay
from uav_env.experts import PSOExpert
from uav_env.registration import register_envs
from uav_env.replay import FORMAT_VERSION, Recorder, Replay

register_envs()


def _snapshots() -> bool:
    return hasattr(uav_env.FleetBatch, "get_fleet_state")


def test_member_failure_pso_round_trip(tmp_path: Path) -> None:
    env = uav_env.parallel_env("member_failure", 3, seed=11)
    path = replay.record(env, "pso", 300, seed=0, path=tmp_path / "mf.npz")
    assert path == tmp_path / "mf.npz" and path.is_file()
    r = Replay.load(path)
    assert (r.scenario, r.policy, r.seed, r.steps, r.n_agents) == (
        "member_failure",
        "pso",
        0,
        300,
        3,
    )
    assert r.positions.shape == (301, 3, 3) and r.attitudes.shape == (301, 3, 4)
    assert r.targets.shape == (301, 3) and r.metrics.shape == (301, uav_env._core.N_METRICS)
    assert r.actions.shape == (300, 3, 2) and r.time[-1] == pytest.approx(30.0)
    # The failed member is in the file: failing at 3 s, then landed on the floor.
    assert r.status[0].tolist() == [0, 0, 0]
    assert r.status[31, 0] == 1 and r.status[-1, 0] == 2 and r.positions[-1, 0, 2] < 0.05
    np.testing.assert_allclose(np.linalg.norm(r.attitudes, axis=-1), 1.0, atol=1e-5)
    again = r.resimulate()
    assert again.differences(r) == []
    assert again.positions.tobytes() == r.positions.tobytes()
    assert r.meta["initial_state"] == ("snapshot" if _snapshots() else "seed")


def test_disturbance_random_round_trip(tmp_path: Path) -> None:
    b = uav_env.FleetBatch(1, "disturbance", 3, seed=5, num_threads=1)
    path = replay.record(b, None, 300, seed=2, path=tmp_path / "d.npz")
    r = Replay.load(path)
    assert r.policy == "random" and r.steps == 300
    assert np.abs(r.actions).max() <= 1.0 and np.unique(r.actions).size > 100
    assert r.resimulate().differences(r) == []
    # Recording is itself deterministic: the same seed gives the same file contents.
    assert Replay.record(b, None, 300, seed=2).differences(r) == []


def test_save_load_is_lossless_and_differences_see_a_change(tmp_path: Path) -> None:
    r = Replay.record(uav_env.parallel_env("moving_target"), "apf", 120, seed=3)
    loaded = Replay.load(r.save(tmp_path / "m.npz"))
    assert loaded.differences(r) == [] and loaded.meta["config"] == r.config
    # A different action changes the re-simulated trajectory, and differences() says where.
    arrays = dict(loaded.arrays)
    arrays["actions"] = arrays["actions"].copy()
    arrays["actions"][60, 1] = -arrays["actions"][60, 1] + 0.5
    changed = Replay(loaded.meta, arrays).resimulate()
    diff = changed.differences(r)
    assert any(d.startswith("positions:") for d in diff)
    assert "first at row 61" in next(d for d in diff if d.startswith("positions:"))


def test_a_file_from_before_sim_precision_replays_on_the_f64_kernel() -> None:
    kw = {"num_threads": 1, "seed": 5}
    r64 = Replay.record(
        uav_env.FleetBatch(1, "disturbance", 3, sim={"precision": "f64"}, **kw), None, 100, seed=2
    )
    # A file written before the field existed names no precision: it was the f64 kernel's.
    meta = json.loads(json.dumps(r64.meta))
    del meta["config"]["sim"]["precision"]
    meta["overrides"] = {k: v for k, v in meta["overrides"].items() if k != "sim"}
    old = Replay(meta, r64.arrays)
    assert old.resimulate().differences(r64) == []
    # A file of the default (f32) kernel names it and re-simulates on it, and the two kernels'
    # trajectories differ.
    r32 = Replay.record(uav_env.FleetBatch(1, "disturbance", 3, **kw), None, 100, seed=2)
    assert r32.config["sim"]["precision"] == "f32"
    assert r32.resimulate().differences(r32) == []
    assert r32.positions.tobytes() != r64.positions.tobytes()


def test_gym_env_expert_objects_and_overrides() -> None:
    g = gym.make("uav_env/FixedTarget-v0", episode_time=5.0, airframe="cf2x")
    r = Replay.record(g, None, seed=1)
    assert r.steps == 50 and r.overrides == {"episode_time": 5.0, "airframe": "cf2x"}
    assert r.resimulate().differences(r) == []
    env = uav_env.parallel_env("switching_target", 4)
    for policy, label in ((PSOExpert(env, seed=9), "pso"), (PSOExpert(env).act, "pso")):
        r = Replay.record(env, policy, 80, seed=4)
        assert r.policy == label and r.n_agents == 4
        assert r.resimulate().differences(r) == []


def test_whole_episode_and_early_end() -> None:
    env = uav_env.parallel_env("fixed_target", episode_time=1.0)
    assert Replay.record(env, "pso", seed=0).steps == 10  # steps=None: until truncation
    assert Replay.record(env, "pso", 1000, seed=0).steps == 10
    assert Replay.record(env, "pso", 0, seed=0).positions.shape == (1, 3, 3)


def test_fleet_of_a_batch() -> None:
    b = uav_env.FleetBatch(3, "disturbance", 3, seed=0, num_threads=2)
    r1 = Replay.record(b, "pso", 60, seed=8, fleet=1)
    r0 = Replay.record(b, "pso", 60, seed=8, fleet=0)
    assert (r1.fleet, r1.meta["num_fleets"]) == (1, 3)
    assert not np.array_equal(r0.positions, r1.positions)  # fleets start differently
    assert r0.resimulate().differences(r0) == []  # fleet 0 of any batch, from its seed
    if _snapshots():
        assert r1.resimulate().differences(r1) == []
    else:
        # Fleet streams are keyed by fleet index; a batch of one only has fleet 0.
        with pytest.raises(uav_env.ReplayError, match=r"fleet 1 of a 3-fleet batch.*snapshot"):
            r1.resimulate()


def test_recorder_in_a_loop_of_your_own(tmp_path: Path) -> None:
    env = uav_env.parallel_env("member_failure")
    obs, _ = env.reset(seed=6)
    rec = Recorder(env, seed=6, policy="half-pso")
    while env.agents:
        act = {a: 0.5 * v for a, v in env.expert_actions("pso").items()}
        obs, *_ = rec.step(act)
    r = Replay.load(rec.replay().save(tmp_path / "own.npz"))
    assert r.steps == 300 and r.policy == "half-pso"
    assert r.actions[-1, 0].tolist() == [0.0, 0.0]  # the failed member got no action
    assert r.resimulate().differences(r) == []


def test_recorder_keeps_one_episode_across_an_autoreset() -> None:
    # A batch that autoresets on the next step starts the fleet's next episode; the replay
    # ends with the first one (it used to go on into the second, which re-simulated wrong).
    b = uav_env.FleetBatch(2, "fixed_target", seed=1, num_threads=1, sim={"episode_time": 1.0})
    assert b.autoreset == "next_step"
    b.reset(seed=4)
    rec = Recorder(b, 4, "pso", fleet=1)
    for _ in range(15):
        rec.step(b.expert_actions("pso"))
    assert b.time[1] == pytest.approx(0.4)  # the batch flew on into its next episode
    r = rec.replay()
    assert r.steps == 10 and r.time[-1] == pytest.approx(1.0) and r.truncated[-1].all()
    assert np.all(np.diff(r.time) > 0)
    assert r.resimulate().differences(r) == []
    with pytest.raises(uav_env.ConfigError, match="same_step"):
        Recorder(uav_env.FleetBatch(1, autoreset="same_step"), 0)


def test_recorder_refuses_an_env_changed_behind_its_back() -> None:
    env = uav_env.UavGymEnv("fixed_target")
    env.reset(seed=1)
    rec = Recorder(env, 1, "zero")
    for _ in range(5):
        rec.step(np.zeros(env.action_space.shape, np.float32))
    env.reset(seed=1)  # mid-episode: the frames would jump back to t = 0
    with pytest.raises(uav_env.StateError, match="reset or stepped other than through"):
        rec.step(np.zeros(env.action_space.shape, np.float32))
    b = uav_env.FleetBatch(2, "fixed_target", num_threads=1)
    b.reset(seed=0)
    rec = Recorder(b, 0)
    b.step(b.expert_actions("pso"))  # not through the recorder: its action is not recorded
    with pytest.raises(uav_env.StateError, match=r"t = 0\.00 s, now 0\.10 s"):
        rec.step(b.expert_actions("pso"))
    assert rec.replay().steps == 0


# --- broken, foreign and old files -----------------------------------------------------------


@pytest.fixture
def saved(tmp_path: Path) -> Path:
    return replay.record(uav_env.parallel_env(), "pso", 50, seed=0, path=tmp_path / "ok.npz")


def test_truncated_file(saved: Path, tmp_path: Path) -> None:
    data = saved.read_bytes()
    for keep in (len(data) // 2, len(data) - 10, 100):
        cut = tmp_path / f"cut{keep}.npz"
        cut.write_bytes(data[:keep])
        with pytest.raises(uav_env.ReplayError, match="truncated"):
            Replay.load(cut)


def test_corrupted_file(saved: Path, tmp_path: Path) -> None:
    data = bytearray(saved.read_bytes())
    with zipfile.ZipFile(saved) as z:
        info = z.getinfo("positions.npy")
    # Flip bytes inside the compressed positions: deflate or the zip CRC-32 notice it.
    for k, off in enumerate((info.header_offset + 80, info.header_offset + 400)):
        bad = bytearray(data)
        bad[off] ^= 0xFF
        path = tmp_path / f"bad{k}.npz"
        path.write_bytes(bytes(bad))
        with pytest.raises(uav_env.ReplayError, match="corrupted"):
            Replay.load(path)


def _rewrite(src: Path, dst: Path, edit_meta=None, edit_arrays=None) -> Path:
    with np.load(src, allow_pickle=False) as z:
        entries = {k: z[k] for k in z.files}
    meta = json.loads(bytes(entries.pop("meta")).decode())
    if edit_meta:
        edit_meta(meta)
    if edit_arrays:
        edit_arrays(entries)
    raw = np.frombuffer(json.dumps(meta).encode(), np.uint8)
    np.savez_compressed(dst, meta=raw, **entries)
    return dst


def test_tampered_arrays_fail_the_digest(saved: Path, tmp_path: Path) -> None:
    def nudge(a: dict) -> None:
        a["positions"] = a["positions"] + 1e-9

    path = _rewrite(saved, tmp_path / "t.npz", edit_arrays=nudge)
    with pytest.raises(uav_env.ReplayError, match="digest"):
        Replay.load(path)


def test_other_format_version(saved: Path, tmp_path: Path) -> None:
    path = _rewrite(saved, tmp_path / "v.npz", lambda m: m.update(format_version=99))
    with pytest.raises(uav_env.ReplayVersionError, match=f"format version 99.*{FORMAT_VERSION}"):
        Replay.load(path)
    assert issubclass(uav_env.ReplayVersionError, uav_env.ReplayError)
    assert issubclass(uav_env.ReplayError, (uav_env.UavEnvError, ValueError))


@pytest.mark.parametrize(
    ("field", "value", "expected"),
    [
        ("steps", "abc", "an int >= 0"),
        ("steps", None, "an int >= 0"),
        ("seed", "x", r"an int in \[0, 2\*\*64\)"),
        ("seed", -1, r"an int in \[0, 2\*\*64\)"),
        ("config", "x", "the resolved configuration"),
        ("config", {"sim": {}}, "the resolved configuration"),
        ("overrides", [1, 2], "a dict of configuration overrides"),
        ("fleet", "x", "an int >= 0"),
        ("fleet", 7, "not one of its 1 fleets"),
        ("n_agents", 3.0, "an int >= 1"),
        ("initial_state", "blob", '"seed" or "snapshot"'),
    ],
)
def test_edited_metadata_is_refused_naming_the_field(
    saved: Path, tmp_path: Path, field: str, value: object, expected: str
) -> None:
    # The digest covers the arrays only: an edited field must still be a ReplayError at
    # load, naming it, not a raw error wherever the field is first used.
    path = _rewrite(saved, tmp_path / "m.npz", lambda m: m.update({field: value}))
    with pytest.raises(uav_env.ReplayError, match=expected) as e:
        Replay.load(path)
    if field != "fleet" or value == "x":
        assert repr(field) in str(e.value)


@pytest.mark.parametrize("version", [True, 1.0, "1"])
def test_a_format_version_must_be_the_int(saved: Path, tmp_path: Path, version: object) -> None:
    path = _rewrite(saved, tmp_path / "v.npz", lambda m: m.update(format_version=version))
    with pytest.raises(uav_env.ReplayVersionError):
        Replay.load(path)


def test_not_a_replay(saved: Path, tmp_path: Path) -> None:
    with pytest.raises(uav_env.ReplayError, match="no replay file"):
        Replay.load(tmp_path / "missing.npz")
    text = tmp_path / "notes.npz"
    text.write_text("hello")
    with pytest.raises(uav_env.ReplayError, match="not a uav_env replay"):
        Replay.load(text)
    other = tmp_path / "other.npz"
    np.savez(other, x=np.arange(3))
    with pytest.raises(uav_env.ReplayError, match="no 'meta' entry"):
        Replay.load(other)
    path = _rewrite(saved, tmp_path / "f.npz", lambda m: m.update(format="something.else"))
    with pytest.raises(uav_env.ReplayError, match="not a uav_env replay"):
        Replay.load(path)

    def drop(a: dict) -> None:
        del a["attitudes"]

    path = _rewrite(saved, tmp_path / "d.npz", edit_arrays=drop)
    with pytest.raises(uav_env.ReplayError):
        Replay.load(path)


def test_bad_arguments() -> None:
    env = uav_env.parallel_env()
    with pytest.raises(uav_env.ConfigError, match="steps = -1"):
        Replay.record(env, "pso", -1, seed=0)
    with pytest.raises(uav_env.ConfigError, match=r"unknown policy 'nope'.*pso"):
        Replay.record(env, "nope", 5, seed=0)
    with pytest.raises(uav_env.InputTypeError, match="policy must be"):
        Replay.record(env, 42, 5, seed=0)  # type: ignore[arg-type]
    with pytest.raises(uav_env.InputTypeError, match="cannot record a object"):
        Replay.record(object(), "pso", 5, seed=0)
    with pytest.raises(uav_env.ConfigError, match="fleet = 1"):
        Replay.record(env, "pso", 5, seed=0, fleet=1)
    b = uav_env.FleetBatch(2, seed=0)
    with pytest.raises(uav_env.ConfigError, match="fleet = 2 is out of range"):
        Replay.record(b, "pso", 5, seed=0, fleet=2)
    with pytest.raises(uav_env.ConfigError, match="same_step"):
        Replay.record(uav_env.FleetBatch(1, autoreset="same_step"), "pso", 5, seed=0)
    with pytest.raises(uav_env.ShapeError, match=r"expected \(2, 3, 2\)"):
        Replay.record(b, lambda obs: np.zeros((2, 2)), 5, seed=0)
    with pytest.raises(uav_env.InputTypeError, match="seed"):
        Recorder(env, seed=None)  # type: ignore[arg-type]


# --- the command line and record_episode -----------------------------------------------------


def test_demo_writes_a_replay_and_view_a_page(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from uav_env.cli import main

    rp = tmp_path / "demo.npz"
    assert main(["demo", "--scenario", "member_failure", "--seed", "3", "--replay", str(rp)]) == 0
    r = Replay.load(rp)
    assert (r.scenario, r.policy, r.seed, r.steps) == ("member_failure", "pso", 3, 300)
    assert r.resimulate().differences(r) == []
    other = replay.record(
        uav_env.parallel_env("member_failure"), "apf", 300, seed=3, path=tmp_path / "apf.npz"
    )
    assert main(["view", str(rp), str(other), "-o", str(tmp_path / "both.html")]) == 0
    assert (tmp_path / "both.html").stat().st_size < 2_000_000
    assert main(["view", str(rp)]) == 0 and (tmp_path / "demo.html").is_file()
    capsys.readouterr()
    assert main(["view", str(tmp_path / "missing.npz")]) == 2
    assert "no replay file" in capsys.readouterr().err


def test_paper_replays_are_run_0(tmp_path: Path) -> None:
    from uav_env.cli import main
    from uav_env.experiments import simulate

    args = ["paper", "--runs", "2", "--scenarios", "disturbance", "--planners", "pso", "apf"]
    assert main([*args, "--no-figures", "--quiet", "--replays", "--out", str(tmp_path)]) == 0
    names = sorted(p.name for p in tmp_path.iterdir())
    assert names == [
        "disturbance_apf.npz",
        "disturbance_pso.npz",
        "disturbance_replays.html",
        "report.md",
    ]
    assert "disturbance_replays.html" in (tmp_path / "report.md").read_text()
    trace = simulate("pso", "disturbance", runs=2, seed=0)
    r = Replay.load(tmp_path / "disturbance_pso.npz")
    assert r.metrics[:, 0].tobytes() == trace.d_t[:, 0].tobytes()  # run 0, exactly
    assert r.resimulate().differences(r) == []


def test_record_episode_writes_the_same_episode_as_a_replay(tmp_path: Path) -> None:
    from uav_env.render import record_episode

    # Unseeded on purpose: record_episode draws a fresh seed and the replay must record it, so
    # that it re-simulates whatever the draw (checked on 20 drawn seeds).
    env = uav_env.parallel_env("member_failure", render_mode="rgb_array")
    pso = PSOExpert(env)
    record_episode(env, tmp_path / "ep.gif", policy=pso.act, steps=40, replay=tmp_path / "ep.npz")
    r = Replay.load(tmp_path / "ep.npz")
    assert r.steps == 40 and r.policy == "pso" and r.resimulate().differences(r) == []
    g = gym.make("uav_env/Disturbance-v0", render_mode="rgb_array", episode_time=2.0)
    record_episode(g, tmp_path / "g.gif", seed=5, replay=tmp_path / "g.npz")
    r = Replay.load(tmp_path / "g.npz")
    assert (r.steps, r.seed, r.policy) == (20, 5, "random")
    assert r.resimulate().differences(r) == []
