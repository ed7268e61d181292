"""The viewer driven in real headless Chromium (Debian's chromium through Playwright; no browser download).

Skips when chromium, Playwright or three.js are missing, unless ``FACEFACTOR_REQUIRE_BROWSER=1``
(set by .ci/run), where their absence fails. ``FACEFACTOR_VIEWER_SCREENSHOT=PATH`` also saves the
screenshot of the edited view there (docs/figures/viewer.png is made so), and
``FACEFACTOR_VIEWER_SCAN_SCREENSHOT=PATH`` that of a fitted scan (docs/figures/viewer_scan.png).
"""

from __future__ import annotations

import contextlib
import os
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

CHROMIUM = os.environ.get("FACEFACTOR_CHROMIUM", "/usr/bin/chromium")
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
                 "--disable-component-update", "--disable-sync", "--no-first-run"]
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


@contextlib.contextmanager
def _viewer_page(url: str, **page_options):
    """A chromium page on the viewer at ``url`` and the list its page errors are collected in."""
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        try:
            page = browser.new_page(**page_options)
            errors: list[str] = []
            page.on("pageerror", lambda e: errors.append(str(e)))
            page.goto(url)
            yield page, errors
        finally:
            browser.close()


def _missing() -> str | None:
    try:
        import playwright.sync_api  # noqa: F401
    except ImportError:
        return "Python Playwright is not installed (pip install facefactor[dev])"
    if not (os.path.isfile(CHROMIUM) and os.access(CHROMIUM, os.X_OK)):
        return f"no chromium at {CHROMIUM} (apt-get install chromium)"
    from facefactor.viz.viewer import find_three

    try:
        find_three()
    except FileNotFoundError as err:
        return str(err)
    return None


@pytest.fixture(scope="module")
def browser_needs():
    why = _missing()
    if why is not None:
        if os.environ.get("FACEFACTOR_REQUIRE_BROWSER") == "1":
            pytest.fail(f"FACEFACTOR_REQUIRE_BROWSER=1 but the browser test cannot run: {why}")
        pytest.skip(why)


@pytest.fixture(scope="module")
def served(browser_needs, tmp_path_factory):
    """A tiny procedural store, a linear run on it, another topology's store, and the viewer serving them."""
    from facefactor.data.synth import SynthConfig, synthesize
    from facefactor.workflow import train_run
    from facefactor.viz.viewer import ViewerApp, make_server

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    root = tmp_path_factory.mktemp("viewer-browser")
    store, other = root / "store", root / "other"
    synthesize(SynthConfig(preset="fw", source="procedural", ids=10, resolution=32), store, progress=lambda m: None)
    synthesize(SynthConfig(preset="fw", source="procedural", ids=3, resolution=24), other, progress=lambda m: None)
    run = train_run("linear", store, root / "run-linear", overrides=["latent_id=6", "latent_exp=10"])
    pca = train_run("pca", store, root / "run-pca", overrides=["latent=8"])
    app = ViewerApp([run, pca], [store], n_directions=3)
    srv = make_server(app, "127.0.0.1", 0)
    srv.start_background()
    yield {"server": srv, "app": app, "root": root, "store": store, "other": other}
    srv.shutdown()
    srv.server_close()
    torch.set_num_threads(threads)


def _download(page, tmp_path: Path, name: str) -> np.ndarray:
    from facefactor.io import read_mesh

    with page.expect_download(timeout=30_000) as info:
        page.click("#download")
    path = tmp_path / name
    info.value.save_as(str(path))
    return read_mesh(path).vertices


def _same_mesh(got: np.ndarray, want: np.ndarray) -> None:
    """The downloaded OBJ equals the server's mesh up to float32 rounding (1e-5 mm): the server's
    own recomputation may differ in the last bit with the thread count."""
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-5)


def _wait_computed(page, n: int) -> None:
    page.wait_for_function(f"window.facefactorViewer.computed >= {n} && !window.facefactorViewer.busy",
                           timeout=30_000)


_DRAWN_SHARE = """() => {
  const c = document.getElementById('view');
  const t = document.createElement('canvas');
  t.width = c.width; t.height = c.height;
  const g = t.getContext('2d');
  g.drawImage(c, 0, 0);
  const d = g.getImageData(0, 0, t.width, t.height).data;
  let n = 0;
  for (let i = 0; i < d.length; i += 4) if (Math.abs(d[i] - 244) + Math.abs(d[i+1] - 244) + Math.abs(d[i+2] - 244) > 30) n++;
  return n / (d.length / 4);
}"""


def test_viewer_in_headless_chromium(served, tmp_path):
    from facefactor.data import Store
    from facefactor.io import write_mesh

    srv, app = served["server"], served["app"]
    with _viewer_page(srv.url, viewport={"width": 1280, "height": 640}, accept_downloads=True) as (page, errors):
        page.wait_for_function("window.facefactorViewer && window.facefactorViewer.ready", timeout=30_000)
        _wait_computed(page, 1)
        assert page.inner_text("#message") == "" and errors == []
        labels = page.locator("#labels div").all_inner_texts()
        assert [t.split("\n")[0] for t in labels] == ["input", "reconstruction", "edited", "identity", "expression"]
        assert page.evaluate(_DRAWN_SHARE) > 0.05  # WebGL drew the faces, not an empty canvas

        # load a face from the store by index
        page.fill("#index", "17")
        page.click("#load")
        _wait_computed(page, 2)
        assert "store#17 (" in page.inner_text("#label-input")
        before = _download(page, tmp_path, "before.obj")
        req = {"run": 0, "face": {"store": 0, "index": 17}}
        _same_mesh(before, app.compute(req)["meshes"]["edited"])

        # move the identity pc1 slider to its end with the keyboard, as a user would
        n = page.evaluate("window.facefactorViewer.computed")
        page.focus("#slider-identity-1")
        page.keyboard.press("End")
        page.wait_for_function(f"window.facefactorViewer.computed > {n} && !window.facefactorViewer.busy",
                               timeout=30_000)
        assert page.input_value("#slider-identity-1") == "3"
        after = _download(page, tmp_path, "after.obj")
        assert np.linalg.norm(after - before, axis=1).max() > 1.0  # the mesh changed (mm)
        want = app.compute({**req, "edits": {"identity": [3.0, 0.0, 0.0]}})["meshes"]["edited"]
        _same_mesh(after, want)

        # the heatmap
        page.check("#heatmap")
        assert page.is_visible("#colorbar") and page.inner_text("#cb-max").endswith("mm")
        page.wait_for_timeout(200)
        shot = tmp_path / "viewer.png"
        page.screenshot(path=str(shot))
        data = shot.read_bytes()
        assert data[:8] == PNG_SIGNATURE and len(data) > 10_000
        extra = os.environ.get("FACEFACTOR_VIEWER_SCREENSHOT")
        if extra:
            shutil.copyfile(shot, extra)

        # a malformed upload: a message in the page, the view unchanged, the server alive
        page.set_input_files("#upload", files=[{"name": "broken.obj", "mimeType": "text/plain",
                                                "buffer": b"v 1.0 2.0 3.0\nv 1.0 oops 3.0\nf 1 2 3\n"}])
        page.wait_for_function("document.getElementById('message').textContent.length > 0", timeout=30_000)
        assert page.get_attribute("#message", "class") == "error"
        assert page.inner_text("#message").startswith("broken.obj:2:")
        # a face of another topology: both vertex counts named
        other = Store.open(served["other"])
        path = write_mesh(tmp_path / "other.obj", np.asarray(other.vertices[0], np.float64), other.faces)
        page.set_input_files("#upload", files=[str(path)])
        page.wait_for_function("document.getElementById('message').textContent.includes('other.obj')",
                               timeout=30_000)
        msg = page.inner_text("#message")
        assert f"{other.num_vertices} vertices, but model 'linear' has {app.runs[0].model.num_vertices}" in msg
        page.screenshot(path=str(tmp_path / "viewer-error.png"))
        assert "store#17 (" in page.inner_text("#label-input")
        _same_mesh(_download(page, tmp_path, "still.obj"), want)

        # a good upload replaces the face
        x = np.asarray(Store.open(served["store"]).vertices[3], np.float64)
        good = write_mesh(tmp_path / "mine.obj", x, Store.open(served["store"]).faces)
        n = page.evaluate("window.facefactorViewer.computed")
        page.set_input_files("#upload", files=[str(good)])
        page.wait_for_function(f"window.facefactorViewer.computed > {n} && !window.facefactorViewer.busy",
                               timeout=30_000)
        assert page.get_attribute("#message", "class") == "info"
        assert "mine.obj" in page.inner_text("#label-input")

        # the expression of a second face, at half intensity
        page.click("#reset")
        page.fill("#index", "17")
        page.click("#load")
        page.fill("#expr-index", "30")
        n = page.evaluate("window.facefactorViewer.computed")
        page.click("#load-expr")
        page.wait_for_function(f"window.facefactorViewer.computed > {n} && !window.facefactorViewer.busy",
                               timeout=30_000)
        n = page.evaluate("window.facefactorViewer.computed")
        page.focus("#intensity")
        for _ in range(10):  # 1.00 -> 0.50 in steps of 0.05
            page.keyboard.press("ArrowLeft")
        page.wait_for_function(f"window.facefactorViewer.computed > {n} && !window.facefactorViewer.busy "
                               "&& window.facefactorViewer.intensity === 0.5", timeout=30_000)
        assert "store#30 (" in page.inner_text("#label-expression")
        got = _download(page, tmp_path, "transfer.obj")
        want = app.compute({"run": 0, "face": {"store": 0, "index": 17}, "expression": {"store": 0, "index": 30},
                            "intensity": 0.5})["meshes"]["edited"]
        _same_mesh(got, want)

        # another run: PCA has one code, no transfer and no intensity
        n = page.evaluate("window.facefactorViewer.computed")
        page.select_option("#run", "1")
        page.wait_for_function(f"window.facefactorViewer.computed > {n} && !window.facefactorViewer.busy",
                               timeout=30_000)
        assert page.locator("#labels div").count() == 3
        assert not page.is_visible("#transfer-box") and not page.is_visible("#intensity-box")
        assert page.locator("#sliders input[type=range]").count() == 3
        page.focus("#slider-latent-2")
        page.keyboard.press("Home")
        page.wait_for_function("window.facefactorViewer.computed > 0 && !window.facefactorViewer.busy "
                               "&& window.facefactorViewer.edits.latent[1] === -3", timeout=30_000)
        _wait_computed(page, page.evaluate("window.facefactorViewer.computed"))
        got = _download(page, tmp_path, "pca.obj")
        want = app.compute({"run": 1, "face": {"store": 0, "index": 0},
                            "edits": {"latent": [0.0, -3.0, 0.0]}})["meshes"]["edited"]
        _same_mesh(got, want)
        assert errors == []


def test_viewer_fills_the_canvas_picks_faces_by_name_and_labels_each_scale(served):

    srv = served["server"]
    with _viewer_page(srv.url, viewport={"width": 1280, "height": 800}) as (page, errors):
        page.wait_for_function("window.facefactorViewer && window.facefactorViewer.ready", timeout=30_000)
        _wait_computed(page, 1)
        # the meshes fill the window's height (was 1.3 x the panel width: the top 40%)
        share = page.evaluate("document.getElementById('view').clientHeight / window.innerHeight")
        assert share > 0.8, share
        # a face by name; then a name that does not exist keeps the face and its label
        page.fill("#index", "id0003/smile")
        page.click("#load")
        _wait_computed(page, 2)
        assert "(id0003, smile)" in page.inner_text("#label-input")
        page.fill("#index", "id0003/nosuch")
        page.click("#load")
        page.wait_for_function("document.getElementById('message').textContent.includes('nosuch')",
                               timeout=30_000)
        assert "no expression 'nosuch'" in page.inner_text("#message")
        assert "(id0003, smile)" in page.inner_text("#label-input")
        assert page.evaluate("window.facefactorViewer.face.index") == "id0003/smile"
        # each heatmap on its own scale, named under its panel
        n = page.evaluate("window.facefactorViewer.computed")
        page.focus("#slider-identity-1")
        page.keyboard.press("End")
        page.wait_for_function(f"window.facefactorViewer.computed > {n} && !window.facefactorViewer.busy",
                               timeout=30_000)
        page.check("#heatmap")
        s = page.evaluate("window.facefactorViewer.result.summary")
        assert s["vmax_edited"] > s["vmax_reconstruction"]  # a 3-std edit moves more than the error
        assert f"colours 0-{s['vmax_reconstruction']:g} mm" in page.inner_text("#label-reconstruction")
        assert f"colours 0-{s['vmax_edited']:g} mm" in page.inner_text("#label-edited")
        assert errors == []


def test_lazy_viewer_opens_at_once_and_shows_progress_while_the_directions_compute(served, monkeypatch):
    """``facefactor serve`` (lazy): the port opens before the sliders' principal directions exist;
    with a slow computation (each code held until the test lets it go) the page draws the faces,
    says how many codes are done and which one is computing, and builds the sliders at the end."""
    import threading
    import time


    from facefactor.apps import edit
    from facefactor.viz.viewer import ViewerApp, make_server

    real, gate, started = edit.run_code_statistics, threading.Semaphore(0), []

    def slow(model, factor, **kw):
        started.append(factor)
        assert gate.acquire(timeout=120), "the test never let the computation go"
        return real(model, factor, **kw)

    monkeypatch.setattr(edit, "run_code_statistics", slow)
    root = served["root"]
    t0 = time.perf_counter()
    app = ViewerApp([root / "run-linear", root / "run-pca"], [served["store"]], n_directions=3, lazy=True)
    srv = make_server(app, "127.0.0.1", 0)
    srv.start_background()
    opened = time.perf_counter() - t0
    status = "document.getElementById('status').textContent"
    try:
        assert opened < 15 and not app.ready and app.info()["loading"]["total"] == 3
        with _viewer_page(srv.url, viewport={"width": 1280, "height": 800}) as (page, errors):
            page.wait_for_function("window.facefactorViewer && window.facefactorViewer.ready", timeout=30_000)
            _wait_computed(page, 1)  # input, reconstruction, ... drawn while nothing is ready
            assert page.evaluate(_DRAWN_SHARE) > 0.05
            page.wait_for_function(f"{status}.includes('0/3 codes done')", timeout=30_000)
            assert "identity code" in page.inner_text("#status") and started == ["identity"]
            assert page.locator("#sliders input[type=range]").count() == 0
            gate.release()  # the identity code's directions: the page counts one
            page.wait_for_function(f"{status}.includes('1/3 codes done') && {status}.includes('expression code')",
                                   timeout=30_000)
            assert not app.ready and page.locator("#sliders input[type=range]").count() == 0
            gate.release(2)  # the rest
            page.wait_for_function(f"{status} === ''", timeout=60_000)
            assert app.ready and started == ["identity", "expression", "latent"]
            page.wait_for_function("document.querySelectorAll('#sliders input[type=range]').length === 6",
                                   timeout=30_000)  # 3 per code of the linear run
            n = page.evaluate("window.facefactorViewer.computed")
            page.focus("#slider-identity-1")
            page.keyboard.press("End")
            page.wait_for_function(f"window.facefactorViewer.computed > {n} && !window.facefactorViewer.busy",
                                   timeout=30_000)
            assert page.input_value("#slider-identity-1") == "3" and errors == []
    finally:
        gate.release(10)
        srv.shutdown()
        srv.server_close()


def test_viewer_fits_an_uploaded_scan_and_edits_it(served, tmp_path):
    """A raw scan through the page: fitted with its progress shown, drawn as points beside the
    fitted face with the mean residual, then edited from the fitted codes; a malformed scan is
    one message in the page."""
    from facefactor.data import Store
    from facefactor.data.scans import make_raw_scan

    srv, app = served["server"], served["app"]
    st = Store.open(served["store"])
    truth = np.asarray(st.vertices[int(st.split("default").test[0])], np.float64)
    sc = make_raw_scan(truth, st.faces, n_points=3000, noise=0.2, max_rotation=10, max_translation=10, seed=3)
    path = tmp_path / "scan.xyz"
    np.savetxt(path, sc.points, fmt="%.4f")
    with _viewer_page(srv.url, viewport={"width": 1280, "height": 640}, accept_downloads=True) as (page, errors):
        page.wait_for_function("window.facefactorViewer && window.facefactorViewer.ready", timeout=30_000)
        _wait_computed(page, 1)
        page.set_input_files("#upload-scan", files=[{"name": "bad.xyz", "mimeType": "text/plain",
                                                     "buffer": b"1 2 3\n4 5\n"}])
        page.wait_for_function("document.getElementById('message').textContent.length > 0", timeout=30_000)
        assert page.get_attribute("#message", "class") == "error"
        assert page.inner_text("#message") == "bad.xyz:2: expected at least 3 numbers (x y z) per point, got 2: '4 5'"
        n = page.evaluate("window.facefactorViewer.computed")
        page.set_input_files("#upload-scan", files=[str(path)])
        page.wait_for_function(f"window.facefactorViewer.computed > {n} && !window.facefactorViewer.busy",
                               timeout=120_000)
        assert "scan.xyz: 3000 points, fitted: mean residual" in page.inner_text("#message")
        labels = page.locator("#labels div").all_inner_texts()
        assert [t.split("\n")[0] for t in labels] == ["scan", "fitted", "edited", "identity", "expression"]
        fit = page.evaluate("window.facefactorViewer.result.summary.fit")
        assert f"mean residual {fit['mean_residual_mm']:.3f} mm" in page.inner_text("#label-fitted")
        assert page.evaluate(_DRAWN_SHARE) > 0.05
        token = page.evaluate("window.facefactorViewer.face.upload")
        n = page.evaluate("window.facefactorViewer.computed")
        page.focus("#slider-identity-1")
        page.keyboard.press("End")
        page.wait_for_function(f"window.facefactorViewer.computed > {n} && !window.facefactorViewer.busy",
                               timeout=30_000)
        want = app.compute({"run": 0, "face": {"upload": token}, "edits": {"identity": [3.0, 0.0, 0.0]}})
        _same_mesh(_download(page, tmp_path, "scan_edited.obj"), want["meshes"]["edited"])
        page.check("#heatmap")  # the scan's points coloured by their residuals
        assert "residual colours 0-" in page.inner_text("#label-scan")
        extra = os.environ.get("FACEFACTOR_VIEWER_SCAN_SCREENSHOT")
        if extra:
            page.wait_for_timeout(200)
            page.screenshot(path=extra)
        assert errors == []
