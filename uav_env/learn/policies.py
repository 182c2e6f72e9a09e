"""Saved Stable-Baselines3 models as batch policies, and the pretrained policy shipped here.

A :class:`SB3Policy` maps raw observations (SI units) of any leading shape, e.g. (E, n, O), to
actions (E, n, A): it applies the VecNormalize observation statistics the model was trained
with, then the model's deterministic action. So it plugs into
:func:`uav_env.eval.experiments.simulate` and :func:`uav_env.eval.evaluate.evaluate` like an expert
name::

    from uav_env.learn.policies import load_shipped_policy
    from uav_env.eval.experiments import simulate, summarise
    ppo = load_shipped_policy()              # PPO, fixed_target, n = 3 (uav_env/data/)
    print(summarise(simulate(ppo, "fixed_target", runs=20, seed=0, name="ppo")))

``predict`` follows SB3's signature (on raw observations), so ``evaluate_policy`` works too.
Needs stable-baselines3 (``pip install -e .[sb3]``); importing this module does not.
"""

from __future__ import annotations

import json
import pickle
import zipfile
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from uav_env.batch import as_float32
from uav_env.errors import ConfigError, ShapeError

__all__ = [
    "SHIPPED_POLICY",
    "SB3Policy",
    "load_policy",
    "load_shipped_policy",
    "require_sb3",
    "shipped_policy_info",
    "shipped_policy_path",
]

#: Base name of the pretrained policy in ``uav_env/data/``: ``<name>.zip`` (the SB3 model),
#: ``<name>_vecnormalize.pkl`` (its observation statistics), ``<name>.json`` (how it was made).
SHIPPED_POLICY = "ppo_fixed_target_n3"

_ALGOS = ("PPO", "A2C", "SAC", "TD3", "DDPG")


def require_sb3() -> Any:
    """Import and return ``stable_baselines3``, or raise a clear ImportError."""
    try:
        import stable_baselines3
    except ImportError as e:  # pragma: no cover - depends on the install
        raise ImportError(
            "loading or training SB3 policies needs stable-baselines3 (and torch): "
            "pip install 'uav_env[sb3]' (or pip install -e '.[sb3]' from a checkout)"
        ) from e
    return stable_baselines3


def _infer_algo(path: Path) -> str:
    """The SB3 algorithm that saved `path`, from the policy class recorded in the zip."""
    try:
        with zipfile.ZipFile(path) as z:
            data = json.loads(z.read("data"))
    except (OSError, KeyError, zipfile.BadZipFile, json.JSONDecodeError) as e:
        raise ConfigError(f"{path} is not a stable-baselines3 model zip ({e})") from e
    module = str(data.get("policy_class", {}).get("__module__", ""))
    for algo in ("sac", "td3", "ddpg"):
        if f".{algo}." in module:
            return algo.upper()
    return "PPO"


class SB3Policy:
    """An SB3 model plus observation normalisation, acting on raw observations.

    Args:
        model: a loaded SB3 algorithm (PPO, SAC, TD3, ...) or policy.
        obs_mean, obs_var: VecNormalize observation statistics (None: no normalisation).
        clip_obs, epsilon: as in VecNormalize.
        name: label used in tables and plots.
        deterministic: use the mean action (the default for evaluation).
    """

    def __init__(
        self,
        model: Any,
        obs_mean: ArrayLike | None = None,
        obs_var: ArrayLike | None = None,
        clip_obs: float = 10.0,
        epsilon: float = 1e-8,
        name: str = "ppo",
        deterministic: bool = True,
    ) -> None:
        self.model = model
        self.policy = getattr(model, "policy", model)
        self.observation_dim = int(self.policy.observation_space.shape[0])
        self.action_dim = int(self.policy.action_space.shape[0])
        self.name = name
        self.deterministic = deterministic
        self.clip_obs = float(clip_obs)
        self.epsilon = float(epsilon)
        self.obs_mean: NDArray[np.float64] | None = None
        self.obs_std: NDArray[np.float64] | None = None
        if obs_mean is not None:
            self.set_normalization(obs_mean, obs_var)

    def set_normalization(self, obs_mean: ArrayLike, obs_var: ArrayLike | None) -> None:
        """Use these observation statistics (mean and variance per observation entry)."""
        mean = np.asarray(obs_mean, np.float64)
        var = np.ones_like(mean) if obs_var is None else np.asarray(obs_var, np.float64)
        if mean.shape != (self.observation_dim,) or var.shape != mean.shape:
            raise ShapeError(
                f"normalisation statistics have shapes {mean.shape} and {var.shape}, "
                f"expected ({self.observation_dim},)"
            )
        self.obs_mean = mean
        self.obs_std = np.sqrt(var + self.epsilon)

    @classmethod
    def from_vec_normalize(cls, model: Any, vec_normalize: Any, **kwargs: Any) -> SB3Policy:
        """Wrap `model` with the (live) statistics of a ``VecNormalize`` (or none if None)."""
        if vec_normalize is None or not getattr(vec_normalize, "norm_obs", False):
            return cls(model, **kwargs)
        rms = vec_normalize.obs_rms
        return cls(
            model,
            rms.mean,
            rms.var,
            clip_obs=vec_normalize.clip_obs,
            epsilon=vec_normalize.epsilon,
            **kwargs,
        )

    def normalize(self, obs: ArrayLike) -> NDArray[np.float32]:
        """Observations (..., O) as the model sees them."""
        x = as_float32(obs, "observations")
        if x.shape[-1:] != (self.observation_dim,):
            raise ShapeError(
                f"observations have shape {x.shape}, expected (..., {self.observation_dim})"
            )
        if self.obs_mean is None or self.obs_std is None:
            return x
        z = np.clip((x - self.obs_mean) / self.obs_std, -self.clip_obs, self.clip_obs)
        return z.astype(np.float32)

    def __call__(self, obs: ArrayLike) -> NDArray[np.float32]:
        """Actions (..., A) in [-1, 1] for raw observations (..., O)."""
        z = self.normalize(obs)
        lead = z.shape[:-1]
        flat = z.reshape(-1, self.observation_dim)
        act, _ = self.policy.predict(flat, deterministic=self.deterministic)
        act = np.clip(np.asarray(act, np.float32), -1.0, 1.0)
        return act.reshape(*lead, self.action_dim)

    def predict(
        self,
        observation: ArrayLike,
        state: Any = None,
        episode_start: Any = None,
        deterministic: bool = True,
    ) -> tuple[NDArray[np.float32], None]:
        """SB3's policy signature on raw observations: (actions, None)."""
        keep = self.deterministic
        self.deterministic = deterministic
        try:
            return self(observation), None
        finally:
            self.deterministic = keep

    def __repr__(self) -> str:
        return (
            f"SB3Policy({type(self.model).__name__}, name={self.name!r}, "
            f"normalised={self.obs_mean is not None})"
        )


def load_policy(
    path: str | Path,
    vec_normalize: str | Path | None = None,
    algo: str | None = None,
    name: str | None = None,
    device: str = "cpu",
) -> SB3Policy:
    """Load a saved SB3 model (``.zip``) and its VecNormalize statistics as a batch policy.

    Args:
        path: the model file written by ``model.save``.
        vec_normalize: the file written by ``VecNormalize.save`` (None: look for
            ``<stem>_vecnormalize.pkl`` or ``vecnormalize.pkl`` next to the model; none there
            means the model was trained on raw observations).
        algo: ``"PPO"``, ``"SAC"``, ``"TD3"``, ... (None: read from the zip).
        name: label for tables (None: the algorithm in lower case).
    """
    sb3 = require_sb3()
    path = Path(path)
    if not path.is_file() and path.with_suffix(".zip").is_file():
        path = path.with_suffix(".zip")
    if not path.is_file():
        raise ConfigError(f"no model file at {path}")
    algo = (algo or _infer_algo(path)).upper()
    if algo not in _ALGOS:
        raise ConfigError(f"unknown algorithm {algo!r}; expected one of {', '.join(_ALGOS)}")
    model = getattr(sb3, algo).load(path, device=device)
    if vec_normalize is None:
        for cand in (
            path.with_name(f"{path.stem}_vecnormalize.pkl"),
            path.parent / "vecnormalize.pkl",
        ):
            if cand.is_file():
                vec_normalize = cand
                break
    label = name or algo.lower()
    if vec_normalize is None:
        return SB3Policy(model, name=label)
    with open(vec_normalize, "rb") as f:
        # VecNormalize pickles without its venv; only the statistics are used here.
        vn = pickle.load(f)
    return SB3Policy.from_vec_normalize(model, vn, name=label)


def shipped_policy_path() -> Path:
    """Path of the shipped pretrained PPO model (``uav_env/data/<SHIPPED_POLICY>.zip``)."""
    return Path(str(resources.files("uav_env") / "data" / f"{SHIPPED_POLICY}.zip"))


def shipped_policy_info() -> dict[str, Any]:
    """How the shipped policy was produced: command, seed, wall time, metrics (a dict)."""
    p = shipped_policy_path().with_suffix(".json")
    return json.loads(p.read_text())


def load_shipped_policy(name: str = "ppo") -> SB3Policy:
    """The pretrained PPO policy for ``fixed_target`` with n = 3 shipped in the package."""
    p = shipped_policy_path()
    if not p.is_file():
        raise ConfigError(f"the shipped policy is missing from this install ({p})")
    return load_policy(p, p.with_name(f"{SHIPPED_POLICY}_vecnormalize.pkl"), "PPO", name)
