"""``locus model versions|compare|restore``: a site's model versions on a running server."""

from __future__ import annotations

import argparse
import json
import sys

from app.client import DEFAULT_URL, ApiError, Client


def _headline(figures: dict) -> str:
    """The figures a reader compares first, in one line."""
    parts = []
    for name, entry in figures.items():
        if not isinstance(entry, dict):
            continue
        if "rp_accuracy_out_of_fold" in entry:
            parts.append(f"{name} RP accuracy {entry['rp_accuracy_out_of_fold']:.3f}")
        selection = entry.get("selection") or {}
        error = selection.get("mde_m")
        if error is not None:
            parts.append(f"{name} cross-validated {error:.2f} m, floors {selection.get('floor_hit_rate', 0):.3f}")
        if "distance_fingerprints" in entry:
            parts.append(f"{name} {entry['distance_fingerprints']} distance fingerprints")
    return "; ".join(parts) or "-"


def _ask(args: argparse.Namespace, command: str, method: str, path: str, **kwargs):
    """The server's JSON answer, or None after one line on stderr naming ``command``."""
    with Client(args.url, args.key) as client:
        try:
            return client.request(method, path, **kwargs).json()
        except ApiError as exc:
            print(f"locus model {command}: {exc}", file=sys.stderr)
            return None


def cmd_versions(args: argparse.Namespace) -> int:
    rows = _ask(args, "versions", "GET", f"/api/v1/sites/{args.site_id}/models/versions")
    if rows is None:
        return 2
    if args.json:
        print(json.dumps(rows))
        return 0
    if not rows:
        print(f"site {args.site_id} has no model versions yet (nothing surveyed, or the first fit is running)")
    for row in rows:
        lines = row["survey_lines"]
        mark = "*" if row["live"] else " "
        kept = "" if row["restorable"] else " (models not kept)"
        print(f"{mark} v{row['number']}  site version {row['site_version']}  fitted {row['fitted_at']}  "
              f"{lines.get('wifi', 0)} wifi, {lines.get('uwb', 0)} uwb lines{kept}\n      {_headline(row['figures'])}")
    return 0


def cmd_compare(args: argparse.Namespace) -> int:
    diff = _ask(args, "compare", "GET", f"/api/v1/sites/{args.site_id}/models/compare",
                params={"a": args.a, "b": args.b})
    if diff is None:
        return 2
    if args.json:
        print(json.dumps(diff))
        return 0
    width = max([len(f["figure"]) for f in diff["figures"]] + [6])
    print(f"{'figure':<{width}}  {'v' + str(args.a):>12}  {'v' + str(args.b):>12}  {'change':>10}")
    for f in diff["figures"]:
        cells = ["-" if f[k] is None else f"{f[k]:g}" for k in ("a", "b", "change")]
        print(f"{f['figure']:<{width}}  {cells[0]:>12}  {cells[1]:>12}  {cells[2]:>10}")
    return 0


def cmd_restore(args: argparse.Namespace) -> int:
    row = _ask(args, "restore", "POST", f"/api/v1/sites/{args.site_id}/models/versions/{args.number}/restore")
    if row is None:
        return 2
    print(json.dumps(row) if args.json else
          f"site {args.site_id}: model version {row['number']} is live again (fitted {row['fitted_at']})")
    return 0


def add_version_commands(model: argparse._SubParsersAction) -> None:
    def common(p: argparse.ArgumentParser) -> None:
        p.add_argument("site_id")
        p.add_argument("--url", default=DEFAULT_URL, help="the server (default: %(default)s)")
        p.add_argument("--key", default=None, help="an API key (default: LOCUS_API_KEY); restore needs admin")
        p.add_argument("--json", action="store_true")

    versions = model.add_parser("versions", help="a site's model versions, newest first (* = live)")
    common(versions)
    versions.set_defaults(func=cmd_versions)
    compare = model.add_parser("compare", help="two model versions' figures side by side")
    common(compare)
    compare.add_argument("a", type=int)
    compare.add_argument("b", type=int)
    compare.set_defaults(func=cmd_compare)
    restore = model.add_parser("restore", help="make an earlier model version live again")
    common(restore)
    restore.add_argument("number", type=int)
    restore.set_defaults(func=cmd_restore)
