"""The measuring page on a server whose reads are closed (`mri3d serve --require-token-for-reads`): it asks for
an API token, sends it with every request (images included, which an <img> cannot do by itself), and measures
as on an open server; a wrong token is refused and asked for again.
"""

from __future__ import annotations

import json

import pytest
from conftest import copy_db

from .browser import browser_missing
from .conftest import close_tab, make_tab, serving

pytestmark = [pytest.mark.browser, pytest.mark.skipif(browser_missing() is not None, reason=str(browser_missing()))]

UNAUTHORIZED = r"Failed to load resource: the server responded with a status of 401"


@pytest.fixture(scope="module")
def closed_server(karlsruhe_db, tmp_path_factory):
    from mri3d.db.store import Store
    from mri3d.tokens import create_token

    db = copy_db(karlsruhe_db, tmp_path_factory.mktemp("closed") / "closed.sqlite")
    with Store(db) as store:
        secret = create_token(store, "page-reader", "reader")["secret"]
    with serving(db, "--require-token-for-reads", "--heavy-processes", "0",
                 health_headers={"Authorization": f"Bearer {secret}"}) as server:
        yield server, secret


@pytest.fixture
def closed_tab(browser, closed_server):
    context, t = make_tab(browser, closed_server[0], {"width": 1280, "height": 800})
    t.allow_console(UNAUTHORIZED)  # the first requests, before the token is given
    yield t
    close_tab(context, t)


def test_the_page_asks_for_a_token_then_reads_and_measures_with_it(closed_tab, closed_server):
    page = closed_tab.open("/?pair=1")
    form = page.locator("[data-role=token-form]")
    form.wait_for(state="visible")
    assert "needs an API token" in form.inner_text() and "token" in form.get_attribute("data-detail")
    assert page.locator("[data-role=pair-list] li").count() == 0     # nothing was shown without it
    page.fill("[data-role=token-input]", "mri3d_wrong")
    page.click("[data-role=token-form] button[type=submit]")
    page.wait_for_selector("body[data-ready=true]")
    form.wait_for(state="visible")
    assert "refused" in page.locator("[data-role=token-reason]").inner_text()
    page.fill("[data-role=token-input]", closed_server[1])
    page.click("[data-role=token-form] button[type=submit]")
    page.wait_for_selector("[data-role=pair-view][data-pair-id='1'][data-ready=true]")
    assert page.locator("[data-role=token-form]").is_hidden()
    assert page.locator("[data-role=pair-list] li").count() == 10
    assert page.locator("[data-role=token-forget]").is_visible()
    drawn = page.evaluate("""() => { const c = document.querySelector('[data-role=left-image]');
        const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data;
        let n = 0; for (let i = 3; i < d.length; i += 4) n += d[i] > 0; return n; }""")
    assert drawn > 1000                                                  # the image arrived (as a blob) and is drawn
    view = json.loads(page.locator("[data-role=left-image]").get_attribute("data-view"))
    box = page.locator("[data-role=left-image]").bounding_box()
    u, v = 420.0, 270.0                                                  # a pixel the matcher accepts
    page.mouse.click(box["x"] + view["offset_x"] + (u + 0.5) * view["scale"],
                     box["y"] + view["offset_y"] + (v + 0.5) * view["scale"])
    page.wait_for_selector("[data-role=measurement][data-kind=point]", timeout=60_000)
    node = page.locator("[data-role=measurement][data-kind=point]").last
    answer, request = json.loads(node.get_attribute("data-json")), json.loads(node.get_attribute("data-request"))
    assert request["left_px"] == pytest.approx([u, v], abs=max(1.0 / view["scale"], 0.5))
    assert answer["match_score"] is not None and len(answer["position"]["ecef_m"]) == 3  # matched, measured
    page.click("[data-role=token-forget]")                               # forgetting it closes the page again
    page.wait_for_selector("body[data-ready=true]")
    page.locator("[data-role=token-form]").wait_for(state="visible")


def test_an_open_server_never_asks_for_a_token(tab):
    page = tab.open("/?pair=1")
    page.wait_for_selector("[data-role=pair-view][data-pair-id='1'][data-ready=true]")
    assert page.locator("[data-role=token-form]").is_hidden()
    assert page.locator("[data-role=token-forget]").is_hidden()
