"""The operator dashboard in a real headless Chromium against the real service graph.

The graph (router, map store, safety, controller, simulator, gateway) runs through the
supervisor on the tiny scene, as in test_graph.py. The browser is driven over the
DevTools protocol (tests/cdp.py): real mouse clicks and key input, page state read
from `window.dashboard.state`. A screenshot goes to tests/artifacts/dashboard.png.

Needs a Chromium (Debian: `apt-get install chromium`); skipped when none is found.
"""

from __future__ import annotations

import json
import math
import re
import signal
import urllib.error
import urllib.request

import pytest

from shared.osutil import free_port
from tests.cdp import Browser, find_chromium
from tests.graph_helpers import wait_services_alive
from tests.helpers_proc import ROOT, child_env, python_module, start_process

CHROMIUM = find_chromium()
pytestmark = pytest.mark.skipif(
    CHROMIUM is None,
    reason="no Chromium found (looked for chromium, chromium-browser, google-chrome; or set SPLATPILOT_CHROMIUM); "
           "install it with `apt-get install -y chromium` or SPLATPILOT_INSTALL_BROWSER=1 bash deploy/install.sh")

TOKEN = "dash-token"
START = "-1.2,0.0,0.6"
GOAL = [-0.85, 0.85, 0.6]  # along the tiny scene's free start circle (as test_graph.py)
ARTIFACT = ROOT / "tests" / "artifacts" / "dashboard.png"


def http(method: str, url: str, body: dict | None = None) -> dict:
    req = urllib.request.Request(url, data=None if body is None else json.dumps(body).encode(), method=method,
                                 headers={"Authorization": f"Bearer {TOKEN}", "Content-Type": "application/json"})
    with urllib.request.urlopen(req, timeout=10) as r:
        return json.loads(r.read())


@pytest.fixture(scope="module")
def graph(tmp_path_factory: pytest.TempPathFactory):
    tmp = tmp_path_factory.mktemp("dashboard")
    port = free_port()
    proc = start_process(python_module("deploy.supervisor", str(ROOT / "deploy" / "graph.toml"), "--log-dir",
                                       str(tmp / "logs"), "--set", f"gateway_port={port}", "--set", "scene=tiny",
                                       "--set", f"start={START}"),
                         tmp / "supervisor.out", env=child_env(SPLATPILOT_TOKEN=TOKEN))
    try:
        wait_services_alive(proc, tmp / "logs", 120)
        yield {"url": f"http://127.0.0.1:{port}", "tmp": tmp}
    finally:
        assert proc.stop(signal.SIGINT, grace=30) == 0


@pytest.fixture(scope="module")
def browser(graph):
    with Browser(CHROMIUM, log_path=graph["tmp"] / "chromium.log") as b:
        yield b


def test_map_points_endpoint(graph):
    body = http("GET", f"{graph['url']}/map/points?max=500")
    assert 0 < body["n"] <= 500 and body["n_total"] >= body["n"]
    assert len(body["xyz"]) == 3 * body["n"] and len(body["rgb"]) == 3 * body["n"]
    assert all(0 <= c <= 255 for c in body["rgb"])
    zs = body["xyz"][2::3]
    assert zs == sorted(zs)  # drawn bottom to top
    with pytest.raises(urllib.error.HTTPError) as e:
        http("GET", f"{graph['url']}/map/points?max=0")
    assert e.value.code == 422


def test_dashboard_goal_by_click_plots_and_param_error(graph, browser):
    url = graph["url"]
    browser.navigate(url + "/")
    assert browser.eval("document.title") == "splatpilot dashboard"

    # the page asks for the token once and keeps it in localStorage
    browser.wait_for("!document.getElementById('token-box').hidden", 10, "the token prompt")
    browser.type_into("#token-input", TOKEN)
    browser.click_selector("#token-save")
    browser.wait_for("document.getElementById('token-box').hidden", 5, "the token prompt to close")
    assert browser.eval("localStorage.getItem('splatpilot.token')") == TOKEN

    # map points, telemetry, health and the parameter form arrive
    browser.wait_for("dashboard.state.map && dashboard.state.map.n > 100", 30, "map points drawn")
    browser.wait_for("dashboard.state.telemetryCount > 20 && dashboard.state.robot", 20, "telemetry in the page")
    browser.wait_for("document.querySelectorAll('#health li[data-alive=\"1\"]').length >= 4", 15, "health list")
    browser.wait_for("document.querySelectorAll('#params-form [data-param]').length > 20", 10, "params form")
    p0 = browser.eval("dashboard.state.robot.slice(0, 3)")
    assert math.dist(p0[:2], [float(v) for v in START.split(",")][:2]) < 0.1, p0
    # the goal's z defaults to the robot's flying height; no pos_var on this map: that colouring is off
    browser.wait_for("dashboard.state.goalZSet", 10, "the goal z from the robot's height")
    assert float(browser.eval("document.getElementById('goal-z').value")) == pytest.approx(round(p0[2], 2))
    assert browser.eval("document.getElementById('color-by-var').checked") is False
    assert browser.eval("document.getElementById('color-by-var').disabled") is True
    # the simulator line follows the simulated time
    t1 = float(browser.wait_for("(document.getElementById('sim-status').textContent.match(/t=([0-9.]+) s/) || [])[1]",
                                10, "t in the simulator line"))
    browser.wait_for(f"parseFloat(document.getElementById('sim-status').textContent.split('t=')[1]) > {t1 + 0.3}", 10,
                     "t advancing")
    # the parameter form shows each range (as the CLI does)
    assert browser.eval("document.getElementById('param-range-eps').textContent").startswith("[")
    plot_before = browser.eval("document.querySelector('canvas[data-plot=barriers]').toDataURL()")
    draws_before = browser.eval("dashboard.state.plotDraws")

    # a goal by clicking the map at the goal's pixel (z from the z field)
    x, y = browser.eval(f"dashboard.worldToClient({GOAL[0]}, {GOAL[1]})")
    browser.click(x, y)
    gid = browser.wait_for("dashboard.state.goal && dashboard.state.goal.id", 10, "the goal accepted")
    sent = http("GET", f"{url}/goals/{gid}")
    assert math.dist(sent["position"], GOAL) < 0.02, sent
    assert sent["status"] in ("planning", "active", "reached")  # the page adopts the goal from its first status record
    browser.wait_for("dashboard.state.plan && dashboard.state.plan.goal_id === dashboard.state.goal.id", 20,
                     "the goal's plan drawn")

    # the robot marker moves, the plots update
    browser.wait_for(f"Math.hypot(dashboard.state.robot[0] - ({p0[0]}), dashboard.state.robot[1] - ({p0[1]})) > 0.15",
                     40, "the robot to move in the page")
    assert browser.eval("dashboard.state.path.length") > 5
    assert browser.eval("dashboard.state.plotDraws") > draws_before
    assert browser.eval("document.querySelector('canvas[data-plot=barriers]').toDataURL()") != plot_before
    assert browser.eval("dashboard.state.samples.filter(s => typeof s.h_s === 'number').length") > 10
    # the perception rows and their slacks live (the graph's drone with the eig service): numbers in the
    # samples, drawn on their own plot with the share of ticks that used them
    browser.wait_for("dashboard.state.samples.filter(s => s.perception && typeof s.h_pi === 'number' && "
                     "typeof s.h_eta === 'number' && typeof s.delta_pi === 'number').length > 5", 30,
                     "perception rows in the telemetry")
    browser.eval("dashboard.drawPlots()")
    assert float(browser.eval("document.querySelector('canvas[data-plot=\"perception rows\"]').dataset.activeFrac")) > 0
    assert browser.eval("document.querySelector('canvas[data-plot=slacks]').dataset.range") is not None
    assert browser.wait_for("dashboard.state.goal.status === 'reached'", 90, "the goal reached (in the page)")
    browser.wait_for("document.getElementById('goal-status').textContent.includes('reached')", 5, "'reached' shown")
    assert browser.eval("dashboard.state.plan.ended") == "reached"
    assert browser.eval("dashboard.state.alerts") == []  # no trapped/unsafe banner on a clean run
    assert browser.eval("document.getElementById('alert-banner').hidden")

    # one spike does not rescale a plot: its range stays the percentiles of the values, the spike is clipped
    browser.eval("(() => { const S = dashboard.state.samples, s = S[S.length - 1]; "
                 "S.push(Object.assign({}, s, {t: s.t + 0.01, h_s: 1e6})); dashboard.drawPlots(); })()")
    lo, hi = map(float, browser.eval("document.querySelector('canvas[data-plot=barriers]').dataset.range").split(","))
    assert hi < 100 and browser.eval("document.querySelector('canvas[data-plot=barriers]').dataset.clipped") == "1"

    # a bad parameter: the gateway's 422 shows next to the field, nothing changes
    before = http("GET", f"{url}/params")
    browser.type_into("#param-input-eps", "1.5")
    browser.click_selector("#params-apply")
    err = browser.wait_for("document.getElementById('param-error-eps').textContent", 10, "the eps error")
    assert re.search(r"0\.999|less than", err), err
    assert browser.eval("document.getElementById('param-input-eps').classList.contains('invalid')")
    assert http("GET", f"{url}/params") == before

    # a good one is applied (the form reloads with the new version)
    browser.type_into("#param-input-eps", "0.8")
    browser.type_into("#param-input-v_max", "0.6")
    browser.click_selector("#params-apply")
    browser.wait_for(f"dashboard.state.params.version === {before['version'] + 1}", 10, "the params applied")
    after = http("GET", f"{url}/params")
    assert after["params"]["eps"] == 0.8 and after["params"]["v_max"] == 0.6
    assert browser.eval("document.getElementById('param-error-eps').textContent") == ""

    # show the error state in the screenshot too
    browser.type_into("#param-input-beta", "-3")
    browser.click_selector("#params-apply")
    browser.wait_for("document.getElementById('param-error-beta').textContent", 10, "the beta error")

    # simulator pause / resume through the buttons
    browser.click_selector("button.sim[data-op=pause]")
    browser.wait_for("document.getElementById('sim-status').textContent.startsWith('paused')", 10, "paused")
    browser.click_selector("button.sim[data-op=resume]")
    browser.wait_for("document.getElementById('sim-status').textContent.startsWith('running')", 10, "resumed")

    browser.eval("window.scrollTo(0, 0)")
    shot = browser.screenshot(ARTIFACT)
    assert shot.stat().st_size > 20_000
    assert browser.console_errors() == []
