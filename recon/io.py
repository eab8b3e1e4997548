"""Telemetry input and product output (netCDF4 via xarray, CF conventions).

Readers validate everything the conventions promise and raise :class:`TelemetryError` naming
the variable and the problem; nothing is silently dropped. Writers add CF attributes and
provenance (input file SHA-256, parameter file content, package version, git commit, creation
time) and write atomically: a temporary file in the same directory, then ``os.replace``.
"""

from __future__ import annotations

import atexit
import contextlib
import datetime as _dt
import hashlib
import logging
import os
import signal
import socket
import subprocess
import sys
import tempfile
import threading
from pathlib import Path

import numpy as np
import xarray as xr

from . import __version__
from .orbit import TLEOrbit, tle_checksum_ok

__all__ = ["MAG_UNITS", "RATE_UNITS", "POS_UNITS", "VEL_UNITS", "TelemetryError", "validate_telemetry", "check_plausibility",
           "read_telemetry",
           "load_run", "read_csv_telemetry", "sha256", "git_commit", "write_atomic", "compression", "write_product",
           "atomic_path", "write_csv", "output_lock", "OutputLock"]

MAG_UNITS = {"nT": 1.0, "nanotesla": 1.0, "uT": 1e3, "µT": 1e3, "μT": 1e3, "microtesla": 1e3, "mT": 1e6,
             "T": 1e9, "tesla": 1e9, "G": 1e5, "gauss": 1e5, "mG": 1e2}
RATE_UNITS = {"rad s-1": 1.0, "rad/s": 1.0, "rad s^-1": 1.0, "deg s-1": np.pi / 180, "deg/s": np.pi / 180,
              "degree s-1": np.pi / 180, "degrees/s": np.pi / 180, "mrad s-1": 1e-3}
POS_UNITS = {"m": 1.0, "km": 1e3}
VEL_UNITS = {"m s-1": 1.0, "m/s": 1.0, "km s-1": 1e3, "km/s": 1e3}

# Physical plausibility (check_plausibility). Sensor biases reach several thousand nT and the field
# 20 000–60 000 nT in low orbit, so a sensor's median |h| within [0.5, 2] × the model's is safe.
FIELD_RATIO_RANGE = (0.5, 2.0)  #: median |h| of a sensor / median |H_IGRF| along the orbit
MAX_FIELD_NT = 1e6  #: a magnetometer sample with |h| beyond this is non-physical: rejected (NaN) and counted
MAX_MEDIAN_RATE_RAD_S = 0.5  #: median |gyro| beyond this (≈ 29 °/s) is no satellite's rotation: a unit mistake
MAX_RATE_RAD_S = 10.0  #: a rate sample with |ω| beyond this is non-physical: rejected (NaN) and counted
MAX_TLE_AGE_DAYS = TLEOrbit.max_age_days  #: largest distance of the TLE epoch from the data span [d]
ORBIT_RADIUS_RANGE_M = (6.4e6, 1e8)  #: median |position| [m]: above the surface, below the Moon's distance
MIN_PLAUSIBILITY_SAMPLES = 10  #: fewer valid samples of a sensor: no median is formed (no check)
_MAG_UNIT_NAMES = {1.0: "nT", 1e2: "mG", 1e3: "µT", 1e5: "G", 1e6: "mT", 1e9: "T"}


class TelemetryError(ValueError):
    """Bad telemetry input: the message names the variable and the problem."""


def _scale(da: xr.DataArray, table: dict, name: str, canonical: str) -> xr.DataArray:
    unit = da.attrs.get("units")
    if unit is None:
        raise TelemetryError(f"variable '{name}' has no 'units' attribute (expected e.g. '{canonical}')")
    if unit not in table:
        raise TelemetryError(f"variable '{name}' has units '{unit}', which cannot be converted to {canonical}")
    out = da.astype(float) * table[unit]
    out.attrs = {**da.attrs, "units": canonical}
    return out


def _check_times(ds, name):
    if name not in ds.coords and name not in ds:
        raise TelemetryError(f"time variable '{name}' is missing")
    t = ds[name].values
    if not np.issubdtype(t.dtype, np.datetime64):
        raise TelemetryError(f"'{name}' is not a CF-encoded time (units 'seconds since …')")
    if len(t) == 0:
        raise TelemetryError(f"'{name}' is empty: no samples")
    if np.any(np.isnat(t)):
        raise TelemetryError(f"'{name}' contains missing times")
    d = np.diff(t)
    if np.any(d <= np.timedelta64(0, "ns")):
        k = int(np.argmax(d <= np.timedelta64(0, "ns")))
        kind = "duplicate" if d[k] == np.timedelta64(0, "ns") else "decreasing"
        raise TelemetryError(f"'{name}' must be strictly increasing: {kind} time at index {k + 1} ({t[k + 1]})")


def _check_values(da, name):
    v = da.values
    if np.any(np.isinf(v)):
        raise TelemetryError(f"'{name}' contains infinite values (use NaN for missing samples)")


def _check_sensor_ids(sensors, params):
    if params is None:
        return
    from .params import load_params

    known = set(load_params(params).magnetometers)
    unknown = [s for s in sensors if s not in known]
    if unknown:
        raise TelemetryError(f"sensor ids {unknown} in 'sensor' are not in the parameter file's magnetometers {sorted(known)}")


TLE_VARIABLES = ("tle_epoch", "tle_line1", "tle_line2")  #: the TLE sequence, along dimension ``tle``
TLE_EPOCH_TOL_S = 1.0  #: largest difference between ``tle_epoch`` and the epoch inside the lines [s]


def _check_tle_sequence(ds, has_ephemeris):
    """The ``tle`` sequence: complete, one dimension, lines with good checksums, epochs strictly
    increasing and equal (within ``TLE_EPOCH_TOL_S``) to the lines' own, and every sample time
    within ``MAX_TLE_AGE_DAYS`` of some set's epoch (when the sequence is the orbit; with an
    ephemeris only logged)."""
    present = [n for n in TLE_VARIABLES if n in ds.variables]
    if not present:
        return
    missing = [n for n in TLE_VARIABLES if n not in ds.variables]
    if missing:
        raise TelemetryError(f"TLE sequence incomplete: {', '.join(present)} given without {', '.join(missing)}")
    for n in TLE_VARIABLES:
        if ds[n].dims != ("tle",):
            raise TelemetryError(f"'{n}' must have the single dimension (tle), has {ds[n].dims}")
    _check_times(ds, "tle_epoch")
    epochs = ds["tle_epoch"].values
    sets = []
    for k in range(ds.sizes["tle"]):
        lines = []
        for i in (1, 2):
            line = ds[f"tle_line{i}"].values[k]
            line = line.decode() if isinstance(line, bytes) else str(line)
            if not (line.startswith(f"{i} ") and tle_checksum_ok(line)):
                raise TelemetryError(f"'tle_line{i}'[{k}] is not a TLE line {i} with a good checksum: {line!r}")
            lines.append(line)
        try:
            sets.append(TLEOrbit(*lines, epochs[k]).tle_epoch)
        except (ValueError, RuntimeError) as exc:
            raise TelemetryError(f"TLE set {k} ('tle_line1'/'tle_line2'[{k}]) cannot be read: {exc}") from exc
        dt = abs((sets[-1] - epochs[k]) / np.timedelta64(1, "s"))
        if dt > TLE_EPOCH_TOL_S:
            raise TelemetryError(f"'tle_epoch'[{k}] = {epochs[k]} differs by {dt:.3g} s from the epoch {sets[-1]} in "
                                 f"'tle_line1'[{k}] (tolerance {TLE_EPOCH_TOL_S:g} s)")
    # every sample within the limit of its nearest set: a sequence with gaps covers a flight of any length
    limit_s = MAX_TLE_AGE_DAYS * 86400.0
    tle_s = (np.asarray(sets, "datetime64[ns]") - epochs[0]) / np.timedelta64(1, "s")
    for name in ("time_mag", "time_gyro"):
        if name not in ds.coords and name not in ds:
            continue
        t = (ds[name].values - epochs[0]) / np.timedelta64(1, "s")
        k = np.clip(np.searchsorted(tle_s, t), 1, max(len(tle_s) - 1, 1))
        gap = np.minimum(np.abs(t - tle_s[k - 1]), np.abs(t - tle_s[np.minimum(k, len(tle_s) - 1)]))
        if np.any(gap > limit_s):
            j = int(np.argmax(gap > limit_s))
            msg = (f"'tle_epoch': the TLE sequence ({len(sets)} sets, {epochs[0]} … {epochs[-1]}) does not cover "
                   f"'{name}' {ds[name].values[j]} (and {int((gap > limit_s).sum()) - 1} more): {gap[j] / 86400:.1f} d "
                   f"from the nearest set's epoch (limit {MAX_TLE_AGE_DAYS:g} d; data span {ds[name].values[0]} … "
                   f"{ds[name].values[-1]})")
            if not has_ephemeris:
                raise TelemetryError(msg)
            logging.getLogger("recon").warning("%s; the ephemeris (position/velocity) is used, not the TLEs", msg)


def validate_telemetry(ds: xr.Dataset, params=None) -> xr.Dataset:
    """Validated copy of a telemetry dataset in canonical units (nT, rad/s, m, m/s); with
    ``params`` (a parameter file), its sensor ids are checked against the file's magnetometers."""
    if "mag" not in ds:
        raise TelemetryError("variable 'mag' (time_mag, sensor, axis) is missing")
    mag = ds["mag"]
    if mag.dims != ("time_mag", "sensor", "axis"):
        raise TelemetryError(f"'mag' must have dims (time_mag, sensor, axis), has {mag.dims}")
    _check_times(ds, "time_mag")
    if ds.sizes["axis"] != 3:
        raise TelemetryError(f"dimension 'axis' must have length 3, has {ds.sizes['axis']}")
    out = ds.copy()
    out["mag"] = _scale(mag, MAG_UNITS, "mag", "nT")
    _check_values(out["mag"], "mag")
    if bool(np.all(np.isnan(out["mag"].values))):
        raise TelemetryError("'mag' holds no valid sample (all NaN)")
    _check_sensor_ids([str(s) for s in ds["sensor"].values], params)
    if "gyro" in ds:
        if ds["gyro"].dims != ("time_gyro", "axis"):
            raise TelemetryError(f"'gyro' must have dims (time_gyro, axis), has {ds['gyro'].dims}")
        _check_times(ds, "time_gyro")
        out["gyro"] = _scale(ds["gyro"], RATE_UNITS, "gyro", "rad s-1")
        _check_values(out["gyro"], "gyro")
    has_tle = "tle_line1" in ds.attrs and "tle_line2" in ds.attrs
    if has_tle:
        for i in (1, 2):
            if not tle_checksum_ok(str(ds.attrs[f"tle_line{i}"])):
                raise TelemetryError(f"global attribute 'tle_line{i}' fails the TLE checksum")
    _check_tle_sequence(ds, "position" in ds and "velocity" in ds)
    has_tle = has_tle or "tle_epoch" in ds.variables
    if "position" in ds:
        _check_times(ds, "time_orbit")
        out["position"] = _scale(ds["position"], POS_UNITS, "position", "m")
        if "velocity" not in ds:
            raise TelemetryError("'position' is given without 'velocity'")
        out["velocity"] = _scale(ds["velocity"], VEL_UNITS, "velocity", "m s-1")
        for n in ("position", "velocity"):
            if not np.all(np.isfinite(out[n].values)):
                raise TelemetryError(f"'{n}' must be finite everywhere")
        to, tm = ds["time_orbit"].values, ds["time_mag"].values
        if to[0] > tm[0] or to[-1] < tm[-1]:
            raise TelemetryError(f"the orbit ('time_orbit' {to[0]} … {to[-1]}) does not cover the data span {tm[0]} … {tm[-1]}")
    elif not has_tle:
        raise TelemetryError("no orbit: give a TLE sequence (tle_epoch/tle_line1/tle_line2), the global attributes "
                             "tle_line1/tle_line2 or variables time_orbit/position/velocity")
    labels = {"mag": mag.attrs.get("units"), "gyro": ds["gyro"].attrs.get("units") if "gyro" in ds else None}
    return _plausibility(out, None, labels)


def check_plausibility(tel: xr.Dataset, params=None) -> xr.Dataset:
    """Physical plausibility of validated telemetry (canonical units, as :func:`validate_telemetry`
    returns it, which calls this too); returns a copy with the non-physical samples rejected.

    Errors (:class:`TelemetryError`, naming the variable and the likely mistake):

    * a sensor's median |h| outside ``FIELD_RATIO_RANGE`` × the median IGRF |H| along the orbit
      (µT or gauss labelled nT, nT labelled G, …); sensors with fewer than
      ``MIN_PLAUSIBILITY_SAMPLES`` valid samples (a dead sensor) are skipped;
    * a median |gyro| above ``MAX_MEDIAN_RATE_RAD_S`` (deg/s labelled rad/s);
    * a median orbit radius outside ``ORBIT_RADIUS_RANGE_M`` (km labelled m);
    * the TLE, when it is the orbit, more than ``MAX_TLE_AGE_DAYS`` from the data span (with an
      ephemeris, which is used instead, a stale TLE is only logged);
    * ``mag``/``gyro`` not in canonical units (not validated), and with ``params`` sensor ids
      that are not the parameter file's.

    Flagged and counted: magnetometer samples with |h| > ``MAX_FIELD_NT`` and rate samples with
    |ω| > ``MAX_RATE_RAD_S`` are set to NaN, counted in the global attributes
    ``mag_rejected_nonphysical`` (int array, one count per ``sensor``) and
    ``gyro_rejected_nonphysical``, and logged (``logging.getLogger("recon")``). The counts add up
    over repeated checks of the same data (already rejected samples are NaN and not counted twice).
    """
    for name, table, canonical in (("mag", MAG_UNITS, "nT"), ("gyro", RATE_UNITS, "rad s-1"),
                                   ("position", POS_UNITS, "m"), ("velocity", VEL_UNITS, "m s-1")):
        if name not in tel:
            if name == "mag":
                raise TelemetryError("variable 'mag' (time_mag, sensor, axis) is missing")
            continue
        unit = tel[name].attrs.get("units")
        if unit is None or table.get(unit) != 1.0:
            raise TelemetryError(f"'{name}' has units {unit!r}, not {canonical}: plausibility is checked on validated telemetry "
                                 "(recon.io.read_telemetry or validate_telemetry)")
    return _plausibility(tel, params, {"mag": tel["mag"].attrs.get("units"),
                                       "gyro": tel["gyro"].attrs.get("units") if "gyro" in tel else None})


def _norms(values) -> np.ndarray:
    with np.errstate(over="ignore", invalid="ignore"):
        return np.sqrt(np.sum(np.square(np.asarray(values, float)), axis=-1))


def _mag_unit_hint(ratio, label) -> str:
    """The likely unit mistake behind a field ratio (model-relative magnitude) far from 1."""
    if not ratio > 1e-12:
        return "the sensor reads (nearly) zero: dead, disconnected or not converted?"
    f_label = MAG_UNITS.get(label, 1.0)
    f_true = f_label / ratio  # the factor to nT the readings seem to need
    best = min(_MAG_UNIT_NAMES, key=lambda f: abs(np.log10(f / f_true)))
    if best != f_label and abs(np.log10(best / f_true)) < 0.5:
        return f"the readings look like {_MAG_UNIT_NAMES[best]} labelled '{label}'"
    return "not a unit mistake by a power of ten: check the readings' scale factor, the sensor and the orbit"


def _orbit_field_nT(tel, t_lo, t_hi, max_points=200) -> float:
    """Median IGRF |H| [nT] along the telemetry's orbit over [t_lo, t_hi]."""
    from .epochs import seconds_since
    from .estimation.segment import telemetry_orbit
    from .geomagnetic import igrf_greenwich

    if "position" in tel and "velocity" in tel:
        # the ephemeris' own positions (building its splines over a whole flight would cost seconds)
        to = tel["time_orbit"].values
        k = np.flatnonzero((to >= t_lo - np.timedelta64(600, "s")) & (to <= t_hi + np.timedelta64(600, "s")))
        if len(k) == 0:
            k = np.array([min(int(np.searchsorted(to, t_lo)), len(to) - 1)])
        k = k[np.unique(np.linspace(0, len(k) - 1, min(len(k), max_points)).astype(int))]
        r, times = tel["position"].values[k], to[k]
    elif "tle_epoch" in tel.variables:
        # the sequence covers every sample (validated): the orbit at the sample times themselves
        tm = tel["time_mag"].values
        k = np.flatnonzero((tm >= t_lo) & (tm <= t_hi))
        times = tm[k[np.unique(np.linspace(0, len(k) - 1, min(len(k), max_points)).astype(int))]]
        try:
            r, _ = telemetry_orbit(tel, t_lo, coarse=True).state(seconds_since(times, t_lo))
        except (RuntimeError, ValueError) as exc:
            raise TelemetryError(f"the orbit of the TLE sequence (tle_epoch/tle_line1/tle_line2) cannot be evaluated over "
                                 f"the data span: {exc}") from exc
    else:
        tle_epoch = TLEOrbit(str(tel.attrs["tle_line1"]), str(tel.attrs["tle_line2"]), t_lo).tle_epoch
        limit = np.timedelta64(int(MAX_TLE_AGE_DAYS * 86400e9), "ns")
        lo, hi = max(t_lo, tle_epoch - limit), min(t_hi, tle_epoch + limit)  # where the elements are valid
        if hi < lo:  # the valid samples lie beyond the elements' validity: the nearest valid time
            lo = hi = min(max(t_lo, tle_epoch - limit), tle_epoch + limit)
        times = lo + ((hi - lo) / np.timedelta64(1, "ns") * np.linspace(0.0, 1.0, max_points)).astype("timedelta64[ns]")
        try:
            r, _ = telemetry_orbit(tel, lo, coarse=True).state(seconds_since(times, lo))
        except (RuntimeError, ValueError) as exc:
            raise TelemetryError(f"the orbit of the TLE (tle_line1/tle_line2) cannot be evaluated over the data span: "
                                 f"{exc}") from exc
    try:
        return float(np.median(_norms(igrf_greenwich(r, times))))
    except ValueError as exc:
        raise TelemetryError(f"the IGRF field along the orbit cannot be evaluated for the data span {t_lo} … {t_hi}: "
                             f"{exc}") from exc


def _plausibility(tel, params, labels) -> xr.Dataset:
    log = logging.getLogger("recon")
    sensors = [str(s) for s in tel["sensor"].values]
    _check_sensor_ids(sensors, params)
    tm = tel["time_mag"].values
    out = tel.copy(deep=False)
    out.attrs = dict(tel.attrs)
    # rate sensor: a median far beyond any satellite is a unit mistake; single wild samples are rejected
    if "gyro" in tel:
        w = _norms(tel["gyro"].values)
        ok = np.isfinite(w)
        if ok.sum() >= MIN_PLAUSIBILITY_SAMPLES and np.median(w[ok]) > MAX_MEDIAN_RATE_RAD_S:
            med = float(np.median(w[ok]))
            label = labels.get("gyro")
            hint = (f"are the readings in deg/s labelled '{label}'?" if RATE_UNITS.get(label) == 1.0
                    else f"is the 'units' attribute ('{label}') right?")
            raise TelemetryError(f"'gyro': median |ω| {med:.3g} rad/s ({np.rad2deg(med):.3g} °/s) exceeds "
                                 f"{MAX_MEDIAN_RATE_RAD_S} rad/s ({np.rad2deg(MAX_MEDIAN_RATE_RAD_S):.0f} °/s), "
                                 f"beyond any satellite's rotation: {hint}")
        with np.errstate(invalid="ignore"):
            bad = (w > MAX_RATE_RAD_S) | np.any(np.abs(np.asarray(tel["gyro"].values, float)) > MAX_RATE_RAD_S, axis=-1)
        n_old = int(tel.attrs.get("gyro_rejected_nonphysical", 0))
        if bad.any():
            values = np.array(tel["gyro"].values, float)
            values[bad] = np.nan
            out["gyro"] = tel["gyro"].copy(data=values)
            log.warning("'gyro': %d non-physical samples (|ω| > %g rad/s) rejected (set to NaN)", int(bad.sum()), MAX_RATE_RAD_S)
        out.attrs["gyro_rejected_nonphysical"] = n_old + int(bad.sum())
    if "position" in tel:
        rad = _norms(tel["position"].values)
        med = float(np.median(rad))
        if not ORBIT_RADIUS_RANGE_M[0] <= med <= ORBIT_RADIUS_RANGE_M[1]:
            hint = "km labelled 'm'" if med < ORBIT_RADIUS_RANGE_M[0] else "m labelled 'km'"
            raise TelemetryError(f"'position': median orbit radius {med:.4g} m is outside {ORBIT_RADIUS_RANGE_M[0]:g}…"
                                 f"{ORBIT_RADIUS_RANGE_M[1]:g} m: are the positions in {hint}?")
    # TLE epoch against the data span (the orbit, unless an ephemeris is given)
    has_eph = "position" in tel and "velocity" in tel
    if "tle_line1" in tel.attrs and "tle_line2" in tel.attrs and "tle_epoch" not in tel.variables:
        tle_epoch = TLEOrbit(str(tel.attrs["tle_line1"]), str(tel.attrs["tle_line2"]), tm[0]).tle_epoch
        gap = max(tm[0] - tle_epoch, tle_epoch - tm[-1], np.timedelta64(0, "ns")) / np.timedelta64(1, "D")
        if gap > MAX_TLE_AGE_DAYS:
            msg = (f"the TLE epoch {tle_epoch} (global attributes tle_line1/tle_line2) is {gap:.1f} d from the data span "
                   f"{tm[0]} … {tm[-1]} (limit {MAX_TLE_AGE_DAYS:g} d)")
            if not has_eph:
                raise TelemetryError(msg + ": use elements valid for the data span")
            log.warning("%s; the ephemeris (position/velocity) is used, not the TLE", msg)
    # field magnitude per sensor against the model's along the orbit
    mag = np.array(tel["mag"].values, float)  # a copy: the caller's data are not changed
    h = _norms(mag)  # (n, s); NaN where any axis is missing
    valid = np.isfinite(h)
    checked = [s for s in range(len(sensors)) if valid[:, s].sum() >= MIN_PLAUSIBILITY_SAMPLES]
    if checked:
        rows = np.flatnonzero(valid[:, checked].any(axis=1))
        model = _orbit_field_nT(tel, tm[rows[0]], tm[rows[-1]])
        lo, hi = FIELD_RATIO_RANGE
        problems = []
        for s in checked:
            med = float(np.median(h[valid[:, s], s]))
            ratio = med / model
            if not lo <= ratio <= hi:
                problems.append(f"sensor {sensors[s]}: median |h| {med:.4g} nT is {ratio:.3g} × the model field "
                                f"(median IGRF |H| {model:.0f} nT along the orbit), expected {lo:g}…{hi:g}: "
                                + _mag_unit_hint(ratio, labels.get("mag")))
        if problems:
            raise TelemetryError("'mag' field magnitude far from the model's: " + "; ".join(problems))
    # non-physical samples: rejected before any fit, flagged and counted (also a wild axis beside a missing one)
    with np.errstate(invalid="ignore"):
        bad = (h > MAX_FIELD_NT) | np.any(np.abs(mag) > MAX_FIELD_NT, axis=-1)
    counts = bad.sum(axis=0).astype(np.int64)
    old = np.atleast_1d(np.asarray(tel.attrs.get("mag_rejected_nonphysical", np.zeros(0)), dtype=np.int64))
    if old.shape == counts.shape:
        counts = counts + old
    if bad.any():
        mag[bad] = np.nan
        out["mag"] = tel["mag"].copy(data=mag)
        log.warning("'mag': %d non-physical samples (|h| > %g nT) rejected (set to NaN): %s", int(bad.sum()), MAX_FIELD_NT,
                    ", ".join(f"{s} {n}" for s, n in zip(sensors, bad.sum(axis=0), strict=True) if n))
        if np.all(np.isnan(mag)):
            raise TelemetryError(f"'mag' holds no valid sample: all {int(bad.sum())} finite ones are non-physical "
                                 f"(|h| > {MAX_FIELD_NT:g} nT)")
    out.attrs["mag_rejected_nonphysical"] = counts
    return out


def read_telemetry(path, params=None) -> xr.Dataset:
    """Open, validate and load a telemetry file (see :func:`validate_telemetry`)."""
    path = Path(path)
    if not path.exists():
        raise TelemetryError(f"telemetry file {path} does not exist")
    try:
        with xr.open_dataset(path) as ds:
            ds = ds.load()
    except Exception as exc:  # a damaged file fails in many layers (HDF5: RuntimeError, OSError, KeyError, …)
        raise TelemetryError(f"cannot read {path} as netCDF (damaged, truncated or not netCDF): "
                             f"{type(exc).__name__}: {exc}") from exc
    if not ds.data_vars:
        raise TelemetryError(f"{path} is empty (no variables)")
    out = validate_telemetry(ds, params)
    out.attrs["input_file"] = str(path)
    out.attrs["input_sha256"] = sha256(path)
    return out


def load_run(telemetry, params, start=None, duration_s=None):
    """What a chapter notebook starts from: (parameters, validated telemetry limited to
    [t0, t1], t0, t1) with t0 = ``start`` and t1 = t0 + ``duration_s``. Paths resolve against the
    repository root; ``start`` None is the first magnetometer sample, ``duration_s`` None the
    rest of the data.

    Raises ``ValueError`` for a ``duration_s`` that is not a positive finite number, a ``start``
    after the last magnetometer sample, and a span holding no magnetometer sample.
    """
    from .epochs import as_datetime64
    from .params import load_params
    from .paths import resolve

    cfg = load_params(resolve(params) if isinstance(params, (str, Path)) else params)
    tel = read_telemetry(resolve(telemetry), cfg)
    if duration_s is not None:
        d = float(duration_s)
        if not (np.isfinite(d) and d > 0):
            raise ValueError(f"duration_s must be a positive, finite number of seconds (or None for all the data), "
                             f"got {duration_s}")
    first, last = tel.time_mag.values[0], tel.time_mag.values[-1]
    t0 = first if start is None else as_datetime64(start)
    if t0 > last:
        raise ValueError(f"start {t0} is after the last magnetometer sample {last} (the data cover {first} … {last})")
    # (a duration beyond 1e9 s, i.e. 31 years, is all the data anyway: capped so that datetime64 cannot overflow)
    t1 = last if duration_s is None else t0 + np.timedelta64(int(round(min(d, 1e9) * 1e9)), "ns")
    tel = tel.sel(time_mag=slice(t0, t1))
    if tel.sizes["time_mag"] == 0:
        raise ValueError(f"no magnetometer sample in the span {t0} … {t1} (the data cover {first} … {last})")
    if "time_gyro" in tel.coords:
        tel = tel.sel(time_gyro=slice(t0, t1))
    return cfg, tel, t0, t1


def read_csv_telemetry(path, *, mag_units="nT", satellite="unknown", tle=None) -> xr.Dataset:
    """Import magnetometer telemetry from CSV.

    Columns: ``time`` (ISO 8601 UTC), ``sensor`` (id), ``x``, ``y``, ``z`` (field in the
    sensor's frame, in ``mag_units``); one row per sensor sample. Samples of different sensors
    at the same time share a ``time_mag`` entry; missing ones become NaN.
    """
    import pandas as pd

    df = pd.read_csv(path)
    missing = {"time", "sensor", "x", "y", "z"} - set(df.columns)
    if missing:
        raise TelemetryError(f"CSV {path} lacks columns {sorted(missing)}")
    df["time"] = pd.to_datetime(df["time"], utc=True).dt.tz_localize(None)
    if df.duplicated(["time", "sensor"]).any():
        raise TelemetryError(f"CSV {path} has duplicate (time, sensor) rows")
    times = np.sort(df["time"].unique())
    sensors = sorted(df["sensor"].astype(str).unique())
    mag = np.full((len(times), len(sensors), 3), np.nan)
    ti = np.searchsorted(times, df["time"].values)
    si = np.searchsorted(sensors, df["sensor"].astype(str).values)
    mag[ti, si] = df[["x", "y", "z"]].to_numpy(float)
    ds = xr.Dataset({"mag": (("time_mag", "sensor", "axis"), mag, {"units": mag_units})},
                    coords={"time_mag": times, "sensor": sensors, "axis": ["x", "y", "z"]},
                    attrs={"satellite": satellite, "source": "flight"})
    if tle:
        ds.attrs["tle_line1"], ds.attrs["tle_line2"] = tle
    return validate_telemetry(ds)


def sha256(path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def git_commit() -> str:
    try:
        return subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, timeout=5,
                              cwd=Path(__file__).parent).stdout.strip() or "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


# ---- writing: atomic, interrupt-safe, permissions from the umask, one run per output directory ----
#
# Every output (netCDF products, figures, CSV tables) is written to a temporary file beside its
# destination (``.tmp-<stem>-XXXXXXXX<suffix>``), then renamed over it, so a reader sees the old
# file or the new one, never a part. The temporary files being written are registered and removed
# on any exit: an exception, KeyboardInterrupt, normal interpreter exit (atexit) and SIGTERM/SIGHUP
# (handlers installed once, on the first write, where the default action was in force: they remove
# the files, then let the signal kill the process as it would have, status 128 + signal). During a
# netCDF write SIGINT is held and acted on when the write returns (the write is then discarded): a
# KeyboardInterrupt inside netCDF4/HDF5 can leave xarray's HDF5 lock taken and deadlock the process;
# a second SIGINT during the same write stops the process at once (temporary files removed).

_EXIT_SIGNALS = tuple(getattr(signal, n) for n in ("SIGTERM", "SIGHUP") if hasattr(signal, n))
_HELD_SIGNALS = (signal.SIGINT, *_EXIT_SIGNALS)
_live_temps: dict[str, int] = {}  # temporary file being written -> PID of the writer (not a forked child's)
_handlers_installed = False


def _remove_temps() -> None:
    """Remove this process's temporary files still being written (atexit hook, signal handlers)."""
    pid = os.getpid()
    for tmp, owner in list(_live_temps.items()):
        if owner == pid:
            with contextlib.suppress(OSError):
                os.unlink(tmp)
            _live_temps.pop(tmp, None)


atexit.register(_remove_temps)


def _die(signum: int) -> None:
    """Remove the temporary files, then end the process by ``signum`` with its default action."""
    _remove_temps()
    for stream in (sys.stdout, sys.stderr):
        with contextlib.suppress(Exception):
            stream.flush()
    signal.signal(signum, signal.SIG_DFL)
    with contextlib.suppress(AttributeError, OSError):
        signal.pthread_sigmask(signal.SIG_UNBLOCK, [signum])
    os.kill(os.getpid(), signum)
    os._exit(128 + signum)  # only if the default action did not end the process


def _on_exit_signal(signum, frame) -> None:
    _die(signum)


def _install_handlers() -> None:
    """Once, from the main thread: SIGTERM/SIGHUP left at their default action remove the temporary
    files before ending the process (handlers someone else installed are left alone)."""
    global _handlers_installed
    if _handlers_installed or threading.current_thread() is not threading.main_thread():
        return
    for s in _EXIT_SIGNALS:
        with contextlib.suppress(OSError, ValueError):
            if signal.getsignal(s) == signal.SIG_DFL:
                signal.signal(s, _on_exit_signal)
    _handlers_installed = True


class _HeldSignals:
    """Within the block (main thread only; elsewhere nothing is changed), SIGINT and Python-level
    handlers of SIGTERM/SIGHUP are not run at once: the signal is noted and its handler runs at
    :meth:`release` (or on leaving the block), so a KeyboardInterrupt is never raised inside
    netCDF4/HDF5. A signal at its default action removes the temporary files and ends the process
    at once; the same signal twice in the block too (a second Ctrl-C stops a long write)."""

    def __init__(self):
        self._saved: dict[int, object] = {}
        self._pending: list[int] = []

    def __enter__(self):
        _install_handlers()
        if threading.current_thread() is threading.main_thread():
            for s in _HELD_SIGNALS:
                try:
                    h = signal.getsignal(s)
                    if h == signal.SIG_DFL:
                        self._saved[s] = signal.signal(s, _on_exit_signal)
                    elif callable(h) and h is not _on_exit_signal:
                        self._saved[s] = signal.signal(s, self._note)
                except (OSError, ValueError):
                    pass
        return self

    def _note(self, signum, frame) -> None:
        if signum in self._pending:
            _die(signum)
        self._pending.append(signum)

    def release(self) -> None:
        """Restore the handlers and run those of the signals that came in (in their order)."""
        for s, h in self._saved.items():
            signal.signal(s, h)
        self._saved = {}
        pending, self._pending = self._pending, []
        for s in pending:
            h = signal.getsignal(s)
            if callable(h):
                h(s, sys._getframe())
            elif h == signal.SIG_DFL:
                _die(s)

    def __exit__(self, *exc):
        self.release()
        return False


def _umask() -> int:
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError, IndexError):
        pass
    mask = os.umask(0o022)  # no /proc: read it by setting it (and back)
    os.umask(mask)
    return mask


@contextlib.contextmanager
def atomic_path(path):
    """Context manager for writing ``path`` atomically: yields a temporary path beside it (same
    suffix, so writers that infer the format from the name work) to write to; on leaving the block
    normally the file gets the permissions ``0666 & ~umask`` (as a newly created file) and is
    renamed over ``path``; on an exception, KeyboardInterrupt, SIGTERM/SIGHUP or interpreter exit
    it is removed and ``path`` is left as it was. Relative paths resolve against the repository
    root (:func:`recon.paths.resolve`); missing directories are created."""
    from .paths import resolve

    path = resolve(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    _install_handlers()
    tmp, committed = None, False
    try:
        with _HeldSignals():  # no interrupt between creating the file and registering it
            fd, tmp = tempfile.mkstemp(prefix=f".tmp-{path.stem}-", suffix=path.suffix, dir=path.parent)
            _live_temps[tmp] = os.getpid()
            os.close(fd)
        yield Path(tmp)
        os.chmod(tmp, 0o666 & ~_umask())
        os.replace(tmp, path)
        committed = True
    finally:
        if tmp is not None:
            if not committed:
                with contextlib.suppress(FileNotFoundError):
                    os.unlink(tmp)
            _live_temps.pop(tmp, None)


def write_atomic(ds: xr.Dataset, path, encoding=None) -> Path:
    """Write netCDF4 to a temporary file beside ``path``, then rename over it (:func:`atomic_path`:
    permissions from the umask, the temporary file removed on any exit). SIGINT during the write
    is acted on when it returns, the write then discarded (``path`` keeps its previous content).
    Relative paths resolve against the repository root."""
    from .paths import resolve

    path = resolve(path)
    with _HeldSignals() as held, atomic_path(path) as tmp:
        ds.to_netcdf(tmp, engine="netcdf4", encoding=encoding or {})
        held.release()  # a KeyboardInterrupt here aborts the rename
    return path


def write_csv(df, path, **kwargs) -> Path:
    """``df.to_csv`` (pandas; ``kwargs`` passed on) to ``path``, atomically (:func:`atomic_path`).
    Relative paths resolve against the repository root."""
    from .paths import resolve

    path = resolve(path)
    with atomic_path(path) as tmp:
        df.to_csv(tmp, **kwargs)
    return path


LOCK_NAME = ".recon.lock"
_held_locks: dict[str, list] = {}  # resolved directory -> [fd, holders in this process, pid]


class OutputLock:
    """An exclusive lock on an output directory (``fcntl.flock`` on ``<out_dir>/.recon.lock``),
    taken on construction: a second run (another process) writing into the same directory gets a
    :class:`RuntimeError` naming the directory and the PID holding it, at once (no waiting).
    Within one process the lock is shared (re-running a notebook cell does not lock itself out).
    Held until :meth:`release`, the end of a ``with`` block, the object's deletion or the end of
    the process (the operating system drops the lock of a process that ends, however it ends)."""

    def __init__(self, out_dir):
        from .paths import resolve

        self.out_dir = resolve(out_dir)
        self.path = self.out_dir / LOCK_NAME
        self._active = False
        self.acquire()

    def acquire(self) -> OutputLock:
        if self._active:
            return self
        import fcntl

        key, pid = str(self.out_dir), os.getpid()
        entry = _held_locks.get(key)
        if entry is not None and entry[2] == pid:
            entry[1] += 1
        else:
            self.out_dir.mkdir(parents=True, exist_ok=True)
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT | getattr(os, "O_CLOEXEC", 0), 0o666)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                holder = self._holder(fd)
                os.close(fd)
                raise RuntimeError(f"output directory {self.out_dir} is in use by another run ({holder}; lock file "
                                   f"{self.path}): wait for it to end or give another out_dir") from None
            except BaseException:
                os.close(fd)
                raise
            os.ftruncate(fd, 0)
            started = _dt.datetime.now(_dt.UTC).strftime("%Y-%m-%dT%H:%M:%SZ")
            os.write(fd, f"{pid}\n{socket.gethostname()} {started} {' '.join(sys.argv)[:200]}\n".encode())
            _held_locks[key] = [fd, 1, pid]
        self._active = True
        return self

    @staticmethod
    def _holder(fd) -> str:
        with contextlib.suppress(OSError, ValueError):
            lines = os.pread(fd, 4096, 0).decode(errors="replace").splitlines()
            if lines and lines[0].strip().isdigit():
                more = f", {lines[1].strip()}" if len(lines) > 1 and lines[1].strip() else ""
                return f"PID {int(lines[0])}{more}"
        return "PID unknown: the holder has not written it yet"

    def release(self) -> None:
        if not self._active:
            return
        self._active = False
        entry = _held_locks.get(str(self.out_dir))
        if entry is None or entry[2] != os.getpid():
            return
        entry[1] -= 1
        if entry[1] == 0:
            del _held_locks[str(self.out_dir)]
            import fcntl

            with contextlib.suppress(OSError):
                os.ftruncate(entry[0], 0)
                fcntl.flock(entry[0], fcntl.LOCK_UN)
            os.close(entry[0])

    @property
    def held(self) -> bool:
        return self._active

    def __enter__(self) -> OutputLock:
        return self.acquire()

    def __exit__(self, *exc):
        self.release()
        return False

    def __del__(self):
        with contextlib.suppress(Exception):
            self.release()

    def __repr__(self):
        return f"OutputLock({str(self.out_dir)!r}, {'held' if self._active else 'released'})"


def output_lock(out_dir) -> OutputLock:
    """Lock the output directory ``out_dir`` for this run (:class:`OutputLock`): in a notebook
    ``lock = io.output_lock(out_dir)`` near the top holds it until the kernel exits; elsewhere
    ``with io.output_lock(out_dir): ...``. Relative paths resolve against the repository root."""
    return OutputLock(out_dir)


#: Product variables stored as float32: measurement-scale quantities whose 24-bit mantissa (6e-8
#: relative: 1e-3 nT at 2e4 nT, 2e-9 of a σ) is far below their own noise — residuals in nT,
#: formal σ, NIS. Attitude, rates, ω̇, estimates, covariances and microaccelerations stay float64.
PRODUCT_FLOAT32 = ("residual", "residual_rms", "rate_fit_rms", "nis")
#: Chunk length along the first dimension of large product variables (netCDF4/HDF5 chunks).
CHUNK = 8192


def _product_float32(name) -> bool:
    return name in PRODUCT_FLOAT32 or name.endswith("_sigma") or name.endswith("_residual")


def compression(ds: xr.Dataset, float32: tuple = (), *, product=False) -> dict:
    """netCDF4 encoding: zlib level 4 with shuffle for every float variable, ``float32`` for the
    names given (and, for a product, :data:`PRODUCT_FLOAT32`), chunks of :data:`CHUNK` along the
    first dimension of variables longer than that, microsecond CF times."""
    enc = {}
    for name, var in ds.data_vars.items():
        if var.dtype.kind == "f":
            enc[name] = {"zlib": True, "complevel": 4, "shuffle": True}
            if name in float32 or (product and _product_float32(name)):
                enc[name]["dtype"] = "float32"
            if var.ndim and var.shape[0] > CHUNK:
                enc[name]["chunksizes"] = (CHUNK,) + tuple(var.shape[1:])
    for name in ds.coords:
        if np.issubdtype(ds[name].dtype, np.datetime64):
            enc[name] = {"units": "microseconds since 1970-01-01 00:00:00", "calendar": "proleptic_gregorian", "dtype": "int64"}
    return enc


_INPUT_RECORDS: dict = {}  # SHA-256 of a telemetry file -> what its products inherit (read once per process)


def _input_record(path, digest) -> dict:
    """What a product inherits from its telemetry file: satellite, source, history, sensor ids and
    the reader's rejection counts (:func:`check_plausibility`), from the file read again by
    :func:`read_telemetry` (its own warnings, said when it was first read, silenced); ``{}`` and a
    warning when it can no longer be read."""
    if digest in _INPUT_RECORDS:
        return _INPUT_RECORDS[digest]
    log = logging.getLogger("recon")
    mute = logging.Filter()
    mute.filter = lambda record: False
    log.addFilter(mute)
    try:
        tel = read_telemetry(path)
    except (TelemetryError, OSError) as exc:
        log.removeFilter(mute)
        log.warning("%s cannot be read again for the product's provenance (rejection counts unknown): %s", path, exc)
        return {}
    finally:
        log.removeFilter(mute)
    rec = {k: tel.attrs[k] for k in ("satellite", "source", "history", "mag_rejected_nonphysical", "gyro_rejected_nonphysical")
           if k in tel.attrs}
    rec["sensors"] = [str(s) for s in tel["sensor"].values]
    _INPUT_RECORDS[digest] = rec
    return rec


def _input_provenance(attrs, method, input_path, params) -> dict:
    """The CF ``title``, ``history`` and ``source`` of a product and the reader's rejection counts of
    its input (``mag_rejected_nonphysical``, ``mag_rejected_nonphysical_sensors``,
    ``gyro_rejected_nonphysical``, ``input_rejection``); ``attrs`` are the product's attributes so
    far (``created``, ``input_sha256``, its own ``history`` if it has one)."""
    from .estimation.products import METHOD_TITLES

    rec = _input_record(input_path, attrs["input_sha256"]) if input_path is not None else {}
    satellite = str(rec.get("satellite", "") or "")
    if not satellite and params is not None:
        from .params import load_params

        satellite = load_params(params).satellite
    out = {"title": f"{satellite or 'unknown satellite'}: {METHOD_TITLES.get(method, method)} ({method})",
           "source": f"{rec.get('source', 'unknown')} telemetry; recon {__version__} {method}"}
    # CF history: the input's audit trail (or the product's own, when it is rewritten), one line added
    line = f"created {attrs['created']} by recon {__version__} {method} from {input_path or 'data in memory (no input file)'}"
    before = str(attrs.get("history") or rec.get("history") or "").rstrip("\n")
    out["history"] = f"{before}\n{line}" if before else line
    if "mag_rejected_nonphysical" in rec:
        counts = np.atleast_1d(np.asarray(rec["mag_rejected_nonphysical"], np.int64))
        out["mag_rejected_nonphysical"] = counts
        out["mag_rejected_nonphysical_sensors"] = " ".join(rec["sensors"])
        per = ", ".join(f"{s} {n}" for s, n in zip(rec["sensors"], counts.tolist(), strict=False))
        text = (f"{int(counts.sum())} magnetometer samples of the input file rejected as non-physical "
                f"(|h| or one axis > {MAX_FIELD_NT:g} nT, recon.io.check_plausibility): {per}")
        if "gyro_rejected_nonphysical" in rec:
            out["gyro_rejected_nonphysical"] = int(rec["gyro_rejected_nonphysical"])
            text += (f"; {int(rec['gyro_rejected_nonphysical'])} rate samples (|omega| or one axis > "
                     f"{MAX_RATE_RAD_S:g} rad/s)")
        out["input_rejection"] = text
    else:
        out["input_rejection"] = ("unknown: no input file" if input_path is None
                                  else "unknown: the input file could not be read again")
    return out


def write_product(ds: xr.Dataset, out_dir, method: str, *, params=None, params_path=None, input_path=None) -> Path:
    """Write ``<out_dir>/<method>.nc`` with provenance attributes, atomically (:func:`write_atomic`);
    a relative ``out_dir`` resolves against the repository root, as for figures (:func:`recon.plots.save`).

    Parameters
    ----------
    params : SatelliteParams, path or mapping, optional
        The parameter file the product was made with (:func:`recon.params.load_params`).
    params_path : path, optional
        The parameter file's path (the older keyword; loaded when ``params`` is not given, and
        recorded as ``params_file`` when given).
    input_path : path, optional
        The telemetry file (its name and SHA-256 are recorded).

    With either, the attributes ``params`` (the file's YAML text), ``params_file`` (its path,
    ``<dict>`` for parameters built in memory) and ``params_defaulted`` (the comma-separated key
    paths filled from the schema's defaults, :attr:`SatelliteParams.defaulted`; empty when none)
    state what the product was made with.
    """
    ds = ds.copy()
    ds.attrs.update({
        "method": method,
        "Conventions": "CF-1.8",
        "recon_version": __version__,
        "git_commit": git_commit(),
        "created": _dt.datetime.now(_dt.UTC).strftime("%Y-%m-%dT%H:%M:%SZ"),
    })
    if params is not None or params_path is not None:
        import yaml

        from .params import load_params

        p = load_params(params if params is not None else params_path)
        text = p.source_text
        if text is None:  # built with the pydantic constructor rather than load_params / from_dict
            text = yaml.safe_dump(p.to_dict(include_defaults=False), sort_keys=False, allow_unicode=True)
        source = params_path if params_path is not None else p.path
        ds.attrs["params_file"] = str(source) if source is not None else "<dict>"
        ds.attrs["params"] = text
        ds.attrs["params_defaulted"] = ", ".join(p.defaulted)
    if input_path is not None:
        ds.attrs["input_file"] = str(input_path)
        ds.attrs["input_sha256"] = sha256(input_path)
    # title, history, source (CF) and the reader's rejection counts of the input: every product says
    # what it is and how many input samples were lost and why
    ds.attrs.update(_input_provenance(ds.attrs, method, input_path, params if params is not None else params_path))
    from .paths import resolve

    return write_atomic(ds, resolve(out_dir) / f"{method}.nc", compression(ds, product=True))
