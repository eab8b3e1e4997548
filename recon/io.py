"""Telemetry input and product output (netCDF4 via xarray, CF conventions).

Readers validate everything the conventions promise and raise :class:`TelemetryError` naming
the variable and the problem; nothing is silently dropped. Writers add CF attributes and
provenance (input file SHA-256, parameter file content, package version, git commit, creation
time) and write atomically: a temporary file in the same directory, then ``os.replace``.
"""

from __future__ import annotations

import datetime as _dt
import hashlib
import os
import subprocess
import tempfile
from pathlib import Path

import numpy as np
import xarray as xr

from . import __version__
from .orbit import tle_checksum_ok

__all__ = ["MAG_UNITS", "RATE_UNITS", "POS_UNITS", "VEL_UNITS", "TelemetryError", "validate_telemetry", "read_telemetry",
           "load_run", "read_csv_telemetry", "sha256", "git_commit", "write_atomic", "compression", "write_product"]

MAG_UNITS = {"nT": 1.0, "nanotesla": 1.0, "uT": 1e3, "µT": 1e3, "μT": 1e3, "microtesla": 1e3, "mT": 1e6,
             "T": 1e9, "tesla": 1e9, "G": 1e5, "gauss": 1e5, "mG": 1e2}
RATE_UNITS = {"rad s-1": 1.0, "rad/s": 1.0, "rad s^-1": 1.0, "deg s-1": np.pi / 180, "deg/s": np.pi / 180,
              "degree s-1": np.pi / 180, "degrees/s": np.pi / 180, "mrad s-1": 1e-3}
POS_UNITS = {"m": 1.0, "km": 1e3}
VEL_UNITS = {"m s-1": 1.0, "m/s": 1.0, "km s-1": 1e3, "km/s": 1e3}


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
    sensors = [str(s) for s in ds["sensor"].values]
    if params is not None:
        from .params import load_params

        known = set(load_params(params).magnetometers)
        unknown = [s for s in sensors if s not in known]
        if unknown:
            raise TelemetryError(f"sensor ids {unknown} in 'sensor' are not in the parameter file's magnetometers {sorted(known)}")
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
        raise TelemetryError("no orbit: give global attributes tle_line1/tle_line2 or variables time_orbit/position/velocity")
    return out


def read_telemetry(path, params=None) -> xr.Dataset:
    """Open, validate and load a telemetry file (see :func:`validate_telemetry`)."""
    path = Path(path)
    if not path.exists():
        raise TelemetryError(f"telemetry file {path} does not exist")
    try:
        with xr.open_dataset(path) as ds:
            ds = ds.load()
    except (OSError, ValueError) as exc:
        raise TelemetryError(f"cannot read {path} as netCDF: {exc}") from exc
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
    rest of the data."""
    from .params import load_params
    from .paths import resolve

    cfg = load_params(resolve(params) if isinstance(params, (str, Path)) else params)
    tel = read_telemetry(resolve(telemetry), cfg)
    if duration_s is not None and not float(duration_s) > 0:
        raise ValueError(f"duration_s must be positive (or None for all the data), got {duration_s}")
    t0 = np.datetime64(start, "ns") if start else tel.time_mag.values[0]
    t1 = t0 + np.timedelta64(int(duration_s * 1e9), "ns") if duration_s else tel.time_mag.values[-1]
    tel = tel.sel(time_mag=slice(t0, t1))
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


def write_atomic(ds: xr.Dataset, path, encoding=None) -> Path:
    """Write netCDF4 to a temporary file beside ``path``, then rename over it."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".tmp-{path.stem}-", suffix=".nc", dir=path.parent)
    os.close(fd)
    try:
        ds.to_netcdf(tmp, engine="netcdf4", encoding=encoding or {})
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return path


def compression(ds: xr.Dataset, float32: tuple = ()) -> dict:
    enc = {}
    for name, var in ds.data_vars.items():
        if var.dtype.kind == "f":
            enc[name] = {"zlib": True, "complevel": 4, "shuffle": True}
            if name in float32:
                enc[name]["dtype"] = "float32"
    for name in ds.coords:
        if np.issubdtype(ds[name].dtype, np.datetime64):
            enc[name] = {"units": "microseconds since 1970-01-01 00:00:00", "calendar": "proleptic_gregorian", "dtype": "int64"}
    return enc


def write_product(ds: xr.Dataset, out_dir, method: str, *, params=None, params_path=None, input_path=None) -> Path:
    """Write ``<out_dir>/<method>.nc`` with provenance attributes, atomically.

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
    return write_atomic(ds, Path(out_dir) / f"{method}.nc", compression(ds))
