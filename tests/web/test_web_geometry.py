"""The page's epipolar geometry for cameras with lens distortion, in the real page against OpenCV.

For a pair that is not rectified and whose cameras have distortion, the page undistorts the clicked left pixel
(window.mri3dPage.undistortPoint), forms its ray and draws the epipolar *curve* in the right image: points along the
ray from 0.5 m to the vanishing point projected with the right camera's K and distortion (projectPoint,
epipolarCurve). Checked here: undistortion against cv2.undistortPoints (iterated to convergence), projection against
cv2.projectPoints, and the true projections of points on the ray against the page's polyline; and that the curve is
what the right image shows after a click.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from .browser import browser_missing

cv2 = pytest.importorskip("cv2")

pytestmark = [pytest.mark.browser, pytest.mark.skipif(browser_missing() is not None, reason=str(browser_missing()))]

SIZE = (1280, 720)
K_L = [[800.0, 0.0, 640.0], [0.0, 810.0, 360.0], [0.0, 0.0, 1.0]]
K_R = [[780.0, 0.0, 630.0], [0.0, 790.0, 350.0], [0.0, 0.0, 1.0]]
DIST = [-0.3, 0.1, 1e-3, -5e-4, 0.01]  # k1 k2 p1 p2 k3: strong barrel distortion
RATIONAL = [-0.3, 0.1, 1e-3, -5e-4, 0.01, 0.05, -0.02, 0.01]  # k1 k2 p1 p2 k3 k4 k5 k6
CONVERGED = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 200, 1e-12)  # cv2.undistortPoints' default: 5 steps
DEPTHS = [0.5, 0.7, 1.0, 1.5, 2.0, 3.0, 5.0, 8.0, 13.0, 20.0, 35.0, 60.0, 100.0, 300.0, 1000.0]


def made_up_pair(dist_l=DIST, dist_r=DIST) -> tuple[dict, np.ndarray, np.ndarray]:
    """A pair whose right camera is rotated 5 deg about y and 3 deg about x and offset in all axes: (pair JSON as the
    API gives it, R and t with x_r = R x_l + t)."""
    a, b = math.radians(5), math.radians(3)
    Ry = np.array([[math.cos(a), 0, math.sin(a)], [0, 1, 0], [-math.sin(a), 0, math.cos(a)]])
    Rx = np.array([[1, 0, 0], [0, math.cos(b), -math.sin(b)], [0, math.sin(b), math.cos(b)]])
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = Ry @ Rx, [0.6, 0.05, -0.1]  # T_left_from_right
    cam = lambda K, d: {"K": K, "dist": list(d), "size_px": list(SIZE), "rectified": False}  # noqa: E731
    pair = {"id": 1, "T_left_from_right": T.tolist(), "left": {"camera": cam(K_L, dist_l)},
            "right": {"camera": cam(K_R, dist_r)}}
    T_rl = np.linalg.inv(T)
    return pair, T_rl[:3, :3], T_rl[:3, 3]


def cv_undistort(K, dist, px) -> np.ndarray:
    """Normalised undistorted (x, y) of raw pixels, cv2.undistortPoints iterated to convergence."""
    return cv2.undistortPoints(np.asarray(px, float).reshape(-1, 1, 2), np.array(K), np.array(dist),
                               criteria=CONVERGED).reshape(-1, 2)


def cv_project(K, dist, X, R=np.eye(3), t=np.zeros(3)) -> np.ndarray:
    rvec, _ = cv2.Rodrigues(np.asarray(R, float))
    uv, _ = cv2.projectPoints(np.asarray(X, float).reshape(-1, 1, 3), rvec, np.asarray(t, float), np.array(K),
                              np.array(dist))
    return uv.reshape(-1, 2)


def to_px(K, xy) -> np.ndarray:
    K = np.asarray(K)
    return np.column_stack([K[0, 0] * xy[:, 0] + K[0, 1] * xy[:, 1] + K[0, 2], K[1, 1] * xy[:, 1] + K[1, 2]])


def distance_to_polylines(p, lines) -> float:
    best = math.inf
    for line in lines:
        P = np.asarray(line, float)
        a, b = P[:-1], P[1:]
        ab = b - a
        s = np.clip(np.einsum("ij,ij->i", p - a, ab) / np.maximum(np.einsum("ij,ij->i", ab, ab), 1e-300), 0, 1)
        best = min(best, float(np.min(np.linalg.norm(a + s[:, None] * ab - p, axis=1))))
    return best


def inside(uv) -> bool:
    return -0.5 <= uv[0] <= SIZE[0] - 0.5 and -0.5 <= uv[1] <= SIZE[1] - 0.5


@pytest.mark.parametrize("dist", [DIST, RATIONAL], ids=["k1-k3", "rational"])
def test_undistortion_and_projection_equal_opencv(tab, dist):
    page = tab.open("/")
    rng = np.random.default_rng(7)
    # (a) undistortion of 20 random pixels (corners included) = cv2.undistortPoints, to 1e-3 px
    px = np.vstack([rng.uniform([-0.5, -0.5], [SIZE[0] - 0.5, SIZE[1] - 0.5], (16, 2)),
                    [[-0.5, -0.5], [SIZE[0] - 0.5, -0.5], [-0.5, SIZE[1] - 0.5], [SIZE[0] - 0.5, SIZE[1] - 0.5]]])
    for K in (K_L, K_R):
        ours = np.array(page.evaluate("([K, d, px]) => px.map((p) => window.mri3dPage.undistortPoint(K, d, p))",
                                      [K, dist, px.tolist()]))
        theirs = cv_undistort(K, dist, px)
        # OpenCV converged: its undistorted points project back onto the raw pixels
        back = cv_project(K, dist, np.column_stack([theirs, np.ones(len(theirs))]))
        assert np.abs(back - px).max() < 1e-6
        assert np.abs(to_px(K, ours) - to_px(K, theirs)).max() < 1e-3
    # (b) projection of points in front of the camera = cv2.projectPoints, to 1e-3 px
    X = rng.uniform([-6, -3.5, 5], [6, 3.5, 12], (40, 3))
    for K in (K_L, K_R):
        ours = np.array(page.evaluate("([K, d, X]) => X.map((x) => window.mri3dPage.projectPoint(K, d, x))",
                                      [K, dist, X.tolist()]))
        assert np.abs(ours - cv_project(K, dist, X)).max() < 1e-3


def test_epipolar_curve_holds_the_true_projections_of_the_ray(tab):
    page = tab.open("/")
    pair, R, t = made_up_pair()
    rng = np.random.default_rng(11)
    clicks = np.vstack([rng.uniform([20, 20], [SIZE[0] - 20, SIZE[1] - 20], (6, 2)), [[1250.0, 25.0], [1250.0, 700.0]]])
    for click in clicks:
        lines = page.evaluate("([p, px, s]) => window.mri3dPage.epipolarCurve(p, px, s)",
                              [pair, click.tolist(), list(SIZE)])
        assert lines, f"no curve for {click}"
        for line in lines:  # clipped to the image
            assert all(-0.5 - 1e-6 <= u <= SIZE[0] - 0.5 + 1e-6 and -0.5 - 1e-6 <= v <= SIZE[1] - 0.5 + 1e-6
                       for u, v in line)
        # (c) points on the clicked pixel's ray (OpenCV's undistortion) at several depths and at infinity,
        # projected by OpenCV into the right image: on the page's polyline within 0.5 px
        ray = np.array([*cv_undistort(K_L, DIST, [click])[0], 1.0])
        X = np.array([d * ray for d in DEPTHS])
        X = X[(X @ R.T + t)[:, 2] > 0.05]
        uv = cv_project(K_R, DIST, X, R, t)
        vanishing = cv_project(K_R, DIST, [R @ ray], np.eye(3))[0]
        seen = [p for p in [*uv, vanishing] if inside(p)]
        assert len(seen) >= 3, (click, uv)
        for p in seen:
            assert distance_to_polylines(p, lines) < 0.5, (click, p)
    # a ray the right camera does not see (its left corner is out of the right view): no curve
    ray = np.array([*cv_undistort(K_L, DIST, [[30.0, 25.0]])[0], 1.0])
    assert not any(inside(p) for p in cv_project(K_R, DIST, np.array([d * ray for d in DEPTHS]), R, t))
    assert page.evaluate("([p, px, s]) => window.mri3dPage.epipolarCurve(p, px, s)", [pair, [30.0, 25.0], list(SIZE)]) == []
    # the distortion matters: the straight line of F (distortion ignored) misses the true projections by pixels
    click = clicks[-1]
    F = np.array(page.evaluate("p => window.mri3dPage.fundamental(p)", pair))
    ray = np.array([*cv_undistort(K_L, DIST, [click])[0], 1.0])
    uv = [p for p in cv_project(K_R, DIST, np.array([d * ray for d in DEPTHS]), R, t) if inside(p)]
    line = F @ [*click, 1.0]
    assert max(abs(line @ [*p, 1.0]) / math.hypot(line[0], line[1]) for p in uv) > 5


def test_which_epipolar_the_page_uses(tab):
    """Rectified: the same row; not rectified without distortion: the line of F; with distortion: the curve."""
    page = tab.open("/")
    px = [400.0, 300.0]
    epi = lambda p: page.evaluate("([p, px, s]) => window.mri3dPage.epipolar(p, px, s)",  # noqa: E731
                                  [p, px, list(SIZE)])
    plain, _, _ = made_up_pair([0.0] * 5, [0.0] * 5)
    F = np.array(page.evaluate("p => window.mri3dPage.fundamental(p)", plain))
    got = epi(plain)
    assert got["type"] == "line" and np.allclose(got["abc"], F @ [*px, 1.0])
    # an all-zero dist curve lies on the line of F (the same geometry drawn the general way)
    lines = page.evaluate("([p, px, s]) => window.mri3dPage.epipolarCurve(p, px, s)", [plain, px, list(SIZE)])
    line = F @ [*px, 1.0]
    assert max(abs(line @ [u, v, 1.0]) / math.hypot(line[0], line[1]) for ln in lines for u, v in ln) < 1e-6
    rectified = json.loads(json.dumps(plain))
    rectified["left"]["camera"]["rectified"] = rectified["right"]["camera"]["rectified"] = True
    assert epi(rectified) == {"type": "line", "abc": [0, 1, -px[1]]}
    distorted, _, _ = made_up_pair()
    got = epi(distorted)
    assert got["type"] == "curve" and len(got["lines"]) >= 1 and len(got["lines"][0]) > 10


def test_the_right_image_shows_the_curve_after_a_click(tab, web_server):
    """The Karlsruhe pair given made-up distortion (and declared not rectified) on its way to the page: after a
    click the right image is drawn over, in the epipolar line's colour, along the page's curve."""
    from .test_web_page import PAIR, TEXTURED, click_pixel, page_point

    stored = web_server.get(f"/api/v1/pairs/{PAIR}")
    fake = json.loads(json.dumps(stored))
    for side in ("left", "right"):
        fake[side]["camera"]["dist"] = DIST
        fake[side]["camera"]["rectified"] = False
    tab.page.route(f"**/api/v1/pairs/{PAIR}", lambda r: r.fulfill(status=200, content_type="application/json",
                                                                  body=json.dumps(fake)))
    page = tab.open(f"/?pair={PAIR}")
    page.wait_for_selector(f"[data-role=pair-view][data-pair-id='{PAIR}'][data-ready=true]")
    click_pixel(page, "left-image", *TEXTURED[0])
    page.wait_for_selector("[data-role=measurement][data-kind=point], [data-role=refusal]:not([hidden])",
                           timeout=60_000)
    size = fake["right"]["camera"]["size_px"]
    lines = page.evaluate("([p, px, s]) => window.mri3dPage.epipolarCurve(p, px, s)", [fake, list(TEXTURED[0]), size])
    assert lines
    box = page.locator("[data-role=right-image]").bounding_box()
    pts = [p for ln in lines for p in ln[:: max(1, len(ln) // 12)]]
    hits = 0
    for u, v in pts:
        x, y = page_point(page, "right-image", u, v)
        x, y = int(x - box["x"]), int(y - box["y"])
        if not (4 <= x < box["width"] - 4 and 4 <= y < box["height"] - 4):
            continue
        data = page.evaluate("""([x, y]) => Array.from(document.querySelector('[data-role=right-image]')
            .getContext('2d').getImageData(x - 4, y - 4, 9, 9).data)""", [x, y])
        rgba = np.array(data).reshape(-1, 4)
        hits += bool(np.any((rgba[:, 2].astype(int) - rgba[:, 0] > 80) & (rgba[:, 1] > 150)))  # #4dd0e1
    assert hits >= 0.8 * len(pts), (hits, len(pts))
