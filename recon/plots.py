"""Publication figure helpers: one style, column-width sizes, PNG + PDF output."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg") if matplotlib.get_backend().lower() == "agg" else None
import matplotlib.pyplot as plt  # noqa: E402

from .paths import resolve  # noqa: E402

__all__ = ["COLUMN_IN", "PAGE_IN", "STYLE", "use_style", "save", "break_wraps", "residual_panel"]

COLUMN_IN = 3.5
PAGE_IN = 7.2

STYLE = {
    "font.size": 8, "axes.labelsize": 8, "axes.titlesize": 8, "legend.fontsize": 7,
    "xtick.labelsize": 7, "ytick.labelsize": 7, "lines.linewidth": 0.8, "axes.grid": True,
    "grid.linewidth": 0.3, "grid.alpha": 0.5, "savefig.dpi": 300, "figure.dpi": 110,
}


def use_style():
    plt.rcParams.update(STYLE)


def save(fig, out_dir, name) -> list[Path]:
    """Write ``<out_dir>/figures/<name>.png`` and ``.pdf``, each atomically (:func:`recon.io.atomic_path`:
    a failed or interrupted save leaves the previous file); returns the paths. A relative ``out_dir``
    resolves against the repository root (:func:`recon.paths.resolve`), as for products."""
    from .io import atomic_path

    d = resolve(out_dir) / "figures"
    paths = [d / f"{name}.png", d / f"{name}.pdf"]
    for p in paths:
        with atomic_path(p) as tmp:
            fig.savefig(tmp, bbox_inches="tight", format=p.suffix[1:])
    return paths


def break_wraps(angle_deg, jump_deg=180.0):
    """Copy of an angle series with NaN inserted where it wraps, so lines do not cross the panel."""
    import numpy as np

    a = np.array(angle_deg, dtype=float)
    a[1:][np.abs(np.diff(a)) > jump_deg] = np.nan
    return a


def residual_panel(ax, product, t_ref, t_end=None, *, unit="m", lw=0.4, ylim_nT=1500.0):
    """The residual panel of the source's figures: measured − model − bias of the product's first
    used magnetometer, axes x, y, z, from ``t_ref`` (to ``t_end``) in minutes (``unit="m"``) or
    hours (``"h"``) from ``t_ref`` [nT]."""
    import numpy as np

    res = product["residual"].sel(sensor=product["sensor_used"].values)
    if t_end is not None:
        res = res.sel(time_mag=slice(t_ref, t_end))
    x = (res["time_mag"].values - t_ref) / np.timedelta64(1, unit)
    for i, c in enumerate("xyz"):
        ax.plot(x, res.values[:, 0, i], lw=lw, label=f"{res['sensor'].values[0]} {c}")
    ax.set(ylabel="residual [nT]", xlabel=f"{'minutes' if unit == 'm' else 'hours'} from {str(t_ref)[:19]} UTC",
           ylim=(-ylim_nT, ylim_nT))
