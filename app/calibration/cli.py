"""``locus anchors calibrate`` (offline, CONTRACT §10) and ``locus anchors simulate-ranges``.

``calibrate`` reads a deployment file and a JSON Lines file of anchor ranges (one
``{"from", "to", "distance_m", ...}`` per line), validates both as the server would and
prints the proposal the server's ``POST .../anchors/calibrate`` would answer (its ``basis``
matches a server holding the same deployment, so the proposal can be applied there).
``simulate-ranges`` writes such a file for a deployment (the demo flat by default) from the
simulator, optionally with the deployment's anchors moved off their true places, to try it.
Bad input is one line on stderr and exit status 2, never a traceback.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

PIN_HELP = ("pinned anchors: ID (trust its whole position), ID:FIX with FIX one of x, y, z, xy, yz, xyz... "
            "(trust those coordinates: an axis), or ID:side (only which side it is on); e.g. P4,P6:yz,P2:side")


def _fail(command: str, message: str) -> int:
    print(f"locus anchors {command}: {message}", file=sys.stderr)
    return 2


def _pins(text: str) -> list:
    pins = []
    for part in (p.strip() for p in text.split(",")):
        if not part:
            continue
        anchor, _, fix = part.partition(":")
        pins.append({"id": anchor, "fix": fix} if fix else anchor)
    return pins


def _load_deployment(path: Path):
    from app.deployment.schemas import DeploymentDocument
    from app.deployment.validation import validate_deployment

    doc = DeploymentDocument.model_validate_json(path.read_bytes())
    validate_deployment(doc)
    return doc


def _table(proposal) -> str:
    rows = [f"site {proposal.site_id}, floor {proposal.floor}: {len(proposal.anchors)} anchors placed, "
            f"{len(proposal.anchors_unplaced)} not, {len(proposal.links_rejected)} links rejected, "
            f"RMSE {proposal.rmse_m} m over {proposal.links_used} links",
            f"{'anchor':<10} {'x_m':>9} {'y_m':>9} {'z_m':>7} {'sigma_xy_m':>10} {'moved_m':>8}  status"]
    for a in proposal.anchors:
        rows.append(f"{a.id:<10} {a.x_m:>9.3f} {a.y_m:>9.3f} {a.z_m:>7.3f} {a.sigma_xy_m:>10.4f} {a.moved_m:>8.3f}  "
                    f"{a.status}")
    for a in proposal.anchors_unplaced:
        rows.append(f"{a.id:<10} {'-':>9} {'-':>9} {'-':>7} {'-':>10} {'-':>8}  {a.status}: {a.reason}")
    for link in proposal.links_rejected:
        rows.append(f"rejected {link.from_}-{link.to}: {link.reason}, residual {link.residual_m} m")
    return "\n".join(rows)


def _read_lines(path: Path) -> tuple[list, list[int]]:
    """The file's JSON lines and their line numbers; ValueError names a line that is not JSON."""
    lines, numbers = [], []
    with path.open() as fh:
        for number, line in enumerate(fh, start=1):
            if line.strip():
                try:
                    lines.append(json.loads(line))
                except json.JSONDecodeError as exc:
                    raise ValueError(f"{path}:{number}: not JSON ({exc.msg})") from None
                numbers.append(number)
    return lines, numbers


def _line_error(exc, path: Path, numbers: list[int]) -> str:
    """The first problem of a refused ranges file, named by its line."""
    first = exc.errors[0] if exc.errors else {"field": exc.field or "", "message": exc.message}
    field = first["field"]
    if field.startswith("ranges[") and "]" in field:
        i = int(field[len("ranges["):field.index("]")])
        rest = field[field.index("]") + 2:]
        field = f"{path}:{numbers[i]}" + (f": {rest}" if rest else "")
    elif field in ("ranges", "body"):
        field = str(path)
    more = f" (and {len(exc.errors) - 1} more)" if len(exc.errors) > 1 else ""
    return f"{field}: {first['message']}{more}"


def cmd_calibrate(args: argparse.Namespace) -> int:
    from pydantic import ValidationError

    from app.calibration.repository import RangeSamples
    from app.calibration.schemas import ApplyIn, CalibrateIn
    from app.calibration.service import applied_document, parse_ranges, propose
    from app.config import Settings
    from app.errors import LocusError, join_errors, validation_errors

    deployment, ranges = Path(args.deployment), Path(args.ranges)
    settings = Settings()
    try:
        doc = _load_deployment(deployment)
    except OSError as exc:
        return _fail("calibrate", f"{deployment}: {exc.strerror}")
    except ValidationError as exc:
        return _fail("calibrate", f"{deployment}: {join_errors(validation_errors(exc.errors()))}")
    except LocusError as exc:
        return _fail("calibrate", f"{deployment}: {exc.to_dict()['detail']}")
    try:
        lines, numbers = _read_lines(ranges)
    except OSError as exc:
        return _fail("calibrate", f"{ranges}: {exc.strerror}")
    except ValueError as exc:
        return _fail("calibrate", str(exc))
    if not lines:
        return _fail("calibrate", f"{ranges}: no ranges in the file")
    try:
        rows = parse_ranges({"ranges": lines}, anchor_ids={a.id for a in doc.anchors}, site_id=doc.site.id,
                            max_distance_m=settings.max_distance_m, max_samples=len(lines), now_s=0.0)
    except LocusError as exc:
        return _fail("calibrate", _line_error(exc, ranges, numbers))
    try:
        request = CalibrateIn.model_validate({
            "pinned": _pins(args.pin), "anchors": args.anchors.split(",") if args.anchors else None,
            "height_sigma_m": None if args.free_heights else args.height_sigma_m})
    except ValidationError as exc:
        return _fail("calibrate", join_errors(validation_errors(exc.errors())))
    samples = RangeSamples.from_rows((r["from_anchor"], r["to_anchor"], r["distance_m"], r["rx_power_dbm"],
                                      r["fp_power_dbm"]) for r in rows)
    try:
        proposal = propose(doc, samples, request, power_threshold_db=settings.nlos_power_threshold_db,
                           deployment_version=None)
        if args.write_deployment:
            new, _ = applied_document(doc, ApplyIn.model_validate(proposal.model_dump(by_alias=True)))
            Path(args.write_deployment).write_text(json.dumps(new.dump(), indent=2) + "\n")
    except LocusError as exc:
        return _fail("calibrate", exc.to_dict()["detail"])
    except OSError as exc:
        return _fail("calibrate", f"{args.write_deployment}: {exc.strerror}")
    print(proposal.model_dump_json(by_alias=True) if args.json else _table(proposal))
    return 0


def cmd_simulate_ranges(args: argparse.Namespace) -> int:
    import numpy as np

    from app.simulation.anchor_ranging import anchor_range_lines, misplace_anchors
    from app.simulation.scenarios import demo_deployment, write_jsonl

    try:
        truth = _load_deployment(Path(args.deployment)).dump() if args.deployment else demo_deployment()
    except OSError as exc:
        return _fail("simulate-ranges", f"{exc.filename}: {exc.strerror}")
    except ValueError as exc:
        return _fail("simulate-ranges", f"{args.deployment}: {str(exc).splitlines()[0]}")
    rng = np.random.default_rng(args.seed)
    try:
        lines = anchor_range_lines(truth, rng=rng, rounds=args.rounds, floor=args.floor, nlos_share=args.nlos_share)
    except ValueError as exc:
        return _fail("simulate-ranges", str(exc))
    write_jsonl(args.out, lines)
    out = {"ranges": str(args.out), "samples": len(lines),
           "pairs": len({tuple(sorted((line["from"], line["to"]))) for line in lines})}
    if args.write_deployment:
        keep = {p.partition(":")[0] for p in args.keep.split(",") if p}
        rough = misplace_anchors(truth, keep=keep, sigma_m=args.misplace_m, rng=rng)
        Path(args.write_deployment).write_text(json.dumps(rough, indent=2) + "\n")
        out["deployment"] = str(args.write_deployment)
    if args.url:
        import httpx

        site = truth["site"]["id"]
        key = args.key or os.environ.get("LOCUS_API_KEY")
        headers = {"Authorization": f"Bearer {key}"} if key else {}
        try:
            for start in range(0, len(lines), 5000):
                r = httpx.post(f"{args.url.rstrip('/')}/api/v1/sites/{site}/anchor-ranges",
                               json={"ranges": lines[start:start + 5000]}, timeout=60, headers=headers)
                if r.status_code != 202:
                    return _fail("simulate-ranges", f"{args.url}: {r.status_code} {r.text[:300]}")
        except httpx.HTTPError as exc:
            return _fail("simulate-ranges", f"{args.url}: {exc}")
        out["posted"] = len(lines)
    print(json.dumps(out))
    return 0


def add_commands(sub) -> None:
    """Register ``locus anchors ...`` on the ``locus`` parser's subcommands."""
    anchors = sub.add_parser("anchors", help="anchor self-calibration").add_subparsers(dest="action", required=True)

    cal = anchors.add_parser("calibrate", help="every anchor's position from anchor-to-anchor ranges (offline)")
    cal.add_argument("--deployment", required=True, help="the deployment file (CONTRACT §2)")
    cal.add_argument("--ranges", required=True, help='JSON Lines, one {"from", "to", "distance_m", ...} per line')
    cal.add_argument("--pin", required=True, help=PIN_HELP)
    cal.add_argument("--anchors", default=None, help="anchors to place, comma-separated (default: every anchor of "
                     "the pins' floor that has ranges)")
    cal.add_argument("--height-sigma-m", type=float, default=0.05,
                     help="how well the deployment's z_m (mount heights) are known (default 0.05 m)")
    cal.add_argument("--free-heights", action="store_true", help="heights unknown: solve z where the geometry allows")
    cal.add_argument("--write-deployment", default=None, metavar="FILE",
                     help="also write the deployment with the proposal applied (for `locus deploy import`)")
    cal.add_argument("--json", action="store_true", help="print the proposal as JSON (as the REST answer)")
    cal.set_defaults(func=cmd_calibrate)

    sim = anchors.add_parser("simulate-ranges", help="simulated anchor-to-anchor ranges to try calibration with")
    sim.add_argument("--deployment", default=None, help="the site (default: the demo flat, site 'demo')")
    sim.add_argument("--out", required=True, help="the JSON Lines file to write")
    sim.add_argument("--rounds", type=int, default=20, help="ranging rounds: samples per pair (default 20)")
    sim.add_argument("--nlos-share", type=float, default=0.0,
                     help="put obstacles on this share of the links, beyond the walls (default 0)")
    sim.add_argument("--floor", default=None, help="the floor whose anchors range (default: the first)")
    sim.add_argument("--seed", type=int, default=0)
    sim.add_argument("--write-deployment", default=None, metavar="FILE",
                     help="also write the deployment with its anchors moved off their true places (--misplace-m)")
    sim.add_argument("--misplace-m", type=float, default=0.5, help="1-sigma of that move in x and y (default 0.5 m)")
    sim.add_argument("--keep", default="", help="anchors left in place (the ones you will pin), comma-separated")
    sim.add_argument("--url", default=None, help="also POST the ranges to this server's /anchor-ranges")
    sim.add_argument("--key", default=None, help="an ingest key for --url (default: LOCUS_API_KEY)")
    sim.set_defaults(func=cmd_simulate_ranges)
