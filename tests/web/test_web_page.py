"""The measuring page (issue 13) in Chromium: map, pair view, measuring by clicks, relocalising, audit.

Every page must request nothing from another origin and log no console error (the `tab` fixture checks both
after each test). Screenshots for the README are written to $MRI3D_SCREENSHOTS (docs/screenshots for the README), else a temporary folder.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from .browser import browser_missing, save_screenshot

pytestmark = [pytest.mark.browser, pytest.mark.skipif(browser_missing() is not None, reason=str(browser_missing()))]

PAIR = 1
TEXTURED = [(420.0, 270.0), (790.0, 150.0)]  # pixels of pair 1's left image that the matcher accepts
WEAK = (600.0, 300.0)  # refused: "weak match" on the road
FAILED_422 = r"Failed to load resource: the server responded with a status of 422"


def view_of(page, role: str) -> dict:
    return json.loads(page.locator(f"[data-role={role}]").get_attribute("data-view"))


def page_point(page, role: str, u: float, v: float) -> tuple[float, float]:
    """The page coordinate (CSS px) of image pixel (u, v)'s centre in the canvas `role`, from its published view."""
    box = page.locator(f"[data-role={role}]").bounding_box()
    view = view_of(page, role)
    return (box["x"] + view["offset_x"] + (u + 0.5) * view["scale"],
            box["y"] + view["offset_y"] + (v + 0.5) * view["scale"])


def click_pixel(page, role: str, u: float, v: float) -> None:
    page.mouse.click(*page_point(page, role, u, v))


def open_pair(tab, pair_id: int = PAIR):
    page = tab.open(f"/?pair={pair_id}")
    page.wait_for_selector(f"[data-role=pair-view][data-pair-id='{pair_id}'][data-ready=true]")
    return page


def last(page, role: str, kind: str | None = None, count: int = 1):
    """The last `[data-role=role]` (of `kind`) once there are `count` of them: (answer, request)."""
    sel = f"[data-role={role}]" + (f"[data-kind={kind}]" if kind else "")
    page.wait_for_function("([s, n]) => document.querySelectorAll(s).length >= n", arg=[sel, count], timeout=60_000)
    node = page.locator(sel).last
    return json.loads(node.get_attribute("data-json")), json.loads(node.get_attribute("data-request") or "null")


def project(image: dict, ecef) -> np.ndarray:
    """Pixel (u, v) of an ECEF point in a stored image (rectified Karlsruhe: no distortion)."""
    T = np.array(image["T_ecef_from_cam"])
    x = T[:3, :3].T @ (np.asarray(ecef) - T[:3, 3])
    uvw = np.array(image["camera"]["K"]) @ x
    return uvw[:2] / uvw[2]


# ---- the map --------------------------------------------------------------------------------------------------


def test_map_shows_tracks_cameras_headings_and_ellipses(tab, web_server):
    page = tab.open("/")
    page.wait_for_selector("[data-role=map][data-ready=true]")
    n_left = sum(1 for im in web_server.get("/api/v1/images?limit=1000")["items"] if im["camera"] == "left")
    m = page.locator("[data-role=map]")
    assert m.locator("path.mri3d-track").count() == 1  # one drive
    assert m.locator("path.mri3d-camera").count() == n_left == 10
    assert m.locator("path.mri3d-camera-ellipse").count() == n_left
    assert m.locator("path.mri3d-camera-ellipse-heading").count() == n_left
    # every pose is direct (GNSS/INS): drawn as such, and the legend says no camera is adjusted
    assert m.locator("path.mri3d-camera.mri3d-pose-direct").count() == n_left
    assert m.locator("path.mri3d-pose-adjusted").count() == 0
    legend = page.locator("[data-role=pose-legend]")
    assert legend.get_attribute("data-sources") == "direct" and legend.get_attribute("data-adjusted") == "0"
    assert "adjusted pose" in legend.inner_text()
    track = m.locator("path.mri3d-track").bounding_box()
    box = m.bounding_box()
    assert track["width"] > 0.3 * box["width"]  # fitted to the drive
    assert box["x"] <= track["x"] and track["x"] + track["width"] <= box["x"] + box["width"] + 1
    # pairs listed; a search by place narrows them (pair 1's left camera, 1 m)
    page.wait_for_selector("[data-role=pair-list] li")
    assert page.locator("[data-role=pair-list] li").count() == 10
    p1 = web_server.get(f"/api/v1/pairs/{PAIR}")["left"]["position"]
    page.fill("[data-role=search-near]", f"{p1['lat_deg']},{p1['lon_deg']}")
    page.fill("[data-role=search-radius]", "1")
    page.click("[data-role=pair-search] button[type=submit]")
    page.wait_for_function("() => document.querySelectorAll('[data-role=pair-list] li').length === 1")
    assert page.locator("[data-role=pair-list] li").get_attribute("data-pair-id") == str(PAIR)
    # no basemap unless configured
    assert page.locator(".leaflet-tile").count() == 0
    assert page.locator("body").get_attribute("data-basemap") == ""
    page.fill("[data-role=search-near]", "")
    page.click("[data-role=search-clear]")
    page.wait_for_function("() => document.querySelectorAll('[data-role=pair-list] li').length === 10")
    save_screenshot(page, "map")
    # a camera on the map opens its pair (the third camera of the drive: pair 3)
    page.locator("[data-role=map] path.mri3d-camera").nth(2).click()
    page.wait_for_selector("[data-role=pair-view][data-pair-id='3'][data-ready=true]")
    assert "pair=3" in page.url


# ---- the pair view --------------------------------------------------------------------------------------------


def test_images_are_shown_whole_fitted_and_centred_beside_the_map(tab, web_server):
    page = open_pair(tab)
    pair = web_server.get(f"/api/v1/pairs/{PAIR}")
    for role in ("left-image", "right-image"):
        check_fitted(page, pair, role)
    # 1280x800: the map beside the images, both images in the window, no sideways scrolling
    assert page.evaluate("document.documentElement.scrollWidth") <= 1280
    map_box = page.locator("[data-role=map]").bounding_box()
    left = page.locator("[data-role=left-image]").bounding_box()
    assert left["x"] >= map_box["x"] + map_box["width"]
    assert left["y"] + left["height"] <= 800 and page.locator("[data-role=right-image]").bounding_box()["y"] < 800


def check_fitted(page, pair: dict, role: str) -> None:
    w, h = pair["left" if role == "left-image" else "right"]["camera"]["size_px"]
    view = view_of(page, role)
    box = page.locator(f"[data-role={role}]").bounding_box()
    assert (view["image_width"], view["image_height"]) == (w, h) and view["fitted"]
    dw, dh = w * view["scale"], h * view["scale"]
    assert dw / dh == pytest.approx(w / h, rel=1e-9)  # aspect kept
    assert dw <= box["width"] + 1e-6 and dh <= box["height"] + 1e-6  # whole
    assert dw == pytest.approx(box["width"], abs=0.5) or dh == pytest.approx(box["height"], abs=0.5)  # fitted
    assert view["offset_x"] == pytest.approx((box["width"] - dw) / 2, abs=0.5)  # centred
    assert view["offset_y"] == pytest.approx((box["height"] - dh) / 2, abs=0.5)
    # the image really is drawn there: the centre is not the letterbox colour, the letterbox is
    def pixel(x, y):
        return page.evaluate("""([role, x, y]) => Array.from(document.querySelector(`[data-role=${role}]`)
            .getContext('2d').getImageData(x, y, 1, 1).data)""", [role, int(x), int(y)])[:3]

    letterbox = [0x20, 0x24, 0x2B]
    assert pixel(box["width"] / 2, box["height"] / 2) != letterbox
    if view["offset_y"] >= 2:
        assert pixel(box["width"] / 2, view["offset_y"] / 2) == letterbox
    if view["offset_x"] >= 2:
        assert pixel(view["offset_x"] / 2, box["height"] / 2) == letterbox


def test_wheel_zooms_drag_pans_escape_cancels_f_fits(tab):
    page = open_pair(tab)
    fitted = view_of(page, "left-image")
    x, y = page_point(page, "left-image", 672, 186)
    page.mouse.move(x, y)
    page.mouse.wheel(0, -400)
    page.wait_for_function("() => !JSON.parse(document.querySelector('[data-role=left-image]').dataset.view).fitted")
    zoomed = view_of(page, "left-image")
    assert zoomed["scale"] > 1.5 * fitted["scale"]
    u0 = (x - page.locator("[data-role=left-image]").bounding_box()["x"] - zoomed["offset_x"]) / zoomed["scale"] - 0.5
    assert u0 == pytest.approx(672, abs=1)  # zoomed about the cursor
    page.mouse.down()
    page.mouse.move(x + 60, y + 20, steps=4)
    panned = view_of(page, "left-image")
    assert panned["offset_x"] == pytest.approx(zoomed["offset_x"] + 60, abs=1)
    page.keyboard.press("Escape")  # cancels the drag: back where it started
    assert view_of(page, "left-image")["offset_x"] == pytest.approx(zoomed["offset_x"], abs=1e-6)
    page.mouse.up()
    assert page.locator("[data-role=measurement]").count() == 0  # a cancelled drag is no click
    page.mouse.move(x + 50, y + 10, steps=4)
    page.mouse.down()
    page.mouse.move(x + 110, y + 30, steps=4)
    page.mouse.up()
    assert view_of(page, "left-image")["offset_x"] == pytest.approx(zoomed["offset_x"] + 60, abs=1)
    assert page.locator("[data-role=measurement]").count() == 0  # a drag is no click either
    page.keyboard.press("f")
    again = view_of(page, "left-image")
    assert again["fitted"] and again["scale"] == pytest.approx(fitted["scale"])


def test_two_finger_pinch_zooms_about_the_fingers(tab):
    page = open_pair(tab)
    fitted = view_of(page, "left-image")
    box = page.locator("[data-role=left-image]").bounding_box()
    cx, cy = box["x"] + box["width"] / 2, box["y"] + box["height"] / 2
    page.evaluate("""([cx, cy]) => {
        const c = document.querySelector('[data-role=left-image]');
        const ev = (type, id, x) => c.dispatchEvent(new PointerEvent(type, { pointerId: id, clientX: x, clientY: cy,
            button: type === 'pointermove' ? -1 : 0, pointerType: 'touch', isPrimary: id === 1, bubbles: true }));
        ev('pointerdown', 1, cx - 20); ev('pointerdown', 2, cx + 20);
        ev('pointermove', 1, cx - 60); ev('pointermove', 2, cx + 60);
        ev('pointerup', 1, cx - 60); ev('pointerup', 2, cx + 60);
    }""", [cx, cy])
    pinched = view_of(page, "left-image")
    assert pinched["scale"] == pytest.approx(3 * fitted["scale"], rel=1e-6)  # fingers 40 px apart, then 120
    u_mid = (box["width"] / 2 - pinched["offset_x"]) / pinched["scale"]
    assert u_mid == pytest.approx((box["width"] / 2 - fitted["offset_x"]) / fitted["scale"], abs=1e-6)
    assert page.locator("[data-role=measurement]").count() == 0 and page.locator("[data-role=refusal]").count() == 0


def test_a_click_measures_the_point_like_the_api(tab, web_server):
    page = open_pair(tab)
    u, v = TEXTURED[0]
    click_pixel(page, "left-image", u, v)
    answer, request = last(page, "measurement", "point")
    # the page sent the clicked pixel (within a CSS pixel of the view) and the CRS of the input
    scale = view_of(page, "left-image")["scale"]
    assert request["pair_id"] == PAIR and request["crs"] == page.input_value("[data-role=crs]") == "EPSG:32632"
    assert request["left_px"] == pytest.approx([u, v], abs=max(1.0 / scale, 0.5))
    # the pair header names the pose source
    assert page.locator("[data-role=pair-pose-source]").get_attribute("data-pose-source") == "direct"
    # the same request made directly gives the same answer
    status, direct = web_server.post("/api/v1/measure/point", request)
    assert status == 200 and answer == direct
    # the expected geometry: the point reprojects to the clicked pixel and to the matched right pixel
    pair = web_server.get(f"/api/v1/pairs/{PAIR}")
    ecef = answer["position"]["ecef_m"]
    assert project(pair["left"], ecef) == pytest.approx(request["left_px"], abs=0.5)
    assert project(pair["right"], ecef) == pytest.approx(answer["right_px"], abs=0.5)
    assert abs(answer["right_px"][1] - v) < 1.5  # on the epipolar line: the same row of a rectified pair
    assert answer["position"]["crs"] == "EPSG:32632" and len(answer["sigma_crs"]) == 3
    # shown: lat/lon/h, the CRS, sigmas, y-parallax, range, angle; and on the map with its ellipse
    text = page.inner_text("[data-role=result]")
    for figure in (f"{answer['position']['lat_deg']:.8f}", f"{answer['position']['crs_xyz'][0]:.3f}",
                   f"{answer['sigma_enu_m'][2]:.3f}", f"{answer['y_parallax_px']:.2f} px",
                   f"{answer['range_m'][0]:.2f}", f"{answer['intersection_angle_deg']:.2f}°"):
        assert figure in text, figure
    assert page.locator("[data-role=map] path.mri3d-point").count() == 1
    assert page.locator("[data-role=map] path.mri3d-point-ellipse").count() == 1
    # the matched pixel is drawn in the right image (the marker's colour at its place)
    rx, ry = page_point(page, "right-image", *answer["right_px"])
    rbox = page.locator("[data-role=right-image]").bounding_box()
    rgba = page.evaluate("""([x, y]) => Array.from(document.querySelector('[data-role=right-image]')
        .getContext('2d').getImageData(x, y, 1, 1).data)""", [int(rx - rbox["x"] + 7), int(ry - rbox["y"])])
    assert rgba[0] > 200 and rgba[2] < 80  # orange ring, 7 px right of the centre
    save_screenshot(page, "pair_measured")


def test_a_refusal_is_shown_then_the_right_pixel_is_clicked_by_hand(tab, web_server):
    tab.allow_console(FAILED_422)  # the refused request itself, as Chromium logs every 4xx response
    page = open_pair(tab)
    click_pixel(page, "left-image", *WEAK)
    problem, request = last(page, "refusal", "point")
    assert problem["status"] == 422 and "weak match" in problem["detail"]
    assert "weak match" in page.inner_text("[data-role=result]")
    assert "by hand" in page.inner_text("[data-role=hint]")
    page.keyboard.press("Escape")  # cancels the hand pick: a right click now measures nothing
    click_pixel(page, "right-image", WEAK[0] - 60, WEAK[1])
    assert "left image first" in page.inner_text("[data-role=hint]")
    click_pixel(page, "left-image", *WEAK)
    last(page, "refusal", "point", count=2)
    click_pixel(page, "right-image", WEAK[0] - 60, WEAK[1])
    answer, request = last(page, "measurement", "point")
    assert request["left_px"] == pytest.approx(WEAK, abs=1) and request["right_px"] == pytest.approx(
        [WEAK[0] - 60, WEAK[1]], abs=1)
    assert answer["match_score"] is None and answer["right_px"] == request["right_px"]
    assert web_server.post("/api/v1/measure/point", request) == (200, answer)


def test_distance_and_height_difference_between_two_clicks(tab, web_server):
    page = open_pair(tab)
    page.check("input[name=mode][value=distance]")
    for u, v in TEXTURED:
        click_pixel(page, "left-image", u, v)
        page.wait_for_function("n => document.querySelectorAll('[data-kind=point]').length >= n",
                               arg=TEXTURED.index((u, v)) + 1)
    answer, request = last(page, "measurement", "distance")
    assert request["a"]["left_px"] + request["b"]["left_px"] == pytest.approx([*TEXTURED[0], *TEXTURED[1]], abs=1.5)
    status, direct = web_server.post("/api/v1/measure/distance", request)
    assert status == 200 and answer == direct
    a, b = (np.array(answer[k]["position"]["enu_m"]) for k in "ab")
    assert answer["distance_m"] == pytest.approx(np.linalg.norm(b - a), rel=1e-9)
    assert answer["height_difference_m"] == pytest.approx(b[2] - a[2], abs=1e-9)
    text = page.inner_text("[data-role=result]")
    assert f"{answer['distance_m']:.3f} ± {answer['sigma_distance_m']:.3f} m" in text
    assert f"{answer['height_difference_m']:.3f} ± {answer['sigma_height_difference_m']:.3f} m" in text


def test_polygon_area_from_clicks(tab, web_server):
    page = open_pair(tab)
    page.check("input[name=mode][value=polygon]")
    vertices = [(420.0, 270.0), (790.0, 150.0), (950.0, 180.0)]
    for i, (u, v) in enumerate(vertices):
        click_pixel(page, "left-image", u, v)
        page.wait_for_function("n => document.querySelectorAll('[data-kind=point]').length"
                               " + document.querySelectorAll('[data-role=refusal]').length >= n", arg=i + 1)
    if page.locator("[data-role=refusal]").count():
        pytest.fail(f"a vertex was refused: {page.locator('[data-role=refusal]').last.get_attribute('data-json')}")
    page.click("[data-role=compute]")
    answer, request = last(page, "measurement", "polygon")
    assert request["closed"] is True and len(request["points"]) == 3
    assert web_server.post("/api/v1/measure/polygon", request) == (200, answer)
    assert f"{answer['area_horizontal_m2']:.3f} ± {answer['sigma_area_horizontal_m2']:.3f} m²" in page.inner_text(
        "[data-role=result]")
    assert page.locator("[data-role=map] path.mri3d-polygon").count() == 1


def test_n_ray_point_from_two_pairs(tab, web_server):
    """The same point clicked in pair 1's two images and in pair 2's left image: one 3-ray intersection."""
    status, p1 = web_server.post("/api/v1/measure/point", {"pair_id": PAIR, "left_px": list(TEXTURED[0])})
    assert status == 200
    pair2 = web_server.get("/api/v1/pairs/2")
    u2, v2 = project(pair2["left"], p1["position"]["ecef_m"])
    page = open_pair(tab)
    page.check("input[name=mode][value=nray]")
    click_pixel(page, "left-image", *TEXTURED[0])
    click_pixel(page, "right-image", *p1["right_px"])
    page.locator("[data-role=pair-list] li[data-pair-id='2']").click()
    page.wait_for_selector("[data-role=pair-view][data-pair-id='2'][data-ready=true]")
    click_pixel(page, "left-image", u2, v2)
    page.click("[data-role=compute]")
    answer, request = last(page, "measurement", "points")
    assert [o["image_id"] for o in request["observations"]] == [1, 2, pair2["left"]["id"]]
    assert web_server.post("/api/v1/measure/points", request) == (200, answer)
    assert answer["image_ids"] == [1, 2, pair2["left"]["id"]]
    assert np.linalg.norm(np.subtract(answer["position"]["enu_m"], p1["position"]["enu_m"])) < 0.5


# ---- relocalising ---------------------------------------------------------------------------------------------


def test_relocalise_a_stored_photo(tab, web_server, tmp_path):
    image = web_server.get("/api/v1/images/7")  # pair 4's left image, as stored
    photo = tmp_path / "I1_000003.png"
    photo.write_bytes(web_server.get_bytes("/api/v1/images/7/file"))
    page = tab.open("/")
    page.wait_for_selector("[data-role=map][data-ready=true]")
    page.fill("[data-role=relocalize-camera]", json.dumps(image["camera"]["K"]))
    page.set_input_files("input[type=file][data-role=relocalize-photo]", str(photo))
    answer, request = last(page, "relocalization")
    assert request["camera"] == {"K": image["camera"]["K"]}
    d_enu = np.subtract(answer["position"]["enu_m"], image["position"]["enu_m"])
    assert np.linalg.norm(d_enu) < 0.05, d_enu  # where the stored image was taken
    assert answer["inliers"] >= 100
    text = page.inner_text("[data-role=relocalize-result]")
    for figure in (f"{answer['inliers']} of", f"PDOP {answer['dop']['PDOP']:.4f}", f"{answer['sigma']['enu_m'][0]:.3f}"):
        assert figure in text, figure
    assert page.locator("[data-role=map] path.mri3d-reloc").count() == 1
    assert page.locator("[data-role=map] path.mri3d-reloc-ellipse").count() == 1
    assert page.locator("[data-role=map] path.mri3d-reloc-ellipse-heading").count() == 1
    # the best-matching stored image's pair opens from the answer
    best = answer["matched_images"][0]["image_id"]
    best_pair = next(im["pair_id"] for im in web_server.get("/api/v1/images?limit=1000")["items"] if im["id"] == best)
    page.locator("[data-role=relocalize-result] .linkish").first.click()
    page.wait_for_selector(f"[data-role=pair-view][data-pair-id='{best_pair}'][data-ready=true]")
    page.evaluate("""() => {  // the answer's figures just below the (sticky) map, for the screenshot
        const side = document.querySelector('.side'), out = document.querySelector('[data-role=relocalize-thumb]');
        const map = document.querySelector('.map-wrap');
        side.scrollTop += out.getBoundingClientRect().top - map.getBoundingClientRect().bottom - 4;
    }""")
    save_screenshot(page, "relocalised")


def test_relocalise_a_dropped_photo(tab, web_server):
    import base64

    image = web_server.get("/api/v1/images/7")
    b64 = base64.b64encode(web_server.get_bytes("/api/v1/images/7/file")).decode()
    page = tab.open("/")
    page.fill("[data-role=relocalize-camera]", json.dumps({"K": image["camera"]["K"]}))
    transfer = page.evaluate_handle("""(b64) => {
        const bin = atob(b64), bytes = new Uint8Array(bin.length);
        for (let i = 0; i < bin.length; i++) bytes[i] = bin.charCodeAt(i);
        const dt = new DataTransfer();
        dt.items.add(new File([bytes], "dropped.png", { type: "image/png" }));
        return dt;
    }""", b64)
    page.dispatch_event("[data-role=relocalize-drop]", "drop", {"dataTransfer": transfer})
    answer, request = last(page, "relocalization")
    assert request["photo"] == "dropped.png"
    assert np.linalg.norm(np.subtract(answer["position"]["enu_m"], image["position"]["enu_m"])) < 0.05


def test_relocalise_refusal_shows_its_reason(tab, web_server, tmp_path):
    tab.allow_console(FAILED_422)
    from PIL import Image

    photo = tmp_path / "noise.png"
    Image.fromarray(np.random.default_rng(1).integers(0, 255, (240, 320), dtype=np.uint8)).save(photo)
    page = tab.open("/")
    page.set_input_files("input[type=file][data-role=relocalize-photo]", str(photo))
    problem, _ = last(page, "refusal", "relocalization")
    assert problem["status"] == 422 and problem["detail"]
    assert problem["detail"] in page.inner_text("[data-role=relocalize-result]")
    assert page.locator("[data-role=relocalization]").count() == 0


# ---- audit ----------------------------------------------------------------------------------------------------


def test_audit_view_draws_y_parallax_and_dop_along_the_track(tab, web_server):
    page = tab.open("/")
    page.wait_for_selector("[data-role=map][data-ready=true]")
    page.click("[data-role=audit-run]")
    page.wait_for_selector("[data-role=audit-chart][data-pairs='10']", timeout=60_000)
    # two y-parallax series and PDOP at 10 and 20 m, a dot per pair each
    assert page.locator("[data-role=audit-chart] circle.audit-point").count() == 4 * 10
    assert page.locator("[data-role=audit-chart] polyline").count() == 4
    assert "10: 10 passing, 0 failing" in page.inner_text("[data-role=audit-summary]")
    assert "no pair fails" in page.inner_text("[data-role=audit-failing]")
    assert page.locator("[data-role=map] path.mri3d-audit").count() == 10
    assert "not been adjusted" in page.inner_text("[data-role=audit-adjustment]")  # no mri3d adjust run yet
    page.evaluate("""() => {
        const side = document.querySelector('.side'), out = document.querySelector('[data-role=audit-summary]');
        side.scrollTop += out.getBoundingClientRect().top - document.querySelector('.map-wrap').getBoundingClientRect().bottom - 30;
    }""")
    save_screenshot(page, "audit")


# ---- layout ---------------------------------------------------------------------------------------------------


def test_phone_viewport_stacks_the_panes(phone_tab):
    page = open_pair(phone_tab)
    page.wait_for_selector("[data-role=map][data-ready=true]")
    width = 390
    assert page.evaluate("document.documentElement.scrollWidth") <= width
    map_box = page.locator("[data-role=map]").bounding_box()
    left = page.locator("[data-role=left-image]").bounding_box()
    right = page.locator("[data-role=right-image]").bounding_box()
    assert map_box["width"] <= width and left["width"] <= width and right["width"] <= width
    assert left["y"] >= map_box["y"] + map_box["height"]  # stacked: the images below the map
    assert right["y"] >= left["y"] + left["height"]
    tools = page.locator("details.panel").first.bounding_box()
    assert tools["y"] >= right["y"] + right["height"]  # the pair view right after the map, the tools below
    for role in ("left-image", "right-image"):
        view = view_of(page, role)
        assert view["fitted"] and view["image_width"] * view["scale"] == pytest.approx(
            page.locator(f"[data-role={role}]").bounding_box()["width"], abs=0.5)
    assert math.isclose(left["width"], right["width"])


# ---- the page's geometry --------------------------------------------------------------------------------------


def test_epipolar_line_and_ellipse_geometry_of_the_page(tab, web_server):
    """The page's F (used for pairs that are not rectified) and its 1-sigma ellipses, against numpy."""
    page = tab.open("/")
    # a general pair: the right camera rotated 5 deg about y and 3 deg about x, offset in all axes
    K_l = [[800.0, 0.0, 640.0], [0.0, 810.0, 360.0], [0.0, 0.0, 1.0]]
    K_r = [[780.0, 0.0, 630.0], [0.0, 790.0, 350.0], [0.0, 0.0, 1.0]]
    a, b = math.radians(5), math.radians(3)
    Ry = np.array([[math.cos(a), 0, math.sin(a)], [0, 1, 0], [-math.sin(a), 0, math.cos(a)]])
    Rx = np.array([[1, 0, 0], [0, math.cos(b), -math.sin(b)], [0, math.sin(b), math.cos(b)]])
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = Ry @ Rx, [0.6, 0.05, -0.1]  # T_left_from_right
    pair = {"T_left_from_right": T.tolist(), "left": {"camera": {"K": K_l}}, "right": {"camera": {"K": K_r}}}
    F = np.array(page.evaluate("p => window.mri3dPage.fundamental(p)", pair))
    T_rl = np.linalg.inv(T)
    rng = np.random.default_rng(3)
    for X in rng.uniform([-5, -3, 4], [5, 3, 30], (20, 3)):
        xl = np.array(K_l) @ X
        xr = np.array(K_r) @ (T_rl[:3, :3] @ X + T_rl[:3, 3])
        xl, xr = xl / xl[2], xr / xr[2]
        line = F @ xl
        assert abs(line @ xr) / math.hypot(line[0], line[1]) < 1e-6  # px from the right pixel to its line
    # the Karlsruhe pair: the matched right pixel lies on the line of the left pixel
    status, answer = web_server.post("/api/v1/measure/point", {"pair_id": PAIR, "left_px": list(TEXTURED[0])})
    assert status == 200
    F1 = np.array(page.evaluate("p => window.mri3dPage.fundamental(p)", web_server.get(f"/api/v1/pairs/{PAIR}")))
    line = F1 @ [*TEXTURED[0], 1.0]
    assert abs(line @ [*answer["right_px"], 1.0]) / math.hypot(line[0], line[1]) < 1.0
    # a 1-sigma ellipse of sigma_e = 2 m, sigma_n = 1 m at 49 deg: 2 m east and 1 m north of the centre
    ring = np.array(page.evaluate("() => window.mri3dPage.ellipseRing(49, 8, [[4, 0], [0, 1]])"))
    lat0, lon0 = 49.0, 8.0
    from pyproj import Geod

    geod = Geod(ellps="WGS84")
    _, _, d = geod.inv(np.full(len(ring), lon0), np.full(len(ring), lat0), ring[:, 1], ring[:, 0])
    az, _, _ = geod.inv(np.full(len(ring), lon0), np.full(len(ring), lat0), ring[:, 1], ring[:, 0])
    east, north = d * np.sin(np.radians(az)), d * np.cos(np.radians(az))
    assert east.max() == pytest.approx(2.0, rel=2e-3) and north.max() == pytest.approx(1.0, rel=2e-3)
