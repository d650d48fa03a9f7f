"""``locus survey ...`` (sessions on a running server) and ``locus fingerprints ...`` (files).

Sessions live on the server that receives the surveying tag's reports, so ``locus survey``
talks to it over REST (``--url``, ``--key`` or ``LOCUS_API_KEY``; an admin key starts,
pauses and stops, a read key watches). ``locus fingerprints import|export`` work on the
database directly (``--database-url``, as ``locus deploy`` does) or, with ``--url``, through
the server's ``/fingerprints`` routes; the formats are :mod:`app.survey.formats`.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from app.client import DEFAULT_URL, ApiError, Client

WATCH_POLL_S = 0.5


def _fail(command: str, message: str) -> int:
    print(f"locus {command}: {message}", file=sys.stderr)
    return 2


def _client(args: argparse.Namespace) -> Client:
    return Client(args.url, args.key)


def describe(session: dict) -> str:
    """One line of a session's progress."""
    where = session["zone_id"] or session["rp_id"] or (
        f"({session['x_m']}, {session['y_m']}) on {session['floor']}" if session["x_m"] is not None else "-")
    target = f"/{session['target_count']}" if session["target_count"] else ""
    parts = [f"session {session['id']}: {session['kind']} survey of {where} by {session['tag_id']}",
             session["state"] + (f" ({session['stop_reason']})" if session["stop_reason"] else ""),
             f"{session['count']}{target} fingerprints"]
    if session["density_per_m2"] is not None:
        parts.append(f"{session['density_per_m2']} per m2")
    parts.append(f"{session['active_s']:.1f} s collecting" + (
        f" of {session['duration_s']:g}" if session["duration_s"] else ""))
    return ", ".join(parts)


def _show(args: argparse.Namespace, session: dict) -> None:
    print(json.dumps(session) if args.json else describe(session))


def _watch(client: Client, site: str, session: dict) -> dict:
    """Poll the session until it stops, drawing its progress (count toward the target, else
    time toward the duration; a session with neither shows its count)."""
    from app.evaluation.progress import ProgressBar

    bar = ProgressBar(f"survey {session['id']}")
    path = f"/api/v1/sites/{site}/surveys/{session['id']}"
    try:
        while True:
            if session["target_count"]:
                bar.update(session["count"], session["target_count"])
            elif session["duration_s"]:
                bar.update(int(session["active_s"]), int(session["duration_s"]))
            else:
                bar.update(session["count"], session["count"] + 1)
            if session["state"] == "stopped":
                return session
            time.sleep(WATCH_POLL_S)
            session = client.get(path)
    finally:
        bar.close()


def cmd_start(args: argparse.Namespace) -> int:
    body = {"kind": args.kind, "tag_id": args.tag}
    for name, value in (("zone_id", args.zone), ("rp_id", args.rp), ("floor", args.floor), ("x_m", args.x),
                        ("y_m", args.y), ("count", args.count), ("duration_s", args.duration)):
        if value is not None:
            body[name] = value
    if args.aux:
        body["auxiliary_anchors"] = [a.strip() for a in args.aux.split(",") if a.strip()]
    try:
        with _client(args) as client:
            session = client.post(f"/api/v1/sites/{args.site}/surveys", json=body)
            if args.watch:
                session = _watch(client, args.site, session)
    except ApiError as exc:
        return _fail("survey start", str(exc))
    _show(args, session)
    return 0


def cmd_list(args: argparse.Namespace) -> int:
    try:
        with _client(args) as client:
            found = client.get(f"/api/v1/sites/{args.site}/surveys")
    except ApiError as exc:
        return _fail("survey list", str(exc))
    if args.json:
        print(json.dumps(found))
    else:
        print("\n".join(describe(s) for s in found) or f"no survey sessions at site {args.site}")
    return 0


def describe_efficacy(figures: dict) -> str:
    """The efficacy figures (``GET .../efficacy``) as a few lines a reader checks."""
    lines = [f"site {figures['site_id']}: {figures['survey_lines']['wifi']} WiFi and "
             f"{figures['survey_lines']['uwb']} UWB survey lines"]
    holdout = figures["wifi_holdout"]
    if holdout:
        lines.append(f"WiFi hold-out ({holdout['positions_held_out']} of {holdout['positions']} positions kept out): "
                     f"mean {holdout['mean_error_m']} m, median {holdout['median_error_m']} m, "
                     f"p90 {holdout['p90_error_m']} m, floors {holdout['floor_hit_rate']}")
    if figures["rp_accuracy"]["points"]:
        lines.append(f"accuracy per reference point (seed 001 eq. 1, kNN): mean {figures['rp_accuracy']['mean']} "
                     f"over {len(figures['rp_accuracy']['points'])} points")
    if figures["zone_identification"]:
        lines.append("zone identification by density: " + ", ".join(
            f"{c['accuracy']:.3f} at {c['density_per_m2']:g}/m2" for c in figures["zone_identification"]))
    for zone in figures["zone_density"]:
        lines.append(f"  zone {zone['zone']}: {zone['fingerprints']} fingerprints, {zone['density_per_m2']} per m2")
    lines += [f"warning: {w}" for w in figures["warnings"]]
    return "\n".join(lines)


def cmd_efficacy(args: argparse.Namespace) -> int:
    from app.survey.efficacy_plots import PLOTS

    try:
        with Client(args.url, args.key, timeout_s=600.0) as client:
            print(f"measuring site {args.site}'s survey ...", file=sys.stderr)
            figures = client.get(f"/api/v1/sites/{args.site}/efficacy")
            written = []
            if args.plots:
                out = Path(args.plots)
                out.mkdir(parents=True, exist_ok=True)
                for name in PLOTS:
                    path = out / f"{args.site}-{name}.png"
                    path.write_bytes(client.request("GET", f"/api/v1/sites/{args.site}/efficacy/{name}.png").content)
                    written.append(str(path))
    except ApiError as exc:
        return _fail("survey efficacy", str(exc))
    print(json.dumps(figures) if args.json else describe_efficacy(figures))
    for path in written:
        print(f"wrote {path}", file=sys.stderr)
    return 0


def cmd_status(args: argparse.Namespace) -> int:
    try:
        with _client(args) as client:
            session = client.get(f"/api/v1/sites/{args.site}/surveys/{args.session}")
            if args.watch:
                session = _watch(client, args.site, session)
    except ApiError as exc:
        return _fail("survey status", str(exc))
    _show(args, session)
    return 0


def cmd_action(args: argparse.Namespace) -> int:
    try:
        with _client(args) as client:
            session = client.post(f"/api/v1/sites/{args.site}/surveys/{args.session}/{args.action}")
    except ApiError as exc:
        return _fail(f"survey {args.action}", str(exc))
    _show(args, session)
    return 0


# Files -----------------------------------------------------------------------------------------

def _origin(text: str | None) -> tuple[float, float] | None:
    if text is None:
        return None
    from app.cli import CommandError

    try:
        east, north = (float(v) for v in text.split(","))
    except ValueError:
        raise CommandError(f"--origin takes E,N in metres, got {text!r}") from None
    return east, north


def cmd_import(args: argparse.Namespace) -> int:
    """A survey file into a site, all lines or none, with a progress bar."""
    from app.evaluation.progress import ProgressBar
    from app.survey import formats

    path = Path(args.file)
    data = path.read_bytes()
    fmt = args.format or formats.detect_format(path.name, data[:65536])
    if args.url:
        return _import_over_rest(args, path, data, fmt)
    from app.cli import LONG_WORK_S, _database
    from app.deployment.service import export_document
    from app.survey import service

    db = _database(args)
    try:
        with db.unit_of_work(timeout_s=LONG_WORK_S) as session:
            survey = formats.read(data, fmt, export_document(session, args.site), origin=_origin(args.origin))
            bar = ProgressBar(f"import {path.name}")
            summary = service.import_file(session, args.site, survey,
                                          progress=lambda done: bar.update(done, len(survey.lines)))
            bar.close()
    finally:
        db.dispose()
    print(summary.model_dump_json())
    return 0


def _import_over_rest(args: argparse.Namespace, path: Path, data: bytes, fmt: str) -> int:
    from app.evaluation.progress import ProgressBar
    from app.survey import formats

    if fmt == "uji" and data[:4] == b"PK\x03\x04":
        data = formats.uji_csv_bytes(data)
    bar = ProgressBar(f"upload {path.name}")
    chunk = 1 << 20

    def body():
        for start in range(0, len(data), chunk):
            yield data[start:start + chunk]
            bar.update(min(start + chunk, len(data)), len(data))

    params = {"format": fmt} if fmt != "jsonl" else {}
    if args.origin:
        params["origin"] = args.origin
    try:
        with Client(args.url, args.key, timeout_s=600.0) as client:
            summary = client.post(f"/api/v1/sites/{args.site}/fingerprints", content=body(), params=params,
                                  headers={"Content-Type": formats.MEDIA_TYPES[fmt]})
    except ApiError as exc:
        bar.close()
        return _fail("fingerprints import", str(exc))
    bar.close()
    print(json.dumps(summary))
    return 0


def cmd_export(args: argparse.Namespace) -> int:
    """A site's fingerprints as a file (or stdout), with a progress bar on stderr."""
    from app.evaluation.progress import ProgressBar
    from app.survey import formats

    if args.url:
        params = {"format": args.format, **({"origin": args.origin} if args.origin else {})}
        try:
            with Client(args.url, args.key, timeout_s=600.0) as client:
                text = client.request("GET", f"/api/v1/sites/{args.site}/fingerprints/export", params=params).text
        except ApiError as exc:
            return _fail("fingerprints export", str(exc))
        chunks, total = [text], 1
    else:
        from app.cli import _database
        from app.deployment.service import export_document
        from app.survey import repository

        db = _database(args)
        try:
            with db.unit_of_work() as session:
                doc = export_document(session, args.site)
                wifi = repository.wifi_fingerprints(session, args.site)
                uwb = repository.uwb_fingerprints(session, args.site) if args.format != "uji" else []
        finally:
            db.dispose()
        total = len(wifi) + len(uwb) + (args.format != "jsonl")  # the CSVs have a header row
        chunks = formats.write(args.format, wifi, uwb, doc, origin=_origin(args.origin))
    out = open(args.output, "w", encoding="utf-8", newline="") if args.output else sys.stdout
    bar = ProgressBar(f"export {args.site}") if args.output else None
    try:
        for done, chunk in enumerate(chunks, start=1):
            out.write(chunk)
            if bar and (done % 1000 == 0 or done == total):
                bar.update(done, total)
    finally:
        if args.output:
            out.close()
        if bar:
            bar.close()
    return 0


def add_commands(sub) -> None:
    """Register ``locus survey ...`` and ``locus fingerprints ...``."""
    def server(p: argparse.ArgumentParser, scope: str) -> None:
        p.add_argument("--url", default=DEFAULT_URL, help="the server (default: %(default)s)")
        p.add_argument("--key", default=None, help=f"an {scope} key (default: LOCUS_API_KEY)")
        p.add_argument("--json", action="store_true", help="print the session(s) as JSON")

    survey = sub.add_parser("survey", help="survey sessions on a running server (issue 12)").add_subparsers(
        dest="action", required=True)
    start = survey.add_parser("start", help="put the site in collection mode for one tag")
    start.add_argument("site")
    start.add_argument("--kind", required=True, choices=("zone", "wifi", "uwb_labelled"),
                       help="zone: FAUL's automatic zone survey; wifi: scans at a point; uwb_labelled: distance "
                            "vectors at a point")
    start.add_argument("--tag", required=True, help="the surveying tag or phone")
    start.add_argument("--zone", default=None, help="the zone surveyed (zone), or the point's zone (uwb_labelled)")
    start.add_argument("--rp", default=None, help="a reference point of the deployment (wifi, uwb_labelled)")
    start.add_argument("--floor", default=None)
    start.add_argument("--x", type=float, default=None, help="x_m of the point")
    start.add_argument("--y", type=float, default=None, help="y_m of the point")
    start.add_argument("--aux", default=None, help="secondary placeholders where auxiliary anchors stand, "
                                                   "comma-separated (zone)")
    start.add_argument("--count", type=int, default=None, help="stop after this many fingerprints")
    start.add_argument("--duration", type=float, default=None, help="stop after this many seconds collecting")
    start.add_argument("--watch", action="store_true", help="show progress until the session stops")
    server(start, "admin")
    start.set_defaults(func=cmd_start)
    listing = survey.add_parser("list", help="a site's sessions, newest first")
    listing.add_argument("site")
    server(listing, "read")
    listing.set_defaults(func=cmd_list)
    status = survey.add_parser("status", help="one session's progress")
    status.add_argument("site")
    status.add_argument("session", type=int)
    status.add_argument("--watch", action="store_true", help="show progress until the session stops")
    server(status, "read")
    status.set_defaults(func=cmd_status)
    for action, text in (("pause", "stop collecting for now"), ("resume", "collect again"),
                         ("stop", "end the session; the site's models train on its fingerprints")):
        p = survey.add_parser(action, help=text)
        p.add_argument("site")
        p.add_argument("session", type=int)
        server(p, "admin")
        p.set_defaults(func=cmd_action)

    efficacy = survey.add_parser("efficacy", help="how good the site's survey is: hold-out accuracy, accuracy per "
                                                 "reference point, zone identification by density, density per zone")
    efficacy.add_argument("site")
    efficacy.add_argument("--plots", default=None, metavar="DIR", help="also write the four plots (PNG) here")
    server(efficacy, "read")
    efficacy.set_defaults(func=cmd_efficacy)

    fp = sub.add_parser("fingerprints", help="survey files in and out").add_subparsers(dest="action", required=True)
    imp = fp.add_parser("import", help="fingerprints from JSON Lines, CSV or UJIIndoorLoc's layout (or its zip)")
    imp.add_argument("file")
    imp.add_argument("--site", required=True)
    imp.add_argument("--format", choices=("jsonl", "csv", "uji"), default=None,
                     help="default: from the file's name and header")
    exp = fp.add_parser("export", help="a site's fingerprints as JSON Lines, CSV or UJIIndoorLoc's layout")
    exp.add_argument("--site", required=True)
    exp.add_argument("--format", choices=("jsonl", "csv", "uji"), default="jsonl")
    exp.add_argument("-o", "--output", default=None, help="the file to write (default: stdout)")
    for p in (imp, exp):
        p.add_argument("--origin", default=None, metavar="E,N",
                       help="uji: what its coordinates are measured from (default: the site name's origin, else 0,0)")
        p.add_argument("--database-url", default=None, help="the database (default: LOCUS_DATABASE_URL)")
        p.add_argument("--url", default=None, help="go through this server's REST API instead of the database")
        p.add_argument("--key", default=None, help="an admin key (import) or read key (export) for --url "
                                                   "(default: LOCUS_API_KEY)")
    imp.set_defaults(func=cmd_import)
    exp.set_defaults(func=cmd_export)
