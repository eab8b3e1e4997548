"""The sensor model every estimator shares: magnetometer samples, the model field in each
sensor's frame and its derivative with respect to the attitude, the bias-eliminated residuals of
Φ (2), and the rate-sensor model (METHODS.md §1b, Chapter 2).

Magnetometer s is mounted by M_s (sensor → body, ``v_body = M_s v_sensor``); the model field in
its frame at attitude q (body → Greenwich) is

    ĥ_s = M_sᵀ R(q)ᵀ H      (ĥ_i(t) = Σ_j H_j g_ji of Φ (2), rotated into sensor s)

H the IGRF field in the Greenwich frame along the orbit [nT]. The rate sensor, mounted by M_g,
reads ω_sensor = M_gᵀ ω + b_g + noise, ω the absolute rate in body axes.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .. import dynamics

__all__ = ["SensorModel", "Measurements", "RateSensor", "RateMeasurements", "field_in_sensors", "centred_residuals"]


@dataclass(frozen=True)
class SensorModel:
    """The magnetometers an estimator uses: ids, mountings (s, 3, 3) sensor → body, noise σ (s,) [nT]
    and the 1-σ mounting error (s,) [rad] per axis (``mounting_sigma_deg``)."""

    sensors: tuple
    mounts: np.ndarray
    sigma_nT: np.ndarray
    mounting_sigma_rad: np.ndarray = None

    @classmethod
    def from_params(cls, params, sensors=None) -> SensorModel:
        """From a parameter file (path, dict or :class:`recon.params.SatelliteParams`);
        ``sensors`` defaults to those with ``use: true``."""
        from ..params import load_params

        params = load_params(params)
        known = list(params.magnetometers)
        sensors = params.used_sensors() if sensors is None else [str(s) for s in sensors]
        unknown = [s for s in sensors if s not in known]
        if unknown:
            raise ValueError(f"sensors {unknown} are not in the parameter file (known: {known})")
        if not sensors:
            raise ValueError("no magnetometer selected for the reconstruction")
        mounts = np.array([params.magnetometers[s].mount() for s in sensors])
        sigma = np.array([float(params.magnetometers[s].noise_nT) for s in sensors])
        mounting = np.deg2rad([float(params.magnetometers[s].mounting_sigma_deg) for s in sensors])
        return cls(tuple(sensors), mounts, sigma, mounting)

    def mounting_jacobian(self, h_model_nT) -> np.ndarray:
        """∂ĥ/∂δ (n, s, 3, 3 s) [nT/rad] of the model readings with respect to a small rotation δ_s
        (body axes) of each sensor's mounting, M_true = R(δ_s) M_s: ĥ_s = M_sᵀ R(δ_s)ᵀ b ≈
        ĥ_s + M_sᵀ [b×] δ_s with the body field b = M_s ĥ_s."""
        h = np.asarray(h_model_nT, float)
        n, s = h.shape[:2]
        b = np.einsum("sij,nsj->nsi", self.mounts, h)
        skew = np.zeros((n, s, 3, 3))
        skew[..., 0, 1], skew[..., 0, 2], skew[..., 1, 2] = -b[..., 2], b[..., 1], -b[..., 0]
        skew[..., 1, 0], skew[..., 2, 0], skew[..., 2, 1] = b[..., 2], -b[..., 1], b[..., 0]
        out = np.zeros((n, s, 3, 3 * s))
        for k in range(s):
            out[:, k, :, 3 * k:3 * k + 3] = np.einsum("ji,njl->nil", self.mounts[k], skew[:, k])
        return out

    def mounting_covariance(self, floor_rad=0.0) -> np.ndarray:
        """P_δ (3 s, 3 s) [rad²] of the mounting errors δ_s (independent axes, ``mounting_sigma_deg``),
        each σ at least ``floor_rad``; zeros without a mounting σ."""
        sig = np.zeros(self.n_sensors) if self.mounting_sigma_rad is None else np.asarray(self.mounting_sigma_rad, float)
        return np.diag(np.repeat(np.maximum(sig, floor_rad) ** 2, 3))

    @property
    def has_mounting_error(self) -> bool:
        """Whether any sensor has a mounting σ > 0 (then the estimators carry it)."""
        return self.mounting_sigma_rad is not None and bool(np.any(np.asarray(self.mounting_sigma_rad) > 0))

    @property
    def n_sensors(self) -> int:
        return len(self.sensors)


@dataclass
class Measurements:
    """Magnetometer samples: times [s from the epoch], readings (n, s, 3) [nT] in each sensor's
    frame (NaN = missing) and a mask (n, s) of samples rejected as outliers."""

    t_s: np.ndarray
    h_nT: np.ndarray
    rejected: np.ndarray = None

    def __post_init__(self):
        if self.rejected is None:
            self.rejected = np.zeros(self.h_nT.shape[:2], bool)

    @property
    def valid(self) -> np.ndarray:
        """(n, s) samples that enter Φ: all three axes finite and not rejected."""
        return np.all(np.isfinite(self.h_nT), axis=-1) & ~self.rejected

    def n_usable_times(self) -> int:
        """Sample times at which at least one sensor has a valid sample."""
        return int((self.valid.sum(axis=1) > 0).sum())

    def window(self, t_a, t_b) -> Measurements:
        """The samples with t_a ≤ t ≤ t_b."""
        m = (self.t_s >= t_a) & (self.t_s <= t_b)
        return Measurements(self.t_s[m], self.h_nT[m], self.rejected[m])

    def with_rejected(self, rejected) -> Measurements:
        return Measurements(self.t_s, self.h_nT, rejected)

    @classmethod
    def from_telemetry(cls, tel, sensors, epoch) -> Measurements:
        """The ``mag`` samples of ``sensors`` (in that order) of a validated telemetry Dataset."""
        from ..epochs import seconds_since

        names = [str(s) for s in tel["sensor"].values]
        missing = [s for s in sensors if s not in names]
        if missing:
            raise ValueError(f"sensors {missing} are not in the telemetry (it has {names})")
        idx = [names.index(s) for s in sensors]
        return cls(seconds_since(tel["time_mag"].values, epoch), np.asarray(tel["mag"].values[:, idx, :], float))


def field_in_sensors(sensors: SensorModel, q, b_greenwich_nT, jacobian=False):
    """ĥ (n, s, 3) [nT] of Φ (2) in each sensor at attitudes q (n, 4) for the Greenwich field (n, 3); with
    ``jacobian`` also ∂ĥ/∂q (n, s, 3, 4) (q need not be unit: the quadratic form of R(q))."""
    b_body = dynamics.to_body(q, b_greenwich_nT)
    h = np.einsum("sji,nj->nsi", sensors.mounts, b_body)
    if not jacobian:
        return h
    jb = dynamics.to_body_jacobian(q, b_greenwich_nT)
    return h, np.einsum("sji,njk->nsik", sensors.mounts, jb)


def centred_residuals(sensors: SensorModel, meas: Measurements, h_model, jac=None, free=None):
    """Residuals of Φ (2) with the bias eliminated: r = (h − ĥ − Δ)/σ on the valid samples.

    ``jac`` (n, s, 3, n_z) is ∂ĥ/∂z and ``free`` a mask over its last axis. Returns (r (m,),
    J_r (m, n_free) or None, Δ (s, 3), per-sample residual (n, s, 3) [nT], valid mask (n, s)).
    J_r = −(∂ĥ/∂z − mean)/σ is the exact Jacobian of the centred residual.
    """
    valid = meas.valid
    e = meas.h_nT - h_model
    n_s = valid.sum(axis=0)  # samples per sensor
    bias = np.full((sensors.n_sensors, 3), np.nan)
    rs, js = [], []
    for s in range(sensors.n_sensors):
        v = valid[:, s]
        if n_s[s] == 0:
            continue
        # Δ_s = mean_n (h − ĥ): the bias that minimises (2)
        bias[s] = e[v, s].mean(axis=0)
        rs.append(((e[v, s] - bias[s]) / sensors.sigma_nT[s]).ravel())
        if jac is not None:
            j = jac[v, s][..., free]
            js.append((-(j - j.mean(axis=0)) / sensors.sigma_nT[s]).reshape(-1, j.shape[-1]))
    r = np.concatenate(rs) if rs else np.zeros(0)
    jr = (np.concatenate(js) if js else np.zeros((0, int(np.sum(free))))) if jac is not None else None
    return r, jr, bias, e - bias[None], valid


@dataclass(frozen=True)
class RateSensor:
    """The rate sensor: mounting M_g (sensor → body) and white-noise σ [rad/s] per sample."""

    mount: np.ndarray
    sigma_rad_s: float

    @classmethod
    def from_params(cls, params) -> RateSensor:
        from ..params import load_params

        params = load_params(params)
        return cls(params.gyro.mount(), float(params.gyro.noise_rad_s))

    def reading(self, omega_body_rad_s, bias_rad_s=0.0):
        """Model reading ω_sensor = M_gᵀ ω + b_g (rad/s), for ω (..., 3) in body axes."""
        return np.asarray(omega_body_rad_s) @ self.mount + bias_rad_s

    def to_body(self, omega_sensor_rad_s, bias_rad_s=0.0):
        """Body-axis rate from readings: ω = M_g (ω_sensor − b_g)."""
        return (np.asarray(omega_sensor_rad_s) - bias_rad_s) @ self.mount.T


@dataclass
class RateMeasurements:
    """Rate-sensor samples: times [s from the epoch] and readings (n, 3) [rad/s] in the sensor frame."""

    t_s: np.ndarray
    omega_sensor_rad_s: np.ndarray

    @classmethod
    def from_telemetry(cls, tel, epoch) -> RateMeasurements | None:
        """The ``gyro`` samples of a validated telemetry Dataset, or None when it has none."""
        from ..epochs import seconds_since

        if "gyro" not in tel or tel.sizes.get("time_gyro", 0) == 0:
            return None
        return cls(seconds_since(tel["time_gyro"].values, epoch), np.asarray(tel["gyro"].values, float))

    def window(self, t_a, t_b) -> RateMeasurements:
        m = (self.t_s >= t_a) & (self.t_s <= t_b)
        return RateMeasurements(self.t_s[m], self.omega_sensor_rad_s[m])
