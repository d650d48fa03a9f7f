"""``locus status SITE``: the site's status (``GET /api/v1/sites/{site_id}/status``) as a table."""

from __future__ import annotations

import argparse
import json
import sys

from app.client import DEFAULT_URL, ApiError, Client


def describe(status: dict) -> str:
    ingestion, fixes = status["ingestion"], status["fixes"]
    models = status.get("models") or {}
    lines = [f"site {status['site_id']} over the last {status['window_s']:g} s: "
             f"{ingestion['uwb_reports_per_s']} UWB reports/s, {ingestion['wifi_scans_per_s']} WiFi scans/s, "
             f"{fixes['per_s']} fixes/s ({', '.join(f'{m} {n}' for m, n in sorted(fixes['by_method'].items())) or 'none'})",
             f"websocket clients here: {status['websocket_clients']}; models: {models.get('status', '-')}"
             + (f" (version {models['model_version']})" if models.get("model_version") else ""),
             f"{'anchor':<12} {'floor':<8} {'health':<7} {'ranges':>7} {'median m':>9}  last range"]
    for a in status["anchors"]:
        median = "-" if a["median_distance_m"] is None else f"{a['median_distance_m']:.2f}"
        lines.append(f"{a['id']:<12} {a['floor']:<8} {a['health']:<7} {a['ranges_in_window']:>7} {median:>9}  "
                     f"{a['last_range_at'] or '-'}")
    return "\n".join(lines)


def cmd_status(args: argparse.Namespace) -> int:
    try:
        with Client(args.url, args.key) as client:
            status = client.get(f"/api/v1/sites/{args.site_id}/status", params={"window_s": args.window})
    except ApiError as exc:
        print(f"locus status: {exc}", file=sys.stderr)
        return 2
    print(json.dumps(status) if args.json else describe(status))
    return 0


def add_commands(sub) -> None:
    p = sub.add_parser("status", help="a site's anchors, rates, clients and models on a running server")
    p.add_argument("site_id")
    p.add_argument("--window", type=float, default=60.0, metavar="S", help="the rates' window (default: 60 s)")
    p.add_argument("--url", default=DEFAULT_URL, help="the server (default: %(default)s)")
    p.add_argument("--key", default=None, help="a read key (default: LOCUS_API_KEY)")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_status)
