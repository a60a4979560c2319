"""The invariants a crash or a race must not break, checked on a PostgreSQL database directly (the twin of
``check_consistent`` in tests/ingest/test_crash_safety.py for SQLite files)."""

from __future__ import annotations

import hashlib
from pathlib import Path

import psycopg

SUFFIXES = {"image/png": ".png", "image/jpeg": ".jpg", "image/tiff": ".tif"}


def check_consistent_pg(url: str, images_dir: Path, stereo: bool = True) -> dict:
    """Assert every invariant; returns {"pairs", "images", "blobs"} counts (zeros before the schema exists)."""
    with psycopg.connect(url, autocommit=True) as conn:
        q = lambda sql, *p: conn.execute(sql, p).fetchall()  # noqa: E731
        if q("SELECT to_regclass('pair')") == [(None,)]:
            return {"pairs": 0, "images": 0, "blobs": 0}  # killed before the schema was committed
        bad = q("""SELECT pair.id FROM pair LEFT JOIN image l ON l.id = pair.left_image_id
                   LEFT JOIN image r ON r.id = pair.right_image_id
                   WHERE l.id IS NULL OR r.id IS NULL OR l.drive_id != pair.drive_id OR r.drive_id != pair.drive_id
                      OR l.t_s != pair.t_s OR r.t_s != pair.t_s OR l.camera_id = r.camera_id""")
        assert not bad, f"pairs without both images: {bad}"
        # every image has its pose (pointing back at it), its blob row and its position for the GiST index
        bad = q("""SELECT image.id FROM image LEFT JOIN pose ON pose.id = image.pose_id
                   LEFT JOIN blob ON blob.sha256 = image.blob_sha256
                   WHERE pose.id IS NULL OR pose.image_id != image.id OR blob.sha256 IS NULL OR image.geom IS NULL
                      OR abs(ST_Y(image.geom) - image.lat_deg) > 0 OR abs(ST_X(image.geom) - image.lon_deg) > 0""")
        assert not bad, f"images without pose, blob or position: {bad}"
        if stereo:
            orphans = q("""SELECT id FROM image WHERE id NOT IN (SELECT left_image_id FROM pair)
                           AND id NOT IN (SELECT right_image_id FROM pair)""")
            assert not orphans, f"images without their pair: {orphans}"
        assert q("SELECT drive_id, t_s FROM pair GROUP BY drive_id, t_s HAVING count(*) > 1") == []
        if q("SELECT image_id FROM feature LIMIT 1"):
            for table in ("feature", "landmark", "retrieval"):
                missing = q(f"SELECT id FROM image WHERE id NOT IN (SELECT image_id FROM {table})")
                assert not missing, f"images stored without their {table} row: {missing}"
        assert q("SELECT id FROM drive WHERE id NOT IN (SELECT drive_id FROM trajectory_sample)") == []
        blobs = q("SELECT sha256, size_bytes, media_type FROM blob")
        for sha, size, media in blobs:
            f = Path(images_dir) / sha[:2] / f"{sha}{SUFFIXES[media]}"
            assert f.is_file(), f"blob {sha} has no file"
            data = f.read_bytes()
            assert len(data) == size and hashlib.sha256(data).hexdigest() == sha, f"{f} is not its row's file"
        return {"pairs": q("SELECT count(*) FROM pair")[0][0], "images": q("SELECT count(*) FROM image")[0][0],
                "blobs": len(blobs)}
