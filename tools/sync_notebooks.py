"""Regenerate notebooks/NAME.ipynb from notebooks/src/NAME.py (jupytext percent format).

The .py files are the one source of truth; the .ipynb files are what papermill runs. The output is
deterministic: no outputs, no execution counts, cell ids cell-0, cell-1, ..., only the `tags` of the
cell metadata kept, so regenerating an unchanged source gives a byte-identical notebook.

    python tools/sync_notebooks.py             # every notebook (what `make notebooks` runs)
    python tools/sync_notebooks.py 01_data     # only these (names or paths of sources)
    python tools/sync_notebooks.py --check     # write nothing; exit 1 if a notebook is out of date
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import jupytext
import nbformat

ROOT = Path(__file__).resolve().parents[1]
NOTEBOOKS = ROOT / "notebooks"
SOURCES = NOTEBOOKS / "src"
FORMAT = "py:percent"
KERNELSPEC = {"name": "recon", "display_name": "Python (recon)", "language": "python"}
LANGUAGE_INFO = {"name": "python"}
KEPT_CELL_METADATA = ("tags",)
_NEW_CELL = {"code": nbformat.v4.new_code_cell, "markdown": nbformat.v4.new_markdown_cell, "raw": nbformat.v4.new_raw_cell}


def build(source: Path) -> nbformat.NotebookNode:
    """The clean notebook of a jupytext percent source (kernelspec from its header if it has one)."""
    text = jupytext.read(str(source), fmt=FORMAT)
    nb = nbformat.v4.new_notebook()
    nb.metadata["kernelspec"] = dict(text.metadata.get("kernelspec") or KERNELSPEC)
    nb.metadata["language_info"] = dict(LANGUAGE_INFO)
    for i, cell in enumerate(text.cells):
        metadata = {k: cell.metadata[k] for k in KEPT_CELL_METADATA if k in cell.metadata}
        new = _NEW_CELL[cell.cell_type](cell.source, metadata=metadata)
        new["id"] = f"cell-{i}"
        nb.cells.append(new)
    nbformat.validate(nb)
    return nb


def render(source: Path) -> str:
    """The exact text of the notebook of `source` (as nbformat.write would write it)."""
    s = nbformat.writes(build(source), version=4)
    return s if s.endswith("\n") else s + "\n"


def notebook_of(source: Path) -> Path:
    return source.resolve().parents[1] / f"{source.stem}.ipynb"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("names", nargs="*", help="notebook names or source paths (default: every notebooks/src/*.py)")
    ap.add_argument("--check", action="store_true", help="write nothing; exit 1 if a notebook differs from its source")
    args = ap.parse_args(argv)
    if args.names:
        sources = [Path(n) if n.endswith(".py") else SOURCES / f"{n}.py" for n in args.names]
    else:
        sources = sorted(SOURCES.glob("*.py"))
    status = 0
    for src in sources:
        if not src.is_file():
            print(f"no source {src}", file=sys.stderr)
            status = 1
            continue
        dst, text = notebook_of(src), render(src)
        rel = dst.relative_to(ROOT) if dst.is_relative_to(ROOT) else dst
        if dst.is_file() and dst.read_text(encoding="utf-8") == text:
            print(f"up to date  {rel}")
        elif args.check:
            print(f"OUT OF DATE {rel} (run `make notebooks`)", file=sys.stderr)
            status = 1
        else:
            dst.write_text(text, encoding="utf-8", newline="\n")
            print(f"written     {rel}")
    if not args.names:
        for nb in sorted(NOTEBOOKS.glob("*.ipynb")):
            if not (SOURCES / f"{nb.stem}.py").is_file():
                print(f"{nb.relative_to(ROOT)} has no source notebooks/src/{nb.stem}.py", file=sys.stderr)
                status = 1
    return status


if __name__ == "__main__":
    sys.exit(main())
