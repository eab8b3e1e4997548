"""Every estimator screens its own sensors: a disturbed sensor is dropped and said so, a dead one
is "no data" without condemning its partners, and a magnetometer_pair.nc is used only when it was
made from the same telemetry over a covering span."""

import numpy as np
import pytest

from recon import io, magnetometers, simulate
from recon.estimation import prepare
from recon.estimation.screening import analyse_pairs

PARAMS = "params/foton_m3.yaml"


@pytest.fixture(scope="module")
def flight(tmp_path_factory):
    d = tmp_path_factory.mktemp("m3")
    simulate.write_flight(PARAMS, d, duration_s=6 * 3600.0)
    return d / "telemetry.nc"


def test_an_estimator_alone_drops_the_disturbed_sensor_and_says_so(flight):
    seg = prepare(flight, PARAMS, duration_s=3 * 3600.0)
    assert "M2" not in seg.sensors.sensors and {"M1", "M3", "M4"} <= set(seg.sensors.sensors)
    assert "dropped M2" in seg.sensor_selection and "screened here" in seg.sensor_selection


def test_a_dead_sensor_is_no_data_and_does_not_condemn_its_partners(flight):
    tel = io.read_telemetry(flight, PARAMS)
    tel["mag"].values[:, list(tel.sensor.values).index("M3")] = np.nan
    pa = analyse_pairs(tel, PARAMS)
    assert pa.no_data == ["M3"] and pa.reasons["M3"] == "no data"
    assert pa.recommended == ["M1", "M4"], pa.reasons  # M2 (disturbed) and M3 (dead) out, the healthy pair kept
    ds = magnetometers.analyse_all_pairs(tel, PARAMS)
    assert ds.attrs["no_data_sensors"] == "M3"
    assert set(ds.status.sel(pair="M1-M3").values) == {"no_data"}


def test_a_pair_product_is_used_only_for_its_own_telemetry(flight, tmp_path):
    tel = io.read_telemetry(flight, PARAMS)
    pp = magnetometers.analyse_all_pairs(tel, PARAMS)
    path = io.write_product(pp, tmp_path, "magnetometer_pair", params=PARAMS, input_path=flight)
    seg = prepare(flight, PARAMS, duration_s=3600.0, pair_product=path)
    assert seg.sensor_selection.startswith("recommended by") and "M2" not in seg.sensors.sensors
    # the same product against other telemetry (another seed): ignored, and the sensors screened again
    other = tmp_path / "other"
    simulate.write_flight(PARAMS, other, duration_s=3 * 3600.0, seed=7)
    seg = prepare(other / "telemetry.nc", PARAMS, duration_s=3600.0, pair_product=path)
    assert "ignored: made from other telemetry" in seg.sensor_selection and "screened here" in seg.sensor_selection
    # a product of a shorter span does not vouch for a longer one
    short = magnetometers.analyse_all_pairs(tel.sel(time_mag=slice(tel.time_mag.values[0], tel.time_mag.values[400])), PARAMS)
    p2 = io.write_product(short, tmp_path / "s", "magnetometer_pair", params=PARAMS, input_path=flight)
    seg = prepare(flight, PARAMS, duration_s=3 * 3600.0, pair_product=p2)
    assert "another span" in seg.sensor_selection
