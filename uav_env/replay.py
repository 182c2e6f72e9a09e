"""Episode files that re-simulate bit for bit, and the trajectories the 3-D viewer shows.

A replay holds what is needed to fly an episode again — the uav_env version, the scenario,
its configuration, the seed, the initial state and every action — and the trajectory a
viewer needs (positions, attitudes, targets, status and metrics at every step)::

    import uav_env
    from uav_env import replay

    env = uav_env.parallel_env("member_failure")
    path = replay.record(env, "pso", 300, seed=0, path="member_failure.npz")
    r = replay.Replay.load(path)
    r.positions.shape                      # (301, 3, 3): frames × drones × xyz
    assert r.resimulate().differences(r) == []   # the same arrays, bit for bit
    r.to_html("member_failure.html")      # a self-contained 3-D viewer page

Re-simulation replays the recorded actions from the initial state, so it needs neither the
policy nor its random streams. The initial state is a core snapshot
(``FleetBatch.get_fleet_state``) when the core provides one; otherwise it is the seed: a batch
built with the stored configuration and reset with the seed starts in the same state, since
every random stream is keyed by the seed (and by the fleet index, which is why, without
snapshots, only fleet 0 of a batch can be re-simulated).

The file is a NumPy ``.npz`` archive (deflate-compressed ``.npy`` arrays, read with
``allow_pickle=False``: loading never runs code). ``docs/REPLAYS.md`` documents every entry.
"""

from __future__ import annotations

import hashlib
import json
import os
import warnings
import zipfile
import zlib
from collections.abc import Callable, Iterable, Mapping
from pathlib import Path
from typing import Any, Literal, cast

import numpy as np
from numpy.typing import NDArray

from uav_env import _core
from uav_env.batch import (
    EXPERTS,
    METRIC_NAMES,
    STATUS,
    FleetBatch,
    _config_json,
    _new_seed,
    as_float32,
)
from uav_env.batch import check_seed as _check_seed
from uav_env.errors import (
    ConfigError,
    InputTypeError,
    ReplayError,
    ReplayVersionError,
    ShapeError,
    StateError,
)

__all__ = ["FORMAT", "FORMAT_VERSION", "Recorder", "Replay", "record", "record_planners"]

#: Name written in every replay's metadata (``meta["format"]``).
FORMAT = "uav_env.replay"
#: Version of the file layout this uav_env writes and reads. Bump it when an entry changes
#: meaning, shape or dtype; files of another version raise :class:`~uav_env.ReplayVersionError`.
FORMAT_VERSION = 1

# Per-drone row of FleetBatch.global_state(): p(3) v(3) q(4: w x y z) ω(3) alive(1), then the
# target's p(3) v(3).
_ROW = 14

#: Per-frame arrays (frame 0 is the state after reset, frame k the state after action k):
#: name → (dtype, shape after the frame axis, with "n" for the drones and "a" for the action
#: size).
_FRAME_ARRAYS: dict[str, tuple[str, tuple[Literal["n", "a"] | int, ...]]] = {
    "time": ("float64", ()),
    "positions": ("float64", ("n", 3)),
    "velocities": ("float64", ("n", 3)),
    "attitudes": ("float32", ("n", 4)),
    "angular_velocities": ("float32", ("n", 3)),
    "targets": ("float64", (3,)),
    "target_velocities": ("float32", (3,)),
    "status": ("uint8", ("n",)),
    "metrics": ("float64", (_core.N_METRICS,)),
    "cost": ("float64", ("n",)),
}
#: Per-step arrays (one per action).
_STEP_ARRAYS: dict[str, tuple[str, tuple[Literal["n", "a"] | int, ...]]] = {
    "actions": ("float32", ("n", "a")),
    "rewards": ("float32", ("n",)),
    "terminated": ("bool", ("n",)),
    "truncated": ("bool", ("n",)),
}
_META_KEYS = (
    "format",
    "format_version",
    "uav_env_version",
    "scenario",
    "n_agents",
    "action_dim",
    "seed",
    "overrides",
    "config",
    "fleet",
    "num_fleets",
    "policy",
    "steps",
    "initial_state",
    "digest",
)

#: A policy: an expert name, "random", or a callable (see :func:`record`).
Policy = str | Callable[[Any], Any] | None


def _digest(arrays: Mapping[str, np.ndarray]) -> str:
    """SHA-256 of every array's name, dtype, shape and bytes (a corruption check that does
    not depend on the container)."""
    h = hashlib.sha256()
    for name in sorted(arrays):
        a = np.ascontiguousarray(arrays[name])
        h.update(f"{name}:{a.dtype.str}:{a.shape};".encode())
        h.update(a.tobytes())
    return h.hexdigest()


def _with_recorded_precision(
    overrides: Mapping[str, Any], config: Mapping[str, Any]
) -> dict[str, Any]:
    """The overrides to rebuild a recorded batch with, its kernel precision pinned: the
    default may have changed since it was recorded, and a file whose configuration names no
    ``sim.precision`` was recorded when the kernel was f64 only."""
    out = dict(overrides)
    sim = dict(out.get("sim") or {})
    sim.setdefault("precision", config.get("sim", {}).get("precision", "f64"))
    out["sim"] = sim
    return out


def _capture(b: FleetBatch, i: int) -> dict[str, Any]:
    """Fleet `i`'s current frame (copies, one slice per array: no per-agent loop)."""
    n = b.n_agents
    gs = b.global_state()[i]
    drones = gs[: n * _ROW].reshape(n, _ROW)
    return {
        "time": np.float64(b.time[i]),
        "positions": b.position[i].copy(),
        "velocities": b.velocity[i].copy(),
        "attitudes": drones[:, 6:10].copy(),
        "angular_velocities": drones[:, 10:13].copy(),
        "targets": b.target_position[i].copy(),
        "target_velocities": gs[n * _ROW + 3 : n * _ROW + 6].copy(),
        "status": b.status[i].copy(),
        "metrics": b.metrics[i].copy(),
        "cost": b.cost[i].copy(),
    }


class Recorder:
    """Records one fleet of an env as it flies, step by step, into a :class:`Replay`.

    Create it right after resetting the env with `seed`, then step the env through
    :meth:`step`; :meth:`replay` returns what was recorded. :func:`record` does all of this
    for a policy; a Recorder is for loops of your own::

        obs, _ = env.reset(seed=3)
        rec = Recorder(env, seed=3, policy="mine")
        while env.agents:
            obs, *_ = rec.step(my_actions(obs))
        rec.replay().save("mine.npz")

    A replay holds one episode: once the recorded fleet's episode has ended (:attr:`done`),
    :meth:`step` still steps the env (a batch's other fleets fly on, and a batch with
    ``autoreset="next_step"`` starts the fleet's next episode) but records nothing more. An
    env reset or stepped other than through :meth:`step` mid-recording raises
    :class:`~uav_env.StateError`: the frames would not follow from the recorded actions.
    A batch with ``autoreset="same_step"`` is refused (its ending step's state is overwritten
    by the reset).

    Args:
        env: a uav_env PettingZoo parallel env, a single-fleet Gymnasium env (wrapped or not)
            or a :class:`~uav_env.FleetBatch` (fleet `fleet` is recorded).
        seed: the seed the env was just reset with (stored: it is the initial state when the
            core takes no snapshots).
        policy: the policy's label in the file and the viewer.
        fleet: for a batch, the fleet to record.
    """

    def __init__(self, env: Any, seed: int, policy: str = "policy", fleet: int = 0) -> None:
        from gymnasium import Env as GymEnv
        from pettingzoo import ParallelEnv

        from uav_env.experts import _find_batch

        batch: FleetBatch | None
        if isinstance(env, FleetBatch):
            self._kind, batch = "batch", env
        elif isinstance(env, (ParallelEnv, GymEnv)):
            self._kind = "parallel" if isinstance(env, ParallelEnv) else "gym"
            batch = _find_batch(env)
            if batch is None or batch.num_fleets != 1:
                raise InputTypeError(
                    f"{type(env).__name__} is not a single-fleet uav_env env; record a vector "
                    "env's fleet through its FleetBatch (env.batch) with fleet=i"
                )
        else:
            raise InputTypeError(
                f"cannot record a {type(env).__name__}: expected a uav_env PettingZoo parallel "
                "env (uav_env.parallel_env), a Gymnasium env (uav_env.UavGymEnv) or a FleetBatch"
            )
        _check_fleet(fleet, batch.num_fleets)
        if batch.autoreset == "same_step":
            raise ConfigError(
                "cannot record a batch with autoreset='same_step': its ending step's state is "
                "overwritten by the reset; build it with autoreset='disabled' or 'next_step'"
            )
        checked = _check_seed(seed)
        if checked is None:
            raise InputTypeError("seed must be the int the env was reset with, got None")
        seed = checked
        self.env, self.batch, self.fleet = env, batch, int(fleet)
        if self._kind == "parallel":
            self._index = {a: i for i, a in enumerate(env.possible_agents)}
        snapshot = getattr(batch, "get_fleet_state", None)
        self.initial_state: bytes | None = None if snapshot is None else bytes(snapshot(fleet))
        self.meta: dict[str, Any] = {
            "format": FORMAT,
            "format_version": FORMAT_VERSION,
            "uav_env_version": _core.__version__,
            "scenario": batch.scenario,
            "n_agents": batch.n_agents,
            "action_dim": batch.action_dim,
            "seed": seed,
            "overrides": json.loads(_config_json(batch.overrides)),
            "config": batch.config,
            "pair_distances": batch.pair_distances.tolist(),
            "fleet": self.fleet,
            "num_fleets": batch.num_fleets,
            "policy": str(policy),
            "source": type(getattr(env, "unwrapped", env)).__name__,
            "status_codes": {str(k): v for k, v in STATUS.items()},
            "metric_names": list(METRIC_NAMES),
            "initial_state": "seed" if self.initial_state is None else "snapshot",
        }
        self._frames = [_capture(batch, self.fleet)]
        self._steps: list[dict[str, Any]] = []
        # The recorded fleet's episode has ended: later steps are not part of the replay.
        self._ended = bool(batch.done[self.fleet])

    def step(self, action: Any) -> Any:
        """Step the env with `action` (its own action type) and record the step; returns what
        the env's ``step`` returns. After the recorded fleet's episode has ended the env is
        stepped and nothing is recorded."""
        if self._ended:
            return self.batch.step(action) if self._kind == "batch" else self.env.step(action)
        self._check_unchanged()
        n, a_dim = self.batch.n_agents, self.batch.action_dim
        if self._kind == "batch":
            out = self.batch.step(action)
            row = as_float32(action, "actions")[self.fleet]
        elif self._kind == "parallel":
            live = list(self.env.agents)
            out = self.env.step(action)
            # The array the env handed to the batch: the live agents' actions, zeros elsewhere
            # (the same float32 conversion as UavParallelEnv.step).
            row = np.zeros((n, a_dim), np.float32)
            row[[self._index[a] for a in live]] = np.asarray([action[a] for a in live])
        else:
            out = self.env.step(action)
            row = as_float32(action, "actions").reshape(n, a_dim)
        self._stepped(row)
        return out

    def _stepped(self, row: NDArray[np.float32]) -> None:
        core, i = self.batch._core, self.fleet  # the step's raw per-agent outputs
        self._steps.append(
            {
                "actions": np.array(row, np.float32),
                "rewards": core.reward[i].copy(),
                "terminated": core.terminated[i].copy(),
                "truncated": core.truncated[i].copy(),
            }
        )
        self._frames.append(_capture(self.batch, i))
        self._ended = bool(self.batch.done[i])

    def _check_unchanged(self) -> None:
        """The fleet is where the last recorded frame left it (not reset or stepped since)."""
        b, i, last = self.batch, self.fleet, self._frames[-1]
        if b.time[i] != last["time"] or b.position[i].tobytes() != last["positions"].tobytes():
            raise StateError(
                f"the recorded fleet changed since the Recorder's last frame (t = "
                f"{float(last['time']):.2f} s, now {float(b.time[i]):.2f} s): the env was reset "
                "or stepped other than through Recorder.step, so the frames would not follow "
                "from the recorded actions; save rec.replay() before, and start a new Recorder "
                "after resetting"
            )

    @property
    def done(self) -> bool:
        """The recorded fleet's episode has ended."""
        return bool(self.batch.done[self.fleet])

    def replay(self) -> Replay:
        """The episode so far as a :class:`Replay`."""
        n, a = self.batch.n_agents, self.batch.action_dim
        arrays: dict[str, np.ndarray] = {}
        for name, (dtype, _) in _FRAME_ARRAYS.items():
            arrays[name] = np.array([f[name] for f in self._frames], dtype=dtype)
        for name, (dtype, tail) in _STEP_ARRAYS.items():
            shape = (0, *(n if s == "n" else a if s == "a" else s for s in tail))
            rows = [s[name] for s in self._steps]
            arrays[name] = np.array(rows, dtype=dtype) if rows else np.zeros(shape, dtype)
        if self.initial_state is not None:
            arrays["initial_state"] = np.frombuffer(self.initial_state, np.uint8).copy()
        return Replay({**self.meta, "steps": len(self._steps)}, arrays)


class Replay:
    """One recorded episode of one fleet: metadata, initial state, actions and trajectory.

    Build one with :meth:`record` (or :func:`record`, which also saves it) or :meth:`load`.
    Arrays have a leading frame axis of length ``steps + 1`` (frame 0 is the state after the
    reset, frame k the state after action k) or a step axis of length ``steps``; n is the
    number of drones.
    """

    def __init__(self, meta: Mapping[str, Any], arrays: Mapping[str, np.ndarray]) -> None:
        self.meta: dict[str, Any] = dict(meta)
        self.arrays: dict[str, np.ndarray] = dict(arrays)
        self.path: Path | None = None
        _validate(self.meta, self.arrays, "replay")

    # --- recording ------------------------------------------------------------------------

    @classmethod
    def record(
        cls,
        env: Any,
        policy: Policy = None,
        steps: int | None = None,
        *,
        seed: int | None = None,
        fleet: int = 0,
        label: str | None = None,
    ) -> Replay:
        """Reset `env` with `seed` and record one episode under `policy`, in memory.

        See :func:`record` for the arguments.
        """
        seed = _check_seed(seed)
        if seed is None:
            seed = _new_seed()
        if steps is not None:
            if isinstance(steps, bool) or not isinstance(steps, (int, np.integer)):
                raise InputTypeError(f"steps must be an int or None, got {type(steps).__name__}")
            if steps < 0:
                raise ConfigError(f"steps = {steps} must be >= 0 (or None: the whole episode)")
        kind = _policy_kind(policy)
        name = label or _policy_label(policy)
        if isinstance(env, FleetBatch):
            return _record_batch(env, policy, kind, steps, seed, fleet, name)
        if fleet != 0:
            raise ConfigError(f"fleet = {fleet}: an env holds one fleet, expected fleet = 0")
        from gymnasium import Env as GymEnv
        from pettingzoo import ParallelEnv

        if isinstance(env, ParallelEnv):
            return _record_parallel(env, policy, kind, steps, seed, name)
        if isinstance(env, GymEnv):
            return _record_gym(env, policy, kind, steps, seed, name)
        raise InputTypeError(
            f"cannot record a {type(env).__name__}: expected a uav_env PettingZoo parallel env "
            "(uav_env.parallel_env), a Gymnasium env (uav_env.UavGymEnv) or a FleetBatch"
        )

    # --- files ----------------------------------------------------------------------------

    def save(self, path: str | Path) -> Path:
        """Write the replay to `path` (an ``.npz`` archive, whatever the suffix) and return it.

        The file is written beside `path` first and then renamed, so a reader never sees a
        half-written file.
        """
        path = Path(path)
        meta = {**self.meta, "digest": _digest(self.arrays)}
        # Any: the arrays go to savez_compressed as keywords, beside its own bool allow_pickle.
        entries: dict[str, Any] = {
            "meta": np.frombuffer(json.dumps(meta, sort_keys=True).encode(), np.uint8),
            **self.arrays,
        }
        tmp = path.with_name(path.name + ".part")
        with open(tmp, "wb") as f:
            np.savez_compressed(f, **entries)
        os.replace(tmp, path)
        self.meta = meta
        self.path = path
        return path

    @classmethod
    def load(cls, path: str | Path) -> Replay:
        """Read a replay file, checking its format version, entries, shapes and digest.

        Raises:
            ReplayVersionError: the file is of another format version.
            ReplayError: the file is missing, not a replay, corrupted or truncated.
        """
        path = Path(path)
        if not path.is_file():
            raise ReplayError(f"no replay file at {path}")
        if not zipfile.is_zipfile(path):
            raise ReplayError(
                f"{path} is not a uav_env replay or is truncated: a replay is an .npz (zip) "
                "archive, and this file has no readable zip directory"
            )
        try:
            with np.load(path, allow_pickle=False) as z:
                if "meta" not in z.files:
                    raise ReplayError(
                        f"{path} is not a uav_env replay: it has no 'meta' entry "
                        f"(entries: {', '.join(z.files) or 'none'})"
                    )
                meta = json.loads(bytes(z["meta"]).decode("utf-8"))
                if not isinstance(meta, dict) or meta.get("format") != FORMAT:
                    raise ReplayError(
                        f"{path} is not a uav_env replay: its metadata does not say "
                        f"format = {FORMAT!r}"
                    )
                version = meta.get("format_version")
                if type(version) is not int or version != FORMAT_VERSION:
                    raise ReplayVersionError(
                        f"{path} is a replay of format version {version!r} (written by uav_env "
                        f"{meta.get('uav_env_version', '?')}); uav_env {_core.__version__} reads "
                        f"format version {FORMAT_VERSION}: load it with the uav_env that wrote "
                        "it, or record it again"
                    )
                arrays = {k: z[k] for k in z.files if k != "meta"}
        except ReplayError:
            raise
        except (
            zipfile.BadZipFile,
            zlib.error,
            EOFError,
            OSError,
            ValueError,
            KeyError,
            UnicodeDecodeError,
        ) as e:
            raise ReplayError(
                f"{path} is corrupted or truncated (reading it failed with {type(e).__name__}: {e})"
            ) from e
        missing = [k for k in _META_KEYS if k not in meta]
        if missing:
            raise ReplayError(f"{path}: the metadata lacks {', '.join(missing)}")
        _check_meta(meta, str(path))
        if meta["digest"] != _digest(arrays):
            raise ReplayError(
                f"{path} is corrupted: its arrays do not match the digest recorded when it "
                "was written"
            )
        _validate(meta, arrays, str(path))
        r = cls(meta, arrays)
        r.path = path
        return r

    # --- re-simulation --------------------------------------------------------------------

    def resimulate(self, num_threads: int | None = 1) -> Replay:
        """Fly the episode again from the initial state with the recorded actions.

        Returns a new :class:`Replay` with the same metadata, initial state and actions and the
        re-simulated trajectory: with the same uav_env, :meth:`differences` against this one
        is empty (bit for bit the same arrays).

        Raises:
            ReplayError: the replay is of fleet i ≠ 0 of a batch and has no snapshot of its
                initial state, or the core cannot restore it.
        """
        m = self.meta
        if m["uav_env_version"] != _core.__version__:
            warnings.warn(
                f"this replay was recorded with uav_env {m['uav_env_version']}, re-simulating "
                f"with {_core.__version__}: the trajectory may differ",
                stacklevel=2,
            )
        b = FleetBatch(
            1,
            m["scenario"],
            m["n_agents"],
            seed=m["seed"],
            num_threads=num_threads,
            autoreset="disabled",
            **_with_recorded_precision(m["overrides"], m["config"]),
        )
        blob = self.initial_state
        if blob is not None and hasattr(b, "set_fleet_state"):
            # The snapshot holds fleet i's state and streams: restored into a batch of one it
            # continues exactly as fleet i did.
            b.set_fleet_state(0, blob)
        elif m["fleet"] == 0:
            # Without a snapshot the seed is the initial state: reset(seed) restarts every
            # stream, and fleet 0's streams are the same in a batch of one as in any batch.
            b.reset(seed=m["seed"])
        else:
            # Fleet streams are keyed by the fleet index, and a batch of one only has fleet 0:
            # fleet i ≠ 0 can only start from a snapshot of its own state.
            why = (
                "the file holds no snapshot of its initial state (it was recorded by a core "
                "without FleetBatch.get_fleet_state)"
                if blob is None
                else "this core cannot restore the file's snapshot (no FleetBatch.set_fleet_state)"
            )
            raise ReplayError(
                f"cannot re-simulate fleet {m['fleet']} of a {m['num_fleets']}-fleet batch: "
                f"{why}; without a snapshot only fleet 0 can be re-simulated, from its seed"
            )
        rec = Recorder(b, m["seed"], m["policy"])
        for a in self.actions:
            rec.step(a[None])
        arrays = rec.replay().arrays
        if blob is not None:
            arrays["initial_state"] = self.arrays["initial_state"].copy()
        else:
            arrays.pop("initial_state", None)
        return Replay(self.meta, arrays)

    def differences(self, other: Replay) -> list[str]:
        """What differs between this replay's arrays and `other`'s, bit for bit (an empty
        list when they are identical; NaN equals NaN of the same bits)."""
        out = []
        for name in sorted(set(self.arrays) | set(other.arrays)):
            a, b = self.arrays.get(name), other.arrays.get(name)
            if a is None or b is None:
                out.append(f"{name}: only in {'the other' if a is None else 'this'} replay")
            elif a.dtype != b.dtype or a.shape != b.shape:
                out.append(f"{name}: {a.dtype}{a.shape} vs {b.dtype}{b.shape}")
            elif a.tobytes() != b.tobytes():
                av = a.reshape(len(a), -1) if a.ndim else a.reshape(1, 1)
                bv = b.reshape(len(b), -1) if b.ndim else b.reshape(1, 1)
                same = (av == bv) | ((av != av) & (bv != bv))
                rows = np.flatnonzero(~same.all(axis=1))
                first = int(rows[0]) if len(rows) else 0
                out.append(f"{name}: {len(rows)} of {len(av)} rows differ, first at row {first}")
        return out

    # --- viewer ---------------------------------------------------------------------------

    def to_html(self, path: str | Path, *others: Replay, title: str | None = None) -> Path:
        """Write a self-contained 3-D viewer page of this replay (and `others` side by side,
        on a shared timeline) to `path`; see :func:`uav_env.viewer.write_html`."""
        from uav_env.viewer import write_html

        return write_html([self, *others], path, title=title)

    # --- contents -------------------------------------------------------------------------

    @property
    def version(self) -> str:
        """The uav_env version that recorded the replay."""
        return str(self.meta["uav_env_version"])

    @property
    def scenario(self) -> str:
        """The scenario flown, one of :data:`uav_env.SCENARIOS`."""
        return str(self.meta["scenario"])

    @property
    def n_agents(self) -> int:
        """Drones in the fleet n."""
        return int(self.meta["n_agents"])

    @property
    def seed(self) -> int:
        """The seed the fleet was reset with."""
        return int(self.meta["seed"])

    @property
    def fleet(self) -> int:
        """Index of the recorded fleet in the batch it flew in."""
        return int(self.meta["fleet"])

    @property
    def policy(self) -> str:
        """Label of the policy that chose the actions."""
        return str(self.meta["policy"])

    @property
    def overrides(self) -> dict[str, Any]:
        """The configuration overrides the batch was built with."""
        return dict(self.meta["overrides"])

    @property
    def config(self) -> dict[str, Any]:
        """The resolved configuration (see :func:`uav_env.resolved_config`)."""
        return dict(self.meta["config"])

    @property
    def steps(self) -> int:
        """Number of actions (the trajectory has ``steps + 1`` frames)."""
        return int(self.meta["steps"])

    @property
    def initial_state(self) -> bytes | None:
        """The core snapshot of the initial state (None: the seed is the initial state)."""
        s = self.arrays.get("initial_state")
        return None if s is None else s.tobytes()

    @property
    def time(self) -> NDArray[np.float64]:
        """(steps + 1,) episode time of each frame, s."""
        return self.arrays["time"]

    @property
    def positions(self) -> NDArray[np.float64]:
        """(steps + 1, n, 3) drone positions, world frame (ENU, z up), m."""
        return self.arrays["positions"]

    @property
    def velocities(self) -> NDArray[np.float64]:
        """(steps + 1, n, 3) drone velocities, world frame, m/s."""
        return self.arrays["velocities"]

    @property
    def attitudes(self) -> NDArray[np.float32]:
        """(steps + 1, n, 4) attitude quaternions (w, x, y, z), body to world."""
        return self.arrays["attitudes"]

    @property
    def angular_velocities(self) -> NDArray[np.float32]:
        """(steps + 1, n, 3) body angular velocities, rad/s."""
        return self.arrays["angular_velocities"]

    @property
    def targets(self) -> NDArray[np.float64]:
        """(steps + 1, 3) target positions, m."""
        return self.arrays["targets"]

    @property
    def target_velocities(self) -> NDArray[np.float32]:
        """(steps + 1, 3) target velocities, m/s."""
        return self.arrays["target_velocities"]

    @property
    def status(self) -> NDArray[np.uint8]:
        """(steps + 1, n) status codes (see :data:`uav_env.STATUS`)."""
        return self.arrays["status"]

    @property
    def metrics(self) -> NDArray[np.float64]:
        """(steps + 1, 5) D_T, D_I, d_min (m; NaN where undefined), collisions and the
        formation error E_F (m): the columns of :attr:`FleetBatch.metrics`."""
        return self.arrays["metrics"]

    @property
    def cost(self) -> NDArray[np.float64]:
        """(steps + 1, n) local cost Λ_i(0) of each agent."""
        return self.arrays["cost"]

    @property
    def actions(self) -> NDArray[np.float32]:
        """(steps, n, A) the actions given to ``FleetBatch.step`` (before clipping)."""
        return self.arrays["actions"]

    @property
    def rewards(self) -> NDArray[np.float32]:
        """(steps, n) per-agent rewards."""
        return self.arrays["rewards"]

    @property
    def terminated(self) -> NDArray[np.bool_]:
        """(steps, n) the batch's ``terminated`` after each step."""
        return self.arrays["terminated"]

    @property
    def truncated(self) -> NDArray[np.bool_]:
        """(steps, n) the batch's ``truncated`` after each step."""
        return self.arrays["truncated"]

    def __repr__(self) -> str:
        return (
            f"Replay(scenario={self.scenario!r}, n_agents={self.n_agents}, "
            f"policy={self.policy!r}, steps={self.steps}, seed={self.seed})"
        )


def _is_int(x: Any, lo: int, hi: int | None = None) -> bool:
    return type(x) is int and x >= lo and (hi is None or x <= hi)


# What each metadata field must be (the digest covers the arrays only, so an edited field is
# caught here rather than as a raw error wherever it is first used).
_META_TYPES: dict[str, tuple[str, Callable[[Any], bool]]] = {
    "uav_env_version": ("a version string", lambda x: isinstance(x, str)),
    "scenario": ("a scenario name", lambda x: isinstance(x, str)),
    "n_agents": ("an int >= 1", lambda x: _is_int(x, 1)),
    "action_dim": ("an int >= 1", lambda x: _is_int(x, 1)),
    "seed": ("an int in [0, 2**64)", lambda x: _is_int(x, 0, 2**64 - 1)),
    "overrides": ("a dict of configuration overrides", lambda x: isinstance(x, dict)),
    "config": (
        "the resolved configuration (a dict of sections)",
        lambda x: isinstance(x, dict) and all(isinstance(x.get(k), dict) for k in _SECTIONS),
    ),
    "fleet": ("an int >= 0", lambda x: _is_int(x, 0)),
    "num_fleets": ("an int >= 1", lambda x: _is_int(x, 1)),
    "policy": ("a str", lambda x: isinstance(x, str)),
    "steps": ("an int >= 0", lambda x: _is_int(x, 0)),
    "initial_state": ('"seed" or "snapshot"', lambda x: x in ("seed", "snapshot")),
    "digest": ("a SHA-256 hex digest", lambda x: isinstance(x, str)),
}
# The configuration sections a replay's readers use (re-simulation, the viewer).
_SECTIONS: tuple[str, ...] = ("sim", "geometry")


def _check_meta(meta: Mapping[str, Any], where: str) -> None:
    for key, (expected, ok) in _META_TYPES.items():
        if not ok(meta[key]):
            raise ReplayError(
                f"{where}: the metadata's {key!r} is {meta[key]!r:.80}, expected {expected}"
            )
    if meta["fleet"] >= meta["num_fleets"]:
        raise ReplayError(
            f"{where}: the metadata's fleet {meta['fleet']} is not one of its "
            f"{meta['num_fleets']} fleets"
        )


def _validate(meta: Mapping[str, Any], arrays: Mapping[str, np.ndarray], where: str) -> None:
    """Every entry present with the documented dtype and a consistent shape."""
    try:
        n, a = int(meta["n_agents"]), int(meta["action_dim"])
    except (KeyError, TypeError, ValueError) as e:
        raise ReplayError(f"{where}: the metadata lacks a valid n_agents/action_dim ({e})") from e
    for name in (*_FRAME_ARRAYS, *_STEP_ARRAYS):
        if name not in arrays:
            raise ReplayError(f"{where}: the entry {name!r} is missing")
    frames = arrays["time"].shape[0] if arrays["time"].ndim == 1 else -1
    if frames < 1:
        raise ReplayError(f"{where}: 'time' must be a non-empty 1-D array")
    for table, length in ((_FRAME_ARRAYS, frames), (_STEP_ARRAYS, frames - 1)):
        for name, (dtype, tail) in table.items():
            want = (length, *(n if s == "n" else a if s == "a" else s for s in tail))
            x = arrays[name]
            if x.dtype != np.dtype(dtype) or x.shape != want:
                raise ReplayError(
                    f"{where}: entry {name!r} is {x.dtype}{x.shape}, expected {dtype}{want}"
                )
    state = arrays.get("initial_state")
    if state is not None and (state.dtype != np.uint8 or state.ndim != 1):
        raise ReplayError(f"{where}: 'initial_state' must be a 1-D uint8 array")
    if "steps" in meta and int(meta["steps"]) != frames - 1:
        raise ReplayError(
            f"{where}: the metadata says {meta['steps']} steps, the arrays hold {frames - 1}"
        )


# --- recording loops ------------------------------------------------------------------------


def _policy_kind(policy: Policy) -> str:
    """ "random", "expert", "batch" (acts on (E, n, O) arrays) or "native" (the env's own
    observation type)."""
    if policy is None or policy == "random":
        return "random"
    if isinstance(policy, str):
        if policy not in EXPERTS:
            raise ConfigError(
                f"unknown policy {policy!r}; expected an expert ({', '.join(EXPERTS)}), "
                "'random', or a callable"
            )
        return "expert"
    if not callable(policy):
        raise InputTypeError(
            f"policy must be an expert name, 'random', None or a callable, got "
            f"{type(policy).__name__}"
        )
    # uav_env's experts and loaded policies declare their dimensions and act on arrays.
    if hasattr(policy, "observation_dim") and hasattr(policy, "action_dim"):
        return "batch"
    return "native"


def _policy_label(policy: Policy) -> str:
    if policy is None:
        return "random"
    if isinstance(policy, str):
        return policy
    owner = getattr(policy, "__self__", None)  # a bound method such as PSOExpert(env).act
    for obj in (policy, owner):
        name = getattr(obj, "name", None)
        if isinstance(name, str) and name:
            return name
    return str(getattr(policy, "__name__", None) or type(policy).__name__)


def _check_fleet(fleet: Any, num_fleets: int) -> None:
    if isinstance(fleet, bool) or not isinstance(fleet, (int, np.integer)):
        raise InputTypeError(f"fleet must be an int, got {type(fleet).__name__}")
    if not 0 <= fleet < num_fleets:
        raise ConfigError(f"fleet = {fleet} is out of range; expected 0 <= fleet < {num_fleets}")


def _batch_actions(b: FleetBatch, policy: Any, what: str) -> NDArray[np.float32]:
    a = as_float32(policy(b.obs.copy()), what)
    want = (b.num_fleets, b.n_agents, b.action_dim)
    if a.shape != want:
        raise ShapeError(f"{what} have shape {a.shape}, expected {want}")
    return a


def _record_batch(
    b: FleetBatch,
    policy: Policy,
    kind: str,
    steps: int | None,
    seed: int,
    fleet: int,
    label: str,
) -> Replay:
    if b.autoreset == "same_step":
        raise ConfigError(
            "cannot record a batch with autoreset='same_step': its ending step's state is "
            "overwritten by the reset; build it with autoreset='disabled' or 'next_step'"
        )
    _check_fleet(fleet, b.num_fleets)
    b.reset(seed=seed)
    rec = Recorder(b, seed, label, fleet)
    rng = np.random.default_rng(seed)
    shape = (b.num_fleets, b.n_agents, b.action_dim)
    k = 0
    while (steps is None or k < steps) and not rec.done:
        if kind == "random":
            a = rng.uniform(-1.0, 1.0, shape).astype(np.float32)
        elif kind == "expert":
            a = b.expert_actions(str(policy))
        else:
            a = _batch_actions(b, policy, f"actions of policy {label!r}")
        rec.step(a)
        k += 1
    return rec.replay()


def _record_parallel(
    env: Any, policy: Policy, kind: str, steps: int | None, seed: int, label: str
) -> Replay:
    obs, _ = env.reset(seed=seed)
    rec = Recorder(env, seed, label)
    index = {a: i for i, a in enumerate(env.possible_agents)}
    k = 0
    while (steps is None or k < steps) and env.agents:
        live = list(env.agents)
        if kind == "random":
            act = {a: env.action_space(a).sample() for a in live}
        elif kind == "expert":
            act = env.expert_actions(str(policy))
        elif kind == "batch":
            arr = _batch_actions(rec.batch, policy, f"actions of policy {label!r}")[0]
            act = {a: arr[index[a]] for a in live}
        else:  # "native": _policy_kind checked that policy is callable
            act = cast(Callable[[Any], Any], policy)(obs)
        obs, _, _, _, _ = rec.step(act)
        k += 1
    return rec.replay()


def _record_gym(
    env: Any, policy: Policy, kind: str, steps: int | None, seed: int, label: str
) -> Replay:
    obs, _ = env.reset(seed=seed)
    rec = Recorder(env, seed, label)
    b = rec.batch
    k, over = 0, False
    while (steps is None or k < steps) and not over:
        if kind == "random":
            action = env.action_space.sample()
        elif kind == "expert":
            action = b.expert_actions(str(policy)).reshape(-1)
        elif kind == "batch":
            action = _batch_actions(b, policy, f"actions of policy {label!r}").reshape(-1)
        else:  # "native": _policy_kind checked that policy is callable
            action = cast(Callable[[Any], Any], policy)(obs)
        obs, _, terminated, truncated, _ = rec.step(action)
        over = bool(terminated or truncated)
        k += 1
    return rec.replay()


def record(
    env: Any,
    policy: Policy = None,
    steps: int | None = None,
    *,
    seed: int | None = None,
    path: str | Path,
    fleet: int = 0,
    label: str | None = None,
) -> Path:
    """Reset `env` with `seed`, fly one episode under `policy`, and save it as a replay.

    Args:
        env: a uav_env PettingZoo parallel env, a Gymnasium env (``UavGymEnv``, wrapped or
            not) or a :class:`~uav_env.FleetBatch` (every fleet is stepped; fleet `fleet` is
            kept). A batch must not use ``autoreset="same_step"``.
        policy: ``None`` or ``"random"`` (uniform actions), an expert name (``"pso"``,
            ``"apf"``, ``"mpc"``: the env's own batched expert), a uav_env expert or loaded
            policy (anything with ``observation_dim`` and ``action_dim``: called on the
            batch's observations (E, n, O) → (E, n, A)), or any other callable, called on the
            env's own observation (the dict of a PettingZoo env, the flat array of a Gymnasium
            env, the (E, n, O) array of a batch) and returning the env's action type.
        steps: stop after this many steps (None: at the end of the episode). Recording also
            stops when the episode ends.
        seed: the reset seed (None: a fresh one, stored in the file).
        path: the file to write (an ``.npz`` archive).
        fleet: for a batch, the fleet to keep.
        label: the policy's name in the file and the viewer (default: from the policy).

    Returns:
        `path`, as a :class:`~pathlib.Path`.
    """
    r = Replay.record(env, policy, steps, seed=seed, fleet=fleet, label=label)
    return r.save(path)


def record_planners(
    scenario: str,
    planners: Iterable[str],
    out: str | Path,
    *,
    seed: int = 0,
    n_agents: int = 3,
    policies: Mapping[str, Any] | None = None,
    html: bool = True,
    **config: Any,
) -> list[Path]:
    """One replay per planner of run 0 of :func:`uav_env.experiments.simulate` (the fleet
    with the same seed), written to ``out/<scenario>_<planner>.npz``, plus the planners side
    by side in ``out/<scenario>_replays.html`` when `html`. `policies` maps planner names
    that are not experts to policies. Returns the files written."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    policies = dict(policies or {})
    replays, files = [], []
    for p in planners:
        b = FleetBatch(
            1, scenario, n_agents, seed=seed, num_threads=1, autoreset="disabled", **config
        )
        r = Replay.record(b, policies.get(p, p), None, seed=seed, label=p)
        files.append(r.save(out / f"{scenario}_{p}.npz"))
        replays.append(r)
    if html and replays:
        files.append(
            replays[0].to_html(
                out / f"{scenario}_replays.html",
                *replays[1:],
                title=f"{scenario}: {', '.join(r.policy for r in replays)} (seed {seed})",
            )
        )
    return files
