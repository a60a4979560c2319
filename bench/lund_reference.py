"""Reference poses for the Lund iPhone sequence (OpenSfM berlin/lund data set).

What the reference is: a pycolmap structure-from-motion solution of the 29 photos
aligned to a local ENU frame by a similarity fitted to their EXIF GPS (iPhone 4S,
~10 m).  Its absolute accuracy is a few metres at best (phone GPS, unknown altitude
datum); its relative accuracy (photo w.r.t. photo) is cm-level, as good as the SfM.
For evaluating relocalisation with an EXIF-GNSS prior (store 28, relocalise the
29th) -- not survey truth.  SIFT (SIMPLE_RADIAL, one shared camera, focal initialised
from EXIF f35/36*max(w,h) as OpenSfM does, held there in the bundle adjustment unless --refine-focal) -> exhaustive matching ->
incremental mapping -> alignment (7-DoF Umeyama with triplet RANSAC, then roll about
the track axis re-fixed from the cameras' horizontal x axes; see the JSON notes).

Run:  python bench/lund_reference.py --out bench/results/lund_reference.json \
        --images /work/shared/data/opensfm_berlin_lund/data/lund/images [--work /tmp/lund/colmap]
"""
import argparse
import itertools
import json
import shutil
import time
from pathlib import Path

import cv2
import numpy as np
import pycolmap
from PIL import Image
from pyproj import Transformer
from scipy.optimize import minimize_scalar
from scipy.spatial.transform import Rotation


def read_exif(path):
    """(lat, lon, alt, f35, (w, h)) from EXIF; lat/lon in degrees."""
    im = Image.open(path)
    g, e, dms = im.getexif().get_ifd(0x8825), im.getexif().get_ifd(0x8769), lambda v: (
        float(v[0]) + float(v[1]) / 60 + float(v[2]) / 3600)
    lat = dms(g[2]) * (-1 if g.get(1) == "S" else 1)
    lon = dms(g[4]) * (-1 if g.get(3) == "W" else 1)
    alt = float(g.get(6, 0.0)) * (-1 if g.get(5) in (1, b"\x01") else 1)
    return lat, lon, alt, float(e.get(41989, 0) or 0), im.size


def enu_rotation(lat, lon):
    """Rows = E, N, U unit vectors in ECEF at (lat, lon) degrees."""
    (sa, ca), (so, co) = [(np.sin(np.radians(v)), np.cos(np.radians(v))) for v in (lat, lon)]
    return np.array([[-so, co, 0.0], [-sa * co, -sa * so, ca], [ca * co, ca * so, sa]])


def umeyama(src, dst):
    """s, R, t minimising |dst - (s R src + t)|^2 (Umeyama 1991), any dimension."""
    mu_s, mu_d = src.mean(0), dst.mean(0)
    xs, xd = src - mu_s, dst - mu_d
    U, D, Vt = np.linalg.svd(xd.T @ xs / len(src))
    S = np.diag([1.0] * (src.shape[1] - 1) + [np.sign(np.linalg.det(U @ Vt))])
    R = U @ S @ Vt
    s = np.trace(np.diag(D) @ S) / (xs ** 2).sum(1).mean()
    return s, R, mu_d - s * R @ mu_s


def ransac_similarity(src, dst, thr=15.0):
    """7-DoF: RANSAC over all triplets, then LS on inliers (re-selected until stable)."""
    best = (-1, 0), None
    for tri in map(list, itertools.combinations(range(len(src)), 3)):
        s, R, t = umeyama(src[tri], dst[tri])
        res = np.linalg.norm(dst - (s * src @ R.T + t), axis=1)
        best = max(best, (((res < thr).sum(), -np.minimum(res, thr).sum()), res < thr),
                   key=lambda b: b[0])
    inl = best[1]
    for _ in range(5):
        s, R, t = umeyama(src[inl], dst[inl])
        res = np.linalg.norm(dst - (s * src @ R.T + t), axis=1)
        inl, old = res < thr, inl
        if (inl == old).all():
            break
    return s, R, t, res, inl


def deroll_similarity(s, R, t, src, dst, inl, xaxes):
    """The centres are nearly collinear (a street): the 7-DoF fit's tilt along the track is
    set by a long GPS baseline, but its roll about the track only by the noisy altitude
    across a few metres.  Re-fix that one angle: rotate about the track axis (through
    the inlier centroid) to minimise the cameras' squared roll (x axes horizontal)."""
    q = s * src @ R.T + t
    c, d = q[inl].mean(0), np.linalg.svd(q[inl] - q[inl].mean(0))[2][0]
    x = xaxes @ R.T
    rd = lambda a: Rotation.from_rotvec(a * d).as_matrix()
    a = minimize_scalar(lambda a: ((x @ rd(a).T)[:, 2] ** 2).sum(), bounds=(-0.8, 0.8),
                        method="bounded").x
    R, t = rd(a) @ R, rd(a) @ (t - c) + c
    return s, R, t, np.linalg.norm(dst - (s * src @ R.T + t), axis=1), float(np.degrees(a))


def reconstruct(image_dir, names, f_init, size, work):
    shutil.rmtree(work, ignore_errors=True)
    work.mkdir(parents=True)
    db, cpu = work / "database.db", pycolmap.Device.cpu
    reader = pycolmap.ImageReaderOptions(camera_model="SIMPLE_RADIAL",  # COLMAP pixel centres
                                         camera_params=f"{f_init},{size[0] / 2},{size[1] / 2},0")
    ext = pycolmap.FeatureExtractionOptions(num_threads=2, use_gpu=False)
    mat = pycolmap.FeatureMatchingOptions(num_threads=2, use_gpu=False)
    pycolmap.extract_features(db, image_dir, image_names=names, reader_options=reader,
                              camera_mode=pycolmap.CameraMode.SINGLE, extraction_options=ext,
                              device=cpu)
    ver = pycolmap.TwoViewGeometryOptions()
    ver.ransac.random_seed = 0
    pycolmap.match_exhaustive(db, matching_options=mat, verification_options=ver, device=cpu)
    opts = pycolmap.IncrementalPipelineOptions(num_threads=2, random_seed=0)
    # Walking-forward street: the default init rejects forward motion (max 0.95) and wants
    # 16 deg triangulation -> only a 2-image model.  Relax init, and the abs-pose thresholds
    # so that the weakly matched 28/29 register.
    m = opts.mapper
    m.init_max_forward_motion, m.init_min_tri_angle, m.init_min_num_inliers = 1.0, 4.0, 50
    m.abs_pose_min_num_inliers, m.abs_pose_min_inlier_ratio = 15, 0.1
    recs = pycolmap.incremental_mapping(db, image_dir, work / "sparse", options=opts)
    return max(recs.values(), key=lambda r: r.num_reg_images())


def fixed_focal_reproj(rec, f):
    """Mean reprojection error after BA with the focal held at f (observability check)."""
    r = pycolmap.Reconstruction(rec)
    cam = next(iter(r.cameras.values()))
    cam.params = np.r_[f, cam.params[1:3], 0.0]
    o = pycolmap.BundleAdjustmentOptions(refine_focal_length=False, print_summary=False)
    pycolmap.bundle_adjustment(r, o)
    return float(r.compute_mean_reprojection_error()), float(cam.params[3]), r


def angle_to_down(y_enu):  # angle (deg) between the mean camera y (down) axis and -U
    return float(np.degrees(np.arccos(-y_enu.mean(0)[2] / np.linalg.norm(y_enu.mean(0)))))


def check_distortion(cam):
    """Project points with COLMAP and with OpenCV (k1 = COLMAP k, pp - 0.5)."""
    f, cx, cy, k = cam.params
    rng = np.random.default_rng(0)
    X = np.c_[rng.uniform(-0.6, 0.6, (50, 2)), np.ones(50)] * rng.uniform(1, 20, (50, 1))
    uv_colmap = np.array([cam.img_from_cam(x) for x in X])
    K = np.array([[f, 0, cx - 0.5], [0, f, cy - 0.5], [0, 0, 1]])
    uv_cv, _ = cv2.projectPoints(X, np.zeros(3), np.zeros(3), K, np.array([k, 0, 0, 0, 0.0]))
    return K, float(np.abs(uv_cv.reshape(-1, 2) - (uv_colmap - 0.5)).max())


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    for k in ("--images", "--out"):
        ap.add_argument(k, required=True, type=Path)
    ap.add_argument("--work", default=Path("/tmp/lund/colmap"), type=Path)
    ap.add_argument("--refine-focal", action="store_true",
                    help="keep COLMAP's refined focal length (by default it is held at the EXIF value: in this "
                         "forward-moving sequence BA drifts it to ~750 px, implausible for an iPhone 4S, ~960-1000 px)")
    a = ap.parse_args()
    t0 = time.time()
    names = sorted(p.name for p in a.images.glob("*.jpg"))
    exif = {n: read_exif(a.images / n) for n in names}
    size = exif[names[0]][4]
    f_init = exif[names[0]][3] / 36.0 * max(size)

    lla = np.array([exif[n][:3] for n in names])
    to_ecef = Transformer.from_crs("EPSG:4979", "EPSG:4978", always_xy=True)
    ecef = np.c_[to_ecef.transform(lla[:, 1], lla[:, 0], lla[:, 2])]
    lat0, lon0, h0 = lla.mean(0)
    o = np.array(to_ecef.transform(lon0, lat0, h0))
    enu = {n: enu_rotation(lat0, lon0) @ (x - o) for n, x in zip(names, ecef)}

    rec = reconstruct(a.images, names, f_init, size, a.work)
    assert rec.num_cameras() == 1, "expected a single shared camera"
    f_refined = float(next(iter(rec.cameras.values())).params[0])
    err_fix, k_fix, rec_fixed = fixed_focal_reproj(rec, f_init)
    if not a.refine_focal:
        rec = rec_fixed
    cam = next(iter(rec.cameras.values()))
    K, dproj = check_distortion(cam)
    reg = {im.name: im for im in rec.images.values() if im.has_pose}
    rn = [n for n in names if n in reg]
    C, P = np.array([reg[n].projection_center() for n in rn]), np.array([enu[n] for n in rn])
    s7, R7, t7, res7, inl7 = ransac_similarity(C, P)
    rot = np.array([reg[n].cam_from_world().rotation.matrix().T for n in rn])  # world_from_cam
    X, Y = rot[:, :, 0], rot[:, :, 1]
    s, R, t, res, droll = deroll_similarity(s7, R7, t7, C, P, inl7, X)
    inl = inl7
    rms, rms7 = (float(np.sqrt((r[i] ** 2).mean())) for r, i in ((res, inl), (res7, inl7)))
    res_h = np.linalg.norm(P[:, :2] - (s * C @ R.T + t)[:, :2], axis=1)

    images = []
    for n in names:
        d = {"name": n, "exif_enu_m": enu[n].round(3).tolist(), "registered": n in reg}
        if n in reg:
            i = rn.index(n)
            wfc = reg[n].cam_from_world().inverse()
            T = np.r_[np.c_[R @ wfc.rotation.matrix(), s * R @ wfc.translation + t], [[0, 0, 0, 1]]]
            d.update(T_enu_from_cam=T.round(6).tolist(), residual_m=round(float(res[i]), 3),
                     residual_horizontal_m=round(float(res_h[i]), 3),
                     alignment_inlier=bool(inl[i]), num_points3D_seen=reg[n].num_points3D)
        images.append(d)
    up_angle, up_angle_7 = angle_to_down(Y @ R.T), angle_to_down(Y @ R7.T)
    roll7 = float(np.degrees(np.arcsin((X @ R7.T)[:, 2])).mean())
    roll = np.degrees(np.arcsin((X @ R.T)[:, 2]))  # camera x axis above the horizon
    out = {
        "origin": {"lat_deg": float(lat0), "lon_deg": float(lon0), "h_m": float(h0)},
        "camera": {"K": K.round(4).tolist(), "dist": [float(cam.params[3]), 0, 0, 0, 0],
                   "size_px": list(size)},
        "images": images,
        "similarity": {"scale": float(s), "R": R.tolist(), "t": t.tolist(), "rms_m": rms,
                       "max_residual_m": float(res.max()), "inliers": int(inl.sum()),
                       "up_angle_deg": up_angle, "deroll_deg": droll, "maps": "p_enu = scale * R @ p_colmap + t"},
        "similarity_7dof_diagnostic": {"scale": float(s7), "rms_m": rms7, "up_angle_deg": up_angle_7,
                                       "inliers": int(inl7.sum()), "max_residual_m": float(res7.max())},
        "reprojection_error_px": float(rec.compute_mean_reprojection_error()),
        "num_points3D": int(rec.num_points3D()),
        "focal_px": {"exif_initial": f_init, "colmap_refined": f_refined, "used": float(cam.params[0]),
                     "reproj_px_if_fixed_at_exif": err_fix, "k_if_fixed_at_exif": k_fix},
        "notes": [
            "SfM aligned to 10-m phone GPS: absolute accuracy a few m at best, relative cm-level.",
            "ENU origin = mean EXIF position; h_m = mean EXIF GPSAltitude used as ellipsoidal "
            "height as-is: the EXIF altitude datum is unknown (probably MSL; geoid ~35 m here).",
            "similarity_7dof_diagnostic: Umeyama on (E, N, EXIF alt), RANSAC over all triplets "
            "(15 m) + LS on inliers.  Centres are nearly collinear, so its roll about the track "
            f"rests on noisy altitude (cameras rolled {roll7:.1f} deg).  'similarity' = the same, "
            f"rotated {droll:.1f} deg about the track axis (through the inlier centroid) to make "
            "the camera x axes horizontal in the least-squares sense (no systematic roll).",
            f"residual_m is 3-D (incl. altitude), residual_horizontal_m E/N only; up_angle = mean "
            f"camera y vs -U; camera roll after alignment {roll.mean():.1f} +- {roll.std():.1f} deg.",
            "T_enu_from_cam: OpenCV camera axes (x right, y down, z forward), metres, ENU world.",
            "K: OpenCV pixels (top-left pixel centre (0,0)) = COLMAP principal point - 0.5; k1 = "
            f"COLMAP SIMPLE_RADIAL k (same definition; projection difference {dproj:.1e} px).",
            "Focal: BA moves it far from EXIF, but holding it at EXIF costs only "
            "reproj_px_if_fixed_at_exif -> weakly observable (forward motion); K is part of the "
            "reference, not truth.  Images 27-29 carry identical EXIF GPS (stale fix).",
            "Mapper relaxed for forward motion: init_max_forward_motion 1.0, init_min_tri_angle 4, "
            "init_min_num_inliers 50, abs_pose_min_num_inliers 15, abs_pose_min_inlier_ratio 0.1.",
        ],
    }
    a.out.parent.mkdir(parents=True, exist_ok=True)
    a.out.write_text(json.dumps(out, indent=1))
    print(f"registered {len(rn)}/{len(names)}, points3D {rec.num_points3D()}, reproj "
          f"{out['reprojection_error_px']:.3f} px; 7-DoF: scale {s7:.3f} RMS {rms7:.2f} m max "
          f"{res7.max():.2f} m up angle {up_angle_7:.1f}")
    print(f"focal: EXIF initial {f_init:.1f} px, COLMAP {cam.params[0]:.1f} px, k={cam.params[3]:.4f}"
          f"; fixed at EXIF: reproj {err_fix:.3f} px (k={k_fix:.4f}); cv/colmap diff {dproj:.1e} px")
    print(f"final: scale {s:.3f} inliers {inl.sum()}/{len(rn)} RMS {rms:.2f} m max {res.max():.2f} m "
          f"up angle {up_angle:.1f} deg, roll {roll.mean():.1f}+-{roll.std():.1f} deg")
    print("name   " + "".join(f"{c:>8s}" for c in "E_sfm N_sfm U_sfm E_gps N_gps U_gps res3d resEN".split()))
    Q = s * C @ R.T + t
    for n in names:
        i = rn.index(n) if n in reg else None
        v = [*Q[i], *enu[n], res[i], res_h[i]] if i is not None else [np.nan] * 3 + list(enu[n])
        flag = "  unregistered" if i is None else ("" if inl[i] else "  outlier")
        print(f"{n:7s}" + "".join(f"{x:8.2f}" for x in v) + flag)
    print(f"wrote {a.out}; runtime {time.time() - t0:.1f} s")


if __name__ == "__main__":
    main()
