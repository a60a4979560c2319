"""The page on an adjusted drive (a copy of Karlsruhe after `mri3d adjust`): cameras with adjusted poses are marked
on the map, in the legend and in the pair header, and the audit view shows the latest adjustment's summary."""

from __future__ import annotations

import pytest

from .browser import browser_missing, save_screenshot
from .test_web_page import open_pair

pytestmark = [pytest.mark.browser, pytest.mark.slow, pytest.mark.skipif(browser_missing() is not None, reason=str(browser_missing()))]

ADJUSTED_FILL = "#41ab5d"  # app.js POSE_COLORS.adjusted.fillColor
DIRECT_FILL = "#6baed6"


def fmt(x, digits=3) -> str:
    return f"{x:.{digits}f}"


def test_adjusted_cameras_are_marked_and_the_audit_shows_the_adjustment(adjusted_tab, adjusted_server):
    items = adjusted_server.get("/api/v1/images?limit=1000")["items"]
    assert {im["pose_source"] for im in items} == {"adjusted"}
    for im in items[:4]:  # the listing's figures are the adjusted pose's, as the image itself gives them
        image = adjusted_server.get(f"/api/v1/images/{im['id']}")
        assert im["pose_source"] == image["pose_source"] and im["yaw_deg"] == image["attitude_deg"]["yaw"]
        assert im["sigma_enu_m"] == image["sigma"]["enu_m"]
    n_left = sum(im["camera"] == "left" for im in items)

    page = adjusted_tab.open("/")
    page.wait_for_selector("[data-role=map][data-ready=true]")
    m = page.locator("[data-role=map]")
    cameras = m.locator("path.mri3d-camera.mri3d-pose-adjusted")
    assert cameras.count() == n_left == 10 and m.locator("path.mri3d-pose-direct").count() == 0
    assert set(cameras.evaluate_all("ps => ps.map((p) => p.getAttribute('fill'))")) == {ADJUSTED_FILL}
    assert m.locator("path.mri3d-camera-ellipse.mri3d-pose-adjusted").count() == n_left
    assert m.locator("path.mri3d-camera-ellipse-heading.mri3d-pose-adjusted").count() == n_left
    legend = page.locator("[data-role=pose-legend]")
    assert legend.get_attribute("data-adjusted") == "10" and legend.get_attribute("data-sources") == "adjusted"
    assert "adjusted pose (after mri3d adjust): 10 camera(s)" in legend.inner_text()

    # the pair header says so; the open pair's camera is highlighted, the others keep the adjusted colour
    page = open_pair(adjusted_tab, 2)
    tag = page.locator("[data-role=pair-pose-source]")
    assert tag.get_attribute("data-pose-source") == "adjusted" and "pose-adjusted" in tag.get_attribute("class")
    assert "adjusted poses" in tag.inner_text()
    fills = cameras.evaluate_all("ps => ps.map((p) => p.getAttribute('fill'))")
    assert sorted(fills).count(ADJUSTED_FILL) == n_left - 1 and DIRECT_FILL not in fills

    # the audit view: the drive's latest adjustment, with the figures the audit answer holds
    with page.expect_response(lambda r: "/api/v1/audit/drives/" in r.url, timeout=60_000) as response:
        page.click("[data-role=audit-run]")
    adj = response.value.json()["adjustment"]
    assert adj is not None and adj["applied"]
    page.wait_for_selector(f"[data-role=audit-adjustment][data-run-id='{adj['run_id']}']")
    text = page.inner_text("[data-role=audit-adjustment]")
    rep = adj["report"]
    res, yp, pc = rep["image_residuals_px"], rep["y_parallax_px"], rep["pose_corrections"]
    for figure in (f"{fmt(res['before']['rms'])} → {fmt(res['after']['rms'])} px",
                   f"{fmt(yp['before']['rms'])} → {fmt(yp['after']['rms'])} px",
                   f"{fmt(pc['position_m']['median'])} / {fmt(pc['position_m']['max'])} m",
                   f"{fmt(pc['rotation_deg']['median'], 4)} / {fmt(pc['rotation_deg']['max'], 4)}°",
                   f"{rep['exposures']} / {rep['observations']} ({rep['inlier_observations']} inliers) / {rep['landmarks']}"):
        assert figure in text, figure
    assert res["after"]["rms"] < res["before"]["rms"]  # the adjustment fitted the tie points
    bias = rep["bias"]
    rows = page.locator("[data-role=adjustment-components] tr[data-component]")
    assert rows.count() == len(bias["components"]) == 6  # no mount calibrated: the bias only
    sigmas = list(bias["sigma_position_m"]) + list(bias["sigma_attitude_deg"])
    for i, name in enumerate(bias["components"]):
        cells = page.locator(f"[data-role=adjustment-components] tr[data-component='{name}'] td").all_inner_texts()
        assert cells[1] == fmt(sigmas[i], 4 if i < 3 else 5), (name, cells)
        assert cells[3] == ("yes" if bias["determined"][name] else "no")
    page.evaluate("""() => {
        const side = document.querySelector('.side'), out = document.querySelector('[data-role=audit-adjustment]');
        side.scrollTop += out.getBoundingClientRect().top - document.querySelector('.map-wrap').getBoundingClientRect().bottom - 30;
    }""")
    save_screenshot(page, "audit_adjusted")
