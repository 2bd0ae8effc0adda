"""The six operator pages in a real browser (Playwright driving Debian's Chromium) against a real server.

One server for the module (``tests/web_server.py``: uvicorn in a thread, recordings as fast
as the CPU allows, the idle cell streaming its sensors). Each test does what an operator
does on one page, screenshots it into ``tests/artifacts/<page>.png`` and checks that the
page logged no JavaScript error.
"""

from __future__ import annotations

import os
import re
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path

import pytest

sync_api = pytest.importorskip("playwright.sync_api")
from web_server import WebServer, free_port, running_server  # noqa: E402

CHROMIUM = "/usr/bin/chromium"
ARTIFACTS = Path(__file__).parent / "artifacts"
VIEWPORT = {"width": 1440, "height": 900}

pytestmark = pytest.mark.skipif(shutil.which(CHROMIUM) is None, reason="Debian's chromium is not installed")

expect = sync_api.expect


# --- fixtures ------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def server(tmp_path_factory) -> WebServer:
    with running_server(tmp_path_factory.mktemp("pages") / "data", viser=False, idle_cell=True, realtime=False) as s:
        yield s


@pytest.fixture(scope="module")
def browser():
    # A real-time test process would hand SCHED_FIFO to Chromium, whose busy renderers then starve
    # the server and its jobs on two cores (what SVT-AV1 once did to this suite; test_lerobot_export).
    assert os.sched_getscheduler(0) == os.SCHED_OTHER, "the test process runs under a real-time scheduling policy"
    with sync_api.sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, args=["--no-sandbox", "--disable-gpu", "--disable-background-networking"])
        yield b
        b.close()


@dataclass
class Tab:
    """A page plus the JS errors it logged; ``allow(text_re, url_re)`` for failures a test provokes on purpose."""

    page: object
    errors: list = field(default_factory=list)
    allowed: list = field(default_factory=list)

    def allow(self, text: str, url: str = "") -> None:
        self.allowed.append((re.compile(text), re.compile(url)))

    def _on_console(self, msg) -> None:
        if msg.type == "error":
            self.errors.append((msg.text, (msg.location or {}).get("url", "")))

    def unexpected_errors(self) -> list:
        return [(t, u) for t, u in self.errors if not any(a.search(t) and b.search(u) for a, b in self.allowed)]

    def assert_no_console_errors(self) -> None:
        assert not self.unexpected_errors(), f"JS console errors: {self.unexpected_errors()}"

    def screenshot(self, name: str) -> None:
        ARTIFACTS.mkdir(exist_ok=True)
        self.page.screenshot(path=str(ARTIFACTS / f"{name}.png"), full_page=True)


@pytest.fixture
def context(browser):
    ctx = browser.new_context(viewport=VIEWPORT)
    ctx.set_default_timeout(15_000)
    yield ctx
    ctx.close()


def open_tab(context, url: str) -> Tab:
    page = context.new_page()
    tab = Tab(page)
    page.on("console", tab._on_console)
    page.on("pageerror", lambda exc: tab.errors.append((f"uncaught: {exc}", "")))
    page.goto(url)
    expect(page.locator("#estop-btn")).to_be_visible()
    return tab


@pytest.fixture(autouse=True)
def robot_left_free(server):
    """Whatever a test leaves behind (a latched e-stop, a running trial) does not leak into the next."""
    yield
    runtime = server.services.runtime
    if runtime.activity is not None:
        for path in ("/api/trials/stop", "/api/campaigns/cancel"):
            server.api("POST", path)
        if runtime.activity and runtime.activity["kind"] == "recording":
            server.api("POST", "/api/demos/stop")
    deadline = time.monotonic() + 30
    while runtime.activity is not None and time.monotonic() < deadline:
        time.sleep(0.1)
    server.api("POST", "/api/robot/reset")


def wait_until(predicate, timeout_s: float, message: str, interval_s: float = 0.2):
    deadline = time.monotonic() + timeout_s
    while True:
        value = predicate()
        if value:
            return value
        assert time.monotonic() < deadline, message
        time.sleep(interval_s)


@pytest.fixture(scope="module")
def demo_dataset(server) -> str:
    """Dataset ``demos`` with at least one complete demo (recorded by the Demos test, else here)."""
    name = "demos"
    stats = {d["dataset"]: d for d in server.api("GET", "/api/datasets").json()}
    if stats.get(name, {}).get("complete", 0) < 1:
        assert server.api("POST", "/api/demos", json={"dataset": name, "coverage_mm": 14, "angle_deg": 10}).status_code == 202
        assert server.services.demos.wait(120)
    return name


@pytest.fixture(scope="module")
def policy(server, tmp_path_factory) -> dict:
    """A tiny untrained exported policy (all three sensors), registered through the API."""
    import torch

    from tactilab.policy.export.untrained import SENSORS, cached_export

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        out, _ = cached_export(tmp_path_factory.mktemp("pages-export"), SENSORS, exporter="torchscript")
    finally:
        torch.set_num_threads(threads)
    r = server.api("POST", "/api/policies", json={"export_dir": str(out), "name": "tiny-all"})
    assert r.status_code == 201, r.text
    return r.json()


@pytest.fixture(scope="module")
def fast_trial(server, policy) -> dict:
    """One finished trial at (7 mm, −20°), run as fast as the CPU allows (not through the page)."""
    from tactilab.backend.trials.service import TrialRequest

    trials = server.services.trials
    tid = trials.start_trial(TrialRequest(policy["id"], 7.0, -20.0, seed=5), realtime=False)
    trial = trials.wait_trial(tid, 120)
    assert trial["status"] == "complete", trial
    return trial


# --- Live ------------------------------------------------------------------------------------------
def test_live_streams_all_three_sensors_and_estop_latches_and_resets(server, context):
    tab = open_tab(context, server.url + "/live")
    page = tab.page
    for sensor in ("realsense", "gelsight", "evetac"):
        fig = page.locator(f"figure.sensor[data-sensor={sensor}]")
        expect(fig).to_have_attribute("data-frames", re.compile(r"^([3-9]|\d{2,})$"), timeout=20_000)
        assert fig.locator("img").get_attribute("src").startswith("blob:")
        expect(fig).to_have_attribute("data-size", re.compile(r"^[1-9]\d*x[1-9]\d*$"))  # decoded and shown
    for sensor in ("realsense", "gelsight", "evetac"):  # measured fps shown once two seconds of frames are in
        expect(page.locator(f"figure.sensor[data-sensor={sensor}]")).to_have_attribute(
            "data-fps", re.compile(r"^[1-9]\d*\.\d$"), timeout=10_000
        )
    expect(page.locator('#state dd[data-field="mode"]')).to_have_text("impedance")
    expect(page.locator("#activity-big")).to_have_text("idle")
    expect(page.locator("#viser-off")).to_be_visible()  # started without the 3D view: said so, no broken iframe
    assert page.locator("#viser-frame").count() == 0
    expect(page.locator("nav a")).to_have_count(7)  # the six pages of the issue + Study

    channel = server.app.state.stop_channel
    served = channel.served
    page.click("#estop-btn")
    expect(page.locator("#estop-state")).to_contain_text("E-STOP LATCHED")
    expect(page.locator("#topbar")).to_have_class(re.compile(r"\blatched\b"))
    expect(page.locator("#reset-btn")).to_be_visible()
    expect(page.locator('#state dd[data-field="mode"]')).to_have_text("stopped")
    assert server.services.runtime.estopped
    assert channel.served == served + 1  # the button went to the stop channel (CORS preflight granted)
    tab.screenshot("live")

    page.click("#reset-btn")
    expect(page.locator("#reset-btn")).to_be_hidden()
    # the stop channel unreachable: the button falls back to the API route
    closed = free_port()  # nothing listens there (a port Chromium does not block as unsafe)
    tab.allow(r"ERR_CONNECTION_REFUSED|Failed to fetch", rf":{closed}/api/robot/estop$")
    page.evaluate(f"document.querySelector('meta[name=tactilab-stop-port]').setAttribute('content', '{closed}')")
    page.click("#estop-btn")
    expect(page.locator("#estop-state")).to_contain_text("E-STOP LATCHED")
    assert server.services.runtime.estopped and channel.served == served + 1

    page.click("#reset-btn")
    expect(page.locator("#reset-btn")).to_be_hidden()
    expect(page.locator("#estop-state")).to_have_text("")
    expect(page.locator('#state dd[data-field="mode"]')).to_have_text("impedance")
    assert not server.services.runtime.estopped

    # without the operator token a mutating call is refused, and the page says so
    tab.allow(r"status of 401", r"/api/robot/estop$")
    page.evaluate("document.querySelector('meta[name=tactilab-token]').remove()")
    page.click("#estop-btn")
    expect(page.locator(".msg-error").first).to_contain_text("401")
    expect(page.locator(".msg-error").first).to_contain_text("operator token")
    assert not server.services.runtime.estopped
    tab.assert_no_console_errors()


# --- Demos -----------------------------------------------------------------------------------------
CLIPPED_BUTTONS_JS = """() => {
  const wrap = document.querySelector('#list-panel .table-wrap').getBoundingClientRect();
  return Array.from(document.querySelectorAll('#demo-table tbody button')).map((b) => [b.textContent, b.getBoundingClientRect()])
    .filter(([, r]) => r.left < wrap.left - 0.5 || r.right > wrap.right + 0.5).map(([t, r]) => `${t}: ${r.left}-${r.right} outside ${wrap.left}-${wrap.right}`);
}"""


def test_demos_record_updates_the_pose_grid_and_replays(server, context, tmp_path):
    tab = open_tab(context, server.url + "/demos")
    page = tab.page
    cell = page.locator('#pose-grid td.cell[data-coverage="21"][data-angle="-10"]')
    expect(cell).to_have_attribute("data-count", "0")

    # a bad dataset name: the 422 names the field, visibly
    tab.allow(r"status of 422", r"/api/demos$")
    page.fill("#dataset", "bad name!")
    page.click("#record-btn")
    expect(page.locator(".msg-error").first).to_contain_text("dataset")
    expect(page.locator(".msg-error").first).to_contain_text("422")
    page.fill("#dataset", "demos")

    cell.click()  # picks the pose
    assert page.input_value("#rec-coverage") == "21" and page.input_value("#rec-angle") == "-10"
    page.click("#record-btn")
    expect(page.locator("#rec-status .badge-recording")).to_be_visible()
    expect(page.locator("#rec-progress")).to_be_visible()
    expect(cell).to_have_attribute("data-count", "1", timeout=90_000)
    expect(page.locator("#rec-status")).to_contain_text("not recording")
    expect(page.locator("#grid-total")).to_have_text("1")
    row = page.locator("#demo-table tbody tr[data-status=complete]").first
    expect(row).to_be_visible()
    expect(row).to_contain_text("21 mm, -10°")
    expect(page.locator("#list-panel h2")).to_have_text("Recorded demos")
    expect(page.locator("#list-dataset")).to_have_text("demos")
    expect(page.locator("#dataset-summary")).to_contain_text(re.compile(r"^\d+ complete demos? ·"))
    for width in (1280, 1440):  # every row's buttons inside the list, not clipped by its scroll box
        page.set_viewport_size({"width": width, "height": 900})
        clipped = page.evaluate(CLIPPED_BUTTONS_JS)
        assert clipped == [], (width, clipped)
    page.set_viewport_size(VIEWPORT)

    row.locator("button[data-action=replay]").click()
    expect(page.locator("#replay-panel")).to_be_visible()
    for sensor in ("realsense", "gelsight", "evetac"):
        expect(page.locator(f"#replay-frames figure[data-sensor={sensor}]")).to_have_attribute("data-index", "0")
    page.eval_on_selector(
        "#scrub", "s => { s.value = String(Math.round((+s.min + +s.max) / 2)); s.dispatchEvent(new Event('input')); }"
    )
    for sensor in ("realsense", "gelsight", "evetac"):
        fig = page.locator(f"#replay-frames figure[data-sensor={sensor}]")
        expect(fig).to_have_attribute("data-index", re.compile(r"^[1-9]\d*$"))
        page.wait_for_function(
            f"(() => {{ const i = document.querySelector('#replay-frames img[data-sensor={sensor}]'); "
            f"return i.complete && i.naturalWidth > 0 && /frames\\/{sensor}\\/[1-9]/.test(i.src); }})()"
        )
    page.click("#replay3d-btn")  # no 3D view in this server: said so, not silently
    expect(page.locator(".msg-warn").first).to_contain_text("no 3D view")
    tab.screenshot("demos")

    # ROS bags in from the page: a bad path is a 422 naming the field, a good bag a new demo
    from helpers.rosbags_fixture import write_ros1_bag

    bag = write_ros1_bag(tmp_path / "demo_001.bag", seconds=0.2)
    topics = Path(__file__).parent.parent / "examples" / "thesis_rosbag_topics.toml"
    page.fill("#dataset", "ros-page")
    page.fill("#import-topics", str(topics))
    tab.allow(r"status of 422", r"/import-rosbag$")
    page.fill("#import-bags", str(tmp_path / "demo_003.bag"))
    page.click("#import-btn")
    expect(page.locator(".msg-error").first).to_contain_text("bags")
    page.fill("#import-bags", str(bag))
    page.click("#import-btn")
    expect(page.locator("#import-status")).to_contain_text("imported demo")
    expect(page.locator("#demo-table tbody tr[data-status=complete]")).to_have_count(1)
    expect(page.locator("#demo-table tbody tr").first).to_contain_text("14 mm, 10°")
    tab.assert_no_console_errors()


# --- Training --------------------------------------------------------------------------------------
def test_training_job_runs_to_finished_with_curves_and_exports(server, context, demo_dataset):
    tab = open_tab(context, server.url + "/training")
    page = tab.page
    expect(page.locator(f'#train-dataset option[value="{demo_dataset}"]')).to_have_count(1)
    page.select_option("#train-dataset", demo_dataset)
    page.uncheck('#sensor-checks input[value="realsense"]')
    page.uncheck('#sensor-checks input[value="evetac"]')
    page.fill("#max-steps", "2")
    page.click("#train-btn")
    row = page.locator("#job-table tbody tr[data-job-id]").first
    expect(row).to_contain_text("GS")
    expect(row).to_have_attribute("data-state", re.compile("starting|running|finished"))
    expect(row).to_have_attribute("data-state", "finished", timeout=120_000)
    expect(row.locator(".progress")).to_have_attribute("data-progress", "1.000")
    expect(row.locator("td.job-msg")).to_have_text(re.compile(r"^finished: (1 epoch|\d+ epochs), (1 step|\d+ steps), best epoch"))
    expect(page.locator("#curves.js-plotly-plot")).to_be_visible(timeout=10_000)
    expect(page.locator("#curves")).to_have_attribute("data-epochs", re.compile(r"^[1-9]"))
    expect(page.locator("#curves-summary")).to_contain_text("train")

    row.locator("button[data-action=export]").click()
    expect(row.locator("td.export")).to_contain_text(re.compile("running|policy"))
    expect(row.locator("td.export a")).to_contain_text("policy", timeout=120_000)
    expect(page.locator("#policy-table tbody tr[data-policy-id]")).to_have_count(1, timeout=20_000)
    tab.screenshot("training")
    tab.assert_no_console_errors()


# --- Trials ----------------------------------------------------------------------------------------
def test_trials_run_perturb_and_log_an_outcome(server, context, policy):
    tab = open_tab(context, server.url + f"/trials?policy={policy['id']}")
    page = tab.page
    expect(page.locator("#policy")).to_have_value(str(policy["id"]))
    page.select_option("#trial-coverage", "14")
    page.select_option("#trial-angle", "10")
    page.click("#run-btn")
    card = page.locator("#trial-card")
    expect(card).to_have_attribute("data-status", "running", timeout=20_000)
    trial_id = int(card.get_attribute("data-trial-id"))
    expect(card).to_have_attribute("data-live", "true", timeout=30_000)  # its cell is being stepped

    page.click("button[data-perturb=force]")
    log_row = page.locator("#perturb-log tbody tr[data-kind=force]")
    expect(log_row).to_have_count(1)
    expect(log_row).to_have_attribute("data-applied", "true")  # applied to the live trial
    for sensor in ("realsense", "gelsight", "evetac"):  # watched live
        expect(page.locator(f"figure.sensor[data-sensor={sensor}]")).to_have_attribute(
            "data-frames", re.compile(r"^([3-9]|\d{2,})$")
        )
    expect(page.locator("#watch-hint")).to_contain_text(f"trial {trial_id}")
    tab.allow(r"status of 409", r"/api/trials$")  # one robot: a second trial is refused, visibly
    page.click("#run-btn")
    expect(page.locator(".msg-error").first).to_contain_text("409")
    expect(page.locator(".msg-error").first).to_contain_text(re.compile(rf"busy.*trial {trial_id}"))
    tab.screenshot("trials")

    expect(card).not_to_have_attribute("data-status", "running", timeout=60_000)
    page.click("#outcome-buttons button[data-outcome=weak_strike]")
    table_row = page.locator(f"#trial-table tbody tr[data-trial-id='{trial_id}']")
    expect(table_row).to_have_attribute("data-operator-outcome", "weak_strike")
    expect(table_row.locator("td.operator-outcome")).to_have_text("weak_strike")
    assert server.api("GET", f"/api/trials/{trial_id}").json()["operator_outcome"] == "weak_strike"
    log = server.api("GET", f"/api/trials/{trial_id}/perturbations").json()
    assert [p["kind"] for p in log] == ["force"] and log[0]["applied"]
    tab.screenshot("trials-outcome")
    tab.assert_no_console_errors()


# --- Results ---------------------------------------------------------------------------------------
HEATMAP_CELL_JS = (
    "() => { const el = document.getElementById('heatmap-realsense-gelsight-evetac');"
    " return el && el.data ? el.data[0].z[0][0] : undefined; }"
)  # row 7 mm, column −20°


def test_results_heatmap_cell_follows_a_logged_outcome(server, context, fast_trial):
    tab = open_tab(context, server.url + "/results")
    page = tab.page
    page.select_option("#auto-s", "2")
    page.wait_for_function(
        HEATMAP_CELL_JS.replace("return el && el.data ? el.data[0].z[0][0] : undefined;", "return !!(el && el.data);")
    )
    before = page.evaluate(HEATMAP_CELL_JS)
    assert before in (0, 1), before  # one decided trial at this pose: 0 % or 100 %
    expect(page.locator("#fig-mean.js-plotly-plot")).to_be_visible()
    expect(page.locator("#fig-marginals.js-plotly-plot")).to_be_visible()
    expect(page.locator("#fig-robustness.js-plotly-plot")).to_be_visible()
    expect(page.locator('#combo-table tr[data-combo="realsense+gelsight+evetac"]')).to_be_visible()
    # the pooled rate with its Wilson 95 % interval and n; a 0 % bar is still drawn
    # (n counts every decided trial of the combination's policies, so earlier tests' trials add to it)
    expect(page.locator('#combo-table tr[data-combo="realsense+gelsight+evetac"] td.interval')).to_have_text(
        re.compile(r"^\s*\d+% \[\d+–\d+%\] n=[1-9]\d*\s*$")
    )
    bar = page.evaluate(
        "() => { const d = document.getElementById('fig-mean').data[0];"
        " return {y: d.y[d.x.indexOf('{RealSense, GelSight, Evetac}')], err: d.error_y.array.length}; }"
    )
    assert bar["y"] > 0 and bar["err"] > 0

    # the operator overrules the automatic outcome on the Trials page, in another tab
    verdict = "broken" if before == 1 else "success"
    trials_tab = open_tab(context, server.url + f"/trials?trial={fast_trial['id']}")
    expect(trials_tab.page.locator("#trial-card")).to_have_attribute("data-trial-id", str(fast_trial["id"]))
    trials_tab.page.click(f"#outcome-buttons button[data-outcome={verdict}]")
    expect(trials_tab.page.locator(f"#trial-table tbody tr[data-trial-id='{fast_trial['id']}']")).to_have_attribute(
        "data-operator-outcome", verdict
    )
    trials_tab.assert_no_console_errors()
    trials_tab.page.close()

    page.wait_for_function(
        f"(() => {{ const v = ({HEATMAP_CELL_JS})(); return v !== undefined && v !== {before}; }})()", timeout=20_000
    )  # auto refresh
    assert page.evaluate(HEATMAP_CELL_JS) == 1 - before
    old = page.locator("#updated").text_content()
    time.sleep(1.1)
    page.click("#refresh-btn")
    expect(page.locator("#updated")).not_to_have_text(old)
    tab.screenshot("results")
    tab.assert_no_console_errors()


# --- Analysis --------------------------------------------------------------------------------------
EVENT_MARKERS_JS = """() => {
  const el = document.getElementById('fig-resp');
  const labels = Array.from(el.querySelectorAll('g.annotation')).map((g) => {
    const r = g.getBoundingClientRect(); return {text: g.textContent, left: r.left, right: r.right, top: r.top, bottom: r.bottom}; });
  return {range: el._fullLayout.xaxis.range, shapes: (el.layout.shapes || []).map((s) => s.x0), labels};
}"""


def test_analysis_responsiveness_and_pose_recovery_render(server, context, fast_trial, policy):
    tab = open_tab(context, server.url + f"/analysis?trial={fast_trial['id']}&policy={policy['id']}")
    page = tab.page
    expect(page.locator("#resp-trial")).to_have_value(str(fast_trial["id"]))
    expect(page.locator("#fig-resp.js-plotly-plot")).to_be_visible(timeout=20_000)
    expect(page.locator("#fig-resp")).to_have_attribute("data-trial-id", str(fast_trial["id"]))
    names = page.evaluate("() => document.getElementById('fig-resp').data.map(t => t.name)")
    assert len(names) >= 3, names  # λ of each of the three modalities
    expect(page.locator("#resp-info")).to_contain_text(f"trial {fast_trial['id']}")
    markers = page.evaluate(EVENT_MARKERS_JS)
    assert markers["shapes"], markers  # at least the end of the trial
    lo, hi = markers["range"]
    assert all(lo <= x <= hi for x in markers["shapes"]), markers  # on the time axis
    boxes = markers["labels"]
    overlapping = [
        (a["text"], b["text"])
        for i, a in enumerate(boxes)
        for b in boxes[i + 1 :]
        if a["left"] < b["right"] and b["left"] < a["right"] and a["top"] < b["bottom"] and b["top"] < a["bottom"]
    ]
    assert overlapping == [], overlapping

    expect(page.locator("#pose-policy")).to_have_value(str(policy["id"]))
    expect(page.locator("#fig-pose")).to_contain_text("not computed yet")
    page.click("#pose-compute")
    expect(page.locator("#fig-pose.js-plotly-plot")).to_be_visible(timeout=120_000)
    z = page.evaluate("() => document.getElementById('fig-pose').data[0].z")
    assert len(z) == 18 and all(len(r) == 18 for r in z)
    expect(page.locator("#pose-info")).to_contain_text("computed")
    tab.screenshot("analysis")
    tab.assert_no_console_errors()


# --- Study -----------------------------------------------------------------------------------------
def test_study_button_starts_a_resumable_study_and_shows_its_stages(server, context):
    tab = open_tab(context, server.url + "/study")
    page = tab.page
    expect(page.locator("#stage-table tbody")).to_contain_text("no study yet")
    page.select_option("#plan", "tiny")
    page.fill("#name", "pagetest")
    page.click("#start-btn")
    try:
        expect(page.locator("#study-select")).to_have_value("pagetest")
        row = page.locator("#stage-table tbody tr", has_text="collect")
        expect(row).to_contain_text("done", timeout=120_000)  # the study process collected its demos
        expect(page.locator("#study-state")).to_contain_text("running")
        assert (server.data_dir / "studies" / "pagetest" / "study.json").is_file()
        page.click("#start-btn")  # a second start of a running study is refused, visibly
        expect(page.locator("#messages")).to_contain_text("already running")
        tab.screenshot("study")
    finally:
        proc = server.services.studies._procs.get("pagetest")
        if proc is not None and proc.poll() is None:
            import os
            import signal

            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(10)
    tab.allow(r"status of 409", r"/api/studies")
    tab.assert_no_console_errors()


# --- the same pages on backend "real" ---------------------------------------------------------------
@pytest.fixture(scope="module")
def hw_server(tmp_path_factory):
    """A server on robot backend ``real`` (tests/hardware_fakes.py: recorded GelSight / Evetac files,
    the Panda and RealSense libraries faked at their boundary)."""
    pytest.importorskip("dv_processing")
    from hardware_fakes import hardware_boundary

    folder = tmp_path_factory.mktemp("hw")
    with (
        hardware_boundary(folder) as toml,
        running_server(folder / "data", idle_cell=False, robot_backend="real", hardware_config=toml) as s,
    ):
        yield s


def test_hardware_live_streams_and_a_kinesthetic_demo_labelled_by_the_operator(hw_server, context):
    tab = open_tab(context, hw_server.url + "/live")
    page = tab.page
    expect(page.locator('#state dd[data-field="cell"]')).to_have_text("real: connected")
    expect(page.locator('#state dd[data-field="lit"]')).to_contain_text("operator logs")
    for sensor in ("realsense", "gelsight", "evetac"):
        fig = page.locator(f"figure.sensor[data-sensor={sensor}]")
        expect(fig).to_have_attribute("data-frames", re.compile(r"^([3-9]|\d{2,})$"), timeout=20_000)
    expect(page.locator("figure.sensor[data-sensor=realsense]")).to_have_attribute("data-size", "640x480")
    tab.screenshot("live_hardware")
    tab.assert_no_console_errors()

    tab = open_tab(context, hw_server.url + "/demos")
    page = tab.page
    expect(page.locator("#record-hint")).to_contain_text("teaching mode")
    expect(page.locator("#demo-outcome")).to_be_visible()
    page.fill("#dataset", "lab")
    page.click("#record-btn")
    expect(page.locator("#rec-progress")).to_contain_text("recorded (teaching mode)")
    time.sleep(1.0)
    page.select_option("#demo-outcome", "broken")
    page.click("#stop-btn")
    expect(page.locator("#rec-status")).to_contain_text("not recording", timeout=15_000)
    demos = hw_server.api("GET", "/api/demos").json()
    assert [(d["status"], d["outcome"], d["dataset"]) for d in demos] == [("complete", "broken", "lab")]
    tab.screenshot("demos_hardware")
    tab.assert_no_console_errors()


def test_trials_page_lists_an_interrupted_campaign_and_resumes_it(server, context, policy):
    from tactilab.backend.storage.models import CampaignRow

    with server.services.sessions() as session, session.begin():
        row = CampaignRow(
            policy_id=policy["id"],
            name="crashed",
            state="interrupted",
            plan={"poses": [[7.0, -20.0]], "trials_per_pose": 1, "perturbation": None, "seed": 0, "workers": 1},
        )
        session.add(row)
        session.flush()
        cid = row.id
    tab = open_tab(context, server.url + "/trials")
    page = tab.page
    page.click("#campaign-box summary")
    entry = page.locator(f".unfinished-campaign[data-campaign-id='{cid}']")
    expect(entry).to_have_attribute("data-state", "interrupted")
    expect(entry).to_contain_text("0/1 trials complete")
    entry.locator(".resume-campaign-btn").click()
    expect(page.locator(".msg-info").first).to_contain_text(f"campaign {cid} resumed: 1 missing")
    expect(entry).to_have_count(0)  # running again: no longer listed as unfinished
    assert server.api("GET", "/api/campaigns").json()[0]["state"] in ("running", "complete")
    tab.assert_no_console_errors()
