"""Survey files: JSON Lines, CSV and UJIIndoorLoc's layout read back what they wrote, name the
row and column of what is wrong, and read the real UJIIndoorLoc training set as its adapter does."""

from __future__ import annotations

import io
import json
import zipfile

import pytest

from app.deployment.schemas import DeploymentDocument
from app.errors import LocusError
from app.survey import formats
from app.survey.service import parse_lines
from tests.conftest import DATASETS_DIR
from tests.factories import rss_for, square_room_deployment

UJI_ZIP = DATASETS_DIR / "ujiindoorloc" / "UJIIndoorLoc.zip"


@pytest.fixture
def doc() -> DeploymentDocument:
    raw = square_room_deployment("fmt")
    raw["floors"][0]["building"] = "0"
    raw["site"]["name"] = "Campus (origin E=-7700, N=4864700; x = LONGITUDE - E, y = LATITUDE - N)"
    return DeploymentDocument.model_validate(raw)


def stored(doc: DeploymentDocument) -> tuple[list[dict], list[dict]]:
    """Rows as the survey tables hand them out (app.survey.repository)."""
    raw = doc.dump()
    wifi = [{"floor": "f0", "x_m": 2.5, "y_m": 3.25, "rp_id": "b0f0s12r2", "rss": rss_for(raw, 2.5, 3.25)},
            {"floor": "f0", "x_m": 7.0, "y_m": 1.0, "rp_id": None, "rss": {"aa:bb:cc:00:00:02": -41.5}}]
    uwb = [{"zone": "west", "distances_m": [3.0, 0.0, 5.5, 6.0], "x_m": None, "y_m": None, "ranges": None},
           {"zone": "east", "distances_m": [8.0, 4.0, 4.5, 0.0], "x_m": 7.0, "y_m": 5.0, "ranges": None}]
    return wifi, uwb


def text(chunks) -> bytes:
    return "".join(chunks).encode()


def as_rows(doc: DeploymentDocument, lines: list[dict]) -> tuple[list[dict], list[dict]]:
    wifi, uwb, errors = parse_lines(lines, doc)
    assert errors == []
    return wifi, uwb


@pytest.mark.parametrize("fmt", ["jsonl", "csv"])
def test_jsonl_and_csv_read_back_what_they_wrote(doc, fmt):
    wifi, uwb = stored(doc)
    data = text(formats.write(fmt, wifi, uwb, doc))
    assert formats.detect_format(f"survey{formats.SUFFIXES[fmt]}", data[:200]) == fmt
    back = formats.read(data, fmt, doc)
    wifi_back, uwb_back = as_rows(doc, back.lines)
    assert [(r["floor_id"], r["x_m"], r["y_m"], r["rp_id"], r["rss"]) for r in wifi_back] == \
           [(r["floor"], r["x_m"], r["y_m"], r["rp_id"], r["rss"]) for r in wifi]
    assert [(r["zone_id"], r["distances_m"], r["x_m"], r["y_m"]) for r in uwb_back] == \
           [(r["zone"], r["distances_m"], r["x_m"], r["y_m"]) for r in uwb]


def test_csv_names_anchors_and_aps_and_leaves_unheard_cells_empty(doc):
    wifi, uwb = stored(doc)
    rows = text(formats.write_csv(wifi, uwb, doc)).decode().splitlines()
    header = rows[0].split(",")
    assert header[:6] == list(formats.CSV_FIELDS)
    assert "rss_dbm:aa:bb:cc:00:00:01" in header and "range_m:A3" in header
    second_wifi = dict(zip(header, rows[2].split(",")))
    assert second_wifi["rss_dbm:aa:bb:cc:00:00:02"] == "-41.5" and second_wifi["rss_dbm:aa:bb:cc:00:00:01"] == ""
    west = dict(zip(header, rows[3].split(",")))
    assert (west["range_m:A1"], west["range_m:A2"], west["range_m:A3"]) == ("3.0", "", "5.5")


def test_ranges_keep_their_samples_in_json_lines_only(doc):
    ranges = [{"anchor_id": "A1", "distance_m": 3.0, "samples_m": [2.9, 3.0, 3.1], "rx_power_dbm": -80.0}]
    row = {"zone": "west", "distances_m": [3.0, 0.0, 0.0, 0.0], "x_m": None, "y_m": None, "ranges": ranges}
    line = json.loads(text(formats.write_jsonl([], [row])))
    assert line == {"kind": "uwb_fingerprint", "zone": "west", "ranges": ranges}
    csv_line = formats.read_csv(text(formats.write_csv([], [row], doc)), doc).lines[0]
    assert csv_line["distances_m"] == [3.0, 0.0, 0.0, 0.0] and "ranges" not in csv_line


def test_a_distance_at_an_anchor_index_the_deployment_lost_survives_a_round_trip(doc):
    row = {"zone": "west", "distances_m": [3.0, 0.0, 0.0, 0.0, 0.0, 7.5], "x_m": None, "y_m": None, "ranges": None}
    data = text(formats.write_csv([], [row], doc))
    assert "range_m:#5" in data.decode().splitlines()[0]
    assert formats.read_csv(data, doc).lines[0]["distances_m"] == row["distances_m"]


@pytest.mark.parametrize(("csv_text", "field", "words"), [
    ("kind,floor,x_m,y_m\nwifi_fingerprint,f0,1,2\nwifi_fingerprint,f0,abc,2\n", "row 3.x_m", "not a number"),
    ("kind,floor,x_m,y_m,rss_dbm:aa\nwifi_fingerprint,f0,1,2,nan\n", "row 2.rss_dbm:aa", "finite"),
    ("kind,zone,range_m:A9\nuwb_fingerprint,west,3\n", "header.range_m:A9", "unknown anchor 'A9'"),
    ("kind,zone,colour\nuwb_fingerprint,west,red\n", "header", "unknown columns ['colour']"),
    ("floor,x_m\nf0,1\n", "header", "no 'kind' column"),
    ("kind,zone,range_m:A1\nuwb_fingerprint,west\n", "row 2", "2 fields, the header has 3"),
    ("kind,floor,x_m,y_m,range_m:A1\nwifi_fingerprint,f0,1,2,3\n", "row 2.range_m:A1", "no distances"),
])
def test_a_bad_csv_names_the_row_and_column(doc, csv_text, field, words):
    with pytest.raises(LocusError) as caught:
        formats.read_csv(csv_text.encode(), doc)
    assert caught.value.status == 422
    assert any(e["field"] == field and words in e["message"] for e in caught.value.errors), caught.value.errors


def test_a_csv_that_is_not_text_is_a_400(doc):
    with pytest.raises(LocusError) as caught:
        formats.read_csv(b"kind,floor\n\xff\xfe,f0\n", doc)
    assert caught.value.status == 400 and "UTF-8" in caught.value.message


def test_uji_layout_reads_back_what_it_wrote(doc):
    wifi, _ = stored(doc)
    data = text(formats.write_uji(wifi, doc))
    header, first = (line.split(",") for line in data.decode().splitlines()[:2])
    row = dict(zip(header, first))
    assert header[-9:] == ["LONGITUDE", "LATITUDE", "FLOOR", "BUILDINGID", "SPACEID", "RELATIVEPOSITION",
                           "USERID", "PHONEID", "TIMESTAMP"]
    assert (float(row["LONGITUDE"]), float(row["LATITUDE"])) == (-7700 + 2.5, 4864700 + 3.25)  # the site's origin
    assert (row["FLOOR"], row["BUILDINGID"], row["SPACEID"], row["RELATIVEPOSITION"]) == ("0", "0", "12", "2")
    second = dict(zip(header, data.decode().splitlines()[2].split(",")))
    assert second["aa:bb:cc:00:00:01"] == "100"  # not heard
    assert formats.detect_format("export.csv", data[:500]) == "uji"
    back = formats.read_uji(data, doc)
    assert [(line["floor"], line["x_m"], line["y_m"], line["rss"]) for line in back.lines] == \
           [(r["floor"], r["x_m"], r["y_m"], r["rss"]) for r in wifi]
    assert back.lines[0]["rp_id"] == "b0f0s12r2" and back.lines[1]["rp_id"] == "b0f0s0r0"


def test_uji_origin_can_be_given(doc):
    wifi, _ = stored(doc)
    data = text(formats.write_uji(wifi[:1], doc, origin=(100.0, 200.0)))
    assert formats.read_uji(data, doc, origin=(100.0, 200.0)).lines[0]["x_m"] == 2.5
    assert formats.read_uji(data, doc).lines[0]["x_m"] == pytest.approx(2.5 + 100 + 7700)


def test_uji_rows_without_a_floor_of_the_site_are_refused_by_row(doc):
    wifi, _ = stored(doc)
    lines = text(formats.write_uji(wifi, doc)).decode().splitlines()
    moved = lines[2].split(",")
    moved[-6] = "3"  # BUILDINGID 3: the site has building 0 only
    data = "\n".join([lines[0], lines[1], ",".join(moved)]).encode()
    with pytest.raises(LocusError) as caught:
        formats.read_uji(data, doc)
    assert caught.value.errors[0]["field"] == "row 3" and "building 3 at level 0" in caught.value.errors[0]["message"]


def test_a_uji_scan_that_heard_nothing_is_skipped_and_counted(doc):
    wifi, _ = stored(doc)
    silent = {**wifi[1], "rss": {}}
    back = formats.read_uji(text(formats.write_uji([wifi[0], silent], doc)), doc)
    assert len(back.lines) == 1 and back.skipped == {"scans that heard no AP": 1}


def test_a_zip_without_the_training_csv_is_refused(doc):
    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, "w") as archive:
        archive.writestr("a.csv", "x")
        archive.writestr("b.csv", "y")
    with pytest.raises(LocusError, match="trainingData.csv"):
        formats.read_uji(buffer.getvalue(), doc)


def test_an_unknown_format_is_named():
    with pytest.raises(LocusError, match="cannot tell the format"):
        formats.detect_format("notes.txt", b"hello world\n")


@pytest.mark.skipif(not UJI_ZIP.is_file(), reason=f"{UJI_ZIP} not present")
def test_the_ujiindoorloc_training_set_reads_as_its_adapter_converts_it():
    from app.datasets import ujiindoorloc

    train, test = ujiindoorloc.load(UJI_ZIP)
    doc = DeploymentDocument.model_validate(ujiindoorloc.build_deployment(train, test))
    survey = formats.read(UJI_ZIP.read_bytes(), "uji", doc)
    assert len(survey.lines) == 19861 and survey.skipped == {"scans that heard no AP": 76}
    e0, n0 = formats.site_origin(doc)
    expected = list(ujiindoorloc._train_lines(train, e0, n0, {"train_empty_skipped": 0}, lambda: None))
    keys = ("floor", "x_m", "y_m", "rp_id", "rss")
    assert all([line[k] for k in keys] == [want[k] for k in keys] for line, want in zip(survey.lines, expected))
    wifi, uwb, errors = parse_lines(survey.lines, doc)
    assert errors == [] and len(wifi) == 19861 and uwb == []
