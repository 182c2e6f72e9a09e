"""Logging fleets to Rerun, live or from a replay (the ``[viz]`` extra, ``rerun-sdk``).

For users who already work in Rerun: :class:`RerunLogger` logs a fleet as it flies — the
drones as oriented boxes coloured by status (failing orange, landed grey, crashed red), the
target, its desired ring, and D_T, D_I, d_min as scalars — on the timeline ``sim_time``
(seconds); :func:`log_replay` logs a whole :class:`~uav_env.replay.Replay`. Where the data
goes is the recording stream's business (``rec.spawn()``, ``rec.save("run.rrd")``,
``rec.connect_grpc()``)::

    import rerun as rr
    from uav_env.viz import RerunLogger

    rec = rr.RecordingStream("uav_env")
    rec.save("flight.rrd")
    batch = uav_env.FleetBatch(4, "member_failure", seed=0)
    log = RerunLogger(rec)
    batch.reset(seed=0)
    log.log(batch)                       # fleet 0 by default
    for _ in range(300):
        batch.step(batch.expert_actions("pso"))
        log.log(batch)

Needs ``pip install 'uav_env[viz]'``; importing this module does not.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from uav_env.errors import ConfigError, InputTypeError
from uav_env.render import _MARK, _PALETTE

if TYPE_CHECKING:
    from uav_env.replay import Replay

__all__ = ["RerunLogger", "log_replay", "require_rerun"]

#: The timeline every value is logged on (episode time, s).
TIMELINE = "sim_time"

_COLOURS = np.array(_PALETTE, np.uint8)
_STATUS_COLOURS = np.array([(0, 0, 0), *(_MARK[k] for k in (1, 2, 3))], np.uint8)
_RING = np.stack([np.cos(np.linspace(0, 2 * np.pi, 97)), np.sin(np.linspace(0, 2 * np.pi, 97))], 1)


def require_rerun() -> Any:
    """Import and return ``rerun``, or raise an ImportError saying how to install it."""
    try:
        import rerun
    except ImportError as e:  # pragma: no cover - depends on the install
        raise ImportError(
            "logging to Rerun needs rerun-sdk: pip install 'uav_env[viz]' "
            "(or pip install -e '.[viz]' from a checkout)"
        ) from e
    return rerun


class RerunLogger:
    """Logs one fleet's state to a Rerun recording, one call per step.

    Args:
        recording: a ``rerun.RecordingStream`` (None: a new one with application id
            ``"uav_env"``, available as :attr:`recording`; send it somewhere yourself).
        prefix: entity path under which everything is logged.
        arm: half size of the drawn drones, m (None: the airframe's arm length).
    """

    def __init__(self, recording: Any = None, prefix: str = "fleet", arm: float | None = None):
        rr = require_rerun()
        if not isinstance(prefix, str) or not prefix.strip("/"):
            raise ConfigError(f"prefix = {prefix!r}: expected a non-empty entity path")
        self.rr = rr
        self.recording = rr.RecordingStream("uav_env") if recording is None else recording
        self.prefix = prefix.strip("/")
        self.arm = arm

    def log(self, env: Any, fleet: int = 0) -> None:
        """Log fleet `fleet` of `env` (a uav_env env or a FleetBatch) at its current time."""
        from uav_env.experts import _find_batch
        from uav_env.replay import _capture

        b = _find_batch(env)
        if b is None:
            raise InputTypeError(
                f"cannot log a {type(env).__name__}: expected a uav_env env or a FleetBatch"
            )
        if not 0 <= int(fleet) < b.num_fleets:
            raise ConfigError(f"fleet = {fleet} is out of range; the batch has {b.num_fleets}")
        f = _capture(b, int(fleet))
        cfg = b.config
        self.log_frame(
            float(f["time"]),
            f["positions"],
            f["attitudes"],
            f["status"],
            f["targets"],
            f["metrics"],
            float(cfg["geometry"]["target_distance"]),
            self._arm(cfg),
        )

    def _arm(self, config: dict[str, Any]) -> float:
        if self.arm is not None:
            return float(self.arm)
        from uav_env.viewer import _AIRFRAMES, _MIN_ARM

        return max(_AIRFRAMES.get(str(config["sim"]["airframe"]), (0.18, 0.2))[0], _MIN_ARM)

    def log_frame(
        self,
        time: float,
        positions: NDArray[np.floating],
        attitudes: NDArray[np.floating],
        status: NDArray[np.integer],
        target: NDArray[np.floating],
        metrics: NDArray[np.floating],
        target_distance: float,
        arm: float = 0.18,
    ) -> None:
        """Log one frame: positions (n, 3), attitudes (n, 4) as (w, x, y, z), status codes
        (n,), the target (3,), metrics (D_T, D_I, d_min, collisions) and the ring radius."""
        rr, rec, p = self.rr, self.recording, self.prefix
        n = len(positions)
        status = np.asarray(status, np.int64)
        colours = np.where(
            (status == 0)[:, None],
            _COLOURS[np.arange(n) % len(_COLOURS)],
            _STATUS_COLOURS[np.clip(status, 0, 3)],
        )
        rec.set_time(TIMELINE, duration=float(time))
        rec.log(
            f"{p}/drones",
            rr.Boxes3D(
                centers=np.asarray(positions, np.float32),
                half_sizes=np.tile(np.array([arm, arm, 0.25 * arm], np.float32), (n, 1)),
                # Rerun's quaternions are (x, y, z, w); the simulator's are (w, x, y, z).
                quaternions=np.asarray(attitudes, np.float32)[:, [1, 2, 3, 0]],
                colors=colours,
                labels=[f"uav_{j}" for j in range(n)],
            ),
        )
        tgt = np.asarray(target, np.float32)
        rec.log(f"{p}/target", rr.Points3D(tgt[None], colors=[(214, 39, 40)], radii=0.08))
        ring = np.column_stack([tgt[:2] + target_distance * _RING, np.full(len(_RING), tgt[2])])
        rec.log(f"{p}/ring", rr.LineStrips3D([ring.astype(np.float32)], colors=[(240, 150, 150)]))
        for name, value in zip(("d_t", "d_i", "d_min"), metrics[:3], strict=True):
            if np.isfinite(value):  # undefined (NaN) with fewer than two live drones
                rec.log(f"{p}/metrics/{name}", rr.Scalars(float(value)))


def log_replay(replay: Replay, recording: Any = None, prefix: str | None = None) -> Any:
    """Log every frame of `replay` to `recording` (None: a new RecordingStream) under
    `prefix` (default: ``<scenario>/<policy>``) and return the recording stream."""
    logger = RerunLogger(recording, prefix or f"{replay.scenario}/{replay.policy}")
    cfg = replay.config
    arm, d_p = logger._arm(cfg), float(cfg["geometry"]["target_distance"])
    for k in range(len(replay.time)):
        logger.log_frame(
            float(replay.time[k]),
            replay.positions[k],
            replay.attitudes[k],
            replay.status[k],
            replay.targets[k],
            replay.metrics[k],
            d_p,
            arm,
        )
    return logger.recording
