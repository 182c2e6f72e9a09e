"""The example scripts refuse bad flags up front: an argparse usage error (exit 2) naming the
flag, before any env is built, data collected, policy loaded or training started, without a
traceback and without creating their output directory."""

from __future__ import annotations

import argparse
import importlib.util
import json
import shlex
import time
from pathlib import Path
from types import ModuleType

import pytest
from _examples import EXAMPLES, load_example

import uav_env.learn.policies as policies
from uav_env.batch import FleetBatch

#: What each script needs installed to be imported.
NEEDS = {
    "train_ppo": "stable_baselines3",
    "train_sac": "stable_baselines3",
    "train_general": "stable_baselines3",
    "bc_from_pso": "stable_baselines3",
    "train_benchmarl": "benchmarl",
    "train_rllib": "ray",
    "gain_probe": "torch",
    "seed_bars": "torch",
    "record": "PIL",
}
#: The scripts that write into an ``--out`` directory.
OUT_DIR = {
    "train_ppo",
    "train_sac",
    "train_general",
    "bc_from_pso",
    "train_benchmarl",
    "train_rllib",
}

_loaded: dict[str, ModuleType] = {}


def _script(name: str) -> ModuleType:
    """Import examples/<name>.py once."""
    if name in NEEDS:
        pytest.importorskip(NEEDS[name])
    if name not in _loaded:
        _loaded[name] = load_example(name)
    return _loaded[name]


class _Worked(Exception):
    """Raised by the patched entry points: the script started real work."""


def _work(*_args: object, **_kwargs: object) -> None:
    raise _Worked("the script built an env, loaded a policy or started Ray before refusing")


@pytest.fixture
def no_work(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    """Building any env (every script flies or trains through FleetBatch), loading the
    shipped policy or starting Ray raises :class:`_Worked`; the cwd is `tmp_path`, so a
    default output directory would show up there."""
    monkeypatch.setattr(FleetBatch, "__init__", _work)
    monkeypatch.setattr(policies, "load_shipped_policy", _work)
    if importlib.util.find_spec("ray") is not None:
        import ray

        monkeypatch.setattr(ray, "init", _work)
    monkeypatch.chdir(tmp_path)


def _refused(name: str, argv: list[str], capsys: pytest.CaptureFixture[str]) -> str:
    """Run `name`'s main(argv), expecting a usage error within seconds; return stderr."""
    mod = _script(name)
    capsys.readouterr()
    t0 = time.perf_counter()
    with pytest.raises(SystemExit) as e:
        mod.main(argv)
    assert time.perf_counter() - t0 < 10
    err = capsys.readouterr().err
    assert e.value.code == 2, err
    assert "Traceback" not in err
    assert "error:" in err
    return err


CASES = [
    # train_benchmarl.py
    ("train_benchmarl", ["--eval-runs", "0"], "--eval-runs"),
    ("train_benchmarl", ["--eval-seed", "-1"], "--eval-seed"),
    ("train_benchmarl", ["--minibatch-size", "0"], "--minibatch-size"),
    ("train_benchmarl", ["--out", "{file}/x"], "--out"),
    # train_rllib.py
    ("train_rllib", ["--experts", "bogus"], "--experts"),
    ("train_rllib", ["--restore", "{tmp}"], "--restore"),
    ("train_rllib", ["--out", "{file}/x"], "--out"),
    # bc_from_pso.py
    ("bc_from_pso", ["--dagger-rounds", "-1"], "--dagger-rounds"),
    ("bc_from_pso", ["--bc-epochs", "-1"], "--bc-epochs"),
    ("bc_from_pso", ["--config", "bogus=1"], "--config"),
    ("bc_from_pso", ["--paper-reward"], "--paper-reward"),  # it was silently ignored
    # record.py
    ("record", ["--out", "{file}/x.gif"], "--out"),
    ("record", ["--out", "{tmp}/x.png"], "--out"),
    ("record", ["--n-agents", "0"], "--n-agents"),
    ("record", ["--seed", "-1"], "--seed"),
    # oscillation_legs.py
    ("oscillation_legs", ["--n-agents", "-1"], "--n-agents"),
    ("oscillation_legs", ["--seed", "-1"], "--seed"),
    # train_ppo.py
    ("train_ppo", ["--torch-threads", "0"], "--torch-threads"),
    ("train_ppo", ["--num-fleets", "0"], "--num-fleets"),
    ("train_ppo", ["--env-threads", "0"], "--env-threads"),
    ("train_ppo", ["--n-steps", "0"], "--n-steps"),
    ("train_ppo", ["--batch-size", "0"], "--batch-size"),
    ("train_ppo", ["--learning-rate", "nan"], "--learning-rate"),
    ("train_ppo", ["--lr-schedule", "bogus"], "--lr-schedule"),
    ("train_ppo", ["--extractor", "bogus"], "--extractor"),
    ("train_ppo", ["--config", "bogus=1"], "--config"),
    ("train_ppo", ["--config", "episode_time=-1"], "--config"),
    ("train_ppo", ["--reward-config", "bogus=1"], "--reward-config"),
    ("train_ppo", ["--out", "{file}/x"], "--out"),
    ("train_ppo", ["--gamma", "5"], "--gamma"),
    ("train_ppo", ["--net-arch", "0"], "--net-arch"),
    ("train_ppo", ["--eval-runs", "-3"], "--eval-runs"),
    ("train_ppo", ["--squash"], "--squash"),
    ("train_ppo", ["--benchmark", "--config", "bogus=1"], "--config"),
    # train_sac.py
    ("train_sac", ["--buffer-size", "0"], "--buffer-size"),
    ("train_sac", ["--max-minutes", "-1"], "--max-minutes"),
    ("train_sac", ["--train-freq", "0"], "--train-freq"),
    # train_general.py
    ("train_general", ["--n-list", "0"], "--n-list"),
    ("train_general", ["--n-weight", "2=abc"], "--n-weight"),
    ("train_general", ["--n-weight", "2=nan"], "--n-weight"),
    ("train_general", ["--n-weight", "2=-1"], "--n-weight"),
    ("train_general", ["--n-weight", "99=1"], "--n-weight"),
    ("train_general", ["--scenario-weight", "bogus=1"], "--scenario-weight"),
    ("train_general", ["--slots-per-part", "0"], "--slots-per-part"),
    ("train_general", ["--calibrate-runs", "10", "--calibrate-block", "3"], "--calibrate-runs"),
    ("train_general", ["--calibrate", "bogus"], "--calibrate"),
    ("train_general", ["--reward-config", "bogus=1"], "--reward-config"),
    ("train_general", ["--paper-reward"], "--paper-reward"),  # it was silently ignored
    # gain_probe.py, seed_bars.py (they share --seeds)
    ("gain_probe", ["--seeds", "20-10"], "--seeds"),
    ("gain_probe", ["--gain", "bogus=1"], "--gain"),
    ("seed_bars", ["--seeds", "20-10"], "--seeds"),
]


@pytest.mark.parametrize(
    ("name", "argv", "flag"), CASES, ids=lambda x: " ".join(x) if isinstance(x, list) else x
)
def test_example_refuses_bad_flag_before_working(
    name: str,
    argv: list[str],
    flag: str,
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    no_work: None,
) -> None:
    (tmp_path / "file").write_text("")
    names = {"file": tmp_path / "file", "tmp": tmp_path}
    argv = [a.format(**names) for a in argv]
    if "--out" not in argv:
        if name in OUT_DIR:
            argv += ["--out", str(tmp_path / "out")]
        elif name == "record":
            argv += ["--out", str(tmp_path / "x.gif")]
    err = _refused(name, argv, capsys)
    assert flag in err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["file"]  # nothing written or made


def test_valid_commands_pass_the_checks(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], no_work: None
) -> None:
    # The shipped policy's recorded command and train_ppo's defaults get as far as building
    # the training env (where the patch stops them): the checks refuse nothing valid.
    pytest.importorskip("stable_baselines3")
    info = json.loads((EXAMPLES.parent / "uav_env/data/ppo_general.json").read_text())
    recorded = shlex.split(info["command"])
    assert recorded[:2] == ["python", "examples/train_general.py"]
    argv = recorded[2:]
    argv[argv.index("--out") + 1] = str(tmp_path / "general")
    for name, args in (
        ("train_general", argv),
        ("train_ppo", ["--out", str(tmp_path / "ppo")]),
        ("train_general", ["--n-list", "2", "4", "--out", str(tmp_path / "g24")]),
    ):
        with pytest.raises(_Worked):
            _script(name).main(args)
    assert "error:" not in capsys.readouterr().err


def test_hyperparameters_without_a_parser_still_exit_with_the_message() -> None:
    # Callers of train_ppo.hyperparameters(args) without a parser keep the old SystemExit.
    train_ppo = _script("train_ppo")
    p = argparse.ArgumentParser()
    train_ppo.add_common_args(p, timesteps=1)
    train_ppo.add_ppo_args(p)
    with pytest.raises(SystemExit, match="need --head basis"):
        train_ppo.hyperparameters(p.parse_args(["--squash"]))


class _Parsed(Exception):
    """Raised by the patched ``parse_args``: carries the parser a script built."""

    def __init__(self, parser: argparse.ArgumentParser) -> None:
        super().__init__()
        self.parser = parser


def _parser(name: str, monkeypatch: pytest.MonkeyPatch) -> argparse.ArgumentParser:
    """The argument parser `name`'s main() builds (caught at parse_args, before any work)."""
    mod = _script(name)

    def catch(self: argparse.ArgumentParser, *_args: object, **_kwargs: object) -> None:
        raise _Parsed(self)

    with monkeypatch.context() as m:
        m.setattr(argparse.ArgumentParser, "parse_args", catch)
        with pytest.raises(_Parsed) as e:
            mod.main([])
    return e.value.parser


@pytest.mark.parametrize("name", sorted(p.stem for p in EXAMPLES.glob("*.py")))
def test_every_example_option_says_what_it_does(
    name: str, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    # `python examples/NAME.py --help` is the script's reference: every option has a help
    # text, and the defaults shown mean something (never a switch's False or a None).
    p = _parser(name, monkeypatch)
    for a in p._actions:
        if not isinstance(a, argparse._HelpAction):
            assert a.help and a.help.strip(), f"{name}.py {a.option_strings or a.dest}: no help"
    capsys.readouterr()
    with pytest.raises(SystemExit) as e:
        _script(name).main(["--help"])
    out = capsys.readouterr().out
    assert e.value.code == 0
    assert out == p.format_help()
    text = " ".join(out.split())  # whatever the terminal's width
    assert "(default: " in text, name
    assert "(default: False)" not in text and "(default: None)" not in text, name
