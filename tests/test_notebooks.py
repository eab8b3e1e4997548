"""Smoke tests: each chapter notebook runs under papermill on a short interval."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _run(nb, tmp_path, **params):
    out = tmp_path / nb
    args = [sys.executable, "-m", "papermill", "-k", "recon", "--cwd", str(tmp_path), str(ROOT / "notebooks" / nb), str(out),
            "-p", "out_dir", str(tmp_path)]
    for k, v in params.items():
        args += ["-p", k, str(v)]
    env = dict(os.environ, MPLBACKEND="Agg")
    res = subprocess.run(args, capture_output=True, text=True, env=env, timeout=900)
    assert res.returncode == 0, res.stderr[-3000:]
    return json.loads(out.read_text())


def test_notebooks_are_clean_in_git():
    for nb in (ROOT / "notebooks").glob("*.ipynb"):
        cells = json.loads(nb.read_text())["cells"]
        assert not any(c.get("outputs") for c in cells if c["cell_type"] == "code"), nb.name
        assert any("parameters" in c.get("metadata", {}).get("tags", []) for c in cells), nb.name


def test_00_models(tmp_path):
    _run("00_models.ipynb", tmp_path, duration_s=3000.0)
    assert (tmp_path / "figures" / "00_free_rotation.png").exists()
    assert (tmp_path / "figures" / "00_igrf_along_orbit.pdf").exists()


@pytest.fixture(scope="module")
def short_telemetry(tmp_path_factory):
    from recon import simulate

    d = tmp_path_factory.mktemp("flight")
    simulate.write_flight(ROOT / "params" / "foton_m3.yaml", d, duration_s=4 * 3600.0)
    return d / "telemetry.nc"


def test_01_data(tmp_path, short_telemetry):
    _run("01_data.ipynb", tmp_path, telemetry=short_telemetry)
    assert (tmp_path / "figures" / "01_truth_motion.png").exists()


def test_ch3_magnetometers(tmp_path, short_telemetry):
    _run("ch3_magnetometers.ipynb", tmp_path, telemetry=short_telemetry)
    import xarray as xr

    with xr.open_dataset(tmp_path / "magnetometer_pair.nc") as ds:
        assert ds.attrs["method"] == "magnetometer_pair" and ds.sizes["pair"] == 6
    assert (tmp_path / "figures" / "ch3_fig6_pair.pdf").exists()


def test_ch1_lsq(tmp_path, short_telemetry):
    _run("ch1_lsq.ipynb", tmp_path, telemetry=short_telemetry, sensors="M1 M3 M4", fig1_intervals=2)
    import xarray as xr

    with xr.open_dataset(tmp_path / "lsq_dynamic.nc") as ds:
        assert ds.attrs["method"] == "lsq_dynamic"
        assert {"quaternion", "omega", "gamma", "delta", "beta", "mag_bias", "residual", "attitude_sigma"} <= set(ds.data_vars)
        assert (ds.status.values == "ok").all()
        assert float(ds.overlap_rms_angle.max()) < 0.5 * 3.14159 / 180
    assert (tmp_path / "ch1_lsq_intervals.csv").exists()
    for name in ("ch1_fig1_lsq", "ch1_lsq_residuals", "ch1_lsq_evolution", "ch1_lsq_errors"):
        assert (tmp_path / "figures" / f"{name}.pdf").exists()
