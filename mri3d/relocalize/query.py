"""Relocalise a new photo against the stored images: the images as a GPS where there is none (Liu et al.).

1. Decode the photo, read its EXIF (:mod:`mri3d.sources.exif`: focal length, GNSS), extract SIFT.
2. Retrieve the ``retrieve`` stored images whose VLAD vectors are nearest (:mod:`mri3d.relocalize.retrieval`,
   FAISS), of which the best ``MATCH_TOP`` (one image per stereo pair) are matched; with a position prior (given, or the photo's EXIF GNSS) only images within its radius
   (R*Tree) are searched.
3. Match the photo with the landmarks of each candidate (RootSIFT, ratio test, mutual check): every
   match is a 2D-3D correspondence with a stored landmark (:mod:`mri3d.relocalize.index`).
4. Spatial verification: PnP RANSAC per candidate, in retrieval order, stopping after
   ``EARLY_STOP_AFTER`` when the place is clear, else going on to ``MATCH_TOP``. The candidate with most inliers fixes the place;
   candidates whose own PnP centre agrees with it join; a candidate that verifies as well elsewhere
   (look-alike places) makes the answer a refusal, not a guess.
5. PnP RANSAC on the joined correspondences, then the least-squares resection
   (:func:`mri3d.adjustment.resection.resect`) on the inliers, re-selecting inliers with the refined pose and
   dropping the blunders data snooping flags. The focal length is estimated with the pose unless the
   caller gives the camera (the EXIF focal, when present, is the starting value instead of a search).

Covariance (ENU, e n u theta_e theta_n theta_u), the sum of its parts, each returned under
``covariance_parts``:

- ``photo_keypoints``: sigma^2 (A'A)^-1 of the resection, with sigma^2 the a-posteriori variance of the
  residuals less what the landmarks' own covariances put into them (never below 0.3 px);
- ``landmarks``: the landmarks' image-noise covariances (:mod:`mri3d.relocalize.landmarks`; a far stereo landmark's
  sigma along its ray is the stereo depth sigma Z^2 / (f B) sqrt(2) sigma_px, metres at 30-50 m from a
  0.57 m baseline) propagated through the resection (``pose_covariance_from_points``), independent
  between landmarks;
- ``stored_poses``: the error of the stored poses the landmarks hang from, common to all landmarks of one
  stored image or pair (a rigid shift and turn of that part of the map), propagated the same way.
  ``covariance_subparts.stored_poses_attitude`` is the share of it due to the stored attitudes alone (not
  added again): what a reference sharing the stored poses' GNSS position error still sees.

Without a given camera a fourth part, ``principal_point``, propagates the principal point assumed at
the image centre with a sigma of 1 % of the longer side (Strecha's is 16 px, 0.5 %, off centre).

Every photo keypoint, photo pixel and landmark counts once (:func:`_gather`; OpenCV's SIFT gives a
keypoint once per dominant orientation, and :func:`mri3d.vision.features.extract` keeps one per pixel): copies
counted as independent inliers made the covariance too small, and an earlier version multiplied the two
observation parts by 2^2 to make up for it. With the copies gone, the factor (OBSERVATION_INFLATION)
is calibrated on real photos and reported on others it never saw (bench/relocalize_eval.py,
``observation_factor``): fitted to a mean position NEES of 3 on the even-numbered Strecha fountain-P11
photos (true K, the other ten stored with their cameras, whose accuracy the source does not state:
assumed 1 mm and 0.001 deg; an error of theirs beyond that is absorbed here): 2.1; on the odd-numbered ones it gives a
mean NEES of 1.8, all five inside the 95 % ellipsoid (factor 1: 4.5, four of five). On synthetic renders
with 2 grey levels of noise and exact stored poses factor 1 is right (bench/relocalize_far.py's drive,
seed 2031, 24 photos: mean NEES 3.6, 96 % inside the 95 % ellipsoid), so there 2.1 is conservative
(tests/relocalize/test_relocalize.py pins that on fixtures/reloc_synthetic): what the factor stands for is in real
images and not in white noise, the errors of neighbouring keypoints that are correlated (the
perspective change between views moves SIFT keypoints alike) and do not average out.

Refusal when the map's parts disagree: every agreeing candidate with ``min_inliers`` of the final
inliers is resected alone (focal length estimated and principal point part added as for the joint
answer), and its camera centre compared with the joint one against its own covariance (chi2, 3 dof);
beyond CONSISTENCY_CHI2 (99.9 %) the joint covariance cannot be trusted and the answer is a refusal
with the figures (e.g. a stored pose off by more than its declared sigma).

A given camera whose focal length the inliers contradict (by more than 3 % and 5 sigma) is refused.
"""

from __future__ import annotations

import io
import warnings
from dataclasses import dataclass

import cv2
import numpy as np

from mri3d.adjustment.errors import DegenerateGeometry, InvalidInput
from mri3d.adjustment.resection import (
    pose_covariance_from_points,
    pose_covariance_from_principal_point,
    projected_point_variance,
    resect,
)
from mri3d.catalog import project_frame
from mri3d.db.store import Store
from mri3d.errors import GeometryError, InputError, PayloadTooLargeError, UnsupportedMediaError
from mri3d.frames.geodesy import near_box
from mri3d.measure.rays import load_camera
from mri3d.quality.resection import check_dist, pose_report
from mri3d.relocalize.retrieval import index_for, vlad
from mri3d.sources.exif import camera_from_exif, read_exif
from mri3d.vision.features import RATIO, extract, match
from mri3d.vision.rectification import undistorted_pixels

MAX_PIXELS = 60_000_000     # a photo larger than this (width x height, read from its header) is refused undecoded
QUERY_MAX_SIDE_PX = 1024     # the photo's features are extracted at most this large (SIFT is half the query time)
QUERY_MAX_FEATURES = 4000    # and at most this many
MATCH_TOP = 6                # most retrieved stored poses (a pair counts once) whose landmarks are matched
EARLY_STOP_AFTER = 3         # ... and fewest, when the place is clear by then:
STRONG_INLIERS = 3           # the best verified has this many times min_inliers, >= 2 agree, no rival elsewhere
FOCAL_GUESS = 1.2            # focal length guess without EXIF, in units of the longer image side
PNP_THRESHOLD_PX = 3.0       # RANSAC reprojection threshold, in feature pixels
MIN_VERIFIED = 12            # PnP inliers for a candidate to count as verified
AGREE_M = 3.0                # verified candidates whose PnP centres are this close (or 10 % of the depth) agree
AMBIGUOUS_RATIO = 0.5        # a disagreeing candidate with this fraction of the best's inliers: refuse
MAX_RMS_PX = 3.0             # refuse a pose whose sigma0 exceeds this, in feature pixels
MIN_SPREAD = 0.02            # refuse when the inliers' convex hull covers less of the photo than this
PRIOR_RADIUS_M = 100.0       # search radius around an EXIF GNSS position (phone GNSS: 5-50 m)
IMAGE_SIGMA_FLOOR_PX = 0.3   # smallest noise assumed for the photo's keypoints, feature pixels
PRINCIPAL_POINT_SIGMA = 0.01  # of the longer side: where an uncalibrated photo's principal point may be
OBSERVATION_INFLATION = 2.1  # sigma factor on the two observation parts, calibrated on real photos (docstring)
CONSISTENCY_CHI2 = 16.27     # chi2_3 at 99.9 %: one candidate's own centre this far from the joint one is refused
FOCAL_MISMATCH = 0.03        # a given focal length off by more than this (and 5 sigma) is refused


@dataclass
class Candidate:
    image_id: int
    score: float                     # VLAD cosine
    query_index: np.ndarray          # (m,) photo keypoints
    xyz: np.ndarray                  # (m, 3) landmarks, ENU metres
    cov: np.ndarray                  # (m, 3, 3) their image-noise covariances, m^2
    reference: object                # the stored pose the landmarks hang from (pair id or image id)
    inliers: int = 0                 # PnP RANSAC inliers of this candidate alone
    centre: np.ndarray | None = None  # its PnP camera centre, ENU metres


def image_size(image_bytes: bytes, max_pixels: int = MAX_PIXELS) -> tuple[int, int]:
    """(width, height) in pixels from the file's header, without decoding it (Pillow opens lazily).

    A decompression bomb (a 1 MB PNG declaring 50000 x 50000 pixels would take gigabytes and minutes to
    decode) is refused here: PayloadTooLargeError over ``max_pixels``; UnsupportedMediaError when the
    header is not one of an image format Pillow knows."""
    from PIL import Image, UnidentifiedImageError

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", Image.DecompressionBombWarning)
            with Image.open(io.BytesIO(image_bytes)) as im:   # reads the header only
                w, h = im.size
    except Image.DecompressionBombError as exc:   # Pillow's own cap (2 x its MAX_IMAGE_PIXELS)
        raise PayloadTooLargeError(f"declares more pixels than {max_pixels}: {exc}", "photo") from exc
    except (UnidentifiedImageError, OSError, ValueError, SyntaxError) as exc:
        raise UnsupportedMediaError("is not an image file mri3d reads (JPEG, PNG, TIFF, ...)", "photo") from exc
    if w * h > max_pixels:
        raise PayloadTooLargeError(f"is {w} x {h} = {w * h} pixels, more than the {max_pixels} allowed", "photo")
    return w, h


def _decode(image_bytes) -> np.ndarray:
    try:
        data = bytes(image_bytes)
        buf = np.frombuffer(data, np.uint8)
    except TypeError as exc:
        raise InputError("must be the bytes of an image file", "photo") from exc
    if buf.size:
        image_size(data)   # before any decoding
    img = cv2.imdecode(buf, cv2.IMREAD_GRAYSCALE) if buf.size else None
    if img is None:
        raise UnsupportedMediaError("is not an image OpenCV can decode (JPEG, PNG, TIFF, ...)", "photo")
    return img


def _exif(image_bytes: bytes):
    """The photo's EXIF, or None when Pillow cannot read a file OpenCV could decode."""
    try:
        return read_exif(image_bytes)
    except InputError:
        return None


def _query_camera(camera, exif, size) -> tuple[np.ndarray, np.ndarray, str]:
    """(K, dist, source) with source 'given', 'exif' (start value, refined) or 'guess' (searched)."""
    w, h = size
    if camera is None:
        from_exif = camera_from_exif(exif) if exif is not None else None
        if from_exif is not None and (exif.width_px, exif.height_px) == (w, h):
            return np.array(from_exif["K"], float), np.zeros(5), "exif"
        f = FOCAL_GUESS * max(w, h)
        return np.array([[f, 0, (w - 1) / 2], [0, f, (h - 1) / 2], [0, 0, 1.0]]), np.zeros(5), "guess"
    try:
        K = np.asarray(camera["K"], float).reshape(3, 3)
    except (KeyError, TypeError, ValueError, AttributeError) as exc:
        raise InputError("needs K (3x3) and optionally dist", "camera") from exc
    dist = check_dist(camera.get("dist", [0, 0, 0, 0, 0]))
    if not (np.all(np.isfinite(K)) and np.all(np.isfinite(dist)) and K[0, 0] > 0 and K[1, 1] > 0):
        raise InputError("K and dist must be finite, with positive focal lengths", "camera")
    return K, dist, "given"


def _prior_ids(store: Store, prior: dict) -> list[int]:
    try:
        lat, lon = float(prior["lat_deg"]), float(prior["lon_deg"])
        radius = float(prior.get("radius_m", PRIOR_RADIUS_M))
    except (KeyError, TypeError, ValueError) as exc:
        raise InputError("needs lat_deg, lon_deg and optionally radius_m", "prior") from exc
    if not (-90 <= lat <= 90 and -180 <= lon <= 180 and 0 < radius < 1e6):
        raise InputError("lat_deg in [-90, 90], lon_deg in [-180, 180], 0 < radius_m < 1e6", "prior")
    return [r["id"] for r in store.image_ids(bbox=near_box(lat, lon, radius))]


def _candidate(store: Store, cam, score: float, desc: np.ndarray, ratio: float) -> Candidate | None:
    """The photo's matches with the landmarks of one stored image (``cam``: its StoredCamera)."""
    lms = store.get_landmarks(cam.image_id)
    feats = store.get_features(cam.image_id)
    if lms is None or feats is None or len(lms[0]) < 2:
        return None
    idx, xyz, cov = lms
    pairs = match(desc, feats[1][idx], ratio)
    return Candidate(cam.image_id, score, pairs[:, 0], xyz[pairs[:, 1]], cov[pairs[:, 1]], _reference(cam))


def _reference(cam) -> tuple[str, int]:
    """The stored pose a stored image's landmarks hang from: its pair's, else its own."""
    return ("pair", cam.pair_id) if cam.pair_id is not None else ("image", cam.image_id)


def _one_per_pose(store: Store, hits: list[tuple[int, float]]) -> list[tuple[object, float]]:
    """(StoredCamera, score) of the first MATCH_TOP hits, one image per stereo pair (both hold the same
    landmarks)."""
    out, seen = [], set()
    for image_id, score in hits:
        cam = load_camera(store, image_id)
        if _reference(cam) not in seen:
            seen.add(_reference(cam))
            out.append((cam, score))
    return out[:MATCH_TOP]


def _pnp(X, px, K, dist, threshold, iterations=1000):
    if len(X) < 6:
        return False, None, None, None
    centre = X.mean(axis=0)
    ok, rvec, tvec, inl = cv2.solvePnPRansac((X - centre).astype(np.float64), px.astype(np.float64), K, dist,
                                             iterationsCount=iterations, reprojectionError=float(threshold),
                                             confidence=0.9999, flags=cv2.SOLVEPNP_EPNP)
    if not ok or inl is None:
        return False, None, None, None
    R_cam_from_enu = cv2.Rodrigues(rvec)[0]
    return True, inl.ravel(), centre - R_cam_from_enu.T @ tvec.ravel(), R_cam_from_enu


def _focal_search(X, px, K, threshold) -> np.ndarray:
    """K with the focal length (0.4 to 4 times the guess's image side) whose PnP RANSAC has most inliers."""
    def inliers(f):
        Kf = K.copy()
        Kf[0, 0] = Kf[1, 1] = f
        ok, inl, _, _ = _pnp(X, px, Kf, None, threshold, 300)
        return 0 if not ok else len(inl)

    side = K[0, 0] / FOCAL_GUESS
    best = max(side * np.geomspace(0.4, 4.0, 25), key=inliers)
    f = max(best * np.geomspace(0.95, 1.05, 11), key=inliers)
    out = K.copy()
    out[0, 0] = out[1, 1] = f
    return out


def _verify_one(c: Candidate, kp, K, dist, threshold) -> None:
    ok, inl, centre, _ = _pnp(c.xyz, kp[c.query_index], K, dist, threshold, 500)
    c.inliers, c.centre = (len(inl), centre) if ok else (0, None)


def _clear(cands: list[Candidate], min_inliers: int) -> bool:
    """True when the candidates so far decide the place: a strong verified best and no rival elsewhere."""
    verified = sorted([c for c in cands if c.inliers >= MIN_VERIFIED], key=lambda c: -c.inliers)
    if len(cands) < EARLY_STOP_AFTER or not verified or verified[0].inliers < STRONG_INLIERS * min_inliers:
        return False
    near, far = _agreeing(verified)
    return len(near) >= 2 and not far


def _match_and_verify(store, hits, desc, kp, K, dist, camera_source, threshold, ratio, min_inliers, project_id):
    """Candidates in retrieval order, each matched and verified by PnP, until the place is clear
    (EARLY_STOP_AFTER at least) or MATCH_TOP are done; K (with a searched focal length when guessed)."""
    cands, pending, focal_known = [], [], camera_source != "guess"
    for cam, score in _one_per_pose(store, hits):
        if cam.project_id != project_id:
            continue
        c = _candidate(store, cam, score, desc, ratio)
        if c is None:
            continue
        cands.append(c)
        pending.append(c)
        if not focal_known and len(c.xyz) >= min_inliers:
            K, focal_known = _focal_search(c.xyz, kp[c.query_index], K, threshold), True
        if focal_known:
            for p in pending:
                _verify_one(p, kp, K, dist, threshold)
            pending = []
            if _clear(cands, min_inliers):
                break
    return cands, K


def _agreeing(verified: list[Candidate]) -> tuple[list[Candidate], list[Candidate]]:
    best = verified[0]
    depth = float(np.median(np.linalg.norm(best.xyz - best.centre, axis=1)))
    limit = max(AGREE_M, 0.1 * depth)
    near = [c for c in verified if np.linalg.norm(c.centre - best.centre) <= limit]
    far = [c for c in verified if np.linalg.norm(c.centre - best.centre) > limit]
    return near, far


def _hull_fraction(px: np.ndarray, size) -> float:
    if len(px) < 3:
        return 0.0
    return float(cv2.contourArea(cv2.convexHull(px.astype(np.float32)))) / float(size[0] * size[1])


def _stored_pose_factor(store: Store, refs: list, X: np.ndarray, attitude_only: bool = False) -> np.ndarray:
    """F (3n, 6 m) with F F' the landmarks' covariance from the m stored poses they hang from; with
    ``attitude_only`` from their attitude errors alone (position block and its correlations zeroed)."""
    keys = sorted(set(refs))
    F = np.zeros((3 * len(X), 6 * len(keys)))
    for k, key in enumerate(keys):
        kind, ref_id = key
        image_id = store.get_pair(ref_id)["left_image_id"] \
            if kind == "pair" else ref_id
        cam = load_camera(store, image_id)
        cov = 0.5 * (cam.covariance + cam.covariance.T)
        if attitude_only:
            cov = np.pad(cov[3:, 3:], ((3, 0), (3, 0)))
        w, V = np.linalg.eigh(cov)
        S = V * np.sqrt(np.clip(w, 0, None))
        rows = np.array([j for j, r in enumerate(refs) if r == key])
        d = X[rows] - cam.T_enu_from_cam[:3, 3]
        L = np.zeros((len(rows), 3, 6))                 # dX_j = dc - [X_j - c]x dtheta
        L[:, :, :3] = np.eye(3)
        L[:, 0, 4], L[:, 0, 5], L[:, 1, 5] = d[:, 2], -d[:, 1], d[:, 0]
        L[:, 1, 3], L[:, 2, 3], L[:, 2, 4] = -d[:, 2], d[:, 1], -d[:, 0]
        block = np.einsum("nij,jk->nik", L, S)
        for a in range(3):
            F[3 * rows + a, 6 * k:6 * k + 6] = block[:, a, :]
    return F


def relocalize(store: Store, image_bytes, camera: dict | None = None, prior: dict | None = None,
               use_exif: bool = True, retrieve: int = 10, min_inliers: int = 20, ratio: float = RATIO,
               sigma_px: float = 1.0, max_side_px: int = QUERY_MAX_SIDE_PX) -> dict:
    """The pose of a new photo from the stored landmarks (see the module docstring).

    ``camera`` {K, dist} in the photo's full-resolution pixels, or None (EXIF focal or estimated);
    ``prior`` {lat_deg, lon_deg, radius_m} narrows the search, by default the photo's EXIF GNSS.
    Raises InputError (field 'photo', 'camera' or 'prior') for bad input, GeometryError when no
    trustworthy pose can be given (too few inliers, poor geometry, look-alike places), with the figures.
    """
    if not (isinstance(retrieve, int) and retrieve >= 1):
        raise InputError("must be an integer >= 1", "retrieve")
    gray = _decode(image_bytes)
    h, w = gray.shape[:2]
    exif = _exif(bytes(image_bytes)) if use_exif else None
    K, dist, camera_source = _query_camera(camera, exif, (w, h))
    prior_source = "given" if prior is not None else None
    if prior is None and exif is not None and exif.has_gnss():
        prior, prior_source = {"lat_deg": exif.lat_deg, "lon_deg": exif.lon_deg, "radius_m": PRIOR_RADIUS_M}, "exif"
    qscale = max(1.0, max(w, h) / max_side_px)
    threshold = PNP_THRESHOLD_PX * qscale
    kp, desc = extract(gray, max_side_px, QUERY_MAX_FEATURES)
    if len(kp) < min_inliers:
        raise GeometryError(f"the photo has {len(kp)} keypoints, fewer than the {min_inliers} inliers needed", "photo")
    allowed = _prior_ids(store, prior) if prior is not None else None
    if allowed is not None and not allowed:
        raise GeometryError(f"no stored image within {prior.get('radius_m', PRIOR_RADIUS_M):g} m of the prior "
                            f"position ({prior_source}); pass no prior to search everywhere", "prior")
    hits = index_for(store, save=False).search(vlad(desc), retrieve, allowed)  # a request does not write it
    if not hits:
        raise GeometryError("no stored image has a retrieval vector (run `mri3d index`)", "photo")
    project_id = load_camera(store, hits[0][0]).project_id
    cands, K = _match_and_verify(store, hits, desc, kp, K, dist, camera_source, threshold, ratio, min_inliers,
                                 project_id)
    matched = [{"image_id": c.image_id, "retrieval_score": round(c.score, 4), "matches": int(len(c.xyz)),
                "verified_inliers": int(c.inliers)} for c in cands]
    best_matches = max((len(c.xyz) for c in cands), default=0)
    if best_matches < min_inliers:
        raise GeometryError(f"too few matches: the best of {len(cands)} retrieved images shares {best_matches} "
                            f"landmarks with the photo, {min_inliers} needed", "photo")
    verified = sorted([c for c in cands if c.inliers >= MIN_VERIFIED], key=lambda c: -c.inliers)
    if not verified:
        raise GeometryError(f"no retrieved image verifies geometrically (best {best_matches} matches, "
                            f"fewer than {MIN_VERIFIED} PnP inliers in each)", "photo")
    near, far = _agreeing(verified)
    rival = [c for c in far if c.inliers >= max(min_inliers, AMBIGUOUS_RATIO * verified[0].inliers)]
    if rival:
        d = float(np.linalg.norm(rival[0].centre - verified[0].centre))
        raise GeometryError(f"ambiguous: image {verified[0].image_id} ({verified[0].inliers} inliers) and image "
                            f"{rival[0].image_id} ({rival[0].inliers} inliers) place the photo {d:.1f} m apart "
                            "(look-alike places" + (", or the given camera is wrong)" if camera_source == "given"
                                                    else ")"), "photo")
    return _solve(store, near, kp, K, dist, camera_source, threshold, qscale, (w, h), min_inliers, sigma_px,
                  project_id, {"matched_images": matched, "keypoints": int(len(kp)), "camera_source": camera_source,
                               "prior": None if prior is None else {**prior, "source": prior_source}})


def _covariance_parts(store, K, r, X, C_lm, refs, estimate_focal, qscale) -> dict:
    """The pose covariance in three parts (see the module docstring), each (6, 6) ENU."""
    T_enu_from_cam = r.T_world_from_cam
    landmark_px2 = float(np.mean(projected_point_variance(K, T_enu_from_cam, X, C_lm)))
    image_px2 = max((IMAGE_SIGMA_FLOOR_PX * qscale) ** 2, r.sigma0_px ** 2 - landmark_px2)
    return {
        "photo_keypoints": r.covariance * (image_px2 / r.sigma0_px ** 2),
        "landmarks": pose_covariance_from_points(K, T_enu_from_cam, X, Sigma_X=C_lm, estimate_focal=estimate_focal),
        "stored_poses": pose_covariance_from_points(K, T_enu_from_cam, X, estimate_focal=estimate_focal,
                                                    factor=_stored_pose_factor(store, refs, X)),
    }


def _stored_attitude_part(store, K, r, X, refs, estimate_focal) -> np.ndarray:
    """(6, 6) ENU: the share of ``stored_poses`` due to the stored poses' attitude alone (their position block
    zeroed). A reference that shares the stored poses' GNSS position error (the query frame's own GPS/INS pose)
    does not share this: a stored camera turned by d_theta moves a photo d metres from it by d_theta x d."""
    return pose_covariance_from_points(K, r.T_world_from_cam, X, estimate_focal=estimate_focal,
                                       factor=_stored_pose_factor(store, refs, X, attitude_only=True))


def _total(parts: dict) -> np.ndarray:
    """The pose covariance (6, 6) ENU from its parts (the model the module docstring states)."""
    return OBSERVATION_INFLATION ** 2 * (parts["photo_keypoints"] + parts["landmarks"]) + parts["stored_poses"] \
        + parts.get("principal_point", 0.0)


def _check_candidates_agree(store, near, K, uv, X, C_lm, used, refs, r, estimate_focal, pp_sigma_px, qscale,
                            sigma_px, min_inliers) -> list[dict]:
    """Each agreeing candidate with ``min_inliers`` of the final inliers resected alone, from the joint pose; its
    camera centre against the joint one, chi2 = d' C_i^-1 d with C_i its own covariance (same model, its own
    inliers and stored pose; the joint answer's error is left out, so the test errs towards answering). Raises
    GeometryError when one exceeds CONSISTENCY_CHI2: the map's parts disagree about where the photo is by more
    than the covariance allows, so the joint covariance cannot be trusted either. Returns the figures."""
    out = []
    if len(near) < 2:
        return out
    key = {ref: k for k, ref in enumerate(dict.fromkeys(refs))}
    ref_of = np.array([key[x] for x in refs])             # the stored pose of each gathered row, as an integer
    for c in near:
        rows = used & (ref_of == key.get(c.reference, -1))
        if rows.sum() < min_inliers or rows.sum() == used.sum():
            continue
        try:
            ri = resect(K, uv[rows], X[rows], sigma_px=sigma_px * qscale, T_init=r.T_world_from_cam,
                        estimate_focal=estimate_focal)
        except (DegenerateGeometry, InvalidInput):
            continue
        parts = _covariance_parts(store, K, ri, X[rows], C_lm[rows], [c.reference] * int(rows.sum()), estimate_focal,
                                  qscale)
        if pp_sigma_px is not None:
            parts["principal_point"] = pose_covariance_from_principal_point(K, ri.T_world_from_cam, X[rows],
                                                                            pp_sigma_px, estimate_focal)
        d = ri.T_world_from_cam[:3, 3] - r.T_world_from_cam[:3, 3]
        chi2 = float(d @ np.linalg.solve(_total(parts)[:3, :3], d))
        out.append({"image_id": c.image_id, "inliers": int(rows.sum()), "offset_m": float(np.linalg.norm(d)),
                    "chi2": chi2})
        if chi2 > CONSISTENCY_CHI2:
            raise GeometryError(f"the agreeing images disagree beyond their covariance: image {c.image_id} alone "
                                f"({int(rows.sum())} inliers) places the photo {np.linalg.norm(d):.2f} m from the "
                                f"joint answer, chi2 {chi2:.1f} > {CONSISTENCY_CHI2} (3 dof, 99.9 %)", "photo")
    return out


def _check_given_focal(K, uv, X, r, qscale) -> None:
    """Refuse when the photo's inliers contradict the given focal length (a wrong K gives a confident wrong pose)."""
    try:
        free = resect(K, uv, X, sigma_px=qscale, T_init=r.T_world_from_cam, estimate_focal=True)
    except (DegenerateGeometry, InvalidInput):
        return
    f, f_free = float(K[0, 0]), float(free.focal_px)
    sigma_f = float(free.focal_sigma_px or 0.0)
    if abs(f_free - f) > max(FOCAL_MISMATCH * f, 5.0 * sigma_f):
        raise GeometryError(f"the given camera does not fit this photo: its focal length is {f:.1f} px, the "
                            f"inliers say {f_free:.1f} +- {sigma_f:.1f} px", "camera")


def _gather(near: list[Candidate], kp):
    """(photo keypoint indices, landmarks (n, 3), their covariances (n, 3, 3), references) of the agreeing
    candidates, each photo keypoint, photo pixel and landmark counted once: a pixel with two keypoints (an older
    database's or photo's SIFT orientation copies) or a landmark matched twice is one measurement, not two."""
    seen_q, seen_px, seen_x, q, X, C, refs = set(), set(), set(), [], [], [], []
    for c in near:
        for qi, x, cv in zip(c.query_index, c.xyz, c.cov):
            px, key = tuple(np.round(kp[int(qi)], 2)), tuple(np.round(x, 6))
            if int(qi) in seen_q or px in seen_px or key in seen_x:
                continue
            seen_q.add(int(qi))
            seen_px.add(px)
            seen_x.add(key)
            q.append(int(qi))
            X.append(x)
            C.append(cv)
            refs.append(c.reference)
    return np.array(q), np.array(X), np.array(C), refs


def _solve(store, near, kp, K, dist, camera_source, threshold, qscale, size, min_inliers, sigma_px, project_id, info):
    q_idx, X, C_lm, refs = _gather(near, kp)
    px_raw = kp[q_idx].astype(float)
    estimate_focal = camera_source != "given"
    ok, inl, _, _ = _pnp(X, px_raw, K, dist, threshold, 2000)
    n_inl = 0 if not ok else len(inl)
    figures = f"{len(q_idx)} correspondences from {len(near)} agreeing images"
    if n_inl < min_inliers:
        raise GeometryError(f"{n_inl} PnP inliers, fewer than {min_inliers}: {figures}", "photo")
    uv = undistorted_pixels(px_raw, K, dist)
    sel = np.zeros(len(q_idx), bool)
    sel[inl] = True
    T_enu_from_cam_start, r = None, None
    for _ in range(6):
        if sel.sum() < min_inliers:
            break
        try:
            r = resect(K, uv[sel], X[sel], sigma_px=sigma_px * qscale, T_init=T_enu_from_cam_start,
                       estimate_focal=estimate_focal)
        except (DegenerateGeometry, InvalidInput) as exc:
            raise GeometryError(f"the resection failed ({exc}): {int(sel.sum())} inliers, {figures}", "photo") from exc
        used = sel.copy()
        if estimate_focal and r.focal_px:
            scale = r.focal_px / K[0, 0]
            K = K.copy()
            K[:2, :2] *= scale
            uv = undistorted_pixels(px_raw, K, dist)
        T_enu_from_cam = r.T_world_from_cam
        R_cam_from_enu = T_enu_from_cam[:3, :3].T
        proj, _ = cv2.projectPoints(X, cv2.Rodrigues(R_cam_from_enu)[0], -R_cam_from_enu @ T_enu_from_cam[:3, 3],
                                    K, dist)
        err = np.linalg.norm(proj.reshape(-1, 2) - px_raw, axis=1)
        new = (err < threshold) & ((X - T_enu_from_cam[:3, 3]) @ T_enu_from_cam[:3, 2] > 0)
        new[np.flatnonzero(used)[list(r.blunders)]] = False
        T_enu_from_cam_start = T_enu_from_cam
        if np.array_equal(new, used):
            break
        sel = new
    if r is None or used.sum() < min_inliers:
        raise GeometryError(f"{int(sel.sum())} inliers after refinement, fewer than {min_inliers}: {figures}", "photo")
    n_inl = int(used.sum())
    spread = _hull_fraction(px_raw[used], size)
    if spread < MIN_SPREAD:
        raise GeometryError(f"the {n_inl} inliers cover {100 * spread:.2f} % of the photo, less than "
                            f"{100 * MIN_SPREAD:.0f} %: poor geometry ({figures})", "photo")
    if r.sigma0_px > MAX_RMS_PX * qscale:
        raise GeometryError(f"reprojection rms {r.sigma0_px:.2f} px over {n_inl} inliers exceeds "
                            f"{MAX_RMS_PX * qscale:.2f} px ({figures})", "photo")
    if camera_source == "given":
        _check_given_focal(K, uv[used], X[used], r, qscale)
    used_refs = [refs[j] for j in np.flatnonzero(used)]
    parts = _covariance_parts(store, K, r, X[used], C_lm[used], used_refs, estimate_focal, qscale)
    if camera_source != "given":   # the principal point of an uncalibrated photo is assumed at the centre
        parts["principal_point"] = pose_covariance_from_principal_point(
            K, r.T_world_from_cam, X[used], PRINCIPAL_POINT_SIGMA * max(size), estimate_focal)
    cov = _total(parts)
    pp_sigma_px = PRINCIPAL_POINT_SIGMA * max(size) if "principal_point" in parts else None
    consistency = _check_candidates_agree(store, near, K, uv, X, C_lm, used, refs, r, estimate_focal, pp_sigma_px,
                                          qscale, sigma_px, min_inliers)
    frame = project_frame(store, project_id)
    return {
        **pose_report(frame, r.T_world_from_cam, cov), "project_id": int(project_id),
        "covariance_parts": {k: v.tolist() for k, v in parts.items()},
        "covariance_subparts": {"stored_poses_attitude": _stored_attitude_part(
            store, K, r, X[used], used_refs, estimate_focal).tolist()},
        "covariance_model": f"{OBSERVATION_INFLATION:g}^2 (photo_keypoints + landmarks) + stored_poses"
                            + (" + principal_point" if "principal_point" in parts else ""),
        "candidate_consistency": consistency,
        "dop": r.dop, "inliers": n_inl, "correspondences": int(len(q_idx)), "inlier_spread": spread,
        "reprojection_rms_px": float(r.sigma0_px), "variance_factor": float(r.sigma0),
        "focal_px": float(K[0, 0]), "focal_sigma_px": r.focal_sigma_px, "focal_estimated": estimate_focal,
        "agreeing_images": [c.image_id for c in near], **info,
    }
