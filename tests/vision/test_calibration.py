"""``mri3d calibrate`` (mri3d.vision.calibration): a stereo rig from chessboard pairs.

Oracles: a rendered board with known truth (two distorted cameras with known K, distortion and extrinsics,
the board at known poses: the images are ray-traced onto it, nothing from the calibration code), where the
focal lengths must come back to 0.2 %, the principal points to 2 px and the baseline to 0.5 %, and the
corners of a view the calibration never saw, triangulated with the calibrated rig, must be as far apart as
the board's grid says. On the real OpenCV chessboard set (../shared, skipped without it): the baseline
in squares that OpenCV's own stereoCalibrate gives (3.34, SOURCE.md), OpenCV's shipped intrinsics
(intrinsics.yml), the rectified y-parallax, and the views it drops, named.
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from conftest import shared

from mri3d.errors import InputError
from mri3d.ingest.manifest import Fields, read_rig
from mri3d.vision.calibration import Pattern, calibrate

SIZE = (640, 480)
K_L = np.array([[800.0, 0, 330.0], [0, 800.0, 245.0], [0, 0, 1]])
K_R = np.array([[805.0, 0, 318.0], [0, 805.0, 238.0], [0, 0, 1]])
D_L = np.array([-0.20, 0.08, 0.0005, -0.0003, 0.0])
D_R = np.array([-0.18, 0.06, -0.0002, 0.0004, 0.0])
T_LR = np.eye(4)                                          # right camera in the left camera's frame
T_LR[:3, :3] = cv2.Rodrigues(np.radians([0.5, -0.3, 0.2]).reshape(3, 1))[0]
T_LR[:3, 3] = [0.12, 0.001, -0.002]
PATTERN = Pattern(9, 6, 0.03)
PPSQ = 48                                                 # texture pixels per square


def texture() -> tuple[np.ndarray, float]:
    """The board (inner corners 9 x 6, so 10 x 7 squares) with one white square of margin, slightly blurred."""
    cols, rows = PATTERN.columns + 1, PATTERN.rows + 1
    squares = (np.add.outer(np.arange(rows + 2), np.arange(cols + 2)) % 2).astype(np.float32)
    squares[0, :] = squares[-1, :] = squares[:, 0] = squares[:, -1] = 1.0        # white margin
    img = np.kron(squares, np.ones((PPSQ, PPSQ), np.float32)) * 200 + 30
    return cv2.GaussianBlur(img, (0, 0), 1.0), -2.0 * PATTERN.square_m         # board x, y of the texture's edge


TEXTURE, EDGE_M = texture()
PIXELS = np.stack(np.meshgrid(np.arange(SIZE[0], dtype=np.float64), np.arange(SIZE[1], dtype=np.float64)),
                  -1).reshape(-1, 1, 2)


def render(K, dist, T_cam_from_board, rng) -> np.ndarray:
    """Each pixel's ray (undistorted to 1e-10) meets the board plane; the texture is read there."""
    xy = cv2.undistortPoints(PIXELS, K, dist, criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50,
                                                        1e-10)).reshape(-1, 2)
    H = np.column_stack([T_cam_from_board[:3, 0], T_cam_from_board[:3, 1], T_cam_from_board[:3, 3]])
    b = np.linalg.solve(H, np.column_stack([xy, np.ones(len(xy))]).T)           # board (X, Y, 1) up to scale
    X, Y = b[0] / b[2], b[1] / b[2]
    u = ((X - EDGE_M) / PATTERN.square_m * PPSQ - 0.5).astype(np.float32).reshape(SIZE[1], SIZE[0])
    v = ((Y - EDGE_M) / PATTERN.square_m * PPSQ - 0.5).astype(np.float32).reshape(SIZE[1], SIZE[0])
    img = cv2.remap(TEXTURE, u, v, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=230)
    return np.clip(img + rng.normal(0, 1.0, img.shape), 0, 255).astype(np.uint8)


def board_poses(n: int, rng) -> list[np.ndarray]:
    """Board poses in the left camera 0.55-0.85 m away, tilted up to 35 degrees, every corner seen by both."""
    poses = []
    corners = PATTERN.object_points().astype(np.float64)
    while len(poses) < n:
        T = np.eye(4)
        T[:3, :3] = cv2.Rodrigues(np.radians([rng.uniform(-35, 35), rng.uniform(-35, 35),
                                              rng.uniform(-10, 10)]).reshape(3, 1))[0]
        T[:3, 3] = [rng.uniform(-0.2, 0.05), rng.uniform(-0.12, 0.02), rng.uniform(0.55, 0.85)]
        ok = True
        for K, d, T_cam in ((K_L, D_L, T), (K_R, D_R, np.linalg.inv(T_LR) @ T)):
            px = cv2.projectPoints(corners, cv2.Rodrigues(T_cam[:3, :3])[0], T_cam[:3, 3], K, d)[0].reshape(-1, 2)
            ok &= bool(np.all((px > 25) & (px < np.array(SIZE) - 25)))
        if ok:
            poses.append(T)
    return poses


@pytest.fixture(scope="module")
def rendered(tmp_path_factory):
    """11 rendered pairs: 10 to calibrate on, the 11th held out; and a blank pair (no board)."""
    root = tmp_path_factory.mktemp("chessboard")
    rng = np.random.default_rng(20261222)
    poses = board_poses(11, rng)
    for k, T in enumerate(poses):
        folder = root / ("held" if k == 10 else "views")
        folder.mkdir(exist_ok=True)
        cv2.imwrite(str(folder / f"left{k:02d}.png"), render(K_L, D_L, T, rng))
        cv2.imwrite(str(folder / f"right{k:02d}.png"), render(K_R, D_R, np.linalg.inv(T_LR) @ T, rng))
    blank = np.full((SIZE[1], SIZE[0]), 128, np.uint8)
    cv2.imwrite(str(root / "views" / "left99.png"), blank)
    cv2.imwrite(str(root / "views" / "right99.png"), blank)
    return root


@pytest.fixture(scope="module")
def report(rendered):
    return calibrate(str(rendered / "views" / "left*.png"), str(rendered / "views" / "right*.png"), PATTERN)


def test_the_rendered_rig_comes_back(report):
    for side, K in (("left", K_L), ("right", K_R)):
        got = np.array(report["rig"]["cameras"][side]["K"])
        assert abs(got[0, 0] / K[0, 0] - 1) < 0.002 and abs(got[1, 1] / K[1, 1] - 1) < 0.002, (side, got)
        assert np.hypot(got[0, 2] - K[0, 2], got[1, 2] - K[1, 2]) < 2.0, (side, got)
    T = np.array(report["T_left_from_right"])
    assert abs(np.linalg.norm(T[:3, 3]) / np.linalg.norm(T_LR[:3, 3]) - 1) < 0.005
    angle = np.degrees(np.linalg.norm(cv2.Rodrigues(T[:3, :3] @ T_LR[:3, :3].T)[0]))
    assert angle < 0.1
    print(f"rendered rig: fx {report['rig']['cameras']['left']['K'][0][0]:.2f} (800), baseline "
          f"{report['baseline_m']:.5f} m (0.12002) +- {report['sigmas']['extrinsics']['baseline_m']:.5f}, "
          f"rotation error {angle:.3f} deg, RMS {report['rms_px']['stereo']:.3f} px, "
          f"y-parallax median {report['rectified_y_parallax_px']['median_abs']:.3f} px")
    assert report["rms_px"]["stereo"] < 0.3 and report["rectified_y_parallax_px"]["median_abs"] < 0.1
    # the jackknife sigma of the baseline is of the size of its actual error (not 10x smaller or larger)
    error = abs(report["baseline_m"] - np.linalg.norm(T_LR[:3, 3]))
    assert error < 4 * report["sigmas"]["extrinsics"]["baseline_m"] + 1e-5


def test_a_view_without_the_board_is_named_not_fatal(report):
    dropped = [v for v in report["views"] if not v["used"]]
    assert [Path(v["left"]).name for v in dropped] == ["left99.png"]
    assert "not found in the left and right image" in dropped[0]["reason"]
    assert report["views_used"] == 10 and report["views_dropped"] == 1


def test_corner_distances_of_a_held_out_view_match_the_grid(report, rendered):
    """Triangulated with the calibrated rig, the corners of a view it never saw: every neighbour distance
    and the board's diagonal against the grid."""
    L, R = report["rig"]["cameras"]["left"], report["rig"]["cameras"]["right"]
    T = np.array(report["T_left_from_right"])
    corners = []
    for side, cam in (("left", L), ("right", R)):
        img = cv2.imread(str(rendered / "held" / f"{side}10.png"), cv2.IMREAD_GRAYSCALE)
        found, c = cv2.findChessboardCorners(img, (9, 6))
        assert found
        c = cv2.cornerSubPix(img, c, (11, 11), (-1, -1), (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 100, 1e-3))
        corners.append(cv2.undistortPoints(c, np.array(cam["K"]), np.array(cam["dist"])).reshape(-1, 2))
    T_rl = np.linalg.inv(T)
    X = cv2.triangulatePoints(np.eye(3, 4), T_rl[:3], corners[0].T, corners[1].T)
    X = (X[:3] / X[3]).T.reshape(6, 9, 3)
    s = PATTERN.square_m
    neighbours = np.concatenate([np.linalg.norm(np.diff(X, axis=1), axis=2).ravel(),
                                 np.linalg.norm(np.diff(X, axis=0), axis=2).ravel()])
    diagonal = np.linalg.norm(X[-1, -1] - X[0, 0])
    err = neighbours - s
    # the stereo depth noise of a corner: Z^2 / (f B) * sigma_disparity, sigma_disparity = sqrt(2) * the RMS
    z = float(np.mean(X[..., 2]))
    sigma_z = z ** 2 / (L["K"][0][0] * report["baseline_m"]) * np.sqrt(2) * report["rms_px"]["stereo"]
    print(f"held-out corners at {z:.2f} m: neighbour distances {np.mean(neighbours) * 1e3:.3f} mm (30), RMS error "
          f"{np.sqrt(np.mean(err ** 2)) * 1e3:.3f} mm (depth noise {sigma_z * 1e3:.3f} mm); diagonal "
          f"{diagonal * 1e3:.2f} mm ({np.hypot(8, 5) * s * 1e3:.2f})")
    assert abs(np.mean(neighbours) - s) < 0.05e-3                     # the scale, over 93 neighbour pairs
    assert np.sqrt(np.mean(err ** 2)) < 3 * sigma_z                   # the scatter: what stereo depth noise allows
    assert abs(diagonal - np.hypot(8, 5) * s) < 0.5e-3


def test_the_rig_section_reads_as_a_manifest_rig(report):
    """Pasted into a manifest with the left camera's mount added, the rig parses and places the right camera."""
    rig = json.loads(json.dumps(report["rig"]))
    rig["cameras"]["left"]["T_imu_from_cam"] = np.eye(4).tolist()
    parsed = read_rig(Fields(rig, "rig"))
    right = parsed.cameras["right"]
    np.testing.assert_allclose(right.mounting.T_imu_from_cam, np.array(report["T_left_from_right"]), atol=1e-9)
    np.testing.assert_allclose(right.camera.K, np.array(report["rig"]["cameras"]["right"]["K"]))


def test_bad_input(rendered, tmp_path):
    with pytest.raises(InputError, match="matches no file"):
        calibrate(str(tmp_path / "left*.png"), str(rendered / "views" / "right*.png"), PATTERN)
    with pytest.raises(InputError, match="counts must agree"):
        calibrate(str(rendered / "views" / "left0*.png"), str(rendered / "views" / "right*.png"), PATTERN)
    with pytest.raises(InputError, match="at least 3"):
        calibrate(str(rendered / "views" / "left99.png"), str(rendered / "views" / "right99.png"), PATTERN)
    with pytest.raises(InputError):
        Pattern.parse("9-6", 0.03)
    with pytest.raises(InputError):
        Pattern.parse("9x6", -1.0)


def test_the_cli_writes_the_report(rendered, tmp_path):
    from click.testing import CliRunner

    from mri3d.cli import main

    out = tmp_path / "rig.json"
    result = CliRunner().invoke(main, ["calibrate", "--pattern", "9x6", "--square-m", "0.03", "--left",
                                       str(rendered / "views" / "left*.png"), "--right",
                                       str(rendered / "views" / "right*.png"), "--out", str(out), "--no-jackknife"])
    assert result.exit_code == 0, result.output
    assert "dropped" in result.output and "left99.png" in result.output
    written = json.loads(out.read_text())
    assert written["views_used"] == 10 and "extrinsics" not in written["sigmas"]


def test_opencv_chessboard_set():
    """The real OpenCV stereo set: 13 pairs, square size undocumented (0.025 m as its sample config says)."""
    data = shared("opencv_samples_stereo", "samples", "data")
    r = calibrate(str(data / "left[0-9]*.jpg"), str(data / "right[0-9]*.jpg"), Pattern(9, 6, 0.025))
    baseline_squares = r["baseline_m"] / 0.025
    fs = cv2.FileStorage(str(data / "intrinsics.yml"), cv2.FILE_STORAGE_READ)
    M1 = fs.getNode("M1").mat()
    fx = r["rig"]["cameras"]["left"]["K"][0][0]
    print(f"OpenCV set: baseline {baseline_squares:.3f} squares (OpenCV stereoCalibrate from scratch: 3.34), "
          f"fx {fx:.2f} px (intrinsics.yml {M1[0, 0]:.2f}), rectified y-parallax median "
          f"{r['rectified_y_parallax_px']['median_abs']:.3f} px, dropped "
          f"{[Path(v['left']).name + ': ' + v['reason'] for v in r['views'] if not v['used']]}")
    assert abs(baseline_squares - 3.34) < 0.02
    assert abs(fx / M1[0, 0] - 1) < 0.005
    assert r["rectified_y_parallax_px"]["median_abs"] < 0.15
    assert r["views_used"] >= 11
    # OpenCV's own stereo calibration of the same views in one joint adjustment (intrinsics and extrinsics
    # together, the same 5-coefficient model) instead of our camera-by-camera fit: the same rig within 0.5 %
    from mri3d.vision.calibration import find_corners

    board = Pattern(9, 6, 0.025)
    obj, left, right = [], [], []
    for v in r["views"]:
        if v["used"]:
            corners = [find_corners(cv2.imread(v[side], cv2.IMREAD_GRAYSCALE), board) for side in ("left", "right")]
            obj.append(board.object_points())
            left.append(corners[0])
            right.append(corners[1])
    K0 = cv2.initCameraMatrix2D(obj, left, (640, 480), 0)
    K1 = cv2.initCameraMatrix2D(obj, right, (640, 480), 0)
    rms, A, _, B, _, _, T, _, _ = cv2.stereoCalibrate(obj, left, right, K0, np.zeros(5), K1, np.zeros(5), (640, 480),
                                                      flags=cv2.CALIB_USE_INTRINSIC_GUESS)
    print(f"OpenCV joint stereoCalibrate: RMS {rms:.3f} px, fx {A[0, 0]:.2f} / {B[0, 0]:.2f}, baseline "
          f"{np.linalg.norm(T):.5f} m; ours {fx:.2f} / {r['rig']['cameras']['right']['K'][0][0]:.2f}, "
          f"{r['baseline_m']:.5f} m")
    assert abs(r["baseline_m"] / np.linalg.norm(T) - 1) < 0.005
    assert abs(fx / A[0, 0] - 1) < 0.005 and abs(r["rig"]["cameras"]["right"]["K"][0][0] / B[0, 0] - 1) < 0.005
