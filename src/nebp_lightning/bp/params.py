"""Per-class parameters of the BP tracker, in one typed object that a Hydra config can fill."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any, Mapping

from nebp_lightning.errors import ConfigError, MissingFileError
from nebp_lightning.utf8 import check_utf8


@dataclass(frozen=True)
class ClassParams:
    """Parameters of the BP tracker for one tracking class (paper Sec. II; bp-mot.md for defaults).

    survival_prob: p_s, probability that an existing object survives one time step.
    detection_prob: p_d in (0, 1], probability that an existing object generates a measurement.
    clutter_mean: mu_FA, mean number of false alarms per frame in the region of interest.
    birth_mean: mu_u, mean number of newly detected objects per frame.
    meas_std_pos, meas_std_vel: standard deviations of the linear Gaussian measurement noise (m, m/s).
    outlier_prob, outlier_scale: not in the paper; 0 (the default) is its Gaussian noise. With w > 0 the noise
        is the scale mixture (1 - w) N(0, R) + w N(0, R_out), R_out's position std outlier_scale times
        meas_std_pos (`models.PositionVelocityMeasurement`): a detector's displaced boxes. The gate uses R_out.
    driving_noise_std: standard deviation of the white-noise jerk of the constant-acceleration model
        (m/s^3); for the constant-velocity model, of the white-noise acceleration (m/s^2).
    birth_vel_std, birth_acc_std: zero-mean Gaussian prior of a new object's velocity and acceleration.
    clutter_vel_max: false-alarm velocities are uniform on [-v, v]^2 (f_FA in the velocity components).
    num_particles: particles per PO (the paper uses 10^4).
    num_iterations, tolerance: data-association iterations L, or stop earlier when the largest change of a
        log message falls below tolerance.
    prune_threshold: T_pru, POs with existence probability below it are removed.
    declare_threshold: T_dec, POs with existence probability above it are declared.
    gate_sigma: PO-measurement pairs farther than this many standard deviations (Mahalanobis distance of the
        predicted measurement) get beta = 0 and are never evaluated densely.
    roi_half_width: half side of the square region of interest around the ego position (m).
    rejuvenation_ess: particle backend only. A PO whose effective sample size after a measurement update
        falls below this fraction of its particles is redrawn from the Gaussian with its weighted particles'
        mean and covariance (`particles.rejuvenate_degenerate`); 0 keeps the plain bootstrap update.
    lazy_births: particle backend only. A new PO keeps its Gaussian birth belief, predicted in closed form,
        until it is first gated with a measurement, and only then draws its particles (from that predicted
        Gaussian: the distribution the eagerly drawn and predicted particles have, so exact in
        distribution); most new POs are pruned before, and never cost particles. False: draw at birth.
    """

    survival_prob: float = 0.999
    detection_prob: float = 0.9
    clutter_mean: float = 5.0
    birth_mean: float = 0.01
    meas_std_pos: float = 0.5
    meas_std_vel: float = 1.0
    outlier_prob: float = 0.0
    outlier_scale: float = 3.0
    driving_noise_std: float = 2.0
    birth_vel_std: float = 5.0
    birth_acc_std: float = 1.0
    clutter_vel_max: float = 20.0
    num_particles: int = 1000
    num_iterations: int = 20
    tolerance: float = 1e-7
    prune_threshold: float = 1e-4
    declare_threshold: float = 0.5
    gate_sigma: float = 5.0
    roi_half_width: float = 54.0
    rejuvenation_ess: float = 0.1
    lazy_births: bool = True

    def __post_init__(self) -> None:
        if not isinstance(self.lazy_births, bool):
            raise ConfigError(f"ClassParams.lazy_births must be true or false, got {self.lazy_births!r}")
        for f in fields(self):
            if f.name == "lazy_births":
                continue
            value = getattr(self, f.name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
                raise ConfigError(f"ClassParams.{f.name} must be a finite number, got {value!r}")
        for name in ("survival_prob", "detection_prob"):
            if not 0.0 < getattr(self, name) <= 1.0:
                raise ConfigError(f"ClassParams.{name} must lie in (0, 1], got {getattr(self, name)!r}")
        for name in ("clutter_mean", "birth_mean", "meas_std_pos", "meas_std_vel", "driving_noise_std",
                     "birth_vel_std", "birth_acc_std", "clutter_vel_max", "gate_sigma", "roi_half_width"):
            if getattr(self, name) <= 0.0:
                raise ConfigError(f"ClassParams.{name} must be positive, got {getattr(self, name)!r}")
        for name in ("num_particles", "num_iterations"):
            value = getattr(self, name)
            if int(value) != value or value < 1:
                raise ConfigError(f"ClassParams.{name} must be a positive integer, got {value!r}")
        if not 0.0 <= self.outlier_prob < 1.0:
            raise ConfigError(f"ClassParams.outlier_prob must lie in [0, 1), got {self.outlier_prob!r}")
        if self.outlier_scale < 1.0:
            raise ConfigError(f"ClassParams.outlier_scale must be at least 1, got {self.outlier_scale!r}")
        if not 0.0 <= self.rejuvenation_ess <= 1.0:
            raise ConfigError(f"ClassParams.rejuvenation_ess must lie in [0, 1], got {self.rejuvenation_ess!r}")
        if self.tolerance < 0.0:
            raise ConfigError(f"ClassParams.tolerance must be non-negative, got {self.tolerance!r}")
        for name in ("prune_threshold", "declare_threshold"):
            if not 0.0 <= getattr(self, name) < 1.0:
                raise ConfigError(f"ClassParams.{name} must lie in [0, 1), got {getattr(self, name)!r}")
        if self.prune_threshold > self.declare_threshold:
            raise ConfigError(
                f"ClassParams.prune_threshold ({self.prune_threshold}) must not exceed "
                f"declare_threshold ({self.declare_threshold})"
            )
        object.__setattr__(self, "num_particles", int(self.num_particles))
        object.__setattr__(self, "num_iterations", int(self.num_iterations))

    def replace(self, **changes: Any) -> "ClassParams":
        return ClassParams(**{**asdict(self), **changes})

    @classmethod
    def from_mapping(cls, values: Mapping[str, Any], where: str = "ClassParams") -> "ClassParams":
        """Build from a mapping (a Hydra config node); unknown keys raise naming `where` and the key."""
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(values) - known)
        if unknown:
            raise ConfigError(f"{where}: unknown tracker parameter(s) {unknown}; known: {sorted(known)}")
        return cls(**dict(values))


SCALED_COMPLEMENT = ("survival_prob", "detection_prob")  # `scale_params` scales 1 - p of these


def scalable_fields() -> set[str]:
    """The ClassParams fields `tracker.scale` may name (lazy_births, not a number, left out)."""
    return {f.name for f in fields(ClassParams)} - {"lazy_births"}


def scale_params(params: ClassParams, scale: Mapping[str, float] | None) -> ClassParams:
    """`params` with every field named in `scale` multiplied by its factor (config `tracker.scale`, what a
    sweep tunes across classes while keeping each class's estimate). For survival_prob and detection_prob the
    factor multiplies the complement 1 - p (the death and the miss probability), p kept >= 1e-3. A factor
    None is 1 (the config lists every field with null, so `tracker.scale.NAME=F` needs no `+`)."""
    scale = {name: factor for name, factor in dict(scale or {}).items() if factor is not None}
    if not scale:
        return params
    known = scalable_fields()
    unknown = sorted(set(scale) - known)
    if unknown:
        raise ConfigError(f"tracker.scale: unknown tracker parameter(s) {unknown}; known: {sorted(known)}")
    changes = {}
    for name, factor in scale.items():
        value = getattr(params, name)
        changes[name] = max(1.0 - (1.0 - value) * factor, 1e-3) if name in SCALED_COMPLEMENT else value * factor
    return params.replace(**changes)


# Per-class parameters that were tried and removed (docs/results.md, "Tried and not kept"): files and checkpoints
# written before hold them, and they are left out when read (score_log_ratio: the detection score in BP).
RETIRED_PARAMS = ("score_log_ratio",)


def without_retired_params(values: Mapping[str, Any]) -> dict[str, Any]:
    """One class's parameter values without RETIRED_PARAMS."""
    return {key: value for key, value in values.items() if key not in RETIRED_PARAMS}


def load_class_params(path: str | Path) -> dict[str, dict[str, float]]:
    """Read a per-class parameter file (YAML or JSON: {class_name: {field: value}}) as plain dicts, without
    RETIRED_PARAMS.

    The file is what `nebp_lightning.data.estimate` writes; values override a tracker config's defaults.
    """
    import json

    import yaml

    path = Path(path)
    if not path.is_file():
        raise MissingFileError(f"tracker parameter file {path} does not exist")
    check_utf8(path, error=ConfigError)
    text = path.read_text(encoding="utf-8")
    try:
        values = json.loads(text) if path.suffix == ".json" else yaml.safe_load(text)
    except (json.JSONDecodeError, yaml.YAMLError) as err:
        raise ConfigError(f"{path}: not valid {'JSON' if path.suffix == '.json' else 'YAML'}: {err}") from err
    if not isinstance(values, dict) or not all(isinstance(v, dict) for v in values.values()):
        raise ConfigError(f"{path}: expected a mapping {{class_name: {{parameter: value}}}}")
    return {name: without_retired_params(section) for name, section in values.items()}
