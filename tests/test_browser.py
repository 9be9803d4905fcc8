"""The student's path in a real browser.

JupyterLab is started the way ``make lab PRESET=quick`` starts it, on a copy of the notebooks (so
that nothing a run writes reaches the committed ones), and Debian's chromium, driven by Playwright's
Python API, opens notebooks 02, 05a and 01, runs every cell from the Run menu, and works each explorer
as a student would: moves a slider, picks a subtask, edits a chunk. It asserts that each widget
rendered and answered (caption and image changed), that no cell errored, that the page logged no
JavaScript error, that a notebook opens unmodified under the project's kernel, and that the frame
explorers fit a laptop screen. Screenshots go to ``build/browser/``.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import pytest

ROOT = Path(__file__).parents[1]
SHOTS = ROOT / "build" / "browser"
LAPTOP = {"width": 1366, "height": 768}
CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
# Not the page's own errors: the lab asks for a favicon and for workspace and lab-extension
# settings that a fresh server does not have (HTTP 404s the lab handles itself).
BENIGN = (re.compile(r"Failed to load resource: the server responded with a status of 404"),)

#: widgets exercised so far, for the summary test at the end
EXERCISED: list[str] = []
#: The explorer tests that fill EXERCISED (the summary test needs all of them in its session).
EXPLORER_TESTS = (
    "test_notebook_02_runs_in_the_browser_and_its_explorers_answer",
    "test_notebook_05a_frame_slider_answers_in_the_browser",
    "test_notebook_01_logprob_explorer_follows_an_edit_in_the_browser",
)
#: Seconds each notebook's 'Run All Cells' took here in the quick preset (this test's own report,
#: build/browser/run_times.json, 2026-12-25, on 2 cores shared with two other CPU-bound jobs), and
#: CALIBRATION_S the calibration loop's time at that moment: the wait for the kernel is
#: RUN_ALL_MARGIN times that (at least RUN_ALL_FLOOR_S), scaled by how much slower the machine is now.
QUICK_RUN_S = {
    "01_actions_as_language.ipynb": 183.0,
    "02_relabeling_walkthrough.ipynb": 10.0,
    "05a_mini_kitchen_tour.ipynb": 16.0,
}
CALIBRATION_S = 0.19
RUN_ALL_MARGIN = 4.0
RUN_ALL_FLOOR_S = 60.0
#: what each Run All took and the bound it had, written to build/browser/run_times.json
RUN_TIMES: dict[str, dict] = {}


def machine_slowdown() -> float:
    """How much slower this machine is now than when QUICK_RUN_S was measured (at least 1): the time
    of a fixed pure-Python loop (one core's share, as a busy machine gives the kernel; no BLAS, whose
    threads make the time erratic under load) over CALIBRATION_S. Measured once per test session."""
    if "slowdown" not in RUN_TIMES:
        t0 = time.perf_counter()
        for _ in range(20):
            sum(i * i for i in range(100_000))
        RUN_TIMES["slowdown"] = {"calibration_s": round(time.perf_counter() - t0, 3)}
    return max(1.0, RUN_TIMES["slowdown"]["calibration_s"] / CALIBRATION_S)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def lab(tmp_path_factory):
    """A JupyterLab server as ``make lab PRESET=quick`` runs it, on a copy of notebooks/."""
    if CHROMIUM is None:
        pytest.fail("Debian's chromium is missing: make setup installs it (apt-get install chromium)")
    root = tmp_path_factory.mktemp("lab")
    shutil.copytree(ROOT / "notebooks", root / "notebooks")
    (root / "data_samples").symlink_to(ROOT / "data_samples")  # the notebooks read ../data_samples
    port, token = _free_port(), "vlm2vla-browser-test"
    env = dict(
        os.environ,
        VLM2VLA_FIGURES_DIR=str(root / "figures"),
        VLM2VLA_RUNS_DIR=str(root / "runs"),
        HF_HUB_OFFLINE="1",
        JUPYTER_CONFIG_DIR=str(root / "jupyter-config"),
        JUPYTERLAB_WORKSPACES_DIR=str(root / "workspaces"),
    )
    args = f"--no-browser --port={port} --ServerApp.token={token} --ServerApp.ip=127.0.0.1 --LabApp.news_url=None --LabApp.check_for_updates_class=jupyterlab.NeverCheckForUpdate"
    # -o: the .venv is set up (this test runs in it); make must not redo the setup
    cmd = [
        "make",
        "--no-print-directory",
        "-C",
        str(ROOT),
        "-o",
        ".venv/.vlm2vla-setup",
        "lab",
        "PRESET=quick",
        f"NOTEBOOK_DIR={root / 'notebooks'}",
        f"JUPYTER_ARGS={args}",
    ]
    log = open(root / "lab.log", "w")
    server = subprocess.Popen(cmd, env=env, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
    url = f"http://127.0.0.1:{port}"
    for _ in range(120):
        try:
            urllib.request.urlopen(f"{url}/api/status?token={token}", timeout=2)
            break
        except OSError:
            if server.poll() is not None:
                pytest.fail(f"make lab exited: {(root / 'lab.log').read_text()[-2000:]}")
            time.sleep(0.5)
    else:
        pytest.fail("JupyterLab did not answer within 60 s")
    yield {"url": url, "token": token, "root": root}
    os.killpg(server.pid, signal.SIGTERM)
    try:
        server.wait(timeout=20)
    except subprocess.TimeoutExpired:
        os.killpg(server.pid, signal.SIGKILL)
    log.close()


@pytest.fixture(scope="module")
def browser():
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        # as root (a container) chromium needs --no-sandbox
        b = p.chromium.launch(executable_path=CHROMIUM, args=["--no-sandbox"] if os.getuid() == 0 else [])
        yield b
        b.close()


class Session:
    """One notebook open in a fresh page, with the page's JavaScript errors collected."""

    def __init__(self, browser, lab, name: str):
        self.lab, self.name = lab, name
        self.page = browser.new_page(viewport=LAPTOP)
        self.errors: list[str] = []
        self.page.on("pageerror", lambda exc: self.errors.append(f"pageerror: {exc}"))
        self.page.on("console", lambda msg: self.errors.append(f"console: {msg.text}") if msg.type == "error" else None)
        # a workspace of its own, reset: otherwise the lab restores the notebooks opened before beside this one
        self.page.goto(f"{lab['url']}/lab/workspaces/{Path(name).stem}/tree/{name}?reset&token={lab['token']}")
        self.page.wait_for_selector(".jp-Notebook .jp-Cell", timeout=60_000)
        self.wait_idle()

    def shot(self, stage: str):
        SHOTS.mkdir(parents=True, exist_ok=True)
        self.page.screenshot(path=str(SHOTS / f"{Path(self.name).stem}_{stage}.png"))

    def tab(self):
        return self.page.locator(".lm-TabBar-tab.jp-mod-current")

    def wait_idle(self, timeout: float = 60):
        """Until the kernel is idle and no cell waits to run."""
        deadline = time.time() + timeout
        while time.time() < deadline:
            # the status bar says 'vlm2vla-lab | Idle' once the kernel is connected and idle (running
            # cells before that opens the lab's 'Select Kernel' dialog)
            connected = self.page.get_by_text(re.compile(r"\| Idle$")).count() > 0
            status = self.page.locator(".jp-Notebook-ExecutionIndicator").first.get_attribute("data-status")
            busy = self.page.locator(".jp-InputPrompt", has_text="[*]").count()
            if connected and status == "idle" and busy == 0:
                return
            time.sleep(0.5)
        raise AssertionError(f"{self.name}: the kernel is still busy after {timeout:.0f} s")

    def run_all(self):
        """Run every cell from the Run menu and wait until the kernel is idle, as long as the quick
        preset took here (QUICK_RUN_S) times RUN_ALL_MARGIN (at least RUN_ALL_FLOOR_S), scaled by
        ``machine_slowdown``; the time it took is recorded in build/browser/run_times.json."""
        bound = max(RUN_ALL_FLOOR_S, RUN_ALL_MARGIN * QUICK_RUN_S[self.name]) * machine_slowdown()
        t0 = time.perf_counter()
        self.page.locator(".lm-MenuBar-itemLabel", has_text=re.compile(r"^Run$")).click()
        self.page.locator(".lm-Menu-itemLabel", has_text=re.compile(r"^Run All Cells$")).click()
        time.sleep(2)
        try:
            self.wait_idle(bound)
        finally:
            RUN_TIMES[self.name] = {"run_all_s": round(time.perf_counter() - t0, 1), "bound_s": round(bound, 1)}
            SHOTS.mkdir(parents=True, exist_ok=True)
            (SHOTS / "run_times.json").write_text(json.dumps(RUN_TIMES, indent=1))
        print(f"{self.name}: Run All took {RUN_TIMES[self.name]['run_all_s']} s (bound {bound:.0f} s)")

    def saved_errors(self) -> list[str]:
        """Save from the page, then read the notebook file: the error outputs of its cells."""
        self.page.keyboard.press("Control+s")
        self.page.wait_for_function(
            "() => !document.querySelector('.lm-TabBar-tab.jp-mod-current.jp-mod-dirty')", timeout=30_000
        )
        nb = json.loads((self.lab["root"] / "notebooks" / self.name).read_text())
        return [
            f"cell {i}: {o.get('ename')}: {o.get('evalue')}"
            for i, c in enumerate(nb["cells"])
            if c["cell_type"] == "code"
            for o in c.get("outputs", [])
            if o.get("output_type") == "error"
        ]

    def js_errors(self) -> list[str]:
        """The page's JavaScript errors, each with the step of the test it came after."""
        errors = [e for e in self.errors if not any(b.search(e) for b in BENIGN)]
        return errors if any(not e.startswith("-- after") for e in errors) else []

    def assert_clean(self):
        """No cell errored (read from the notebook as the page saves it) and the page logged no JavaScript
        error. One message is judged by what it did instead: the widget manager sometimes logs 'widget
        model not found' when a progress bar's view is asked for while its model is still being made (a
        race inside @jupyter-widgets/jupyterlab-manager, seen in about 1 run in 3 on 2 busy cores). A
        widget that really failed shows 'Error displaying widget' in its output: that fails the test."""
        self.step("explorers")
        assert self.saved_errors() == []
        self.step("save")
        errors = self.js_errors()
        real = [
            e
            for e in errors
            if not e.startswith("-- after") and not e.startswith("console: Error: widget model not found")
        ]
        assert real == [], errors
        if errors:  # only the race: every widget output on the page must still have rendered
            cells = self.page.locator(".jp-Notebook .jp-Cell")
            for i in range(cells.count()):
                cells.nth(i).scroll_into_view_if_needed()
            shown = self.page.locator(".jp-Notebook").first.inner_text()
            assert "Error displaying widget" not in shown, errors

    def step(self, name: str):
        self.errors.append(f"-- after {name}")

    def close(self):
        """Screenshot the page as left, close it and shut its kernel down (the next notebook gets the cores)."""
        self.shot("last")
        self.page.close()
        url, token = self.lab["url"], self.lab["token"]
        for k in json.loads(urllib.request.urlopen(f"{url}/api/kernels?token={token}", timeout=10).read()):
            req = urllib.request.Request(f"{url}/api/kernels/{k['id']}?token={token}", method="DELETE")
            urllib.request.urlopen(req, timeout=30)


def _slider(page, label: str):
    """The ipywidgets slider whose description is ``label``, and its widget box."""
    slider = (
        page.locator(".widget-slider")
        .filter(has=page.locator(".widget-label", has_text=re.compile(rf"^{re.escape(label)}$")))
        .last
    )
    slider.wait_for(state="attached", timeout=60_000)
    slider.scroll_into_view_if_needed()
    return slider


def _text(locator, timeout: float = 20) -> str:
    """The locator's text once a widget view has rendered it (views render after the kernel is idle)."""
    deadline = time.time() + timeout
    locator.scroll_into_view_if_needed()  # the lab skips laying out cells off screen (content-visibility)
    while time.time() < deadline:
        text = locator.inner_text().strip()
        if text:
            return text
        time.sleep(0.3)
    return ""


def _changed(get, before, timeout: float = 20):
    """``get()`` once it differs from ``before`` (a widget's update crosses the kernel and back); for a
    tuple, once every part differs (a caption and an image arrive in separate messages)."""
    deadline = time.time() + timeout
    now = before
    while time.time() < deadline:
        now = get()
        if all(a != b for a, b in zip(now, before)) if isinstance(before, tuple) else now != before:
            return now
        time.sleep(0.3)
    return now


def _move(page, slider, presses: int = 3):
    slider.scroll_into_view_if_needed()
    handle = slider.locator(".noUi-handle").first
    handle.focus()
    for _ in range(presses):
        page.keyboard.press("ArrowRight")


def _frame_explorer_answers(s: Session, label: str, what: str):
    """A frame explorer (slider, image, caption): moving the slider changes both, and the three fit on a laptop screen."""
    page = s.page
    slider = _slider(page, label)
    box = slider.locator("xpath=ancestor::div[contains(@class, 'widget-vbox')][1]")
    image, caption = box.locator("img").first, box.locator(".widget-html").first
    before = (image.get_attribute("src"), _text(caption))
    _move(page, slider)
    after = _changed(lambda: (image.get_attribute("src"), caption.inner_text().strip()), before)
    assert after[1] != before[1], f"{s.name}: the {what} caption did not follow the slider ({before[1]!r})"
    assert after[0] != before[0], f"{s.name}: the {what} image did not follow the slider"
    top, img, cap = slider.bounding_box(), image.bounding_box(), caption.bounding_box()
    assert img["width"] <= 330, f"{s.name}: the {what} image is {img['width']:.0f} px wide"
    bottom = max(img["y"] + img["height"], cap["y"] + cap["height"])
    assert bottom - top["y"] <= LAPTOP["height"], f"{s.name}: the {what}'s slider and caption do not fit on one screen"
    EXERCISED.append(f"{Path(s.name).stem}: {what}")
    return after


def test_notebook_02_runs_in_the_browser_and_its_explorers_answer(lab, browser):
    s = Session(browser, lab, "02_relabeling_walkthrough.ipynb")
    try:
        time.sleep(3)
        # the lab rewrites a notebook's language_info from the kernel's: the committed one is this Python's
        stored = json.loads((ROOT / "notebooks" / s.name).read_text())["metadata"]["language_info"]["version"]
        if stored == ".".join(map(str, sys.version_info[:3])):
            assert "jp-mod-dirty" not in s.tab().get_attribute("class"), "the notebook shows as modified when opened"
        kernel = s.page.locator(".jp-KernelName").first.inner_text().strip()
        assert kernel == "vlm2vla-lab", f"the notebook opens under {kernel!r}, not the project's kernel"
        s.shot("opened")
        s.run_all()
        s.shot("ran")
        # the chunk explorer: the cap slider and the subtask dropdown both change the summary and the plot
        page = s.page
        cap = _slider(page, "cap [m]")
        box = cap.locator("xpath=ancestor::div[contains(@class, 'widget-vbox')][1]")
        summary, plot = box.locator(".widget-html").first, box.locator("img").first
        before = (_text(summary), plot.get_attribute("src"))
        assert "raw actions" in before[0]
        _move(page, cap, presses=6)
        after = _changed(lambda: (summary.inner_text().strip(), plot.get_attribute("src")), before)
        assert after[0] != before[0] and after[1] != before[1], "the chunk explorer did not follow its cap slider"
        EXERCISED.append("02: chunk explorer cap slider")
        dropdown = box.locator("select").first
        options = dropdown.locator("option").all_inner_texts()
        assert all("Spoon" in o or o.endswith("Retract") for o in options), (
            f"the chunk explorer lists another demonstration's steps: {options}"
        )
        dropdown.select_option(index=1)
        assert _changed(lambda: summary.inner_text().strip(), after[0]) != after[0], (
            "the chunk explorer did not follow its subtask dropdown"
        )
        EXERCISED.append("02: chunk explorer subtask dropdown")
        s.shot("chunk_explorer")
        caption = _frame_explorer_answers(s, "t", "frame slider")[1]
        assert "Spoon" in caption or "Retract" in caption, (
            f"the frame slider labels the spoon demonstration with {caption!r}"
        )
        s.shot("frame_slider")
        s.assert_clean()
    finally:
        s.close()


def test_notebook_05a_frame_slider_answers_in_the_browser(lab, browser):
    s = Session(browser, lab, "05a_mini_kitchen_tour.ipynb")
    try:
        s.run_all()
        _frame_explorer_answers(s, "t", "frame slider")
        s.shot("frame_slider")
        s.assert_clean()
    finally:
        s.close()


def test_notebook_01_logprob_explorer_follows_an_edit_in_the_browser(lab, browser):
    s = Session(browser, lab, "01_actions_as_language.ipynb")
    try:
        s.run_all()
        s.step("run all")
        page = s.page
        box = page.locator(".widget-vbox").filter(has=page.locator(".widget-textarea")).last
        box.scroll_into_view_if_needed()
        text, result = box.locator("textarea").first, box.locator(".widget-html").first
        before = _text(result)
        assert "per token" in before
        text.fill("[[0.012, -0.034, 0.005, 1.0], [0.0, 0.0, -0.02, 0.0]]")
        page.keyboard.press("Tab")
        after = _changed(lambda: result.inner_text().strip(), before)
        assert after != before and "per token" in after, "the log-prob explorer's scores did not follow the edit"
        text.fill("not a chunk")
        page.keyboard.press("Tab")
        assert "not an action chunk" in _changed(lambda: result.inner_text().strip(), after)
        EXERCISED.append("01: log-prob explorer")
        s.shot("logprob_explorer")
        s.assert_clean()
    finally:
        s.close()


def test_the_results_page_make_figures_writes_loads_every_image(browser, tmp_path):
    """``make figures`` writes build/site: the executed notebooks as HTML and an index of their figures
    and tables; in the browser every image on it loads and every notebook link opens its notebook."""
    from vlm2vla_lab.teaching.notebooks import build_site, execute_notebook, figure_snapshot, written_since

    figures = tmp_path / "figures"
    before = figure_snapshot(figures)
    execute_notebook(
        ROOT / "notebooks" / "02_relabeling_walkthrough.ipynb",
        "quick",
        figures_dir=figures,
        out_dir=tmp_path / "executed",
    )
    written = written_since(before, figures)
    index = build_site(
        [(tmp_path / "executed" / "02_relabeling_walkthrough.ipynb", written)], figures, tmp_path / "site", "quick"
    )
    page = browser.new_page(viewport=LAPTOP)
    errors = []
    page.on("pageerror", lambda exc: errors.append(str(exc)))
    page.goto(index.as_uri())
    page.wait_for_load_state("load")
    images = page.eval_on_selector_all(
        "img", "els => els.map(e => [e.getAttribute('src'), e.complete && e.naturalWidth > 0])"
    )
    assert len(images) == sum(r.endswith(".png") for r in written) == 6
    assert all(ok for _, ok in images), [src for src, ok in images if not ok]
    assert page.locator("details table").count() == sum(r.endswith(".csv") for r in written)
    SHOTS.mkdir(parents=True, exist_ok=True)
    page.screenshot(path=str(SHOTS / "site_index.png"))
    page.locator("a", has_text="the executed notebook").first.click()
    page.wait_for_load_state("load")
    assert "Relabeling a robot trajectory" in page.title() + page.locator("h1").first.inner_text()
    assert page.locator("img").count() >= 6  # the executed notebook's own figures
    assert errors == []
    page.close()


def test_every_explorer_was_exercised_and_screenshots_written(request):
    collected = {item.originalname for item in request.session.items}
    if not set(EXPLORER_TESTS) <= collected:  # a -k selection: the explorers did not run here
        pytest.skip("needs the explorer tests above in the same session (run the whole file)")
    assert len(EXERCISED) == 5, EXERCISED
    assert len(list(SHOTS.glob("*.png"))) >= 6
