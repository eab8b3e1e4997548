"""Time arguments: ISO strings with a zone offset are converted to UTC, never silently dropped."""

import datetime as dt

import numpy as np
import pytest

from recon.epochs import as_datetime64


@pytest.mark.parametrize("given, utc", [
    ("2007-09-14T11:00+03:00", "2007-09-14T08:00"), ("2007-09-14T11:00-02:30", "2007-09-14T13:30"),
    ("2007-09-14T11:00Z", "2007-09-14T11:00"), ("2007-09-14T11:00", "2007-09-14T11:00"),
    (dt.datetime(2007, 9, 14, 11, tzinfo=dt.timezone(dt.timedelta(hours=5))), "2007-09-14T06:00"),
    (np.datetime64("2007-09-14T11:00"), "2007-09-14T11:00")])
def test_time_arguments_are_utc(given, utc):
    assert as_datetime64(given) == np.datetime64(utc, "ns")


def test_a_bad_time_is_a_clear_error():
    with pytest.raises(ValueError, match="not a valid ISO 8601"):
        as_datetime64("14/09/2007 11:00")
