"""Write <out>/index.html: every figure (thumbnail, linked to its PDF) and product of a `make reports`
run with one line on what it shows, the run's parameters and each notebook's wall time.

The figure descriptions come from the README's table "Where each figure comes from" (one source of
truth); the products' from their own `method` attribute and variables.

    python tools/make_index.py OUT --telemetry T --params P
"""

from __future__ import annotations

import argparse
import html
import re
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from recon import io  # noqa: E402

PRODUCTS = {
    "magnetometer_pair": "two-magnetometer consistency (4) for every pair and interval, screening verdict (Chapter 3)",
    "lsq_dynamic": "batch least squares with the full motion model on overlapping intervals (Chapter 1, Φ (2))",
    "kf_f1": "Kalman filter, variant f1, nodes at the integrator's steps (Chapter 1 §1c)",
    "kf_f2": "Kalman filter, variant f2, Δt = 200 s (Chapter 1 §1c)",
    "kf_f2_500": "Kalman filter, variant f2, Δt = 500 s (Chapter 1 §1c)",
    "rts": "nonlinear RTS smoother after the f2 (200 s) pass (Chapter 1 §1c)",
    "lsq_kinematic": "batch kinematic method from the rate sensor and the magnetometers (Chapter 2)",
    "kf_kinematic": "kinematic Kalman filter (Chapter 2)",
    "microacceleration": "quasi-static microaccelerations at the experiment points",
}


def figure_descriptions():
    """{figure name: (notebook, what it shows)} from the README table."""
    out = {}
    text = (ROOT / "README.md").read_text()
    sec = text.split("## Where each figure comes from", 1)[-1].split("\n## ", 1)[0]
    for line in sec.splitlines():
        cells = [c.strip() for c in re.split(r"(?<!\\)\|", line)[1:-1]]
        if len(cells) == 3 and cells[0].startswith("`"):
            for name in re.findall(r"`([^`]+)`", cells[0]):
                out[name] = (cells[1].strip("`"), cells[2].replace("\\|", "|"))
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("out")
    ap.add_argument("--telemetry", default="")
    ap.add_argument("--params", default="")
    a = ap.parse_args(argv)
    out = Path(a.out)
    desc = figure_descriptions()
    timings = []
    if (out / "timings.txt").exists():
        timings = [ln.split() for ln in (out / "timings.txt").read_text().splitlines() if ln.strip()]
    total = sum(float(t[1]) for t in timings)
    rows = ["<!doctype html><html><head><meta charset='utf-8'><title>recon reports</title>",
            "<style>body{font-family:sans-serif;max-width:1100px;margin:auto}figure{display:inline-block;width:330px;"
            "vertical-align:top;margin:6px}img{width:320px;border:1px solid #ccc}td,th{padding:2px 8px;text-align:left}</style>",
            "</head><body><h1>recon — reports</h1>",
            f"<p>telemetry: <code>{html.escape(a.telemetry)}</code><br>parameters: <code>{html.escape(a.params)}</code><br>"
            f"wall time: {total:.0f} s</p>"]
    if timings:
        rows.append("<table><tr><th>notebook</th><th>wall time [s]</th></tr>" + "".join(
            f"<tr><td><a href='{html.escape(n)}.ipynb'>{html.escape(n)}</a></td><td>{float(s):.0f}</td></tr>" for n, s in timings)
            + "</table>")
    rows.append("<h2>Products</h2><table><tr><th>file</th><th>what</th><th>size</th></tr>")
    for p in sorted(out.glob("*.nc")):
        rows.append(f"<tr><td><a href='{p.name}'>{p.name}</a></td><td>{html.escape(PRODUCTS.get(p.stem, ''))}</td>"
                    f"<td>{p.stat().st_size / 1e6:.1f} MB</td></tr>")
    for p in sorted(out.glob("*.csv")):
        rows.append(f"<tr><td><a href='{p.name}'>{p.name}</a></td><td>table</td><td>{p.stat().st_size / 1e3:.0f} kB</td></tr>")
    rows.append("</table><h2>Figures</h2>")
    for p in sorted((out / "figures").glob("*.png")):
        nb, what = desc.get(p.stem, ("", ""))
        rows.append(f"<figure><a href='figures/{p.stem}.pdf'><img src='figures/{p.name}' alt='{p.stem}'></a>"
                    f"<figcaption><b>{p.stem}</b> ({html.escape(nb)}): {html.escape(what)}</figcaption></figure>")
    rows.append("</body></html>")
    target = out / "index.html"
    with io.atomic_path(target) as tmp:
        Path(tmp).write_text("\n".join(rows))
    print(f"→ {target}")


if __name__ == "__main__":
    main()
