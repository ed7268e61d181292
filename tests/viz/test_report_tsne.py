"""Tests of the t-SNE figure of the HTML report (facefactor.viz.report)."""

from __future__ import annotations

import base64
import re

import numpy as np
import pytest
import torch

from facefactor.viz.report import build_report, tsne_scatter_svg


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    from facefactor.data.synth import SynthConfig, synthesize
    from facefactor.workflow import train_run

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    root = tmp_path_factory.mktemp("report-tsne")
    store = root / "store"
    # the FaceScape-like preset holds out 30 % of the identities: 3 test identities x 20 expressions
    synthesize(SynthConfig(preset="scape", source="procedural", ids=10, resolution=24), store, progress=lambda m: None)
    linear = train_run("linear", store, root / "run-linear", overrides=["latent_id=5", "latent_exp=8"])
    pca = train_run("pca", store, root / "run-pca", overrides=["latent=10"])
    yield {"store": store, "linear": linear, "pca": pca}
    torch.set_num_threads(threads)


def _tsne_svgs(text: str) -> list[str]:
    figs = re.findall(r'<figure class="tsne">.*?</figure>', text, flags=re.S)
    assert len(figs) == 1
    uris = re.findall(r'src="data:image/svg\+xml;base64,([^"]+)"', figs[0])
    return [base64.b64decode(u, validate=True).decode("utf-8") for u in uris]


def _fills(svg: str) -> list[str]:
    return re.findall(r'<circle [^>]*fill="(#[0-9a-f]{6})"', svg)


def test_report_tsne_figure_of_both_codes(runs):
    from facefactor.data import Store
    from facefactor.metrics.clusters import silhouette_score

    store = Store.open(runs["store"])
    test = np.asarray(store.split("default").test)
    text = build_report([runs["linear"], runs["pca"]], runs["store"])
    svgs = _tsne_svgs(text)  # exactly one figure: the linear run's (PCA has no identity / expression codes)
    assert len(svgs) == 4
    titles = [re.search(r"<text [^>]*>([^<]+)</text>", s).group(1) for s in svgs]
    assert [t.split(" (")[0] for t in titles] == ["identity codes by identity", "identity codes by expression",
                                                  "expression codes by identity", "expression codes by expression"]
    ident = np.asarray(store.samples.identity)[test].astype(str)
    expr = np.asarray(store.samples.expression)[test].astype(str)
    from facefactor.models import load_model

    model = load_model(runs["linear"])
    with torch.no_grad():
        codes = model.encode(torch.as_tensor(np.asarray(store.vertices[test]), dtype=torch.float32))
    want = {}
    for factor in ("identity", "expression"):
        x = getattr(codes, factor).double().numpy()
        for by, lab in (("identity", ident), ("expression", expr)):
            want[(factor, by)] = silhouette_score(x, lab)
    got = [float(re.search(r"silhouette (-?\d+\.\d\d)\)", t).group(1)) for t in titles]
    assert got == [round(want[k], 2) for k in [("identity", "identity"), ("identity", "expression"),
                                               ("expression", "identity"), ("expression", "expression")]]
    # the linear model's codes are disentangled on this data: each code clusters by its own label
    assert want[("identity", "identity")] > want[("identity", "expression")]
    assert want[("expression", "expression")] > want[("expression", "identity")]
    # one point per test sample; one colour per label, the same for the same label
    for svg, lab in zip(svgs, [ident, expr, ident, expr]):
        fills = _fills(svg)
        assert len(fills) == len(test)
        pairs = set(zip(lab.tolist(), fills))
        assert len(pairs) == len(set(lab.tolist())) == len(set(fills))
    assert "facefactor report" in text.split('<figure class="tsne">')[1].split("</figure>")[0]
    assert f"of all {len(test)} test samples" in text


def test_report_tsne_draws_at_most_the_cap(runs, monkeypatch):
    import facefactor.viz.report as report

    monkeypatch.setattr(report, "TSNE_MAX_POINTS", 20)
    text = build_report([runs["linear"]], runs["store"])
    svgs = _tsne_svgs(text)
    assert all(len(_fills(s)) == 20 for s in svgs)
    assert "20 (drawn at random, seed 0) of the" in text


def test_tsne_scatter_svg_positions():
    svg = tsne_scatter_svg([[0.0, 0.0], [2.0, 0.0], [0.0, 1.0]], ["b", "a", "b"], "t <x>", size=100)
    # plot area x 12..88, y 28..88: span 2, scale min(76, 60) / 2 = 30, centre (50, 58), +y up
    pts = [(float(a), float(b)) for a, b in re.findall(r'cx="([^"]+)" cy="([^"]+)"', svg)]
    assert pts == [(20.0, 73.0), (80.0, 73.0), (20.0, 43.0)]
    fills = _fills(svg)
    assert fills[0] == fills[2] != fills[1]
    assert fills[1] == "#1f77b4"  # "a" sorts first: the first colour
    assert "t &lt;x&gt;" in svg
    with pytest.raises(ValueError, match=r"shape \(N, 2\)"):
        tsne_scatter_svg(np.zeros((3, 3)), [0, 1, 2], "x")
    with pytest.raises(ValueError, match="3 points but labels of shape"):
        tsne_scatter_svg(np.zeros((3, 2)), [0, 1], "x")
    with pytest.raises(ValueError, match="NaN or inf"):
        tsne_scatter_svg([[0.0, np.nan]], [0], "x")
