"""Build clean notebooks from cell lists (cells separated by '# %%'; '# %% [markdown]' for text)."""
import sys, nbformat
from pathlib import Path
src, dst = Path(sys.argv[1]), Path(sys.argv[2])
nb = nbformat.v4.new_notebook()
nb.metadata["kernelspec"] = {"name": "recon", "display_name": "Python (recon)", "language": "python"}
nb.metadata["language_info"] = {"name": "python"}
for block in src.read_text().split("# %%")[1:]:
    head, _, body = block.partition("\n")
    body = body.strip("\n")
    if "[markdown]" in head:
        nb.cells.append(nbformat.v4.new_markdown_cell("\n".join(l[2:] if l.startswith("# ") else l.lstrip("#") for l in body.splitlines())))
    else:
        c = nbformat.v4.new_code_cell(body)
        if "parameters" in head:
            c.metadata["tags"] = ["parameters"]
        nb.cells.append(c)
for i, c in enumerate(nb.cells):
    c["id"] = f"cell-{i}"
nbformat.write(nb, dst)
