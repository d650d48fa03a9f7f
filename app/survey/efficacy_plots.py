"""The plots of a site's efficacy (:func:`app.survey.efficacy.site_efficacy`) as PNG bytes:
the hold-out error CDF, accuracy per reference point on the plan, zone identification
against fingerprint density (seed 000 Fig. 7) and the density map per zone."""

from __future__ import annotations

import io

import numpy as np

from app.survey.efficacy import FAUL_DENSITY_PER_M2

PLOTS = ("holdout_cdf", "rp_accuracy", "zone_identification", "zone_density")


def _figure():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 4.4), dpi=110)
    return plt, fig, ax


def _png(plt, fig) -> bytes:
    fig.tight_layout()
    out = io.BytesIO()
    fig.savefig(out, format="png")
    plt.close(fig)
    return out.getvalue()


def _empty(ax, text: str) -> None:
    ax.text(0.5, 0.5, text, ha="center", va="center", transform=ax.transAxes, color="dimgrey")
    ax.set_xticks([])
    ax.set_yticks([])


def plot(efficacy: dict, name: str) -> bytes:
    """One of :data:`PLOTS` as PNG bytes."""
    if name not in PLOTS:
        raise ValueError(f"Expected a plot among {PLOTS}, got {name!r}")
    plt, fig, ax = _figure()
    site = efficacy["site_id"]
    if name == "holdout_cdf":
        holdout = efficacy["wifi_holdout"]
        if not holdout or not holdout["errors_m"]:
            _empty(ax, "no WiFi hold-out: fewer than 10 surveyed positions")
        else:
            errors = np.asarray(holdout["errors_m"])
            ax.step(errors, np.arange(1, errors.size + 1) / errors.size, where="post", lw=1.8, color="#1f77b4")
            for q, style in ((50, ":"), (90, "--")):
                value = float(np.percentile(errors, q))
                ax.axvline(value, ls=style, color="grey", lw=1)
                ax.text(value, 0.04 + q / 500, f" p{q} {value:.2f} m", fontsize=8, color="dimgrey")
            ax.set_xlabel("horizontal error (m)")
            ax.set_ylabel("fraction of held-out scans")
            ax.set_ylim(0, 1.01)
            ax.set_xlim(left=0)
            ax.grid(alpha=0.3)
            ax.set_title(f"{site}: WiFi hold-out ({holdout['positions_held_out']} of {holdout['positions']} "
                         f"positions), mean {holdout['mean_error_m']} m", fontsize=9)
    elif name == "rp_accuracy":
        points = [p for p in efficacy["rp_accuracy"]["points"]]
        if not points:
            _empty(ax, "no reference points surveyed")
        else:
            xy = np.array([[p["x_m"], p["y_m"]] for p in points])
            acc = np.array([np.nan if p["accuracy"] is None else p["accuracy"] for p in points])
            _zones(ax, efficacy)
            never = ~np.isfinite(acc)
            art = ax.scatter(xy[~never, 0], xy[~never, 1], c=acc[~never], cmap="RdYlGn", vmin=0, vmax=1, s=30,
                             edgecolors="k", linewidths=0.3)  # an empty selection still carries the colour map
            if never.any():
                ax.scatter(xy[never, 0], xy[never, 1], marker="x", color="k", s=20, label="no eq. 1 figure (one scan, or never predicted)")
                ax.legend(fontsize=8, loc="upper right")
            fig.colorbar(art, ax=ax, label="RP accuracy (seed 001 eq. 1)")
            ax.set_aspect("equal", adjustable="datalim")
            ax.set_xlabel("x (m)")
            ax.set_ylabel("y (m)")
            mean = efficacy["rp_accuracy"]["mean"]
            ax.set_title(f"{site}: accuracy per reference point (kNN, out-of-fold), mean "
                         f"{'-' if mean is None else mean}", fontsize=9)
    elif name == "zone_identification":
        curve = efficacy["zone_identification"]
        if not curve:
            _empty(ax, "no zone fingerprints surveyed")
        else:
            ax.plot([c["density_per_m2"] for c in curve], [c["accuracy"] for c in curve], "o-", color="#1f77b4")
            ax.axvline(FAUL_DENSITY_PER_M2, ls="--", color="grey", lw=1)
            ax.text(FAUL_DENSITY_PER_M2, 0.05, f" {FAUL_DENSITY_PER_M2:g}/m2 (seed 000)", fontsize=8, color="dimgrey")
            ax.set_xscale("log")
            ax.set_ylim(0, 1.02)
            ax.set_xlabel("zone fingerprints per m2 in the database")
            ax.set_ylabel("zone identification accuracy")
            ax.grid(alpha=0.3, which="both")
            ax.set_title(f"{site}: FAUL zone identification against density (held-out fifth)", fontsize=9)
    else:
        if not efficacy["zone_density"]:
            _empty(ax, "the deployment has no zones")
        else:
            _zones(ax, efficacy, coloured=True, fig=fig)
            ax.set_aspect("equal", adjustable="datalim")
            ax.set_xlabel("x (m)")
            ax.set_ylabel("y (m)")
            ax.set_title(f"{site}: zone fingerprints per m2 (red edge: below {FAUL_DENSITY_PER_M2:g})", fontsize=9)
    return _png(plt, fig)


def _zones(ax, efficacy: dict, *, coloured: bool = False, fig=None) -> None:
    import matplotlib
    from matplotlib import cm, colors
    from matplotlib.patches import Polygon

    zones = efficacy["zone_density"]
    top = max([z["density_per_m2"] or 0 for z in zones] + [FAUL_DENSITY_PER_M2 * 2])
    norm = colors.Normalize(vmin=0, vmax=top)
    cmap = matplotlib.colormaps["viridis"]
    for z in zones:
        polygon = np.asarray(z["polygon_m"])
        face = cmap(norm(z["density_per_m2"] or 0)) if coloured else (0.9, 0.9, 0.9, 0.5)
        edge = "#d62728" if coloured and z["warning"] else "dimgrey"
        ax.add_patch(Polygon(polygon, closed=True, facecolor=face, edgecolor=edge, lw=2 if coloured else 0.8))
        cx, cy = polygon.mean(axis=0)
        label = f"{z['zone']}\n{z['density_per_m2'] or 0:.1f}/m2" if coloured else z["zone"]
        ax.text(cx, cy, label, ha="center", va="center", fontsize=7)
        ax.update_datalim(polygon)
    ax.autoscale_view()
    if coloured and fig is not None:
        fig.colorbar(cm.ScalarMappable(norm=norm, cmap=cmap), ax=ax, label="fingerprints per m2")
