"""Train the shipped site-normalised NLOS model (an edge: reads files, writes JSON).

``python -m app.training.nlos_site --data .../uwb-kolakowski-2018/ranges.csv --out
app/estimation/data/nlos_site_diagnostics.json`` fits
:class:`app.estimation.nlos_calibration.SiteDiagnosticsClassifier` on every simulated
environment x radio of :mod:`app.simulation.nlos_sites` (two draws of 300 tag points each)
and, with ``--data``, the real Kolakowski 2018 ranges, each site on its own scale
(:class:`~app.estimation.nlos_calibration.SiteNormalisation` fitted on its unlabelled
ranges). Its leave-one-environment-out figures are ``bench/nlos_generalise.py``'s
``diagnostics_site`` (there retrained without the environment it is scored on).
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

from app.estimation.nlos_calibration import SITE_PARAMETERS_FORMAT, SiteDiagnosticsClassifier, SiteNormalisation
from app.simulation.nlos_sites import ENVIRONMENTS, RADIOS, simulate_site

SEEDS = (100, 200)
N_POINTS = 300


def training_sites(ranges_csv: Path | None) -> list[tuple[str, np.ndarray, np.ndarray]]:
    """(name, features on the site's own scale, labels) per training site."""
    out = []
    for env in ENVIRONMENTS:
        for radio in RADIOS:
            draws = [simulate_site(env, radio, n_points=N_POINTS, seed=s) for s in SEEDS]
            scale = SiteNormalisation.fit(draws[0].rx_power_dbm, draws[0].fp_power_dbm, draws[0].distance_m)
            for d in draws:
                out.append((f"{env}/{radio}", scale.features(d.rx_power_dbm, d.fp_power_dbm, d.distance_m), d.nlos))
    if ranges_csv is not None:
        from app.datasets.kolakowski import load_ranges

        r = load_ranges(ranges_csv)
        scale = SiteNormalisation.fit(r["rx_power_dbm"], r["fp_power_dbm"], r["distance_m"])
        out.append(("uwb-kolakowski-2018", scale.features(r["rx_power_dbm"], r["fp_power_dbm"], r["distance_m"]),
                    r["nlos"]))
    return out


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=None, help="Kolakowski ranges.csv (optional)")
    ap.add_argument("--out", type=Path, default=None, help="write the parameters JSON here")
    args = ap.parse_args(argv)
    sites = training_sites(args.data)
    x = np.concatenate([s[1] for s in sites])
    y = np.concatenate([s[2] for s in sites])
    clf = SiteDiagnosticsClassifier().fit(x, y)
    names = sorted({s[0] for s in sites})
    clf.provenance = {"sites": names, "ranges": int(y.size), "nlos_fraction": round(float(y.mean()), 4)}
    doc = {
        "format": SITE_PARAMETERS_FORMAT,
        "description": "LOS/NLOS logistic model on diagnostics normalised per site (the gap against the site's "
                       "own fitted threshold in LOS sigmas, rx against the site's own LOS path loss)",
        "trained_at": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "command": "python -m app.training.nlos_site " + " ".join(sys.argv[1:] if argv is None else argv),
        "classifier": clf.to_dict(),
    }
    text = json.dumps(doc, indent=2) + "\n"
    if args.out is not None:
        args.out.write_text(text, encoding="utf-8")
    print(text, end="")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
