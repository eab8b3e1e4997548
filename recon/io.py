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
from .orbit import tle_checksum_ok

__all__ = ["MAG_UNITS", "RATE_UNITS", "POS_UNITS", "VEL_UNITS", "TelemetryError", "validate_telemetry", "read_telemetry",
           "load_run", "read_csv_telemetry", "sha256", "git_commit", "write_atomic", "compression", "write_product",
           "atomic_path", "write_csv", "output_lock", "OutputLock"]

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
    from .paths import resolve

    return write_atomic(ds, resolve(out_dir) / f"{method}.nc", compression(ds))
