"""UJIIndoorLoc (Torres-Sospedra et al., IPIN 2014; UCI, CC BY 4.0) -> Locus files.

Source: ``UJIIndoorLoc.zip`` (or a directory holding it, or a directory holding
``trainingData.csv`` and ``validationData.csv``). Each CSV row is one WiFi scan: RSS
columns ``WAP001``..``WAP520`` in dBm with **100 = not detected**, then LONGITUDE, LATITUDE
(projected metres), FLOOR, BUILDINGID, SPACEID, RELATIVEPOSITION, USERID, PHONEID,
TIMESTAMP (UNIX seconds).

What the adapter writes (CONTRACT §2 and §5), site id ``ujiindoorloc``:

- ``deployment.json``: the three buildings and their floors become the floors of one site,
  floor id ``b{B}f{F}`` with ``building = str(B)`` and ``level = F``; each floorplan is a
  plain box (no image) from the origin to that building's furthest training point plus
  ``margin_m``. ``wifi_aps`` lists every AP heard in the training set; its floor is the floor
  where the survey heard it most often (ties: the floor with the strongest reading).
  ``reference_points``: one per distinct ``rp_id`` at the mean position of its scans.
- ``train.jsonl``: the training set, file order, ``kind: "wifi_fingerprint"``, tag
  ``survey``, ``rp_id = b{B}f{F}s{SPACEID}r{RELATIVEPOSITION}``.
- ``test.jsonl``: the validation set sorted by TIMESTAMP (stable), ``kind: "wifi"``, tag
  ``phone-{PHONEID}``, ``truth`` = {x_m, y_m, floor}.

Decisions worth knowing:

- **Local frame.** x = LONGITUDE - E0, y = LATITUDE - N0 with E0 / N0 the training minimum
  minus ``margin_m``, rounded down to a whole metre (so validation points, which reach
  4.6 m further west than any training point, are still non-negative). The deployment
  format has no field for it, so the origin is written into ``site.name``:
  ``"UJIIndoorLoc (origin E=-7702, N=4864735; x = LONGITUDE - E, y = LATITUDE - N)"``.
  Only training data fixes the frame and the floorplans.
- **Units.** The data set's coordinates are Web-Mercator (EPSG:3857) metres, which at the
  campus' 40 deg N are about 1.31 times ground metres. They are kept as they are, because
  every published UJIIndoorLoc error (and METHODS.md's figures) is in these units.
- **Not heard** (100) is left out of a scan's ``rss`` map. A scan that heard nothing (76 in
  the training set, none in validation) is skipped, because CONTRACT §3 treats an empty
  report as malformed; the summary counts them.
- **APs never heard in the training set** (55 of the 520) are left out of ``wifi_aps``:
  nothing in the survey says where they are, and taking their floor from the validation
  set would leak test data into the deployment. Scans that hear them exercise the
  contract's "AP not in the deployment: ignored and counted" path. The summary lists them.
- 137 training readings are exactly 0 dBm (a known quirk of the data set); they are kept.
"""

from __future__ import annotations

import io
import math
import re
import time
import zipfile
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

import numpy as np

from ._common import (
    DEPLOYMENT_FILE,
    TEST_FILE,
    TRAIN_FILE,
    Progress,
    floorplan_box,
    prepare_out_dir,
    report,
    summary,
    write_json,
    write_jsonl,
)

NAME = "ujiindoorloc"
SITE_ID = "ujiindoorloc"
NOT_HEARD_DBM = 100.0
TRAIN_CSV = "trainingData.csv"
TEST_CSV = "validationData.csv"
META_COLUMNS = (
    "LONGITUDE",
    "LATITUDE",
    "FLOOR",
    "BUILDINGID",
    "SPACEID",
    "RELATIVEPOSITION",
    "USERID",
    "PHONEID",
    "TIMESTAMP",
)
_WAP = re.compile(r"^WAP\d+$")
_PROGRESS_EVERY = 2000


@dataclass(frozen=True)
class Scans:
    """One UJIIndoorLoc CSV as arrays; n scans, m APs.

    rss_dbm : (n, m) float, NaN where the AP was not heard (the file's 100).
    lon_m, lat_m : (n,) float, the data set's projected coordinates.
    floor, building, space_id, relative_position, user_id, phone_id : (n,) int.
    timestamp_s : (n,) float, UNIX seconds.
    """

    path: str
    aps: tuple[str, ...]
    rss_dbm: np.ndarray
    lon_m: np.ndarray
    lat_m: np.ndarray
    floor: np.ndarray
    building: np.ndarray
    space_id: np.ndarray
    relative_position: np.ndarray
    user_id: np.ndarray
    phone_id: np.ndarray
    timestamp_s: np.ndarray

    def __len__(self) -> int:
        return int(self.rss_dbm.shape[0])

    def floor_ids(self) -> list[str]:
        return [floor_id(b, f) for b, f in zip(self.building.tolist(), self.floor.tolist())]


def floor_id(building: int, floor: int) -> str:
    return f"b{building}f{floor}"


def rp_id(building: int, floor: int, space_id: int, relative_position: int) -> str:
    return f"b{building}f{floor}s{space_id}r{relative_position}"


# ---------------------------------------------------------------------------- reading


@contextmanager
def open_members(src: Path) -> Iterator[dict[str, Callable[[], IO[str]]]]:
    """Yield {"train": opener, "test": opener} for a zip or a directory."""
    src = Path(src)
    if not src.exists():
        raise ValueError(f"UJIIndoorLoc source not found: {src}")
    if src.is_dir():
        csvs = {TRAIN_CSV: src / TRAIN_CSV, TEST_CSV: src / TEST_CSV}
        if all(p.is_file() for p in csvs.values()):
            yield {
                "train": lambda: csvs[TRAIN_CSV].open(encoding="ascii", newline=""),
                "test": lambda: csvs[TEST_CSV].open(encoding="ascii", newline=""),
            }
            return
        zips = sorted(src.glob("*.zip"))
        if len(zips) != 1:
            raise ValueError(
                f"Expected a directory with {TRAIN_CSV} and {TEST_CSV} (or one UJIIndoorLoc "
                f"zip), but {src} holds neither"
            )
        src = zips[0]
    try:
        zf = zipfile.ZipFile(src)
    except zipfile.BadZipFile as exc:
        raise ValueError(
            f"Expected the UJIIndoorLoc zip or a directory with {TRAIN_CSV} and {TEST_CSV}, "
            f"but {src} is not a zip archive"
        ) from exc
    with zf:
        by_base = {Path(n).name: n for n in zf.namelist() if not n.startswith("__MACOSX")}
        missing = [n for n in (TRAIN_CSV, TEST_CSV) if n not in by_base]
        if missing:
            raise ValueError(
                f"Expected {TRAIN_CSV} and {TEST_CSV} in {src}, but it lacks {missing}; "
                f"it holds {sorted(by_base)[:10]}"
            )

        def opener(member: str) -> Callable[[], IO[str]]:
            return lambda: io.TextIOWrapper(zf.open(member), encoding="ascii", newline="")

        yield {"train": opener(by_base[TRAIN_CSV]), "test": opener(by_base[TEST_CSV])}


def read_scans_csv(open_: Callable[[], IO[str]], label: str, *, any_ap_names: bool = False) -> Scans:
    """One CSV in the data set's layout. The AP columns are ``WAPnnn``; with ``any_ap_names``,
    every column but the nine named ones (a survey exported from Locus names them by BSSID)."""
    with open_() as fh:
        header = [h.strip().strip('"') for h in fh.readline().strip().split(",")]
        aps = [h for h in header if (h not in META_COLUMNS if any_ap_names else _WAP.match(h))]
        missing = [c for c in META_COLUMNS if c not in header]
        if not aps or missing:
            raise ValueError(
                f"{label} is not a UJIIndoorLoc CSV: expected columns WAP001..WAPnnn and "
                f"{', '.join(META_COLUMNS)}; missing "
                f"{(['WAPnnn'] if not aps else []) + missing}; header starts {header[:5]}"
            )
        try:
            table = np.loadtxt(fh, delimiter=",", dtype=np.float64, ndmin=2)
        except ValueError as exc:
            raise ValueError(f"{label}: non-numeric or ragged row ({exc})") from exc
    if table.shape[0] == 0:
        raise ValueError(f"{label} has a header but no scans")
    if table.shape[1] != len(header):
        raise ValueError(f"{label}: rows have {table.shape[1]} fields, header {len(header)}")
    col = {h: i for i, h in enumerate(header)}
    rss = table[:, [col[a] for a in aps]]
    rss[rss == NOT_HEARD_DBM] = np.nan

    def ints(name: str) -> np.ndarray:
        return table[:, col[name]].astype(np.int64)

    return Scans(
        path=label,
        aps=tuple(aps),
        rss_dbm=rss,
        lon_m=table[:, col["LONGITUDE"]].copy(),
        lat_m=table[:, col["LATITUDE"]].copy(),
        floor=ints("FLOOR"),
        building=ints("BUILDINGID"),
        space_id=ints("SPACEID"),
        relative_position=ints("RELATIVEPOSITION"),
        user_id=ints("USERID"),
        phone_id=ints("PHONEID"),
        timestamp_s=table[:, col["TIMESTAMP"]].copy(),
    )


def load(src: Path | str) -> tuple[Scans, Scans]:
    """Read (training, validation) scans from the zip or a directory."""
    src = Path(src)
    with open_members(src) as members:
        train = read_scans_csv(members["train"], f"{src}:{TRAIN_CSV}")
        test = read_scans_csv(members["test"], f"{src}:{TEST_CSV}")
    if train.aps != test.aps:
        raise ValueError(f"{src}: training and validation files list different WAP columns")
    return train, test


# ---------------------------------------------------------------------------- building


def _origin(train: Scans, margin_m: float) -> tuple[float, float]:
    return (
        float(math.floor(train.lon_m.min() - margin_m)),
        float(math.floor(train.lat_m.min() - margin_m)),
    )


def _fmt(v: float) -> str:
    return f"{v:.0f}" if float(v).is_integer() else f"{v:.3f}"


def _ap_floors(train: Scans, floors: list[str]) -> dict[str, str]:
    """Floor where each AP is heard most often; ties go to the strongest reading."""
    fidx = {f: i for i, f in enumerate(floors)}
    row_floor = np.array([fidx[f] for f in train.floor_ids()])
    heard = ~np.isnan(train.rss_dbm)
    onehot = np.zeros((len(train), len(floors)))
    onehot[np.arange(len(train)), row_floor] = 1.0
    counts = heard.T.astype(np.float64) @ onehot  # (m APs, n floors)
    out: dict[str, str] = {}
    for j, ap in enumerate(train.aps):
        if counts[j].max() == 0:
            continue
        best = np.flatnonzero(counts[j] == counts[j].max())
        if len(best) > 1:
            strongest = [np.nanmax(train.rss_dbm[heard[:, j] & (row_floor == k), j]) for k in best]
            best = best[[int(np.argmax(strongest))]]
        out[ap] = floors[int(best[0])]
    return out


def build_deployment(train: Scans, test: Scans, *, margin_m: float = 10.0) -> dict[str, Any]:
    """The CONTRACT §2 document for the site; only the training scans shape it."""
    e0, n0 = _origin(train, margin_m)
    x = train.lon_m - e0
    y = train.lat_m - n0
    pairs = sorted(
        set(zip(train.building.tolist(), train.floor.tolist()))
        | set(zip(test.building.tolist(), test.floor.tolist()))
    )
    floors: list[dict[str, Any]] = []
    for b, f in pairs:
        in_b = train.building == b
        if not in_b.any():  # a building only the validation set visits: size it from that
            in_b = test.building == b
            xb, yb = test.lon_m[in_b] - e0, test.lat_m[in_b] - n0
        else:
            xb, yb = x[in_b], y[in_b]
        floors.append(
            {
                "id": floor_id(b, f),
                "level": int(f),
                "building": str(b),
                "name": f"Building {b}, floor {f}",
                "floorplan": floorplan_box(float(xb.max()), float(yb.max()), margin_m=margin_m),
            }
        )
    floor_list = [fl["id"] for fl in floors]
    ap_floor = _ap_floors(train, floor_list)
    wifi_aps = [{"bssid": ap, "floor": ap_floor[ap]} for ap in train.aps if ap in ap_floor]

    rps: dict[tuple[int, int, int, int], list[int]] = {}
    keys = zip(
        train.building.tolist(),
        train.floor.tolist(),
        train.space_id.tolist(),
        train.relative_position.tolist(),
    )
    for i, key in enumerate(keys):
        rps.setdefault(key, []).append(i)
    reference_points = [
        {
            "id": rp_id(*key),
            "floor": floor_id(key[0], key[1]),
            "x_m": round(float(x[rows].mean()), 3),
            "y_m": round(float(y[rows].mean()), 3),
        }
        for key, rows in sorted(rps.items())
    ]
    return {
        "version": 1,
        "site": {
            "id": SITE_ID,
            "name": (
                f"UJIIndoorLoc (origin E={_fmt(e0)}, N={_fmt(n0)}; "
                f"x = LONGITUDE - E, y = LATITUDE - N)"
            ),
        },
        "floors": floors,
        "anchors": [],
        "wifi_aps": wifi_aps,
        "reference_points": reference_points,
    }


def rss_map(aps: tuple[str, ...], row: np.ndarray) -> dict[str, float]:
    idx = np.flatnonzero(~np.isnan(row))
    return {aps[j]: float(row[j]) for j in idx}


def _train_lines(
    train: Scans, e0: float, n0: float, counter: dict[str, int], tick: Callable[[], None]
) -> Iterator[dict[str, Any]]:
    fl = train.floor_ids()
    for i in range(len(train)):
        tick()
        rss = rss_map(train.aps, train.rss_dbm[i])
        if not rss:
            counter["train_empty_skipped"] += 1
            continue
        yield {
            "kind": "wifi_fingerprint",
            "tag_id": "survey",
            "site_id": SITE_ID,
            "timestamp": float(train.timestamp_s[i]),
            "floor": fl[i],
            "x_m": round(float(train.lon_m[i] - e0), 4),
            "y_m": round(float(train.lat_m[i] - n0), 4),
            "rp_id": rp_id(
                int(train.building[i]),
                int(train.floor[i]),
                int(train.space_id[i]),
                int(train.relative_position[i]),
            ),
            "rss": rss,
        }


def _test_lines(
    test: Scans, e0: float, n0: float, counter: dict[str, int], tick: Callable[[], None]
) -> Iterator[dict[str, Any]]:
    fl = test.floor_ids()
    for i in np.argsort(test.timestamp_s, kind="stable").tolist():
        tick()
        rss = rss_map(test.aps, test.rss_dbm[i])
        if not rss:
            counter["test_empty_skipped"] += 1
            continue
        yield {
            "kind": "wifi",
            "tag_id": f"phone-{int(test.phone_id[i])}",
            "site_id": SITE_ID,
            "timestamp": float(test.timestamp_s[i]),
            "rss": rss,
            "truth": {
                "x_m": round(float(test.lon_m[i] - e0), 4),
                "y_m": round(float(test.lat_m[i] - n0), 4),
                "floor": fl[i],
            },
        }


def convert(
    src: Path | str,
    out_dir: Path | str,
    *,
    progress: Progress = None,
    margin_m: float = 10.0,
) -> dict[str, Any]:
    """Convert UJIIndoorLoc at `src` into deployment.json, train.jsonl, test.jsonl in `out_dir`.

    margin_m : metres added around the training points for the frame origin and floorplans.
    Returns the summary (counts, files, assumptions).
    """
    if not margin_m >= 0:
        raise ValueError(f"Expected margin_m >= 0, but margin_m = {margin_m}")
    t0 = time.perf_counter()
    src = Path(src)
    train, test = load(src)
    out = prepare_out_dir(out_dir)
    deployment = build_deployment(train, test, margin_m=margin_m)
    e0, n0 = _origin(train, margin_m)
    write_json(out / DEPLOYMENT_FILE, deployment)

    total = len(train) + len(test)
    done = 0

    def tick() -> None:
        nonlocal done
        done += 1
        if done % _PROGRESS_EVERY == 0:
            report(progress, done, total)

    counter = {"train_empty_skipped": 0, "test_empty_skipped": 0}
    n_train = write_jsonl(out / TRAIN_FILE, _train_lines(train, e0, n0, counter, tick))
    n_test = write_jsonl(out / TEST_FILE, _test_lines(test, e0, n0, counter, tick))
    report(progress, total, total)

    surveyed = {ap["bssid"] for ap in deployment["wifi_aps"]}
    heard_train = ~np.isnan(train.rss_dbm)
    counts = {
        "train_scans": len(train),
        "test_scans": len(test),
        "train_lines": n_train,
        "test_lines": n_test,
        **counter,
        "buildings": len({fl["building"] for fl in deployment["floors"]}),
        "floors": len(deployment["floors"]),
        "ap_columns": len(train.aps),
        "wifi_aps": len(deployment["wifi_aps"]),
        "reference_points": len(deployment["reference_points"]),
        "train_zero_dbm_readings": int((heard_train & (train.rss_dbm == 0.0)).sum()),
        "elapsed_s": round(time.perf_counter() - t0, 3),
    }
    return {
        **summary(
            adapter=NAME,
            site_id=SITE_ID,
            src=src,
            out=out,
            files={"deployment": DEPLOYMENT_FILE, "train": TRAIN_FILE, "test": TEST_FILE},
            counts=counts,
            assumptions=[
                f"local frame: x = LONGITUDE - ({_fmt(e0)}), y = LATITUDE - ({_fmt(n0)}); "
                f"origin = training minimum - {margin_m} m, floored; written in site.name",
                "coordinates are the data set's Web-Mercator metres (about 1.31 x ground "
                "metres at 40 N), kept for comparability with published UJIIndoorLoc errors",
                "RSS 100 (not detected) omitted from rss; scans hearing no AP skipped",
                "AP floor = floor where the training survey heard it most often",
                "APs never heard in training left out of wifi_aps (see unsurveyed_aps)",
            ],
        ),
        "unsurveyed_aps": [ap for ap in train.aps if ap not in surveyed],
    }
