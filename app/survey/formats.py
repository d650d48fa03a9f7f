"""Survey files: fingerprints in and out as JSON Lines, CSV and UJIIndoorLoc's CSV layout.

Every format reads into CONTRACT §5 lines (``wifi_fingerprint`` / ``uwb_fingerprint``
dicts), which :func:`app.survey.service.import_lines` validates against the deployment and
stores all or nothing; every format writes from the rows the survey tables hold.

- **JSON Lines** (``jsonl``): the contract's lines, one per line. Lossless: a distance report
  that came as ``ranges`` keeps its samples and radio diagnostics.
- **CSV** (``csv``): one row per fingerprint, both kinds in one file. Columns ``kind, floor,
  zone, x_m, y_m, rp_id``, then ``rss_dbm:<bssid>`` (one per AP) and ``range_m:<anchor id>``
  (one per anchor); an empty cell is "not heard" / "not measured". Distances only: sample
  windows and diagnostics need JSON Lines.
- **UJIIndoorLoc** (``uji``): the data set's own layout (Torres-Sospedra et al., IPIN 2014),
  WiFi only: one column per AP (RSS in dBm, **100 = not heard**), then LONGITUDE, LATITUDE,
  FLOOR, BUILDINGID, SPACEID, RELATIVEPOSITION, USERID, PHONEID, TIMESTAMP. Coordinates are
  the site's x/y plus an origin (E, N): given, or read from the site's name as the
  UJIIndoorLoc adapter writes it (``origin E=..., N=...``), else (0, 0). (BUILDINGID, FLOOR)
  name the floor whose ``building`` and ``level`` they are (or ``b{B}f{F}``, the adapter's
  ids); SPACEID and RELATIVEPOSITION make the reference point ``b{B}f{F}s{S}r{R}``. A scan
  that heard no AP is skipped and counted (the training set has 76). Importing reads
  ``trainingData.csv`` out of the data set's zip, or any CSV in the layout; AP columns may be
  named by BSSID (what an export from a site whose APs are not ``WAPnnn`` writes).
"""

from __future__ import annotations

import csv
import io
import json
import math
import re
import zipfile
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import PurePath

import numpy as np
from pydantic import TypeAdapter, ValidationError

from app.datasets.ujiindoorloc import META_COLUMNS, NOT_HEARD_DBM, TRAIN_CSV, read_scans_csv, rp_id, rss_map
from app.deployment.schemas import DeploymentDocument
from app.errors import LocusError

FORMATS = ("jsonl", "csv", "uji")
MEDIA_TYPES = {"jsonl": "application/x-ndjson", "csv": "text/csv", "uji": "text/csv"}
SUFFIXES = {"jsonl": ".jsonl", "csv": ".csv", "uji": ".uji.csv"}
CSV_FIELDS = ("kind", "floor", "zone", "x_m", "y_m", "rp_id")
RSS_PREFIX = "rss_dbm:"
RANGE_PREFIX = "range_m:"
# A stored distance at an anchor index the deployment no longer has: "range_m:#<index>".
ORPHAN_INDEX = "#"
MAX_ERRORS = 20
_ORIGIN = re.compile(r"origin E=(-?\d+(?:\.\d+)?), N=(-?\d+(?:\.\d+)?)")
_UJI_RP = re.compile(r"^b(\d+)f(-?\d+)s(\d+)r(\d+)$")
_LINE = TypeAdapter(dict)
_LINES = TypeAdapter(list[dict])


@dataclass
class SurveyFile:
    """Lines read from a survey file, where each came from (for error messages) and what was
    skipped on purpose, by reason."""

    lines: list[dict]
    sources: list[str]
    skipped: dict[str, int] = field(default_factory=dict)

    def where(self, index: int) -> str:
        return self.sources[index] if index < len(self.sources) else f"[{index}]"


def detect_format(name: str, head: bytes) -> str:
    """The format of a survey file from its name and first bytes."""
    suffix = PurePath(name).suffix.lower()
    if suffix == ".zip" or head[:4] == b"PK\x03\x04":
        return "uji"
    if suffix in (".jsonl", ".ndjson", ".json") or head.lstrip()[:1] in (b"{", b"["):
        return "jsonl"
    first = head.split(b"\n", 1)[0].decode("utf-8", "replace").lstrip("\ufeff")
    columns = {c.strip().strip('"') for c in first.split(",")}
    if {"LONGITUDE", "LATITUDE", "FLOOR", "BUILDINGID"} <= columns:
        return "uji"
    if "kind" in columns:
        return "csv"
    raise LocusError(f"cannot tell the format of {name!r}: expected JSON Lines, a CSV with a 'kind' column, or "
                     "UJIIndoorLoc's layout (LONGITUDE, LATITUDE, FLOOR, BUILDINGID columns); name it with "
                     f"format= one of {list(FORMATS)}", status=400, field="format")


def read(data: bytes, fmt: str, doc: DeploymentDocument, *, origin: tuple[float, float] | None = None) -> SurveyFile:
    """Survey lines from a file's bytes in ``fmt`` (see :data:`FORMATS`)."""
    if fmt == "jsonl":
        return read_jsonl(data)
    if fmt == "csv":
        return read_csv(data, doc)
    if fmt == "uji":
        return read_uji(data, doc, origin=origin)
    raise LocusError(f"unknown format {fmt!r}; expected one of {list(FORMATS)}", field="format")


# Reading ---------------------------------------------------------------------------------------

def read_jsonl(data: bytes) -> SurveyFile:
    """A JSON array of line objects, or JSON Lines (blank lines skipped); a line that is not a
    JSON object is a 400 naming its number."""
    if data.lstrip()[:1] == b"[":
        try:
            lines = _LINES.validate_json(data)
        except ValidationError as exc:
            raise LocusError(f"not a JSON array of objects ({exc.errors()[0].get('msg', 'invalid')})",
                             status=400, field="body") from None
        return SurveyFile(lines, [f"[{i}]" for i in range(len(lines))])
    lines, sources = [], []
    for number, line in enumerate(data.splitlines(), start=1):
        if not line.strip():
            continue
        try:
            lines.append(_LINE.validate_json(line))
        except ValidationError as exc:
            message = exc.errors()[0].get("msg", "invalid")
            raise LocusError(f"not a JSON object ({message})", status=400, field=f"line {number}") from None
        sources.append(f"line {number}")
    return SurveyFile(lines, sources)


def _text(data: bytes) -> str:
    try:
        return data.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        raise LocusError(f"not UTF-8 text (byte {exc.start})", status=400, field="body") from None


def read_csv(data: bytes, doc: DeploymentDocument) -> SurveyFile:
    """Locus' CSV (module docstring): a 422 names the row and column of every bad cell."""
    rows = csv.reader(io.StringIO(_text(data)))
    try:
        header = [h.strip() for h in next(rows)]
    except StopIteration:
        raise LocusError("empty CSV: expected a header row", field="header") from None
    except csv.Error as exc:
        raise LocusError(f"not CSV ({exc})", status=400, field="row 1") from None
    problems = []
    if "kind" not in header:
        problems.append({"field": "header", "message": "no 'kind' column"})
    unknown = [h for h in header if h not in CSV_FIELDS and not h.startswith((RSS_PREFIX, RANGE_PREFIX))]
    if unknown:
        problems.append({"field": "header", "message": f"unknown columns {unknown[:5]}; expected {list(CSV_FIELDS)}, "
                                                        f"{RSS_PREFIX}<bssid> and {RANGE_PREFIX}<anchor id>"})
    repeated = sorted({h for h in header if header.count(h) > 1})
    if repeated:
        problems.append({"field": "header", "message": f"columns appear twice: {repeated[:5]}"})
    index_of = {a.id: a.index for a in doc.anchors}
    ranges: list[tuple[int, int]] = []  # (column, anchor index)
    for column, name in enumerate(header):
        if name.startswith(RANGE_PREFIX):
            anchor = name.removeprefix(RANGE_PREFIX)
            if anchor.startswith(ORPHAN_INDEX) and anchor[1:].isdigit():
                ranges.append((column, int(anchor[1:])))
            elif anchor in index_of:
                ranges.append((column, index_of[anchor]))
            else:
                problems.append({"field": f"header.{name}", "message": f"unknown anchor {anchor!r}"})
    if problems:
        raise LocusError.from_errors(problems)
    col = {name: i for i, name in enumerate(header)}
    rss_columns = [(i, h.removeprefix(RSS_PREFIX)) for i, h in enumerate(header) if h.startswith(RSS_PREFIX)]
    width = max((index for _, index in ranges), default=-1) + 1
    lines, sources, errors = [], [], []

    def number(row: int, name: str, cell: str) -> float | None:
        try:
            value = float(cell)
        except ValueError:
            errors.append({"field": f"row {row}.{name}", "message": f"not a number: {cell[:20]!r}"})
            return None
        if not math.isfinite(value):
            errors.append({"field": f"row {row}.{name}", "message": "not a finite number"})
            return None
        return value

    try:
        for row_number, row in enumerate(rows, start=2):
            if len(errors) >= MAX_ERRORS:
                break
            if not any(cell.strip() for cell in row):
                continue
            if len(row) != len(header):
                errors.append({"field": f"row {row_number}",
                               "message": f"{len(row)} fields, the header has {len(header)}"})
                continue
            line: dict = {"kind": row[col["kind"]].strip()}
            for name in CSV_FIELDS[1:]:
                cell = row[col[name]].strip() if name in col else ""
                if cell:
                    line[name] = number(row_number, name, cell) if name in ("x_m", "y_m") else cell
            if line["kind"] == "wifi_fingerprint":
                line["rss"] = {bssid: number(row_number, header[i], row[i]) for i, bssid in rss_columns
                               if row[i].strip()}
                given = [header[i] for i, _ in ranges if row[i].strip()]
                if given:
                    errors.append({"field": f"row {row_number}.{given[0]}",
                                   "message": "a wifi_fingerprint has no distances"})
            elif line["kind"] == "uwb_fingerprint":
                vector = [0.0] * width
                for i, index in ranges:
                    if row[i].strip():
                        vector[index] = number(row_number, header[i], row[i]) or 0.0
                line["distances_m"] = vector
            lines.append(line)
            sources.append(f"row {row_number}")
    except csv.Error as exc:
        raise LocusError(f"not CSV ({exc})", status=400, field=f"row {rows.line_num}") from None
    if errors:
        raise LocusError.from_errors(errors)
    return SurveyFile(lines, sources)


def site_origin(doc: DeploymentDocument) -> tuple[float, float]:
    """The (E, N) that UJIIndoorLoc coordinates are measured from: what the site's name says
    (the adapter writes it there), else (0, 0)."""
    found = _ORIGIN.search(doc.site.name or "")
    return (float(found.group(1)), float(found.group(2))) if found else (0.0, 0.0)


def uji_csv_bytes(data: bytes) -> bytes:
    """The training CSV of the data set's zip, or ``data`` itself when it is a CSV."""
    if data[:4] != b"PK\x03\x04":
        return data
    try:
        with zipfile.ZipFile(io.BytesIO(data)) as archive:
            members = [n for n in archive.namelist() if not n.startswith("__MACOSX") and n.lower().endswith(".csv")]
            chosen = [n for n in members if PurePath(n).name == TRAIN_CSV] or (members if len(members) == 1 else [])
            if not chosen:
                raise LocusError(f"the zip holds no {TRAIN_CSV} (its CSVs: {members[:5]})", field="file")
            return archive.read(chosen[0])
    except zipfile.BadZipFile as exc:
        raise LocusError(f"not a zip archive ({exc})", status=400, field="file") from None


def floor_index(doc: DeploymentDocument) -> dict[tuple[int, int], str]:
    """(BUILDINGID, FLOOR) -> floor id: ``b{B}f{F}`` where the deployment has it, else the floor
    of that building (a whole-number ``building``, or the building's place among the site's
    buildings in sorted order) and level."""
    buildings = sorted({f.building or "" for f in doc.floors})
    found: dict[tuple[int, int], str] = {}
    for floor in doc.floors:
        name = floor.building or ""
        building = int(name) if name.isdigit() else buildings.index(name)
        found.setdefault((building, floor.level), floor.id)
    for floor in doc.floors:
        matched = re.fullmatch(r"b(\d+)f(-?\d+)", floor.id)
        if matched:
            found[(int(matched.group(1)), int(matched.group(2)))] = floor.id
    return found


def read_uji(data: bytes, doc: DeploymentDocument, *, origin: tuple[float, float] | None = None) -> SurveyFile:
    """A UJIIndoorLoc-layout CSV (or the data set's zip) as ``wifi_fingerprint`` lines."""
    text = _text(uji_csv_bytes(data))
    try:
        scans = read_scans_csv(lambda: io.StringIO(text), "file", any_ap_names=True)
    except ValueError as exc:
        raise LocusError(str(exc), field="file") from None
    e0, n0 = origin if origin is not None else site_origin(doc)
    floors = floor_index(doc)
    pairs = list(zip(scans.building.tolist(), scans.floor.tolist()))
    missing = sorted({p for p in pairs if p not in floors})
    if missing:
        rows = [i + 2 for i, p in enumerate(pairs) if p == missing[0]]
        raise LocusError.from_errors([
            {"field": f"row {rows[0]}", "message": f"no floor of building {b} at level {f} in site {doc.site.id!r} "
                                                   f"(BUILDINGID {b}, FLOOR {f}; {sum(p == (b, f) for p in pairs)} rows)"}
            for b, f in missing[:MAX_ERRORS]])
    x = scans.lon_m - e0
    y = scans.lat_m - n0
    heard = ~np.isnan(scans.rss_dbm)
    lines, sources = [], []
    empty = 0
    for i, (b, f) in enumerate(pairs):
        if not heard[i].any():
            empty += 1
            continue
        lines.append({"kind": "wifi_fingerprint", "floor": floors[(b, f)], "x_m": round(float(x[i]), 4),
                      "y_m": round(float(y[i]), 4),
                      "rp_id": rp_id(b, f, int(scans.space_id[i]), int(scans.relative_position[i])),
                      "rss": rss_map(scans.aps, scans.rss_dbm[i])})
        sources.append(f"row {i + 2}")
    return SurveyFile(lines, sources, {"scans that heard no AP": empty} if empty else {})


# Writing ---------------------------------------------------------------------------------------

def write(fmt: str, wifi: list[dict], uwb: list[dict], doc: DeploymentDocument, *,
          origin: tuple[float, float] | None = None) -> Iterator[str]:
    """The file's text in chunks (a header, then one row or line per fingerprint) from the
    survey tables' rows (:func:`app.survey.repository.wifi_fingerprints`, ``uwb_fingerprints``)."""
    if fmt == "jsonl":
        return write_jsonl(wifi, uwb)
    if fmt == "csv":
        return write_csv(wifi, uwb, doc)
    if fmt == "uji":
        return write_uji(wifi, doc, origin=origin)
    raise LocusError(f"unknown format {fmt!r}; expected one of {list(FORMATS)}", field="format")


def wifi_line(row: dict) -> dict:
    line = {"kind": "wifi_fingerprint", "floor": row["floor"], "x_m": row["x_m"], "y_m": row["y_m"]}
    if row["rp_id"] is not None:
        line["rp_id"] = row["rp_id"]
    line["rss"] = row["rss"]
    return line


def uwb_line(row: dict) -> dict:
    line: dict = {"kind": "uwb_fingerprint", "zone": row["zone"]}
    if row["ranges"]:
        line["ranges"] = row["ranges"]
    else:
        line["distances_m"] = row["distances_m"]
    for name in ("x_m", "y_m"):
        if row[name] is not None:
            line[name] = row[name]
    return line


def write_jsonl(wifi: list[dict], uwb: list[dict]) -> Iterator[str]:
    for row in wifi:
        yield json.dumps(wifi_line(row), separators=(",", ":")) + "\n"
    for row in uwb:
        yield json.dumps(uwb_line(row), separators=(",", ":")) + "\n"


def _csv_row(cells: list) -> str:
    out = io.StringIO()
    csv.writer(out, lineterminator="\n").writerow(["" if c is None else c for c in cells])
    return out.getvalue()


def _bssids(wifi: list[dict], doc: DeploymentDocument) -> list[str]:
    """The deployment's APs in its order, then any other BSSID the survey heard."""
    known = [ap.bssid for ap in doc.wifi_aps]
    listed = set(known)
    others = sorted({b for row in wifi for b in row["rss"]} - listed)
    return known + others


def write_csv(wifi: list[dict], uwb: list[dict], doc: DeploymentDocument) -> Iterator[str]:
    bssids = _bssids(wifi, doc)
    id_of = {a.index: a.id for a in sorted(doc.anchors, key=lambda a: a.index)}
    used = {i for row in uwb for i, d in enumerate((row["distances_m"] or [])) if d > 0}
    indexes = sorted(set(id_of) | used)
    names = [id_of.get(i, f"{ORPHAN_INDEX}{i}") for i in indexes]
    yield _csv_row([*CSV_FIELDS, *(RSS_PREFIX + b for b in bssids), *(RANGE_PREFIX + n for n in names)])
    blank_ranges = [None] * len(indexes)
    for row in wifi:
        rss = row["rss"]
        yield _csv_row(["wifi_fingerprint", row["floor"], None, row["x_m"], row["y_m"], row["rp_id"],
                        *(rss.get(b) for b in bssids), *blank_ranges])
    blank_rss = [None] * len(bssids)
    for row in uwb:
        vector = (row["distances_m"] or [])
        yield _csv_row(["uwb_fingerprint", None, row["zone"], row["x_m"], row["y_m"], None, *blank_rss,
                        *((vector[i] if i < len(vector) and vector[i] > 0 else None) for i in indexes)])


def write_uji(wifi: list[dict], doc: DeploymentDocument, *, origin: tuple[float, float] | None = None) -> Iterator[str]:
    """WiFi fingerprints in the data set's layout (module docstring); distance fingerprints have
    no place in it."""
    e0, n0 = origin if origin is not None else site_origin(doc)
    bssids = _bssids(wifi, doc)
    place = {floor_id: key for key, floor_id in floor_index(doc).items()}
    yield _csv_row([*bssids, *META_COLUMNS])
    for row in wifi:
        building, level = place.get(row["floor"], (0, 0))
        matched = _UJI_RP.match(row["rp_id"] or "")
        space, relative = (int(matched.group(3)), int(matched.group(4))) if matched else (0, 0)
        rss = row["rss"]
        values = [rss.get(b, NOT_HEARD_DBM) for b in bssids]
        yield _csv_row([*(_number(v) for v in values), _number(row["x_m"] + e0), _number(row["y_m"] + n0),
                        level, building, space, relative, 0, 0, 0])


def _number(value: float) -> str:
    """Shortest text that reads back as the same float; whole numbers without a point."""
    return str(int(value)) if float(value).is_integer() else repr(float(value))
