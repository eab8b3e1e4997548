"""Two-magnetometer consistency (Chapter 3): peer check, recovery on simulated pairs, screening."""

import numpy as np
import pytest
import yaml
from scipy.spatial.transform import Rotation

from recon import magnetometers as mm
from recon import simulate
from recon.paths import resolve

PARAMS = "params/foton_m3.yaml"


def test_bias_free_rotation_equals_scipy_align_vectors():
    rng = np.random.default_rng(2)
    big_h = rng.normal(size=(200, 3)) * 3e4
    b_true = Rotation.from_rotvec([0.3, -0.2, 0.5]).as_matrix()
    h = big_h @ b_true.T + rng.normal(size=(200, 3)) * 100
    b, delta = mm.align(h, big_h, with_bias=False)
    ref, _ = Rotation.align_vectors(h, big_h)
    assert np.all(delta == 0)
    assert mm.rotation_angle_deg(b, ref.as_matrix()) * np.pi / 180 <= 1e-9
    assert np.isclose(np.linalg.det(b), 1.0)


def test_reflection_is_never_returned():
    rng = np.random.default_rng(4)
    big_h = rng.normal(size=(100, 3))
    h = big_h * np.array([1, 1, -1])  # a mirror: the best proper rotation, not the mirror
    b, _ = mm.align(h, big_h)
    assert np.isclose(np.linalg.det(b), 1.0)


@pytest.fixture(scope="module")
def flight():
    tel, truth, _ = simulate.simulate(PARAMS, duration_s=6 * 3600.0)
    return tel, truth, yaml.safe_load(resolve(PARAMS).read_text())


def test_dimac_pair_recovered(flight):
    tel, truth, _ = flight
    k3, k4 = list(tel.sensor.values).index("M3"), list(tel.sensor.values).index("M4")
    m3, m4 = truth.mount_true.values[k3], truth.mount_true.values[k4]
    b_true = m3.T @ m4
    delta_true = truth.mag_bias_true.values[k3] - b_true @ truth.mag_bias_true.values[k4]
    t = (tel.time_mag.values - tel.time_mag.values[0]) / np.timedelta64(1, "s")
    sel = t <= 4 * 3600.0
    f = mm.fit_pair(tel.mag.values[sel, k3], tel.mag.values[sel, k4])
    ang = mm.rotation_angle_deg(f.rotation, b_true)
    err = np.abs(f.bias_difference_nT - delta_true).max()
    print(f"DIMAC pair over 4 h: B error {ang:.4f}°, Δ error {err:.1f} nT, RMS {f.residual_rms_nT:.0f} nT, "
          f"rejected {f.n_rejected}, σ(B) {np.rad2deg(f.rotation_sigma_rad):.4f}°")
    assert f.status == "ok" and ang <= 0.05 and err <= 20.0 and f.residual_rms_nT <= 600.0


def test_screening_flags_exactly_the_disturbed_sensor(flight):
    tel, truth, cfg = flight
    ds = mm.analyse_all_pairs(tel, cfg, window_s=2 * 3600.0)
    flagged = {s for s, f in zip(ds.sensor.values, ds.sensor_flag.values, strict=True) if f}
    disturbed = {s for s, f in zip(truth.sensor.values, truth.disturbed.values, strict=True) if f}
    print("screening:", dict(zip(ds.sensor.values, ds.screening_reason.values, strict=True)))
    assert flagged == disturbed and ds.attrs["recommended_sensors"].split() == [s for s in ds.sensor.values if s not in disturbed]
    assert set(ds.pair.values) == {"M1-M2", "M1-M3", "M1-M4", "M2-M3", "M2-M4", "M3-M4"}


def test_degenerate_and_bad_input():
    t = np.linspace(0, 3600, 400)
    fixed = np.tile([2e4, -1e4, 3e4], (400, 1)) + np.random.default_rng(0).normal(size=(400, 3)) * 50
    f = mm.fit_pair(fixed + 100, fixed)
    assert f.status == "unobservable" and np.isnan(f.rotation).all()
    few = mm.fit_pair(np.full((400, 3), np.nan), fixed)
    assert few.status == "too_few_samples"
    with pytest.raises(ValueError, match="shape"):
        mm.fit_pair(fixed[:, :2], fixed[:, :2])
    # grids without overlap: resampling leaves nothing to pair
    r = mm.resample(t, fixed, t + 1e5)
    assert np.isnan(r).all() and mm.fit_pair(fixed, r).status == "too_few_samples"




@pytest.mark.parametrize("name", ["foton_m2", "foton_12"])
def test_screening_on_the_other_flights(name):
    """Six sensors with two disturbed (M-2) and five with one (Foton-12): exactly those flagged."""
    params = resolve(f"params/{name}.yaml")
    tel, truth, _ = simulate.simulate(params, duration_s=6 * 3600.0)
    ds = mm.analyse_all_pairs(tel, yaml.safe_load(params.read_text()), window_s=2 * 3600.0)
    flagged = {s for s, f in zip(ds.sensor.values, ds.sensor_flag.values, strict=True) if f}
    disturbed = {s for s, f in zip(truth.sensor.values, truth.disturbed.values, strict=True) if f}
    print(name, "screening:", dict(zip(ds.sensor.values, ds.screening_reason.values, strict=True)))
    assert flagged == disturbed and len(disturbed) == (2 if name == "foton_m2" else 1)
    n = tel.sizes["sensor"]
    assert ds.sizes["pair"] == n * (n - 1) // 2
