"""UTC epochs and time arguments.

Times in code are float64 seconds from an epoch carried beside them (a ``numpy.datetime64``
in UTC). UT1 − UTC (< 0.9 s) is neglected: Earth-rotation angles use UTC (CONVENTIONS).
"""

from __future__ import annotations

import numpy as np

__all__ = ["as_datetime64", "seconds_since", "at_seconds", "julian_date", "day_of_year", "decimal_year"]

_J2000 = np.datetime64("2000-01-01T12:00:00", "ns")


def as_datetime64(t) -> np.datetime64:
    """UTC ``datetime64[ns]`` from a datetime64, an ISO 8601 string (``Z`` or a ``±hh:mm`` offset
    converted to UTC) or a ``datetime`` (an aware one converted to UTC, a naive one taken as UTC)."""
    import datetime as _dt

    if isinstance(t, str):
        s = t.strip()
        try:
            d = _dt.datetime.fromisoformat(s[:-1] + "+00:00" if s.endswith("Z") else s)
        except ValueError:
            d = None
        if d is not None and d.tzinfo is not None:
            t = d.astimezone(_dt.UTC).replace(tzinfo=None)
        elif d is None:
            raise ValueError(f"not a valid ISO 8601 UTC time: {t!r}")
    elif isinstance(t, _dt.datetime) and t.tzinfo is not None:
        t = t.astimezone(_dt.UTC).replace(tzinfo=None)
    out = np.datetime64(t, "ns")
    if np.isnat(out):
        raise ValueError(f"not a valid UTC time: {t!r}")
    return out


def seconds_since(times, epoch) -> np.ndarray:
    """Float seconds of ``times`` (datetime64) after ``epoch``."""
    epoch = as_datetime64(epoch)
    return (np.asarray(times, dtype="datetime64[ns]") - epoch) / np.timedelta64(1, "s")


def at_seconds(t_s, epoch) -> np.ndarray:
    """datetime64[ns] times ``epoch + t_s`` (rounded to the nanosecond)."""
    return as_datetime64(epoch) + np.round(np.asarray(t_s, dtype=float) * 1e9).astype("timedelta64[ns]")


def julian_date(times) -> np.ndarray:
    """Julian date (UTC) of datetime64 times."""
    return 2451545.0 + (np.asarray(times, dtype="datetime64[ns]") - _J2000) / np.timedelta64(1, "D")


def day_of_year(times) -> np.ndarray:
    """Day number within the year (1 on 1 January 00:00 … < 367), fractional."""
    t = np.asarray(times, dtype="datetime64[ns]")
    start = t.astype("datetime64[Y]").astype("datetime64[ns]")
    return 1.0 + (t - start) / np.timedelta64(1, "D")


def decimal_year(times) -> np.ndarray:
    """Fractional year of datetime64 times."""
    t = np.asarray(times, dtype="datetime64[ns]")
    y = t.astype("datetime64[Y]")
    start = y.astype("datetime64[ns]")
    length = ((y + 1).astype("datetime64[ns]") - start) / np.timedelta64(1, "D")
    return y.astype(int) + 1970 + (t - start) / np.timedelta64(1, "D") / length
