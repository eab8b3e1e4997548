"""Acceptance of the batch LSQ on a simulated Foton M-3 (slow: make test-all).

The dissertation's Fig. 1 set-up: 11 intervals of 6200 s with 800 s overlaps (16.7 h) from the
start of the flight, the sensors the magnetometer check recommends (M1, M3, M4), the truth of a
higher-fidelity simulator (NRLMSIS instead of GOST, 30×30 field, misaligned sensors)."""

import numpy as np
import pytest

from recon import load_params, simulate, validation
from recon.estimation import lsq_dynamic
from recon.paths import resolve

pytestmark = pytest.mark.slow
SENSORS = ["M1", "M3", "M4"]


@pytest.fixture(scope="module")
def fig1():
    params = resolve("params/foton_m3.yaml")
    tel, truth, _ = simulate.simulate(params, duration_s=60300.0)
    cfg = load_params(params)
    return tel, truth, cfg


def test_fig1_accuracy_against_truth(fig1):
    tel, truth, cfg = fig1
    chain = lsq_dynamic.reconstruct(tel, cfg, sensors=SENSORS, duration_s=60200.0)
    prod = chain.to_dataset()
    assert len(chain.fits) == 11 and all(f.ok for f in chain.fits)
    ang, dw = validation.errors(prod, truth)
    joints = np.rad2deg(prod.overlap_rms_angle.values[1:])
    noise = np.array([cfg.magnetometers[s].noise_nT for s in SENSORS])
    rms = np.sqrt(np.mean(prod.residual_rms.values ** 2, axis=(0, 2)))
    print(f"\nFig. 1 span: attitude error RMS {np.rad2deg(validation.rms(ang)):.3f}°, "
          f"ω error RMS {validation.rms(dw):.2e} rad/s; "
          f"joints RMS max {joints.max():.3f}°; residual RMS {rms.round(0)} nT vs noise {noise}")
    assert np.rad2deg(validation.rms(ang)) <= 0.1
    assert validation.rms(dw) <= 2e-5
    assert joints.max() <= 0.2
    assert np.all(np.abs(rms / noise - 1.0) <= 0.10)


def test_global_stage_converges_on_every_interval_without_help(fig1):
    tel, truth, cfg = fig1
    chain = lsq_dynamic.reconstruct(tel, cfg, sensors=SENSORS, duration_s=60200.0, global_every_interval=True)
    prod = chain.to_dataset()
    a, _ = validation.per_interval(prod, truth)
    ok = np.array([f.ok for f in chain.fits]) & (np.rad2deg(a) < 0.5)
    print(f"\nglobal stage alone: {ok.sum()} of {len(ok)} intervals converge to the truth")
    assert ok.mean() >= 0.95
