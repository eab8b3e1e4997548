"""GOST R 25645.166-2004 against the standard's own check tables (Tables 4–10)."""

import json
from pathlib import Path

import numpy as np
import pytest

from recon import atmosphere as gost

CHECK = json.loads((Path(__file__).parent / "data" / "gost_check_tables.json").read_text())["tables"]
# Known defect of the available transcription of Table 7: at 780 km, F0 = 125 it reads 4.466
# between neighbours 2.442 (760 km) and 2.487 (800 km): a one-digit typo (2 → 4). Not compared.
TYPOS = {("table7_K2", 33, 2)}


def _cases(table):
    for row, values in CHECK[table].items():
        for col, v in enumerate(values):
            if (table, int(row), col) not in TYPOS:
                yield int(row), col, v


@pytest.mark.parametrize("table,which", [("table5_K0", "K0"), ("table6_K1", "K1"), ("table7_K2", "K2"),
                                         ("table8_K3", "K3"), ("table9_K4", "K4")])
def test_height_factors_match_check_tables(table, which):
    """Every entry within one unit of its last printed digit, ≥ 95 % within half a unit.

    The check tables were computed by the standard's authors from coefficients with more
    digits than Tables 2-3 print, so a few entries differ by one unit in the last digit
    (seen: 0.0007 at most in K0'); a wrong coefficient shows as a drift of many units
    (e.g. the one-digit typo in d4 gives 0.015 at 1500 km) and fails here.
    """
    diffs = np.array([abs(gost.factor_polynomial(which, 120.0 + 20.0 * row, col) - printed)
                      for row, col, printed in _cases(table)])
    assert diffs.max() <= 0.001, f"{which}': worst difference {diffs.max():.4g}"
    assert np.mean(diffs <= 0.0005 + 1e-9) >= 0.95, f"{which}': {np.mean(diffs <= 0.0005):.2%} within half a unit"


def test_night_density_matches_table4():
    for row, col, printed in _cases("table4_night_density"):
        value = gost.night_density(120.0 + 20.0 * row, col)
        ulp = 10.0 ** (np.floor(np.log10(printed)) - 2)  # 3 significant digits
        assert abs(value - printed) <= 0.5 * ulp * (1 + 1e-6), (row, col, value, printed)


def test_kp_factor_matches_table10():
    for row, col, printed in _cases("table10_K4pp_daily_kp"):
        assert abs(gost.kp_factor(row / 3.0, col) - printed) <= 0.0005 + 1e-9, (row, col)


def test_typo_entry_is_a_typo():
    """The excluded entry: our value lies between its printed neighbours, as 2.466 would."""
    v = gost.factor_polynomial("K2", 780.0, 2)
    assert 2.442 < v < 2.487
    assert abs(v - 2.466) <= 0.0005 + 1e-9


def test_density_at_foton_height_low_activity():
    """At 270 km and F0 = 75 the total density lies within 1.2e-11 … 3.7e-11 kg/m³."""
    times = np.datetime64("2007-09-20T00:00") + np.arange(0, 86400, 600).astype("timedelta64[s]")
    lon = np.linspace(0, 2 * np.pi, 8, endpoint=False)
    rho = []
    for lam in lon:
        for lat in np.deg2rad([-60, -30, 0, 30, 60]):
            r = (6378137.0 * (1 - np.sin(lat) ** 2 / 298.257) + 270e3) * np.array(
                [np.cos(lat) * np.cos(lam), np.cos(lat) * np.sin(lam), np.sin(lat)])
            from recon.frames import geodetic_from_greenwich
            h = geodetic_from_greenwich(r)[2]
            r = r * (1 + (270e3 - h) / np.linalg.norm(r))
            rho.append(gost.density(np.broadcast_to(r, (len(times), 3)), times,
                                    gost.SolarGeomagnetic(f107=68.0, f81=70.0, kp=1.0)))
    rho = np.concatenate(rho)
    assert rho.min() >= 1.2e-11 and rho.max() <= 3.7e-11, (rho.min(), rho.max())


def test_bad_heights_raise():
    with pytest.raises(ValueError, match="120–1500 km"):
        gost.night_density(100.0, 0)
    with pytest.raises(ValueError, match="120–1500 km"):
        gost.factor_polynomial("K1", np.nan, 0)


def test_f0_column_nearest():
    assert list(gost.f0_column(np.array([60, 80, 90, 112.4, 113, 230, 300]))) == [0, 0, 1, 1, 2, 6, 6]
    with pytest.raises(ValueError):
        gost.f0_column(-5.0)


def test_space_weather_outside_the_file_is_a_clear_error():
    import numpy as np
    import pytest

    from recon import spaceweather

    with pytest.raises(ValueError, match="no space-weather data"):
        spaceweather.gost_indices(np.array(["1930-01-01T00:00"], dtype="datetime64[ns]"))
    with pytest.raises(ValueError, match="no space-weather data"):
        spaceweather.gost_indices(np.array(["2199-01-01T00:00"], dtype="datetime64[ns]"))
    # fixed indices need no file at all
    ind = spaceweather.gost_indices(np.array(["2199-01-01T00:00"], dtype="datetime64[ns]"), {"f107": 70, "f81": 70, "kp": 2})
    assert float(ind.f107[0]) == 70.0
