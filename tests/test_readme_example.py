"""The README's "A reconstruction in ten lines" runs as printed and gives a product Dataset."""

import re
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
README = REPO / "README.md"
TELEMETRY = REPO / "data" / "foton_m3" / "telemetry.nc"
HEADING = "## A reconstruction in ten lines"


def readme_example() -> str:
    """The first ```python block after the heading (and before the next ``## `` heading)."""
    text = README.read_text(encoding="utf-8")
    assert HEADING in text, f"README.md has no heading {HEADING!r}"
    section = text.split(HEADING, 1)[1].split("\n## ", 1)[0]
    m = re.search(r"^```python\n(.*?)^```", section, flags=re.S | re.M)
    assert m, f"no ```python block under {HEADING!r} in README.md"
    return m.group(1)


def test_readme_example_is_short():
    lines = readme_example().strip().splitlines()
    assert len(lines) <= 10, f"the example has {len(lines)} lines"


@pytest.mark.skipif(not TELEMETRY.exists(), reason=f"{TELEMETRY.relative_to(REPO)} is missing (make data)")
def test_readme_example_runs(monkeypatch, capsys):
    import xarray as xr

    monkeypatch.chdir(REPO)  # the README says: run it from the repository root
    namespace = {"__name__": "readme_example"}
    exec(compile(readme_example(), str(README), "exec"), namespace)
    ds = namespace.get("ds")
    assert isinstance(ds, xr.Dataset), "the example does not leave a Dataset in `ds`"
    assert "quaternion" in ds and ds["quaternion"].dims == ("time", "component")
    assert "omega" in ds and {"gamma", "delta", "beta"} <= set(ds.data_vars)
    assert str(ds["status"].values[0]) == "ok", ds["status_message"].values
    assert capsys.readouterr().out.strip(), "the example prints nothing"
