"""`uav-env` refuses bad input up front: exit 2 and ``uav-env: error: ...`` (or argparse's usage
error) naming the flag, before any simulation, without partial outputs and without a traceback."""

from __future__ import annotations

import time
from pathlib import Path

import pytest

from uav_env.batch import FleetBatch
from uav_env.eval.cli import main


def _no_step(*_args: object, **_kwargs: object) -> None:
    raise AssertionError("the command simulated before refusing its input")


@pytest.fixture
def no_flight(monkeypatch: pytest.MonkeyPatch) -> None:
    """Any simulation step fails the test: a refused command must not fly first."""
    monkeypatch.setattr(FleetBatch, "step", _no_step)


def _refused(argv: list[str], capsys: pytest.CaptureFixture[str]) -> str:
    """Run `argv`, expecting exit 2 within seconds; return stderr."""
    capsys.readouterr()
    t0 = time.perf_counter()
    try:
        code = main(argv)
    except SystemExit as e:  # argparse's usage errors
        code = e.code
    assert time.perf_counter() - t0 < 10
    assert code == 2
    captured = capsys.readouterr()
    assert "Traceback" not in captured.err
    assert "error:" in captured.err
    return captured.err


PAPER = ["paper", "--runs", "1", "--scenarios", "fixed_target", "--no-figures", "--quiet"]
EVAL = ["eval", "--runs", "1", "--scenarios", "fixed_target", "--no-figures", "--quiet"]


@pytest.mark.parametrize(
    ("argv", "flag", "message"),
    [
        (["demo", "--replay", "{missing}/x.npz"], "--replay", "does not exist"),
        (["demo", "--gif", "{missing}/x.gif"], "--gif", "does not exist"),
        (["demo", "--replay", "{file}/x.npz"], "--replay", "is not a directory"),
        (["demo", "--replay", "{tmp}"], "--replay", "is a directory"),
        (["demo", "--gif", "{tmp}/x.png"], "--gif", ".gif or .mp4"),
        ([*PAPER, "--planners", "apf", "--out", "{file}/x"], "--out", "is not a directory"),
        ([*PAPER, "--planners", "apf", "--out", "{file}"], "--out", "is not a directory"),
        ([*EVAL, "--experts", "apf", "--out", "{file}/x"], "--out", "is not a directory"),
        ([*EVAL, "--experts", "apf", "--grid", "2", "--out", "{file}/x"], "--out", "not a dir"),
        ([*EVAL, "--experts", "--out", "{tmp}/e"], "--experts", "nothing to evaluate"),
        (
            [*PAPER, "--planners", "ppo", "--policy", "nope", "--out", "{tmp}/p"],
            "--policy",
            "'general'",
        ),
        (
            [*PAPER, "--planners", "apf", "--policy", "general", "--out", "{tmp}/p"],
            "--policy",
            "ppo",
        ),
    ],
)
def test_cli_refuses_bad_input_before_flying(
    argv: list[str],
    flag: str,
    message: str,
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    no_flight: None,
) -> None:
    (tmp_path / "file").write_text("")
    names = {"missing": tmp_path / "missing", "file": tmp_path / "file", "tmp": tmp_path}
    err = _refused([a.format(**names) for a in argv], capsys)
    assert flag in err and message in err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["file"]  # nothing written


@pytest.mark.parametrize(
    ("argv", "flag"),
    [
        (["demo", "--n-agents", "0"], "--n-agents"),
        (["demo", "--seed", "-1"], "--seed"),
        ([*PAPER, "--runs", "0"], "--runs"),
        ([*PAPER, "--n-agents", "-2"], "--n-agents"),
        ([*EVAL, "--shipped", "--experts", "--torch-threads", "0"], "--torch-threads"),
        ([*EVAL, "--torch-threads", "two"], "--torch-threads"),
        ([*EVAL, "--runs", "0"], "--runs"),
        ([*EVAL, "--grid", "0"], "--grid"),
        ([*EVAL, "--seeds", "0", "-1"], "--seeds"),
        (["view", "x.npz", "--at", "nan"], "--at"),
        (["view", "x.npz", "--at", "-1"], "--at"),
    ],
)
def test_cli_refuses_bad_numbers_at_parse_time(
    argv: list[str],
    flag: str,
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    no_flight: None,
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.chdir(tmp_path)
    err = _refused([*argv, "--out", str(tmp_path / "out")] if argv[0] != "demo" else argv, capsys)
    assert f"argument {flag}" in err and "expected" in err
    assert list(tmp_path.iterdir()) == []


def test_view_refuses_bad_outputs_before_writing(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from uav_env.replay import Replay

    rp = Replay.record(FleetBatch(1, "fixed_target", 2, 0, num_threads=1), "pso", 3, seed=0)
    rp = rp.save(tmp_path / "r.npz")
    for argv, flag in [
        (["-o", str(tmp_path / "missing" / "x.html")], "--out"),
        (["-o", str(tmp_path)], "--out"),
        (["--screenshot", str(tmp_path / "missing" / "x.png")], "--screenshot"),
        (["--screenshot", str(tmp_path / "x.png"), "--size", "0x300"], "--size"),
        (["--screenshot", str(tmp_path / "x.png"), "--size", "big"], "--size"),
        # The replay ends at 0.3 s: a later screenshot would show the last frame instead.
        (["--screenshot", str(tmp_path / "x.png"), "--at", "10"], "the replays end at 0.3 s"),
        (["--at", "0.2"], "needs --screenshot"),  # the page itself opens at 0 whatever --at
    ]:
        assert flag in _refused(["view", str(rp), *argv], capsys)
        assert sorted(p.name for p in tmp_path.iterdir()) == ["r.npz"]  # no page either


def test_paper_skips_ppo_only_when_not_asked_for(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    # Without stable-baselines3 the default planner list still runs (ppo skipped with a note);
    # asking for ppo explicitly is an error instead of a report without it.
    import uav_env.learn.policies as policies

    def no_sb3(*_args: object, **_kwargs: object) -> None:
        raise ImportError("loading or training SB3 policies needs stable-baselines3")

    monkeypatch.setattr(policies, "load_shipped_policy", no_sb3)
    out = tmp_path / "p"
    assert main([*PAPER, "--out", str(out)]) == 0
    assert "skipping the shipped PPO policy" in capsys.readouterr().err
    text = (out / "report.md").read_text()
    assert "| pso |" in text and "| ppo |" not in text
    monkeypatch.setattr(FleetBatch, "step", _no_step)
    for extra in (["--planners", "pso", "ppo"], ["--policy", "general"]):
        err = _refused([*PAPER, *extra, "--out", str(tmp_path / "q")], capsys)
        assert "stable-baselines3" in err and extra[0] in err
        assert not (tmp_path / "q").exists()


def test_paper_makes_its_out_directory_up_front(tmp_path: Path) -> None:
    out = tmp_path / "a" / "b"
    assert main([*PAPER, "--planners", "apf", "--out", str(out)]) == 0
    assert (out / "report.md").is_file()
