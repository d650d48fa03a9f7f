"""Anchor self-calibration: store anchor-to-anchor ranges, propose every anchor's position,
apply a proposal to the deployment (CONTRACT §10).

Ranges are validated like UWB measurements (CONTRACT §3): finite, non-negative, under
LOCUS_MAX_DISTANCE_M, between two different anchors the site knows; one bad sample refuses
the whole request. A proposal is computed from the deployment document and the stored
samples by ``app.estimation.anchor_calibration`` (the same function ``locus anchors
calibrate`` runs offline) and carries a ``basis``, a digest of the site's anchors it was
computed from. Apply takes the proposal in the body and writes it through the deployment
service (validated as a whole document, bumping the site's version) only while the basis
still matches, so a proposal computed before someone moved an anchor cannot overwrite the
move. Services never commit; the caller's unit of work does.
"""

from __future__ import annotations

import hashlib
import json
import time
from collections import Counter

import numpy as np
from pydantic import ValidationError
from sqlalchemy.orm import Session

from app.calibration import repository
from app.calibration.repository import RangeSamples
from app.calibration.schemas import (
    AnchorRangesIn,
    AnchorRangesSummary,
    ApplyIn,
    ApplyResult,
    CalibrateIn,
    MovedAnchor,
    PairSummary,
    Proposal,
    ProposedAnchor,
    RejectedLink,
    UnplacedAnchor,
)
from app.deployment import repository as deployment_repository
from app.deployment.schemas import DeploymentDocument
from app.deployment.service import export_document, import_document
from app.errors import Conflict, LocusError, validation_errors
from app.estimation.anchor_calibration import AnchorStatus, CalibrationError, LinkStatus, calibrate_anchors
from app.storage.types import epoch_to_datetime

# Which request field to name for each kind of calibration problem.
_PROBLEM_FIELD = {"pins": "pinned", "links": "ranges", "heights": "height_sigma_m", "input": "ranges"}
_REASON = {LinkStatus.NLOS_POWER: "nlos_power", LinkStatus.NLOS_SPREAD: "nlos_spread",
           LinkStatus.RESIDUAL: "residual"}
_DIGITS = 6  # micrometres: finer than any ranging, so proposals round-trip unchanged


# --------------------------------------------------------------------------- ranges in


def parse_ranges(payload: object, *, anchor_ids: set[str], site_id: str, max_distance_m: float,
                 max_samples: int, now_s: float) -> list[dict]:
    """A ``{"ranges": [...]}`` body checked whole: rows to store, or one 4xx naming every
    field that is wrong (nothing is stored then)."""
    if not isinstance(payload, dict):
        raise LocusError('expected an object {"ranges": [...]}', field="body")
    ranges = payload.get("ranges")
    if isinstance(ranges, list) and len(ranges) > max_samples:
        raise LocusError(f"{len(ranges)} ranges in one request; at most {max_samples} (LOCUS_MAX_REPORTS_PER_REQUEST)",
                         status=413, field="ranges")
    try:
        body = AnchorRangesIn.model_validate(payload)
    except ValidationError as exc:
        raise LocusError.from_errors(validation_errors(exc.errors())) from None
    if not body.ranges:
        raise LocusError("empty: send at least one range", field="ranges")
    errors, rows = [], []
    for i, r in enumerate(body.ranges):
        where = f"ranges[{i}]"
        for name, anchor in (("from", r.from_), ("to", r.to)):
            if anchor not in anchor_ids:
                errors.append({"field": f"{where}.{name}", "message": f"unknown anchor {anchor!r} on site {site_id!r}"})
        if r.from_ == r.to:
            errors.append({"field": f"{where}.to", "message": f"an anchor cannot range itself ({r.to!r})"})
        if r.distance_m > max_distance_m:
            errors.append({"field": f"{where}.distance_m",
                           "message": f"{r.distance_m} m exceeds the {max_distance_m} m limit (LOCUS_MAX_DISTANCE_M)"})
        rows.append({"from_anchor": r.from_, "to_anchor": r.to, "distance_m": r.distance_m,
                     "rx_power_dbm": r.rx_power_dbm, "fp_power_dbm": r.fp_power_dbm,
                     "timestamp": epoch_to_datetime(r.timestamp if r.timestamp is not None else now_s)})
    if errors:
        raise LocusError.from_errors(errors)
    return rows


def add_ranges(session: Session, site_id: str, payload: object, *, max_distance_m: float, max_samples: int) -> int:
    doc = export_document(session, site_id)
    rows = parse_ranges(payload, anchor_ids={a.id for a in doc.anchors}, site_id=site_id,
                        max_distance_m=max_distance_m, max_samples=max_samples, now_s=time.time())
    for row in rows:
        row["site_id"] = site_id
    repository.insert_ranges(session, rows)
    return len(rows)


def ranges_summary(session: Session, site_id: str) -> AnchorRangesSummary:
    export_document(session, site_id)  # 404 for an unknown site
    s = repository.load_ranges(session, site_id)
    lo = np.where(s.from_anchor <= s.to_anchor, s.from_anchor, s.to_anchor)
    hi = np.where(s.from_anchor <= s.to_anchor, s.to_anchor, s.from_anchor)
    pairs = []
    for a, b in sorted(set(zip(lo.tolist(), hi.tolist()))):
        d = s.distance_m[(lo == a) & (hi == b)]
        pairs.append(PairSummary(from_=a, to=b, samples=int(d.size), median_m=round(float(np.median(d)), _DIGITS)))
    return AnchorRangesSummary(site_id=site_id, samples=int(s.distance_m.size), pairs=pairs)


def clear_ranges(session: Session, site_id: str) -> int:
    export_document(session, site_id)
    return repository.delete_ranges(session, site_id)


# --------------------------------------------------------------------------- proposal


def anchors_basis(doc: DeploymentDocument) -> str:
    """Digest of the site's anchors (ids, floors, positions, roles): what a proposal rests on."""
    rows = sorted([a.id, a.floor, a.x_m, a.y_m, a.z_m, a.role] for a in doc.anchors)
    return hashlib.sha256(json.dumps(rows, separators=(",", ":")).encode()).hexdigest()[:32]


def _pins(request: CalibrateIn, anchors: dict, errors: list[dict]) -> list[tuple[str, str]]:
    pins, seen = [], {}
    for i, pin in enumerate(request.pinned):
        if pin.id not in anchors:
            errors.append({"field": f"pinned[{i}]", "message": f"unknown anchor {pin.id!r}"})
        elif pin.id in seen:
            errors.append({"field": f"pinned[{i}]",
                           "message": f"anchor {pin.id!r} pinned twice (also pinned[{seen[pin.id]}])"})
        else:
            seen[pin.id] = i
            pins.append((pin.id, pin.fix))
    return pins


def propose(doc: DeploymentDocument, samples: RangeSamples, request: CalibrateIn, *, power_threshold_db: float,
            deployment_version: int | None) -> Proposal:
    """Every anchor's position on the pins' floor from ``samples``; a 422 naming the field
    for anything that cannot be calibrated (unknown or too few pins, an anchor with too few
    links, heights nothing fixes)."""
    anchors = {a.id: a for a in doc.anchors}
    errors: list[dict] = []
    pins = _pins(request, anchors, errors)
    if errors:
        raise LocusError.from_errors(errors)
    floors = sorted({anchors[a].floor for a, _ in pins})
    if len(floors) > 1:
        raise LocusError(f"pinned anchors on floors {', '.join(map(repr, floors))}: calibrate one floor at a time "
                         "(an anchor's z is measured from its own floor)", field="pinned")
    floor = floors[0]
    measured = set(samples.from_anchor.tolist()) | set(samples.to_anchor.tolist())
    if request.anchors is not None:
        for i, a in enumerate(request.anchors):
            if a not in anchors:
                errors.append({"field": f"anchors[{i}]", "message": f"unknown anchor {a!r}"})
            elif anchors[a].floor != floor:
                errors.append({"field": f"anchors[{i}]", "message": f"anchor {a!r} is on floor {anchors[a].floor!r}, "
                                                                    f"the pins on {floor!r}"})
            elif a not in measured:
                errors.append({"field": f"anchors[{i}]", "message": f"anchor {a!r} has no ranges to other anchors"})
        if errors:
            raise LocusError.from_errors(errors)
        wanted = set(request.anchors) | {a for a, _ in pins}
    else:
        wanted = {a.id for a in doc.anchors if a.floor == floor and a.id in measured} | {a for a, _ in pins}
    ids = [a.id for a in doc.anchors if a.id in wanted]
    index = {a: i for i, a in enumerate(ids)}
    keep = np.array([f in index and t in index for f, t in zip(samples.from_anchor, samples.to_anchor)], dtype=bool)
    if not keep.any():
        raise LocusError(f"no anchor ranges between the anchors of floor {floor!r} ({samples.distance_m.size} stored "
                         f"for the site): POST them to /api/v1/sites/{doc.site.id}/anchor-ranges", field="ranges")
    pairs = np.array([[index[f], index[t]] for f, t in zip(samples.from_anchor[keep], samples.to_anchor[keep])],
                     dtype=np.int64)

    n = len(ids)
    deployed = np.array([[anchors[a].x_m, anchors[a].y_m, anchors[a].z_m] for a in ids], float)
    pinned = np.full((n, 3), np.nan)
    hints = np.full((n, 2), np.nan)
    for a, fix in pins:
        if fix == "side":
            hints[index[a]] = deployed[index[a], :2]
        else:
            for c in fix:
                pinned[index[a], "xyz".index(c)] = deployed[index[a], "xyz".index(c)]
    heights = deployed[:, 2].copy() if request.height_sigma_m is not None else np.full(n, np.nan)
    try:
        res = calibrate_anchors(
            pairs, samples.distance_m[keep], n_anchors=n, pinned_m=pinned, heights_m=heights,
            height_sigma_m=request.height_sigma_m or 1.0, side_hint_m=hints,
            rx_power_dbm=samples.rx_power_dbm[keep], fp_power_dbm=samples.fp_power_dbm[keep],
            power_threshold_db=power_threshold_db, anchor_ids=ids)
    except CalibrationError as exc:
        raise LocusError(str(exc), field=_PROBLEM_FIELD[exc.problem]) from None
    return _proposal(doc, floor, ids, deployed, res, samples_used=int(keep.sum()), version=deployment_version)


def _r(v: float) -> float:
    return round(float(v), _DIGITS)


def _proposal(doc, floor, ids, deployed, res, *, samples_used: int, version: int | None) -> Proposal:
    placed, unplaced = [], []
    cov = res.covariance_m2
    for i, a in enumerate(ids):
        status = AnchorStatus(res.status[i])
        if status in (AnchorStatus.PLACED, AnchorStatus.PINNED):
            x, y, z = res.position_m[i]
            placed.append(ProposedAnchor(
                id=a, x_m=_r(x), y_m=_r(y), z_m=_r(z), sigma_m=_r(res.sigma_m[i]),
                sigma_xy_m=_r(np.sqrt(max(cov[i, 0, 0] + cov[i, 1, 1], 0.0))),
                sigma_z_m=_r(np.sqrt(max(cov[i, 2, 2], 0.0))),
                status="pinned" if status == AnchorStatus.PINNED else "placed",
                links_used=int(res.links_used[i]), moved_m=_r(np.linalg.norm(res.position_m[i] - deployed[i]))))
        elif status in (AnchorStatus.TOO_FEW_LINKS, AnchorStatus.NOT_RIGID):
            links = int(((res.link_pairs == i).any(axis=1)).sum())
            if status == AnchorStatus.TOO_FEW_LINKS:
                reason = (f"after the links that disagree were rejected, too few of its {links} links are left "
                          "to place it")
            else:
                reason = ("its links do not fix it: not connected to the pinned anchors, flexible, all to anchors "
                          "on one line, or in a part of the network that fits the ranges as well placed elsewhere "
                          "(cut off by two anchors, or held by one link): add ranges to other anchors")
            unplaced.append(UnplacedAnchor(id=a, status=status.name.lower(), reason=reason, links=links))
    rejected = []
    for k in res.links_rejected:
        i, j = res.link_pairs[k]
        r = res.link_residual_m[k]
        rejected.append(RejectedLink(from_=ids[i], to=ids[j], residual_m=None if np.isnan(r) else _r(r),
                                     reason=_REASON[LinkStatus(res.link_status[k])], samples=int(res.link_samples[k])))
    finite = np.isfinite(res.rmse_m)
    return Proposal(
        site_id=doc.site.id, floor=floor, anchors=placed, anchors_unplaced=unplaced, links_rejected=rejected,
        rmse_m=_r(res.rmse_m) if finite else None,
        links_used=int((res.link_status == LinkStatus.USED).sum()), samples_used=samples_used,
        range_sigma_m=_r(res.range_sigma_m), variance_factor=_r(res.variance_factor),
        nlos_excess_m=None if np.isnan(res.nlos_excess_m) else _r(res.nlos_excess_m),
        deployment_version=version, basis=anchors_basis(doc),
    )


def calibrate(session: Session, site_id: str, request: CalibrateIn, *, power_threshold_db: float) -> Proposal:
    doc = export_document(session, site_id)
    since = epoch_to_datetime(request.since) if request.since is not None else None
    samples = repository.load_ranges(session, site_id, since=since)
    return propose(doc, samples, request, power_threshold_db=power_threshold_db,
                   deployment_version=deployment_repository.site_version(session, site_id))


# --------------------------------------------------------------------------- apply


def applied_document(doc: DeploymentDocument, body: ApplyIn) -> tuple[DeploymentDocument, list[MovedAnchor]]:
    """``doc`` with the proposal's anchors moved; 422 for unknown or repeated anchors, 409
    when the proposal's basis is not ``doc``'s (unless ``doc`` already holds it)."""
    anchors = {a.id: a for a in doc.anchors}
    errors = []
    counts = Counter(a.id for a in body.anchors)
    for i, a in enumerate(body.anchors):
        if a.id not in anchors:
            errors.append({"field": f"anchors[{i}].id", "message": f"unknown anchor {a.id!r} on site {doc.site.id!r}"})
        elif counts[a.id] > 1:
            errors.append({"field": f"anchors[{i}].id", "message": f"anchor {a.id!r} appears {counts[a.id]} times"})
    if errors:
        raise LocusError.from_errors(errors)
    target = {a.id: (a.x_m, a.y_m, a.z_m) for a in body.anchors}
    holds = all((anchors[a].x_m, anchors[a].y_m, anchors[a].z_m) == xyz for a, xyz in target.items())
    if body.basis != anchors_basis(doc) and not holds:
        raise Conflict("the site's anchors changed since this proposal was computed (its basis no longer matches): "
                       "calibrate again", field="basis")
    moved = []
    for a, (x, y, z) in target.items():
        old = anchors[a]
        moved.append(MovedAnchor(id=a, from_=[old.x_m, old.y_m, old.z_m], to=[x, y, z],
                                 moved_m=_r(np.linalg.norm(np.subtract((x, y, z), (old.x_m, old.y_m, old.z_m))))))
    new = [a.model_copy(update=dict(zip(("x_m", "y_m", "z_m"), target[a.id]))) if a.id in target else a
           for a in doc.anchors]
    return doc.model_copy(update={"anchors": new}), moved


def apply(session: Session, site_id: str, body: ApplyIn) -> ApplyResult:
    """Write the proposal into the deployment: a new version, validated as a whole
    document (an anchor moved off its floor is a 422); applying it twice changes nothing."""
    doc, moved = applied_document(export_document(session, site_id), body)
    result = import_document(session, doc)
    return ApplyResult(site_id=site_id, changed=result.changed, version=result.version, anchors=moved)
