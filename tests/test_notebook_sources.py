"""notebooks/src/NAME.py (jupytext percent format) is the one source of notebooks/NAME.ipynb.

Fast: nothing is executed. Rebuild the notebooks with `make notebooks` (tools/sync_notebooks.py).
"""

import ast
import functools
import importlib.util
import json
import shutil
from pathlib import Path

import jupytext
import pytest

ROOT = Path(__file__).resolve().parents[1]
NOTEBOOKS = ROOT / "notebooks"
SOURCES = NOTEBOOKS / "src"
KERNELSPEC = {"name": "recon", "display_name": "Python (recon)", "language": "python"}
REQUIRED_PARAMETERS = {"telemetry", "params", "out_dir", "start", "duration_s"}
NAMES = sorted(p.stem for p in SOURCES.glob("*.py"))
HINT = "notebook and source differ: edit notebooks/src/*.py and run `make notebooks`"


@functools.cache
def _sync_tool():
    spec = importlib.util.spec_from_file_location("sync_notebooks", ROOT / "tools" / "sync_notebooks.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _source_cells(py: Path):
    nb = jupytext.read(str(py), fmt="py:percent")
    return [(c.cell_type, c.source, list(c.metadata.get("tags", []))) for c in nb.cells]


def _notebook_cells(ipynb: Path):
    nb = json.loads(ipynb.read_text(encoding="utf-8"))
    return [(c["cell_type"], "".join(c["source"]), list(c.get("metadata", {}).get("tags", []))) for c in nb["cells"]]


def _first_different_line(x: str, y: str) -> tuple[int, str, str]:
    lx, ly = x.splitlines(), y.splitlines()
    k = next((k for k, (u, v) in enumerate(zip(lx, ly, strict=False)) if u != v), min(len(lx), len(ly)))
    return k, lx[k] if k < len(lx) else "(end of cell)", ly[k] if k < len(ly) else "(end of cell)"


def _differences(py: Path, ipynb: Path) -> list[str]:
    """Where the cells of `ipynb` (type, source, tags) differ from what jupytext reads from `py`."""
    src, nb = _source_cells(py), _notebook_cells(ipynb)
    out = [f"{len(src)} cells in {py.name}, {len(nb)} in {ipynb.name}"] if len(src) != len(nb) else []
    for i, (a, b) in enumerate(zip(src, nb, strict=False)):
        for what, x, y in zip(("type", "source", "tags"), a, b, strict=True):
            if what == "source" and x != y:
                k, u, v = _first_different_line(x, y)
                out.append(f"cell {i} source line {k + 1}: {u!r} in {py.name} != {v!r} in {ipynb.name}")
            elif x != y:
                out.append(f"cell {i}: {what} {x!r} in {py.name} != {y!r} in {ipynb.name}")
    return out


def _parameter_names(source: str) -> set[str]:
    names = set()
    for node in ast.parse(source).body:
        targets = node.targets if isinstance(node, ast.Assign) else [node.target] if isinstance(node, ast.AnnAssign) else []
        names |= {t.id for t in targets if isinstance(t, ast.Name)}
    return names


def test_every_source_has_a_notebook_and_vice_versa():
    notebooks = {p.stem for p in NOTEBOOKS.glob("*.ipynb")}
    assert NAMES, "no notebooks/src/*.py"
    assert not set(NAMES) - notebooks, f"sources without a notebook (run `make notebooks`): {sorted(set(NAMES) - notebooks)}"
    assert not notebooks - set(NAMES), f"notebooks without a source in notebooks/src: {sorted(notebooks - set(NAMES))}"


@pytest.mark.parametrize("name", NAMES)
def test_notebook_cells_equal_source(name):
    ipynb = NOTEBOOKS / f"{name}.ipynb"
    if not ipynb.exists():
        pytest.fail(f"{ipynb.name} missing (run `make notebooks`)")
    assert _differences(SOURCES / f"{name}.py", ipynb) == [], HINT


@pytest.mark.parametrize("name", NAMES)
def test_notebook_is_byte_identical_to_rebuild(name):
    """Also catches stray metadata, cell ids and formatting that the cell comparison does not see."""
    ipynb = NOTEBOOKS / f"{name}.ipynb"
    assert ipynb.exists() and ipynb.read_text(encoding="utf-8") == _sync_tool().render(SOURCES / f"{name}.py"), HINT


@pytest.mark.parametrize("name", NAMES)
def test_notebook_is_clean(name):
    nb = json.loads((NOTEBOOKS / f"{name}.ipynb").read_text(encoding="utf-8"))
    assert nb["metadata"]["kernelspec"] == KERNELSPEC
    for i, c in enumerate(nb["cells"]):
        assert c.get("id") == f"cell-{i}"
        if c["cell_type"] == "code":
            assert c["outputs"] == [], f"cell {i} has outputs"
            assert c["execution_count"] is None, f"cell {i} has an execution count"


@pytest.mark.parametrize("name", NAMES)
def test_one_parameters_cell(name):
    nb = json.loads((NOTEBOOKS / f"{name}.ipynb").read_text(encoding="utf-8"))
    cells = [c for c in nb["cells"] if "parameters" in c.get("metadata", {}).get("tags", [])]
    assert len(cells) == 1, f"{len(cells)} cells tagged `parameters`"
    assert cells[0]["cell_type"] == "code"
    missing = REQUIRED_PARAMETERS - _parameter_names("".join(cells[0]["source"]))
    assert not missing, f"parameters cell lacks {sorted(missing)}"


def _edit(path: Path, old: str, new: str):
    text = path.read_text(encoding="utf-8")
    assert old in text
    path.write_text(text.replace(old, new, 1), encoding="utf-8")


def test_a_one_sided_edit_is_detected(tmp_path):
    """On a copy: editing only the .py, or only the .ipynb, makes the comparison fail; a rebuild fixes it."""
    tool, name = _sync_tool(), NAMES[0]
    (tmp_path / "src").mkdir()
    py, ipynb = tmp_path / "src" / f"{name}.py", tmp_path / f"{name}.ipynb"
    shutil.copy(SOURCES / f"{name}.py", py)
    shutil.copy(NOTEBOOKS / f"{name}.ipynb", ipynb)
    assert _differences(py, ipynb) == []
    assert tool.notebook_of(py) == ipynb.resolve()

    _edit(py, "\n# %%\n", "\n# %%\nx_added_in_py_only = 1\n")  # code edited in the source only
    assert any("source" in d for d in _differences(py, ipynb))
    ipynb.write_text(tool.render(py), encoding="utf-8")  # what `make notebooks` does
    assert _differences(py, ipynb) == [] and ipynb.read_text(encoding="utf-8") == tool.render(py)

    _edit(py, '# %% tags=["parameters"]\n', "# %%\n")  # tag lost in the source
    assert any("tags" in d for d in _differences(py, ipynb))
    ipynb.write_text(tool.render(py), encoding="utf-8")

    _edit(py, "\n# %%\n", "\n# %% [markdown]\n# a new text cell\n# %%\n")  # cell added in the source
    assert any("cells in" in d for d in _differences(py, ipynb))
    ipynb.write_text(tool.render(py), encoding="utf-8")
    assert _differences(py, ipynb) == []

    _edit(ipynb, "x_added_in_py_only = 1", "x_edited_in_ipynb_only = 2")  # notebook edited by hand
    assert any("source" in d for d in _differences(py, ipynb))
    assert ipynb.read_text(encoding="utf-8") != tool.render(py)
