"""Check-point accuracy on a real pair: Middlebury Motorcycle measured against its dense ground truth."""

import json

import cv2
import numpy as np
import pytest
from click.testing import CliRunner
from conftest import FIXTURES

from mri3d.cli import main
from mri3d.db.store import Store
from mri3d.ingest.drive import ingest
from mri3d.ingest.manifest import load_manifest
from mri3d.measure.accuracy import accuracy_table, load_checkpoints, write_outputs
from mri3d.sources.middlebury import checkpoints_from_ground_truth, manifest_from_pair

MOTORCYCLE = FIXTURES / "middlebury" / "motorcycle"


@pytest.fixture(scope="module")
def middlebury(tmp_path_factory):
    root = tmp_path_factory.mktemp("middlebury")
    manifest = root / "m.json"
    manifest.write_text(json.dumps(manifest_from_pair(MOTORCYCLE, manifest)))
    store = Store(root / "db.sqlite")
    assert ingest(store, load_manifest(manifest)).stored == 1
    yield root, store
    store.close()


def checkpoint_file(root, n=60, seed=2):
    """Check points from the ground truth: non-occluded, textured left pixels and their true 3D points."""
    path = root / "checkpoints.json"
    path.write_text(json.dumps(checkpoints_from_ground_truth(MOTORCYCLE, n, seed)))
    return path


def test_measured_points_against_dense_ground_truth(middlebury):
    root, store = middlebury
    table = accuracy_table(store, load_checkpoints(checkpoint_file(root), store))
    s = table["summary"]
    errors = np.array([p["error_3d_m"] for p in table["points"]])
    # random textured points, not the corners a surveyor would pick: ~40 % are refused (ambiguous or weak
    # correlation, with the reason), which the matcher's own Middlebury test measures; the rest must be right
    assert s["count"] >= 30 and len(s["refused"]) == 60 - s["count"]
    # depth error of a 0.3 px disparity error at 3 m with f = 999 px, B = 0.193 m is ~14 mm
    assert np.median(errors) < 0.015
    assert np.percentile(errors, 80) < 0.04
    # Real matching has blunders (wrong matches at depth edges, the matcher's own test finds ~3-7 %): the
    # covariance cannot predict those, but it must describe the rest. 99 % chi-square(3) bound: 11.34.
    nees = np.array([p["nees"] for p in table["points"]])
    assert np.mean(nees < 11.34) >= 0.8
    # chi-square(3) has median 2.37; measured 0.73 here (sigma conservative by ~1.8x for the clean matches,
    # whose tail the matcher's calibration must also cover). Neither wildly over- nor under-confident:
    assert 0.4 < np.median(nees) < 6.0
    out = write_outputs(table, root / "report")
    assert cv2.imread(out["png"]) is not None
    assert len((root / "report" / "accuracy.csv").read_text().splitlines()) == s["count"] + 1


def test_accuracy_command(middlebury):
    root, _ = middlebury
    result = CliRunner().invoke(main, ["accuracy", str(checkpoint_file(root, n=12, seed=9)), "--db",
                                       str(root / "db.sqlite"), "--out", str(root / "cli"), "--json"])
    assert result.exit_code == 0, result.output
    summary = json.loads(result.output)["summary"]
    assert summary["count"] >= 4 and summary["rms_3d_m"] < 0.05
    assert (root / "cli" / "accuracy.png").exists()


def test_accuracy_over_http(middlebury):
    from mri3d.api.app import create_app

    root, _ = middlebury
    body = json.loads(checkpoint_file(root, n=10, seed=9).read_text())
    client = create_app({"DB_PATH": str(root / "db.sqlite"), "TESTING": True}).test_client()
    r = client.post("/api/v1/accuracy", json=body)
    assert r.status_code == 200, r.get_json()
    out = r.get_json()
    assert out["summary"]["count"] + len(out["summary"]["refused"]) == 10
    assert all(len(p["error_enu_m"]) == 3 for p in out["points"])
    bad = client.post("/api/v1/accuracy", json={"points": [{"xyz": [1, 2], "pair_id": 1, "left_px": [1, 1]}]})
    assert bad.status_code == 400 and bad.headers["Content-Type"] == "application/problem+json"
