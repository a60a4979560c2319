"""The field's languages (issue 15): what GeoJSON, STAC, "sees", monoplotting and calibration cost.

Every figure is a median over repeated in-process requests (the Flask test client on the demo database of
10 Karlsruhe pairs), against a baseline measured in the same run on the same database:

- GeoJSON: ``GET /pairs?limit=1000`` and ``POST /measure/point`` with ``format=geojson`` against the JSON
  answer of the same request (the ratio is what the conversion adds);
- STAC: ``/stac/search`` (bbox + datetime), ``/stac/collections/{drive}/items?limit=20`` against
  ``GET /api/v1/images?limit=20``;
- sees: ``GET /images?sees=...`` of a measured kerb point against ``GET /images?near=...&radius_m=100``;
- monoplot: ``POST /measure/monoplot`` on the drive's own terrain map (built here, 0.25 m grid) against
  ``POST /measure/point`` with the right pixel given (the intersection alone, no matching);
- calibrate: ``mri3d.vision.calibration.calibrate`` on the OpenCV chessboard set (../shared; skipped
  without it), with and without the jackknife;
- karlsruhe40: the 40-pair Karlsruhe drive of ../shared (skipped without it), ingested with features and
  mapped (0.25 m grid): the STAC collection and the GeoJSON track; at seeded left pixels of the lower image
  half (road, kerbs, cars) answered by the point matcher, the same pixel monoplotted on the drive's own grid
  (distance to the stereo point, squared Mahalanobis distance with the independent parts: stereo image-only,
  monoplot pixel and DSM) and ``sees`` of the stereo point (its own pair found, and its pixel there).

Run from the repository root; writes bench/results/ecosystem.json:

    python bench/ecosystem.py [--repeat 30] [--out bench/results/ecosystem.json]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from bench.http_server import ingest_demo, provenance  # noqa: E402
from provenance import shared_data, write_result  # noqa: E402

DRIVE = "2010_03_09_drive_0023"
KERB = {"pair_id": 3, "left_px": [227.44265541294737, 322.06235600865693]}
ROAD = {"image_id": 9, "px": [380.0, 290.3]}


def timed(call, repeat: int) -> dict:
    call()                                     # warm: caches, first-use imports
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        r = call()
        times.append(time.perf_counter() - t0)
        assert r.status_code == 200, (r.status_code, r.get_json())
    return {"p50_ms": float(np.median(times) * 1e3), "p90_ms": float(np.percentile(times, 90) * 1e3),
            "n": repeat}


def compare(name: str, subject, baseline, repeat: int) -> dict:
    s, b = timed(subject, repeat), timed(baseline, repeat)
    out = {"subject": s, "baseline": b, "ratio_p50": s["p50_ms"] / b["p50_ms"]}
    print(f"[bench] {name}: {s['p50_ms']:.2f} ms against {b['p50_ms']:.2f} ms (ratio {out['ratio_p50']:.2f})",
          file=sys.stderr)
    return out


def http_sections(db: Path, repeat: int) -> dict:
    from mri3d.api.app import create_app
    from mri3d.db.store import Store
    from mri3d.terrain.maps import TerrainOptions, build_terrain, record_map

    with Store(db) as store:
        t0 = time.perf_counter()
        report = build_terrain(store, DRIVE, db.with_name("map.ply"), TerrainOptions(camera_height_m=1.6,
                               min_spacing_m=0.0), grid_cell_m=0.25, grid_path=db.with_name("grid.tif"))
        record_map(store, report)
        terrain_s = time.perf_counter() - t0
    c = create_app({"DB_PATH": str(db), "TESTING": True}).test_client()
    kerb = c.post("/api/v1/measure/point", json=KERB).get_json()
    p = kerb["position"]
    where = f"{p['lat_deg']},{p['lon_deg']},{p['h_m']}"
    first = c.get("/api/v1/images/1").get_json()
    lon, lat = first["position"]["lon_deg"], first["position"]["lat_deg"]
    right = kerb["right_px"]
    out = {
        "geojson_pairs": compare("GET /pairs?limit=1000 GeoJSON vs JSON",
                                 lambda: c.get("/api/v1/pairs?limit=1000&format=geojson"),
                                 lambda: c.get("/api/v1/pairs?limit=1000"), repeat),
        "geojson_point": compare("POST /measure/point GeoJSON vs JSON",
                                 lambda: c.post("/api/v1/measure/point?format=geojson", json=KERB),
                                 lambda: c.post("/api/v1/measure/point", json=KERB), repeat),
        "stac_search": compare("/stac/search bbox+datetime vs /images?limit=20",
                               lambda: c.get(f"/stac/search?bbox={lon - 1e-3},{lat - 1e-3},{lon + 1e-3},{lat + 1e-3}"
                                             "&datetime=2010-03-09T00:00:00Z/..&limit=20"),
                               lambda: c.get("/api/v1/images?limit=20"), repeat),
        "stac_items": compare(f"/stac/collections/{DRIVE}/items?limit=20 vs /images?limit=20",
                              lambda: c.get(f"/stac/collections/{DRIVE}/items?limit=20"),
                              lambda: c.get("/api/v1/images?limit=20"), repeat),
        "sees": compare("/images?sees vs /images?near (100 m)",
                        lambda: c.get(f"/api/v1/images?sees={where}"),
                        lambda: c.get(f"/api/v1/images?near={p['lat_deg']},{p['lon_deg']}&radius_m=100"), repeat),
        "monoplot": compare("/measure/monoplot vs /measure/point with right_px",
                            lambda: c.post("/api/v1/measure/monoplot", json=ROAD),
                            lambda: c.post("/api/v1/measure/point", json={**KERB, "right_px": right}), repeat),
        "terrain_map_for_monoplot_s": terrain_s,
    }
    return out


def calibration_section() -> dict:
    data = shared_data("opencv_samples_stereo", "samples", "data")
    if data is None:
        print("[bench] calibrate: ../shared/data/opencv_samples_stereo is not there: skipped", file=sys.stderr)
        return {"skipped": "../shared/data/opencv_samples_stereo is not there"}
    from mri3d.vision.calibration import Pattern, calibrate

    args = (str(data / "left[0-9]*.jpg"), str(data / "right[0-9]*.jpg"), Pattern(9, 6, 0.025))
    t0 = time.perf_counter()
    plain = calibrate(*args, jackknife=False)
    t1 = time.perf_counter()
    full = calibrate(*args, jackknife=True)
    t2 = time.perf_counter()
    out = {"views_used": full["views_used"], "views_dropped": full["views_dropped"],
           "seconds_without_jackknife": t1 - t0, "seconds_with_jackknife": t2 - t1,
           "ratio_jackknife": (t2 - t1) / (t1 - t0), "rms_px": full["rms_px"], "baseline_m": full["baseline_m"],
           "baseline_sigma_m": full["sigmas"]["extrinsics"]["baseline_m"],
           "rectified_y_parallax_px": full["rectified_y_parallax_px"],
           "same_answer_without_jackknife": plain["T_left_from_right"] == full["T_left_from_right"]}
    print(f"[bench] calibrate (13 OpenCV pairs): {t1 - t0:.2f} s, {t2 - t1:.2f} s with the jackknife", file=sys.stderr)
    return out


def karlsruhe40_section(work: Path, points: int = 200) -> dict:
    from bench.ingest import karlsruhe_manifest

    manifest, source = karlsruhe_manifest(work / "k40")
    if source != "../shared/data/karlsruhe_2010_03_09_drive_0023":
        print("[bench] karlsruhe40: ../shared/data/karlsruhe_2010_03_09_drive_0023 is not there: skipped",
              file=sys.stderr)
        return {"skipped": "../shared/data/karlsruhe_2010_03_09_drive_0023 is not there"}
    from mri3d.api.app import create_app
    from mri3d.db.store import Store
    from mri3d.ingest.drive import ingest
    from mri3d.ingest.manifest import load_manifest
    from mri3d.terrain.maps import TerrainOptions, build_terrain, record_map

    db = work / "k40.sqlite"
    with Store(db) as store:
        ingest(store, load_manifest(manifest))
        record_map(store, build_terrain(store, DRIVE, work / "k40.ply", TerrainOptions(camera_height_m=1.6,
                                        min_spacing_m=0.0), grid_cell_m=0.25, grid_path=work / "k40.tif"))
    c = create_app({"DB_PATH": str(db), "TESTING": True}).test_client()
    n_pairs = c.get("/api/v1/pairs?limit=1").get_json()["total"]
    stac_items = c.get(f"/stac/collections/{DRIVE}/items?limit=1").get_json()["numberMatched"]
    track = c.get(f"/api/v1/drives/{DRIVE}/track").get_json()
    rng = np.random.default_rng(0)
    distances, m2, sees_found, sees_px = [], [], [], []
    for _ in range(points):
        body = {"pair_id": int(rng.integers(1, n_pairs + 1)),
                "left_px": [float(rng.uniform(40, 1300)), float(rng.uniform(200, 340))]}
        stereo = c.post("/api/v1/measure/point", json=body)
        if stereo.status_code != 200:
            continue
        s = stereo.get_json()
        mono = c.post("/api/v1/measure/monoplot", json={"image_id": s["image_ids"][0], "px": body["left_px"]})
        if mono.status_code == 200:
            m = mono.get_json()
            d = np.subtract(m["position"]["enu_m"], s["position"]["enu_m"])
            C = np.diag(np.square(s["sigma_image_only_enu_m"]) + np.square(m["sigma_pixel_only_enu_m"])
                        + np.square(m["sigma_dsm_only_enu_m"]))
            distances.append(float(np.linalg.norm(d)))
            m2.append(float(d @ np.linalg.solve(C, d)))
        p = s["position"]
        seen = c.get(f"/api/v1/images?sees={p['lat_deg']},{p['lon_deg']},{p['h_m']}&limit=1000").get_json()["items"]
        own = [it for it in seen if it["id"] == s["image_ids"][0]]
        sees_found.append(bool(own) and own[0]["pair_sees"])
        if own:
            sees_px.append(float(np.hypot(*np.subtract(own[0]["px"], body["left_px"]))))
    m2 = np.array(m2)
    out = {"pairs": n_pairs, "stac_items": stac_items, "track_exposures": track["properties"]["exposures"],
           "track_length_horizontal_m": track["properties"]["length_horizontal_m"],
           "stereo_points": len(sees_found), "monoplotted": len(distances),
           "monoplot_vs_stereo_m": {"median": float(np.median(distances)), "p90": float(np.percentile(distances, 90)),
                                    "max": float(np.max(distances))},
           "monoplot_vs_stereo_mahalanobis2": {"median": float(np.median(m2)),
                                               "within_95pct_bound_7.81": float(np.mean(m2 <= 7.815)),
                                               "within_99pct_bound_11.34": float(np.mean(m2 <= 11.34))},
           "sees_finds_its_own_pair": float(np.mean(sees_found)),
           "sees_pixel_vs_clicked_px": {"median": float(np.median(sees_px)), "max": float(np.max(sees_px))}}
    print(f"[bench] karlsruhe40: {n_pairs} pairs, {stac_items} STAC items, track "
          f"{out['track_length_horizontal_m']:.1f} m; "
          f"{len(distances)} monoplots vs stereo: median {out['monoplot_vs_stereo_m']['median']:.3f} m, "
          f"{out['monoplot_vs_stereo_mahalanobis2']['within_95pct_bound_7.81']:.1%} within the 95 % bound; sees "
          f"found its own pair for {out['sees_finds_its_own_pair']:.1%}", file=sys.stderr)
    return out


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=30)
    parser.add_argument("--out", default=str(ROOT / "bench" / "results" / "ecosystem.json"))
    args = parser.parse_args()
    with tempfile.TemporaryDirectory(prefix="mri3d-bench-ecosystem-") as work:
        db = Path(work) / "demo.sqlite"
        ingest_demo(str(db))
        result = {"benchmark": "ecosystem", **provenance(), "database": "demo (10 Karlsruhe pairs)",
                  "http_in_process": http_sections(db, args.repeat), "calibrate": calibration_section(),
                  "karlsruhe40": karlsruhe40_section(Path(work))}
    print(f"[bench] wrote {write_result(args.out, result)}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
