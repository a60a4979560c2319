"""Quality audits on the real Karlsruhe pairs: y-parallax, DOP, predicted sigmas, reports, API and CLI."""

import itertools
import json

import numpy as np
import pytest
from click.testing import CliRunner

from mri3d.api.app import create_app
from mri3d.cli import main
from mri3d.db.store import Store
from mri3d.errors import NotFoundError
from mri3d.quality import audit
from mri3d.quality.audit_report import write_report

DRIVE = "2010_03_09_drive_0023"


@pytest.fixture(scope="module")
def store(karlsruhe_db):
    with Store(karlsruhe_db, create=False) as s:
        yield s


@pytest.fixture(scope="module")
def pair_audit(store):
    return audit.audit_pair(store, 1)


@pytest.fixture(scope="module")
def drive_audit(store):
    return audit.audit_drive(store, DRIVE)


def test_pair_y_parallax_matches_the_dataset(pair_audit):
    y = pair_audit["y_parallax"]
    assert 0.1 <= y["median_abs_px"] <= 0.5  # SOURCE.md: 0.26 px median from SIFT
    assert y["tie_points"] >= 50 and y["rms_px"] >= y["median_abs_px"] and y["max_abs_px"] >= y["rms_px"]
    assert 0 < y["median_abs_m"] < 0.05


def test_pose_sigmas_are_the_stored_ones(pair_audit):
    s = pair_audit["pose_sigma"]
    assert len(s["left"]["enu_m"]) == 3 and len(s["right"]["attitude_deg"]) == 3
    assert s["left_horizontal_m"] == pytest.approx(np.hypot(*s["left"]["enu_m"][:2]))


def test_dop_grows_as_range_squared_in_depth(pair_audit):
    dops = {d["range_m"]: d for d in pair_audit["dop"]}
    assert list(dops) == [5.0, 10.0, 20.0, 40.0] and not any("error" in d for d in dops.values())
    pdop = [d["dop"]["PDOP"] for d in dops.values()]
    assert all(a < b for a, b in itertools.pairwise(pdop))
    # depth DOP = sqrt(2) Z^2 / (f b): (40/10)^2 = 16 where depth dominates, lateral terms (~Z) add a little
    assert 10 < dops[40.0]["dop"]["PDOP"] / dops[10.0]["dop"]["PDOP"] <= 16.0 + 1e-6
    for d in dops.values():
        assert d["depth_dop"] == pytest.approx(d["depth_dop_stereo_formula"], rel=1e-3)
        assert d["predicted_sigma_total"]["total_m"] >= d["predicted_sigma_image_only"]["total_m"]
        assert np.all(np.array(d["predicted_sigma_total"]["enu_m"]) + 1e-12
                      >= np.array(d["predicted_sigma_image_only"]["enu_m"]))
        assert d["predicted_sigma_image_only"]["total_m"] == pytest.approx(d["dop"]["PDOP"])  # sigma_px = 1


def test_unknown_pair_and_drive(store):
    with pytest.raises(NotFoundError):
        audit.audit_pair(store, 999)
    with pytest.raises(NotFoundError):
        audit.audit_drive(store, "no-such-drive")


def test_drive_audit_flags_by_the_rules(store, drive_audit):
    s = drive_audit["summary"]
    assert s["pairs"] == 10 and len(drive_audit["pairs"]) == 10
    for p in drive_audit["pairs"]:  # the default rules, checked pair by pair
        th = audit.Thresholds()
        should_fail = (p["y_parallax"]["rms_px"] > th.max_rms_px or p["y_parallax"]["tie_points"] < th.min_tie_points
                       or p["pose_sigma"]["left_horizontal_m"] > th.max_sigma_h_m)
        assert bool(p["failures"]) == should_fail
    assert s["failing"] == len(drive_audit["failing_pairs"]) == 0
    assert 0.1 <= s["y_parallax_median_abs_px"]["median"] <= 0.5
    assert sum(s["y_parallax_histogram"]["counts"]) + s["y_parallax_histogram"]["below"] \
        + s["y_parallax_histogram"]["above"] == s["tie_points"]
    assert drive_audit["ingest"]["runs"] and drive_audit["ingest"]["skipped_by_reason"] == {}
    json.dumps(drive_audit, allow_nan=False)
    strict = [dict(p, failures=audit.failures(p, audit.Thresholds(max_rms_px=0.1))) for p in drive_audit["pairs"]]
    assert all(any("RMS" in r for r in p["failures"]) for p in strict)
    few = [audit.failures(p, audit.Thresholds(min_tie_points=10**6)) for p in drive_audit["pairs"]]
    assert all(any("too few tie points" in r for r in f) for f in few)
    tight = [audit.failures(p, audit.Thresholds(max_sigma_h_m=1.0)) for p in drive_audit["pairs"]]
    assert all(any("horizontal pose sigma" in r for r in f) for f in tight)


def test_report_files(drive_audit, tmp_path):
    paths = write_report(drive_audit, tmp_path)
    for key in ("audit_json", "report_html", "dop_track", "y_parallax_track", "y_parallax_histogram", "quality_map"):
        assert paths[key].is_file() and paths[key].stat().st_size > 0
    assert json.loads(paths["audit_json"].read_text())["summary"]["pairs"] == 10
    text = paths["report_html"].read_text()
    assert text.count("data:image/png;base64,") == 4
    for name in ("dop_track.png", "y_parallax_track.png", "y_parallax_histogram.png", "quality_map.png"):
        assert name in text
    assert "No pair fails" in text


def test_api(karlsruhe_db):
    client = create_app({"DB_PATH": str(karlsruhe_db), "TESTING": True}).test_client()
    r = client.get("/api/v1/audit/pairs/2")
    assert r.status_code == 200, r.get_json()
    assert r.get_json()["pair_id"] == 2 and len(r.get_json()["dop"]) == 4
    for route in ("/api/v1/audit/pairs/999", f"/api/v1/audit/pairs/{2**63}", "/api/v1/audit/drives/nope"):
        r = client.get(route)
        assert r.status_code == 404 and r.mimetype == "application/problem+json", route
    assert client.get("/api/v1/audit/pairs/2?sigma_px=-1").status_code == 400
    r = client.get(f"/api/v1/audit/drives/{DRIVE}?max_rms_px=0.1")
    assert r.status_code == 200
    assert r.get_json()["summary"]["pairs"] == 10 and r.get_json()["summary"]["failing"] == 10
    assert r.get_json()["adjustment"] is None  # no adjustment run yet (mri3d adjust)


def test_cli_writes_the_report(karlsruhe_db, tmp_path):
    result = CliRunner().invoke(main, ["audit", "--db", str(karlsruhe_db), "--out", str(tmp_path / "rep"),
                                       "--drive", DRIVE, "--no-progress"])
    assert result.exit_code == 0, result.output
    assert "10 pairs, 0 failing" in result.output and "report_html" in result.output
    assert (tmp_path / "rep" / "report.html").is_file() and (tmp_path / "rep" / "audit.json").is_file()
    result = CliRunner().invoke(main, ["audit", "--db", str(karlsruhe_db), "--out", str(tmp_path), "--drive", "x"])
    assert result.exit_code == 2 and "no drive" in result.output
