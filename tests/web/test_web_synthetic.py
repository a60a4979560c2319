"""The measuring page against exact truth: `mri3d serve` on fixtures/reloc_synthetic, five rectified stereo pairs
rendered from tests/synthetic/scene.py's street (tests/synthetic/far_drive.py) and stored with their exact poses.

Known world points on the scene's textured surfaces are projected into pair 1's left image with the true pose;
the test clicks those pixels in the browser and compares the page's answers with the truth: the point the
true left camera sees at the pixel the page sent (the ray cast into the scene), its ECEF coordinates, and the
true distance between two of them.
"""

from __future__ import annotations

import re

import numpy as np
import pytest

from mri3d.frames.geodesy import LocalFrame

from .browser import browser_missing
from .test_web_page import click_pixel, last, open_pair, view_of

pytestmark = [pytest.mark.browser, pytest.mark.skipif(browser_missing() is not None, reason=str(browser_missing()))]

PAIR = 1
ORIGIN = (49.0, 8.4, 150.0)  # far_drive.manifest's ENU origin (lat, lon, h)
CLOSE_M = 0.05               # "within a few cm": the points are 5-6 m away (disparity about 33 px)


def world_points(scene) -> dict[str, np.ndarray]:
    """Named ENU points on textured surfaces in front of pair 1: two on the near box's side facing the track,
    one on the ground (the street's plane, up = -1.6 m)."""
    side = next(s for s in scene.surfaces if s.name == "box1_side1")
    on_side = lambda s, q: side.origin + s * side.axis_a + q * side.axis_b  # s along the face, q up it
    return {"box high": on_side(0.8, 1.9), "box low": on_side(0.7, 0.4),
            "ground": np.array([4.6, -1.0, scene.info["ground_up"]])}


def pixel_of(K, T_enu_from_cam, X) -> np.ndarray:
    x = T_enu_from_cam[:3, :3].T @ (X - T_enu_from_cam[:3, 3])
    assert x[2] > 0
    uvw = K @ x
    return uvw[:2] / uvw[2]


@pytest.fixture
def truth_of_pair(synthetic_drive):
    _, truth, scene = synthetic_drive
    K = np.array(truth["K"])
    T = np.array(truth["pairs"][PAIR - 1]["T_enu_from_left"])
    points = world_points(scene)
    pixels = {}
    for name, X in points.items():
        uv = pixel_of(K, T, X)
        w, h = truth["size_px"]
        assert 0 <= uv[0] < w and 0 <= uv[1] < h, (name, uv)
        seen, idx = scene.hit_points(K, T, [uv])
        assert idx[0] >= 0 and np.linalg.norm(seen[0] - X) < 1e-9, (name, "hidden")  # the point itself is seen
        pixels[name] = uv
    return scene, K, T, points, pixels


def seen_at(scene, K, T, px) -> np.ndarray:
    """The exact scene point the true left camera sees at pixel px (the ray cast into the scene)."""
    X, idx = scene.hit_points(K, T, [px])
    assert idx[0] >= 0
    return X[0]


def check_point(answer: dict, X_true: np.ndarray, frame: LocalFrame) -> np.ndarray:
    """The answer's ENU and ECEF points within 3 sigma (per ENU axis) and within CLOSE_M of the truth; the error."""
    e = np.array(answer["position"]["enu_m"]) - X_true
    sigma = np.array(answer["sigma_enu_m"])
    assert np.all(np.abs(e) <= 3 * sigma), (e, sigma)
    assert np.linalg.norm(e) < CLOSE_M, e
    ecef_true = (frame.T_ecef_from_enu @ np.append(X_true, 1.0))[:3]
    e_ecef = np.array(answer["position"]["ecef_m"]) - ecef_true
    assert np.linalg.norm(e_ecef) == pytest.approx(np.linalg.norm(e), abs=1e-3)  # the same point in ECEF
    assert np.linalg.norm(e_ecef) <= 3 * np.linalg.norm(sigma)
    return e


def test_clicked_points_are_the_true_points_within_their_sigma(synthetic_tab, synthetic_server, truth_of_pair):
    scene, K, T, points, pixels = truth_of_pair
    frame = LocalFrame(*ORIGIN)
    page = open_pair(synthetic_tab, PAIR)
    scale = view_of(page, "left-image")["scale"]
    errors = {}
    for n, (name, uv) in enumerate(pixels.items(), start=1):
        click_pixel(page, "left-image", *uv)
        answer, request = last(page, "measurement", "point", count=n)
        assert request["pair_id"] == PAIR
        assert request["left_px"] == pytest.approx(uv, abs=max(1.0 / scale, 0.5))  # the pixel clicked
        # the truth is the point seen at the pixel sent; the chosen world point is within a click of it
        X_true = seen_at(scene, K, T, request["left_px"])
        assert np.linalg.norm(X_true - points[name]) < 0.05
        errors[name] = check_point(answer, X_true, frame)
        # and the page shows it: the point's latitude and its sigmas
        text = page.inner_text("[data-role=result]")
        assert f"{answer['position']['lat_deg']:.8f}" in text and f"{answer['sigma_enu_m'][0]:.3f}" in text
    print({k: np.round(v, 4).tolist() for k, v in errors.items()})
    assert page.locator("[data-role=map] path.mri3d-point").count() == len(pixels)


def test_a_distance_between_two_known_points_is_the_true_distance(synthetic_tab, truth_of_pair):
    scene, K, T, _, pixels = truth_of_pair
    page = open_pair(synthetic_tab, PAIR)
    page.check("input[name=mode][value=distance]")
    for n, name in enumerate(("box high", "ground"), start=1):
        click_pixel(page, "left-image", *pixels[name])
        page.wait_for_function("n => document.querySelectorAll('[data-kind=point]').length >= n", arg=n)
    answer, request = last(page, "measurement", "distance")
    a_true = seen_at(scene, K, T, request["a"]["left_px"])
    b_true = seen_at(scene, K, T, request["b"]["left_px"])
    d_true = np.linalg.norm(b_true - a_true)
    assert abs(answer["distance_m"] - d_true) <= 3 * answer["sigma_distance_m"], (answer["distance_m"], d_true)
    assert abs(answer["distance_m"] - d_true) < CLOSE_M
    dh_true = b_true[2] - a_true[2]
    assert abs(answer["height_difference_m"] - dh_true) <= 3 * answer["sigma_height_difference_m"]
    assert abs(answer["height_difference_m"] - dh_true) < CLOSE_M
    print(f"distance {answer['distance_m']:.4f} ± {answer['sigma_distance_m']:.4f} m, true {d_true:.4f} m; "
          f"dh {answer['height_difference_m']:.4f} ± {answer['sigma_height_difference_m']:.4f} m, true {dh_true:.4f} m")
    assert f"{answer['distance_m']:.3f} ± {answer['sigma_distance_m']:.3f} m" in page.inner_text("[data-role=result]")


def test_the_map_draws_the_true_headings_from_the_listing(synthetic_tab, synthetic_server, synthetic_drive):
    """The five left cameras with their heading ticks and ellipses, from the images listing alone; the listing's
    yaw is the true optical axis's."""
    _, truth, _ = synthetic_drive
    requests = []
    synthetic_tab.page.on("request", lambda r: requests.append(r.url))
    page = synthetic_tab.open("/")
    page.wait_for_selector("[data-role=map][data-ready=true]")
    m = page.locator("[data-role=map]")
    n = len(truth["pairs"])
    assert m.locator("path.mri3d-camera").count() == m.locator("path.mri3d-camera-ellipse-heading").count() == n
    assert m.locator("path.mri3d-camera-ellipse").count() == n
    assert not [u for u in requests if "/api/v1/images/" in u]  # no request per image
    items = synthetic_server.get("/api/v1/images?limit=1000")["items"]
    lefts = sorted((im for im in items if im["camera"] == "left"), key=lambda im: im["time_since_origin_s"])
    ticks = [re.findall(r"-?[\d.]+", d) for d in
             m.locator("path.mri3d-camera-ellipse-heading").evaluate_all("ps => ps.map((p) => p.getAttribute('d'))")]
    for im, p, tick in zip(lefts, truth["pairs"], ticks):  # cameras in id order = drive order here
        axis = np.array(p["T_enu_from_left"])[:3, 2]
        true_yaw = np.degrees(np.arctan2(axis[1], axis[0]))
        assert im["yaw_deg"] == pytest.approx(true_yaw, abs=1e-9)
        assert im["pose_source"] == "imported"
        x1, y1, x2, y2 = map(float, tick[:4])  # "M x1 y1 L x2 y2" in screen pixels (y down; Mercator is conformal)
        assert np.degrees(np.arctan2(-(y2 - y1), x2 - x1)) == pytest.approx(true_yaw, abs=1.0)
    assert page.locator("[data-role=pose-legend]").get_attribute("data-adjusted") == "0"
