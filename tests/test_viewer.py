"""The viewer query panel: its outputs in closed form, the panel on a small trained run (same instances as
`ilov3splat-query`, RGB restored exactly, "no match", "no semantic heads"), and `ns-viewer` driven by headless
Chromium (Debian's chromium + chromium-driver, selenium; `scripts/install.sh test` installs them)."""

from __future__ import annotations

import io
import json
import os
import re
import shutil
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path
from types import SimpleNamespace
from typing import Optional

import numpy as np
import pytest
import torch

from ilov3splat_ns.viewer.outputs import (
    DIM,
    HIGHLIGHT,
    HIGHLIGHT_MIX,
    compose_outputs,
    gaussian_values,
    highlighted_pixels,
    instance_along_ray,
    normalised_relevancy,
)

# ----------------------------------------------------------------------------------------------------------------
# Closed form (no training)


def test_compose_outputs_highlights_selected_pixels_and_dims_the_rest() -> None:
    rgb = torch.rand(4, 5, 3)
    rendered = torch.zeros(4, 5, 5)
    rendered[1:3, 2:4, 1] = 0.8  # selected coverage above 0.5
    rendered[0, 0, 1] = 0.3  # partly covered: not selected
    rendered[..., 0] = 0.25
    out = compose_outputs(rgb, rendered)
    expected = torch.zeros(4, 5, dtype=torch.bool)
    expected[1:3, 2:4] = True
    assert torch.equal(highlighted_pixels(out["selection"], rgb), expected)
    highlight = torch.tensor(HIGHLIGHT)
    assert torch.allclose(out["selection"][1, 2], (1 - HIGHLIGHT_MIX) * rgb[1, 2] + HIGHLIGHT_MIX * highlight)
    assert torch.allclose(out["selection"][0, 0], DIM * rgb[0, 0])
    assert out["relevancy"].shape == (4, 5, 1) and torch.allclose(out["relevancy"], torch.full((4, 5, 1), 0.25))


def test_normalised_relevancy_maps_tie_to_zero_and_best_to_one() -> None:
    first = torch.tensor([0.4, 0.5, 0.6, 0.7])
    second = torch.tensor([0.9, 0.5, 0.5, 0.5])
    heat = normalised_relevancy([first, second])
    assert torch.allclose(heat, torch.tensor([1.0, 0.0, 0.5, 1.0]))
    values = gaussian_values(heat, torch.tensor([True, False, True, False]), torch.ones(4, 3), 4, torch.device("cpu"))
    assert values.shape == (4, 5) and values[:, 1].tolist() == [1.0, 0.0, 1.0, 0.0]


def test_click_ray_picks_the_front_instance() -> None:
    # Two blobs on the z axis (instance 3 at z=2 in front of instance 5 at z=4), one off the ray.
    means = torch.tensor([[0.0, 0.0, 2.0], [0.0, 0.0, 4.0], [1.0, 0.0, 3.0]])
    log_scales = torch.log(torch.full((3, 3), 0.1))
    opacities = torch.tensor([0.9, 0.9, 0.9])
    labels = torch.tensor([3, 5, 7])
    origin, forward = torch.zeros(3), torch.tensor([0.0, 0.0, 2.0])
    assert instance_along_ray(means, log_scales, opacities, labels, origin, forward) == 3
    assert instance_along_ray(means, log_scales, opacities * torch.tensor([0.0, 1, 1]), labels, origin, forward) == 5
    assert instance_along_ray(means, log_scales, opacities, labels, origin, -forward) == -1  # behind the camera
    assert instance_along_ray(means, log_scales, opacities, labels, torch.tensor([1.0, 0, 0]), forward) == 7


# ----------------------------------------------------------------------------------------------------------------
# The session's small trained runs (tests/runs.py: TINY, 40 steps, and TINY_RGB, 5 steps without semantic heads)


@pytest.fixture(scope="module")
def runs(tiny_run, tiny_rgb_run, tmp_path_factory) -> SimpleNamespace:
    """semantic: a copy of the tiny run (the viewer's export writes into it); rgb_only: the RGB-only run."""
    from runs import copy_run

    semantic = copy_run(tiny_run.config, tmp_path_factory.mktemp("viewer_runs"))
    return SimpleNamespace(semantic=semantic, rgb_only=tiny_rgb_run)


@pytest.mark.slow
def test_panel_selects_what_the_query_cli_selects_and_clear_restores_rgb(runs: SimpleNamespace, tmp_path, capsys):
    from runs import console

    from ilov3splat_ns.query_cli import QueryConfig, run_query
    from ilov3splat_ns.trained_run import TrainedRun

    run = TrainedRun.load(runs.semantic)
    model, panel = run.pipeline.model, run.pipeline.Ilov3Splat
    panel.attach(run)
    _, camera = run.eval_views()[0]
    before = model.get_outputs_for_camera(camera)
    assert "selection" not in before and "relevancy" not in before

    panel._elements["query"].value = "red ball, blue box, purple elephant"
    results = panel.update_query()
    out = model.get_outputs_for_camera(camera)
    assert {"relevancy", "selection", "instances"} <= set(out)
    assert 0.0 <= float(out["relevancy"].min()) and float(out["relevancy"].max()) <= 1.0
    assert torch.equal(out["rgb"], before["rgb"])  # the RGB output itself never changes
    status = panel._get("status")
    assert "'purple elephant': no match" in status and results[2].selection.is_empty

    code = console(run_query, QueryConfig, "--load-config", runs.semantic, "--output-dir", tmp_path / "q", "--masks",
                   "none", "red ball", "blue box", "purple elephant")  # fmt: skip
    assert code == 0, capsys.readouterr().err[-2000:]
    summary = json.loads((tmp_path / "q" / "summary.json").read_text())
    for result, entry in zip(results, summary["queries"]):
        assert sorted(i.id for i in result.selection.instances) == sorted(i["id"] for i in entry["instances"])
        assert [round(i.score, 4) for i in result.selection.instances] == [i["score"] for i in entry["instances"]]

    panel.clear()
    cleared = model.get_outputs_for_camera(camera)
    assert set(cleared) == set(before) and torch.equal(cleared["rgb"], before["rgb"])

    panel._elements["query"].value = "purple elephant"
    panel.update_query()
    nothing = model.get_outputs_for_camera(camera)
    assert not highlighted_pixels(nothing["selection"], nothing["rgb"]).any()
    assert panel._get("status").startswith("'purple elephant': no match")
    panel.clear()


@pytest.mark.slow
def test_viewer_on_a_run_without_semantic_heads_says_so(runs: SimpleNamespace) -> None:
    from nerfstudio.utils.eval_utils import eval_setup
    from nerfstudio.viewer.utils import parse_object
    from nerfstudio.viewer.viewer_elements import ViewerElement

    _, pipeline, _, _ = eval_setup(runs.rgb_only, test_mode="test")
    model = pipeline.model
    assert not model.has_semantics
    # What nerfstudio's viewer does first: read every attribute of the pipeline for its elements (this raised
    # before the model's instance features became [N, 0] without heads).
    names = [path for path, _ in parse_object(pipeline, ViewerElement, "Custom Elements")]
    assert any(path.startswith("Custom Elements/Ilov3Splat/") for path in names)
    viewer = SimpleNamespace(pipeline=pipeline, trainer=None, log_filename=runs.rgb_only.parent / "viewer_log.txt")
    pipeline.Ilov3Splat.viewer_control._setup(SimpleNamespace(**vars(viewer), viser_server=None))
    assert pipeline.Ilov3Splat._get("status").startswith("no semantic heads: ")
    pipeline.Ilov3Splat._elements["query"].value = "red ball"
    assert pipeline.Ilov3Splat.update_query() == []
    assert pipeline.Ilov3Splat._get("status").startswith("no semantic heads: ")
    camera = pipeline.datamanager.eval_dataset.cameras[0:1]
    outputs = model.get_outputs_for_camera(camera)
    assert "selection" not in outputs and outputs["rgb"].shape[-1] == 3


# ----------------------------------------------------------------------------------------------------------------
# A real browser


def _chromium():
    """(chromium, chromedriver) paths, or a skip with the reason."""
    browser = shutil.which("chromium") or shutil.which("chromium-browser")
    driver = shutil.which("chromedriver")
    try:
        import selenium  # noqa: F401
    except ImportError:
        pytest.skip("selenium is not installed (bash scripts/install.sh test installs it)")
    if browser is None or driver is None:
        pytest.skip("Chromium / chromedriver not installed (bash scripts/install.sh test installs Debian's chromium "
                    "and chromium-driver as root)")  # fmt: skip
    return browser, driver


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def _wait(condition, timeout: float, what: str, poll: float = 0.5):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = condition()
        if value is not None and value is not False and (not hasattr(value, "__len__") or len(value)):
            return value
        time.sleep(poll)
    raise AssertionError(f"timed out after {timeout:.0f} s waiting for {what}")


_FIND_INPUT = """
const label = arguments[0];
const nodes = [...document.querySelectorAll('body *')].filter(e => e.childElementCount === 0 &&
                                                              e.textContent.trim() === label);
for (const node of nodes) {
  let parent = node;
  for (let k = 0; k < 5 && parent; k++) {
    parent = parent.parentElement;
    const input = parent && parent.querySelector('input:not([type=hidden])');
    if (input) return input;
  }
}
return null;
"""


class _Page:
    """The viewer page in headless Chromium, found by the labels a user reads."""

    def __init__(self, driver) -> None:
        self.driver = driver

    def input(self, label: str):
        return _wait(lambda: self.driver.execute_script(_FIND_INPUT, label), 30, f"the {label!r} input")

    def value(self, label: str) -> str:
        return self.input(label).get_attribute("value")

    def choose(self, label: str, option: str) -> None:
        from selenium.webdriver.common.by import By

        self.input(label).click()
        xpath = f"//*[@role='option' and normalize-space()='{option}']"
        _wait(lambda: self.driver.find_elements(By.XPATH, xpath), 30, f"option {option!r} of {label!r}")[0].click()
        _wait(lambda: self.value(label) == option, 30, f"{label!r} to show {option!r}")

    def button(self, text: str) -> None:
        from selenium.webdriver.common.by import By

        xpath = f"//button[normalize-space()='{text}']"
        _wait(lambda: self.driver.find_elements(By.XPATH, xpath), 30, f"the {text!r} button")[0].click()

    def canvas(self) -> np.ndarray:
        """[H, W, 3] uint8 of the 3D view (the narrowest full-height canvas: the one left of the panel)."""
        from PIL import Image

        rect = self.driver.execute_script(
            "const cs=[...document.querySelectorAll('canvas')].map(c=>c.getBoundingClientRect())"
            ".filter(r=>r.width>100); cs.sort((a,b)=>a.width-b.width); const r=cs[0];"
            "return [r.x, r.y, r.width, r.height];"
        )
        page = np.asarray(Image.open(io.BytesIO(self.driver.get_screenshot_as_png())).convert("RGB"))
        x, y, w, h = (int(round(v)) for v in rect)
        return page[y : y + h, x : x + w]

    def resolution(self) -> int:
        """The larger side of the last frame the viewer sent (its stats line "Resolution: WxHpx"), 0 before any."""
        text = self.driver.execute_script("return document.body.innerText")
        found = re.search(r"Resolution: (\d+)x(\d+)px", text)
        return max(int(found.group(1)), int(found.group(2))) if found else 0

    def settled(self, unlike: Optional[np.ndarray] = None, timeout: float = 240, polls: int = 3) -> np.ndarray:
        """The 3D view once the viewer's full-resolution frame ("Max res") is shown and `polls` screenshots in a
        row, half a second apart, agree; with `unlike`, only after a frame different from it has arrived."""
        max_res = int(float(self.value("Max res")))
        if unlike is not None:
            _wait(lambda: self.canvas().shape != unlike.shape or np.abs(self.canvas().astype(int) - unlike).max() > 8,
                  timeout, "a new frame")  # fmt: skip
        previous, agreeing = [self.canvas()], [0]

        def same():
            current = self.canvas()
            stable = (self.resolution() == max_res and current.shape == previous[0].shape
                      and np.abs(current.astype(int) - previous[0]).max() <= 2)  # fmt: skip
            previous[0], agreeing[0] = current, agreeing[0] + 1 if stable else 0
            return current if agreeing[0] >= polls - 1 else None

        return _wait(same, timeout, "the viewer's full-resolution frame")


@pytest.mark.slow
def test_browser_query_highlights_the_object(runs: SimpleNamespace, tmp_path: Path) -> None:
    browser, driver_path = _chromium()
    from PIL import Image
    from selenium import webdriver
    from selenium.webdriver.chrome.options import Options
    from selenium.webdriver.chrome.service import Service

    port = _free_port()
    log = open(tmp_path / "viewer.log", "w")
    env = dict(os.environ, OMP_NUM_THREADS=os.environ.get("OMP_NUM_THREADS", "1"))
    viewer = subprocess.Popen(
        [sys.executable, "-m", "nerfstudio.scripts.viewer.run_viewer", "--load-config", str(runs.semantic),
         "--viewer.websocket-host", "127.0.0.1", "--viewer.websocket-port", str(port),
         "--viewer.image-format", "png", "--viewer.max-num-display-images", "0"],
        stdout=log, stderr=subprocess.STDOUT, env=env,
    )  # fmt: skip
    options = Options()
    options.binary_location = browser
    for argument in ("--headless=new", "--no-sandbox", "--disable-dev-shm-usage", "--window-size=1000,700",
                     "--use-angle=swiftshader", "--enable-unsafe-swiftshader", "--force-device-scale-factor=1"):  # fmt: skip
        options.add_argument(argument)
    driver = None
    try:

        def serving():
            if viewer.poll() is not None:
                raise AssertionError("ns-viewer exited:\n" + (tmp_path / "viewer.log").read_text()[-3000:])
            try:
                return urllib.request.urlopen(f"http://127.0.0.1:{port}", timeout=2).status == 200
            except OSError:
                return False

        _wait(serving, 300, "ns-viewer to serve")
        driver = webdriver.Chrome(service=Service(driver_path), options=options)
        driver.set_page_load_timeout(60)
        driver.set_script_timeout(30)
        driver.get(f"http://127.0.0.1:{port}")
        page = _Page(driver)
        assert page.value("Status").startswith("type a query")
        page.choose("Go to eval view", _first_eval_view(runs.semantic))
        before = page.settled()
        Image.fromarray(before).save(tmp_path / "before.png")

        # This checks that the browser shows the server's selection, not the model's quality (test_semantic_training
        # does that): the 40-iteration run decodes every cluster table-like, so "table" is the query it answers
        # (selecting its clusters); "red ball" is, rightly, no match there.
        page.input("Query").send_keys("table")
        _wait(lambda: "'table':" in page.value("Status"), 120, "the status line to answer 'table'")
        assert "instance(s)" in page.value("Status"), page.value("Status")
        page.choose("Output type", "selection")
        summary_path = runs.semantic.parent / "queries" / "summary.json"
        after = page.settled(unlike=before)
        for _ in range(3):  # a keystroke's query may still re-render after a frame looked final: export, re-check
            summary_path.unlink(missing_ok=True)
            page.button("Export selection")
            _wait(lambda: summary_path.exists() and "view" in json.loads(summary_path.read_text()), 60, "the export")
            again = page.settled()
            if np.abs(again.astype(int) - after).max() <= 2:
                break
            after = again
        Image.fromarray(after).save(tmp_path / "after.png")
        if os.environ.get("ILOV3SPLAT_VIEWER_SCREENSHOT"):  # scripts/viewer_screenshot.py: the README's picture
            page.driver.save_screenshot(os.environ["ILOV3SPLAT_VIEWER_SCREENSHOT"])
        assert page.value("Exported to") == str(summary_path)
        summary = json.loads(summary_path.read_text())
        assert summary["queries"][0]["query"] == "table" and Path(summary["queries"][0]["ply"]).is_file()
        server_mask = np.asarray(Image.open(summary["view"]["mask"])) > 0  # the server's selected pixels
    finally:
        if driver is not None:
            driver.quit()
        viewer.terminate()
        try:
            viewer.wait(timeout=30)
        except subprocess.TimeoutExpired:
            viewer.kill()
        log.close()

    # The server's render fills the 3D view (same aspect ratio): compare at the screenshot's size.
    height, width = before.shape[:2]
    expected = np.asarray(Image.fromarray(server_mask).resize((width, height), Image.NEAREST))
    assert 0.002 < expected.mean() < 0.9, f"selection covers {expected.mean():.3f} of the view"
    b, a = before.astype(float), after.astype(float)
    overlay = np.abs(a - b).max(-1) <= 2  # unchanged pixels: the browser's own drawing over the render, not the render
    highlighted = (np.abs(a - DIM * b).max(-1) > 12) & ~overlay
    # The browser resamples the 512-px frame to the canvas (bilinear): compare 4 px away from the mask boundary.
    from scipy.ndimage import binary_dilation, binary_erosion

    boundary = binary_dilation(expected, iterations=4) & ~binary_erosion(expected, iterations=4)
    inside, outside = expected & ~boundary & ~overlay, ~expected & ~boundary & ~overlay
    print(f"browser: {inside.sum()} px inside the selection, highlighted {highlighted[inside].mean():.3f}; "
          f"{outside.sum()} px outside, dimmed only {1 - highlighted[outside].mean():.4f}")  # fmt: skip
    assert inside.sum() > 50
    assert highlighted[inside].mean() >= 0.95  # differs where the queried object is ...
    assert highlighted[outside].mean() <= 0.01  # ... and nowhere else (there it is the RGB, dimmed)


def _first_eval_view(config: Path) -> str:
    from ilov3splat_ns.trained_run import TrainedRun

    return TrainedRun.load(config).eval_views()[0][0]
