"""Saved Stable-Baselines3 models as batch policies, and the pretrained policy shipped here.

A :class:`SB3Policy` maps raw observations (SI units) of any leading shape, e.g. (E, n, O), to
actions (E, n, A): it applies the VecNormalize observation statistics the model was trained
with, then the model's deterministic action. So it plugs into
:func:`uav_env.eval.experiments.simulate` and :func:`uav_env.eval.evaluate.evaluate` like an expert
name::

    from uav_env.learn.policies import load_shipped_policy
    from uav_env.eval.experiments import simulate, summarise
    ppo = load_shipped_policy()              # PPO, every scenario, any n (uav_env/data/)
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
from uav_env.errors import ConfigError, InputTypeError, NonFiniteError, ShapeError

__all__ = [
    "DEFAULT_SHIPPED",
    "OBS_LIMIT",
    "SHIPPED_POLICIES",
    "SHIPPED_POLICY",
    "SB3Policy",
    "load_policy",
    "load_shipped_policy",
    "require_sb3",
    "shipped_policy_info",
    "shipped_policy_path",
]

#: The pretrained policies in ``uav_env/data/``, by name → base file name: ``<base>.zip`` (the
#: SB3 model), ``<base>_vecnormalize.pkl`` (its normalisation statistics), ``<base>.json`` (how
#: it was made: command, seed, training time, metrics).
SHIPPED_POLICIES: dict[str, str] = {
    "general": "ppo_general",
    "fixed_target_n3": "ppo_fixed_target_n3",
}
#: The policy :func:`load_shipped_policy` loads by default.
DEFAULT_SHIPPED = "general"
#: Base file name of the default shipped policy.
SHIPPED_POLICY = SHIPPED_POLICIES[DEFAULT_SHIPPED]

_ALGOS = ("PPO", "A2C", "SAC", "TD3", "DDPG")

#: The largest observation magnitude a policy takes (SI units: m, m/s, rad/s). A uav_env
#: observation is metres to hundreds of metres; the float32 features of the error-basis
#: policy multiply up to three entries, and overflowed from about 3e12 (1e20 m gave NaN
#: actions), so larger values are refused rather than turned into NaN.
OBS_LIMIT = 1e6


def check_observations(x: NDArray[Any], what: str = "observations") -> None:
    """NonFiniteError unless every entry of `x` (..., O) is finite and within ±OBS_LIMIT,
    naming the first bad row (its index in the leading dimensions) and column. One
    vectorised pass when the input is good."""
    if (np.abs(x) <= OBS_LIMIT).all():  # False for NaN too
        return
    bad = ~(np.abs(x) <= OBS_LIMIT)
    flat = int(np.flatnonzero(bad.ravel())[0])
    where = np.unravel_index(flat, x.shape)
    lead = tuple(int(i) for i in where[:-1])
    row = lead[0] if len(lead) == 1 else lead
    at = f"in row {row} of the leading shape {x.shape[:-1]}, " if lead else "in "
    value = float(x.ravel()[flat])
    kind = "NaN or inf" if not np.isfinite(value) else f"a value beyond ±{OBS_LIMIT:g}"
    raise NonFiniteError(
        f"{what} hold {kind} (first {value!r} {at}column {int(where[-1])}); expected finite "
        f"values within ±{OBS_LIMIT:g} (SI units), as uav_env envs produce"
    )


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


def _pools_slots(policy: Any) -> bool:
    """Whether every feature extractor of an SB3 policy is slot-symmetric
    (:class:`uav_env.learn.features.FormationFeatures`)."""
    names = ("features_extractor", "pi_features_extractor", "vf_features_extractor")
    found = [getattr(policy, k) for k in names if getattr(policy, k, None) is not None]
    return bool(found) and all(type(f).__name__ == "FormationFeatures" for f in found)


def _float64(x: ArrayLike, what: str) -> NDArray[np.float64]:
    """`x` as a float64 array, or InputTypeError/ShapeError (strings, ragged lists)."""
    try:
        a = np.asarray(x)
    except (ValueError, TypeError) as e:
        raise ShapeError(f"{what} must be a rectangular numeric array: {e}") from e
    if a.dtype.kind not in "fiub":
        raise InputTypeError(f"{what} must be numeric, got dtype {a.dtype}")
    return a.astype(np.float64)


def _positive(value: Any, name: str, zero: bool) -> float:
    """`value` as a finite float > 0 (≥ 0 with `zero`), or the uav_env error."""
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, float, np.number)):
        raise InputTypeError(f"{name} must be a number, got {type(value).__name__}")
    v = float(value)
    if not (np.isfinite(v) and (v >= 0.0 if zero else v > 0.0)):
        raise ConfigError(f"{name} = {v!r} must be a finite number {'>=' if zero else '>'} 0")
    return v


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
        # A policy that pools its neighbour slots symmetrically under the valid mask
        # (FormationFeatures) reads any number of slots the same way, so observations with
        # another slot count can be padded with invalid slots or cut to the nearest ones.
        self.slot_invariant = _pools_slots(self.policy)
        self.name = name
        self.deterministic = deterministic
        self.clip_obs = _positive(clip_obs, "clip_obs", zero=False)
        self.epsilon = _positive(epsilon, "epsilon", zero=True)
        self.obs_mean: NDArray[np.float64] | None = None
        self.obs_std: NDArray[np.float64] | None = None
        if obs_mean is not None:
            self.set_normalization(obs_mean, obs_var)

    def set_normalization(self, obs_mean: ArrayLike, obs_var: ArrayLike | None) -> None:
        """Use these observation statistics (mean and variance per observation entry).

        Both must be finite numeric (O,) arrays and the variance ≥ 0 (with ``epsilon`` added,
        > 0); otherwise the uav_env error says which, and the statistics in use are kept."""
        mean = _float64(obs_mean, "obs_mean")
        var = np.ones_like(mean) if obs_var is None else _float64(obs_var, "obs_var")
        if mean.shape != (self.observation_dim,) or var.shape != mean.shape:
            raise ShapeError(
                f"normalisation statistics have shapes {mean.shape} and {var.shape}, "
                f"expected ({self.observation_dim},)"
            )
        for what, v in (("obs_mean", mean), ("obs_var", var)):
            if not np.isfinite(v).all():
                k = int(np.flatnonzero(~np.isfinite(v))[0])
                raise NonFiniteError(
                    f"{what} holds {float(v[k])!r} at entry {k}; expected finite values"
                )
        if not (var + self.epsilon > 0.0).all():
            k = int(np.flatnonzero(~(var + self.epsilon > 0.0))[0])
            raise ConfigError(
                f"obs_var holds {float(var[k])!r} at entry {k}; expected variances >= 0 "
                f"(> 0 with epsilon = {self.epsilon:g})"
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

    def adapt(self, obs: ArrayLike) -> NDArray[np.float32]:
        """Observations (..., O') with any neighbour slot count as (..., O) for the model.

        For a slot-invariant policy (:attr:`slot_invariant`), missing slots are appended as
        invalid (all zero, exactly what the core writes for a slot without a neighbour) and
        extra slots are dropped from the far end (slots are nearest first). Other policies
        need the width they were trained on."""
        x = as_float32(obs, "observations")
        width = x.shape[-1] if x.ndim else 0
        if width == self.observation_dim:
            return x
        if self.slot_invariant and x.ndim:
            from uav_env.learn.features import slot_count

            try:
                slot_count(width)
            except ValueError as e:
                raise ShapeError(f"observations have shape {x.shape}: {e}") from None
            if width > self.observation_dim:
                return np.ascontiguousarray(x[..., : self.observation_dim])
            pad = np.zeros((*x.shape[:-1], self.observation_dim - width), np.float32)
            return np.concatenate([x, pad], axis=-1)
        raise ShapeError(
            f"observations have shape {x.shape}, expected (..., {self.observation_dim})"
            + (
                ""
                if self.slot_invariant
                else " (this policy reads a fixed neighbour slot count; build the env with "
                f"geometry={{'neighbour_slots': {self._slots()}}})"
            )
        )

    def _slots(self) -> int | str:
        from uav_env.learn.features import slot_count

        try:
            return slot_count(self.observation_dim)
        except ValueError:
            return "?"

    def normalize(self, obs: ArrayLike) -> NDArray[np.float32]:
        """Observations (..., O') as the model sees them: :meth:`adapt`, then normalised.

        Raises :class:`~uav_env.NonFiniteError` for NaN, inf or values beyond
        ±:data:`OBS_LIMIT`, naming the row."""
        x = as_float32(obs, "observations")
        if x.ndim:  # a scalar is refused by adapt
            check_observations(x)
        x = self.adapt(x)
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
        act = np.asarray(act, np.float32)
        if not np.isfinite(act).all():
            # Observations were checked: only the model itself (e.g. weights gone NaN in
            # training) can get here. Raise rather than hand NaN actions on.
            row = int(np.flatnonzero(~np.isfinite(act).all(axis=1))[0])
            raise NonFiniteError(
                f"the model {type(self.model).__name__} returned NaN or inf actions for "
                f"finite observations (first in flat row {row}); check its weights"
            )
        act = np.clip(act, -1.0, 1.0)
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


def _shipped_base(which: str) -> str:
    if not isinstance(which, str):
        raise InputTypeError(
            f"the shipped policy's name must be a str, one of "
            f"{', '.join(map(repr, SHIPPED_POLICIES))}; got {which!r} ({type(which).__name__})"
        )
    if which == "ppo":  # the label older code passed: the default policy
        which = DEFAULT_SHIPPED
    if which not in SHIPPED_POLICIES:
        raise ConfigError(
            f"no shipped policy {which!r}; expected one of {', '.join(map(repr, SHIPPED_POLICIES))}"
        )
    return SHIPPED_POLICIES[which]


def shipped_policy_path(which: str = DEFAULT_SHIPPED) -> Path:
    """Path of a shipped pretrained PPO model (``uav_env/data/<base name>.zip``)."""
    return Path(str(resources.files("uav_env") / "data" / f"{_shipped_base(which)}.zip"))


def shipped_policy_info(which: str = DEFAULT_SHIPPED) -> dict[str, Any]:
    """How a shipped policy was produced: command, seed, wall time, metrics (a dict)."""
    p = shipped_policy_path(which).with_suffix(".json")
    return json.loads(p.read_text())


def load_shipped_policy(which: str = DEFAULT_SHIPPED, *, name: str = "ppo") -> SB3Policy:
    """A pretrained PPO policy shipped in the package, as a batch policy labelled `name`.

    ``"general"`` (the default) is one policy for every scenario and fleet size, trained on
    all five scenarios with n = 2 … 8 (``examples/train_general.py``); it flies envs built
    with the default configuration for any n (its input pads or cuts the neighbour slots).
    ``"fixed_target_n3"`` is the earlier policy trained on ``fixed_target`` with three
    agents only. ``"ppo"`` (the label older code passed) means the default."""
    p = shipped_policy_path(which)
    if not p.is_file():
        raise ConfigError(f"the shipped policy is missing from this install ({p})")
    base = _shipped_base(which)
    return load_policy(p, p.with_name(f"{base}_vecnormalize.pkl"), "PPO", name)
