"""Tests of the HTML report (facefactor.viz.report, ``facefactor report``)."""

from __future__ import annotations

import base64
import json
import re
import struct
import zlib

import numpy as np
import pytest
import torch

from facefactor.cli.main import main
from facefactor.viz.report import cumulative_curves_svg, metric_rows, png_data_uri

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """A tiny procedural store, a linear and a PCA run on it, and a store of another topology."""
    from facefactor.data.synth import SynthConfig, synthesize
    from facefactor.workflow import train_run

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    root = tmp_path_factory.mktemp("report")
    store = root / "store"
    synthesize(SynthConfig(preset="fw", source="procedural", ids=16, resolution=24), store,
               progress=lambda m: None)
    other = root / "other"
    synthesize(SynthConfig(preset="fw", source="procedural", ids=4, resolution=26), other,
               progress=lambda m: None)
    linear = train_run("linear", store, root / "run-linear", overrides=["latent_id=8", "latent_exp=8"])
    pca = train_run("pca", store, root / "run-pca", overrides=["latent=10"])
    yield {"root": root, "store": store, "other": other, "linear": linear, "pca": pca}
    torch.set_num_threads(threads)


def _printed_e_avd(run, store, capsys) -> str:
    """The E_avd mean cell of the table ``facefactor eval`` prints."""
    assert main(["eval", str(run), str(store), "--no-generation"]) == 0
    out = capsys.readouterr().out
    header = next(line for line in out.splitlines() if line.startswith("| model"))
    row = next(line for line in out.splitlines() if line.startswith("| ") and "model" not in line)
    cols = [c.strip() for c in header.strip("|").split("|")]
    return [c.strip() for c in row.strip("|").split("|")][cols.index("E_avd mean")]


def _decode_png(data: bytes) -> tuple[int, int, np.ndarray]:
    """Width, height and pixels of an 8-bit RGB PNG, decoded with a slow obvious loop."""
    assert data[:8] == PNG_SIGNATURE
    pos, idat, width = 8, b"", None
    while pos < len(data):
        (n,), kind = struct.unpack(">I", data[pos:pos + 4]), data[pos + 4:pos + 8]
        body = data[pos + 8:pos + 8 + n]
        if kind == b"IHDR":
            width, height, depth, ctype = struct.unpack(">IIBB", body[:10])
            assert (depth, ctype) == (8, 2)
        elif kind == b"IDAT":
            idat += body
        pos += 12 + n
    raw = zlib.decompress(idat)
    stride = 3 * width + 1
    assert len(raw) == stride * height
    prev, rows = [0] * (3 * width), []
    for r in range(height):  # filters "None" (0) and "Up" (2), those encode_png writes
        kind, line = raw[r * stride], raw[r * stride + 1:(r + 1) * stride]
        assert kind in (0, 2)
        cur = [(b + (p if kind == 2 else 0)) % 256 for b, p in zip(line, prev)]
        rows.append(bytes(cur))
        prev = cur
    return width, height, np.frombuffer(b"".join(rows), dtype=np.uint8).reshape(height, width, 3)


def test_report_of_two_runs(runs, tmp_path, capsys):
    store, linear, pca = runs["store"], runs["linear"], runs["pca"]
    out = tmp_path / "x.html"
    assert main(["report", str(linear), str(pca), "--store", str(store), "--out", str(out)]) == 0
    assert "wrote" in capsys.readouterr().out
    text = out.read_text()
    assert text.startswith("<!DOCTYPE html>") and "</html>" in text
    # both runs' E_avd as `facefactor eval` prints it, in a cell of the metric table
    values = []
    for run in (linear, pca):
        value = _printed_e_avd(run, store, capsys)
        assert re.fullmatch(r"\d+\.\d{4}", value)
        assert re.search(rf'<td( class="best")?>{re.escape(value)}</td>', text)
        values.append(value)
    # the lower E_avd of the two is marked best in its row, which states its unit and direction
    row = re.search(r"<tr><td>E_avd mean</td>.*?</tr>", text).group(0)
    assert "mm &darr;" in row and f'<td class="best">{min(values, key=float)}</td>' in row
    assert "<tr><td>SP</td>" in text and "<tr><td>DIV</td>" in text
    assert "linear (run-linear)" in text and "pca (run-pca)" in text
    # embedded images decode: PNG signature, header and pixel data of the right size
    uris = re.findall(r'src="data:image/png;base64,([^"]+)"', text)
    assert len(uris) == 1 + 1 + 4  # heatmaps of each run; linear: decomposition, interpolation, 2 transfer
    for u in uris:
        data = base64.b64decode(u, validate=True)
        w, h, pix = _decode_png(data)
        assert w > 100 and h > 100 and pix.min() < 128 < pix.max()  # a drawing, not a blank image
    assert not re.search(r'src="(?!data:)', text)  # self-contained: no external image
    # one SVG with one cumulative curve per run
    svg = re.findall(r"<svg.*?</svg>", text, flags=re.S)
    assert len(svg) == 1 and svg[0].count("<polyline") == 2
    # reproduction commands
    assert f"facefactor interpolate {linear} {store}#" in text
    assert "--factor identity --steps 5" in text and "--factor expression --steps 5" in text
    assert f"facefactor transfer {linear} --identity {store}#" in text
    assert f"facefactor neutralize {linear} {store}#" in text
    assert f"facefactor eval {pca} {store}" in text
    # PCA does not disentangle: a note instead of its figures
    assert "pca does not disentangle identity from expression" in text
    assert f"facefactor interpolate {pca}" not in text
    assert not list(tmp_path.glob(".x.html.*"))  # no temporary file left


def test_report_reads_matching_eval_json_only(runs, tmp_path, capsys):
    store, linear = runs["store"], runs["linear"]
    doc_path = linear / "eval.json"
    try:
        assert main(["eval", str(linear), str(store), "--no-generation", "--json", str(doc_path)]) == 0
        capsys.readouterr()
        doc = json.loads(doc_path.read_text())
        doc["reconstruction"]["e_avd"]["mean"] = 123.456789  # a mark to see whether it was read
        doc_path.write_text(json.dumps(doc))
        out = tmp_path / "a.html"
        assert main(["report", str(linear), "--store", str(store), "--out", str(out)]) == 0
        text = out.read_text()
        assert "<td>123.4568</td>" in text and "read from eval.json" in text
        doc["split"] = "another"  # no longer this store's test set: evaluated afresh
        doc_path.write_text(json.dumps(doc))
        assert main(["report", str(linear), "--store", str(store), "--out", str(out)]) == 0
        text = out.read_text()
        assert "123.4568" not in text and "evaluated now" in text
    finally:
        doc_path.unlink(missing_ok=True)


@pytest.mark.parametrize("case", ["missing_run", "other_topology", "missing_store"])
def test_report_bad_input(runs, tmp_path, capsys, case):
    run, store = str(runs["linear"]), str(runs["store"])
    if case == "missing_run":
        run = str(tmp_path / "nope")
    elif case == "other_topology":
        store = str(runs["other"])
    else:
        store = str(tmp_path / "no-store")
    out = tmp_path / "r.html"
    assert main(["report", run, "--store", store, "--out", str(out)]) == 1
    err = capsys.readouterr().err
    assert err.startswith("facefactor: error:") and err.count("\n") == 1
    assert {"missing_run": "nope", "other_topology": "vertices", "missing_store": "no-store"}[case] in err
    assert not out.exists()


def test_cumulative_curves_svg_points():
    thr, share = [0.0, 1.0, 2.0], [0.0, 0.5, 1.0]
    svg = cumulative_curves_svg([("a <b>", thr, share)], width=248, height=152)
    # plot box: x from 48 to 48 + 188, y from 12 (100 %) to 12 + 100 (0 %)
    pts = re.search(r'points="([^"]+)"', svg).group(1).split()
    expect = [(48 + 188 * x / 2.0, 12 + 100 * (1 - y)) for x, y in zip(thr, share)]
    got = np.array([[float(c) for c in p.split(",")] for p in pts])
    np.testing.assert_allclose(got, np.array(expect), atol=0.05)
    assert "a &lt;b&gt;" in svg
    with pytest.raises(ValueError, match="no curve"):
        cumulative_curves_svg([])
    with pytest.raises(ValueError, match="2 thresholds but 3 shares"):
        cumulative_curves_svg([("x", [0, 1], [0, 0.5, 1])])


def test_metric_rows_transposes_the_printed_table():
    from facefactor.metrics.protocol import format_eval_table

    def doc(e):
        s = {"mean": e, "median": e / 2}
        return {"method": "m", "reconstruction": {"e_avd": s, "e_sed": s}, "timing": {}}

    header, rows = metric_rows([doc(1.0), doc(2.5)], ["r1", "r2"])
    assert header == ["metric", "r1", "r2"]
    table = format_eval_table([doc(1.0), doc(2.5)], ["r1", "r2"]).splitlines()
    cols = [c.strip() for c in table[0].strip("|").split("|")]
    assert [r[0] for r in rows] == cols[1:]
    assert rows[cols.index("E_avd mean") - 1] == ["E_avd mean", "1.0000", "2.5000"]
    assert rows[cols.index("E_avd median") - 1] == ["E_avd median", "0.5000", "1.2500"]


def test_png_data_uri_round_trip():
    img = np.zeros((3, 4, 3), dtype=np.uint8)
    img[1, 2] = (10, 200, 30)
    uri = png_data_uri(img)
    assert uri.startswith("data:image/png;base64,")
    w, h, pix = _decode_png(base64.b64decode(uri.split(",", 1)[1]))
    assert (w, h) == (4, 3) and np.array_equal(pix, img)


def test_cumulative_curve_spans_the_data():
    from facefactor.metrics.protocol import CURVE_THRESHOLDS

    thr = np.asarray(CURVE_THRESHOLDS)
    assert thr[0] == 0.0 and thr.max() >= 100 and np.all(np.diff(thr) > 0)
    good = np.clip(thr / 2.0, 0, 1)            # all vertices under 2 mm
    poor = np.clip(thr / 40.0, 0, 1)           # reaches 100% at 40 mm
    svg = cumulative_curves_svg([("good", thr, good), ("poor", thr, poor)])
    ticks = [float(t) for t in re.findall(r'text-anchor="middle">([\d.]+)</text>', svg)]
    assert max(ticks) == 40.0  # the axis ends where the poorer curve reaches 100%, not at 5 mm
    svg_good = cumulative_curves_svg([("good", thr, good)])
    assert max(float(t) for t in re.findall(r'text-anchor="middle">([\d.]+)</text>', svg_good)) == 2.0


def test_training_section_reads_any_log_columns(tmp_path):
    from facefactor.viz.report import training_section_html

    run = tmp_path / "run"
    (run / "phases" / "1-id").mkdir(parents=True)
    (run / "config.json").write_text('{"epochs": 3, "lr": 0.001}')
    (run / "train_summary.json").write_text('{"n_train_samples": 12, "split": "default", "train_time_s": 4.5}')
    (run / "phases" / "1-id" / "log.csv").write_text(
        "epoch,step,train/loss,val/loss,time/epoch_s\n1,4,2.0,2.5,1.0\n2,8,1.0,1.5,1.5\n3,12,0.5,1.25,2.0\n")
    html = training_section_html(run)
    assert "phases/1-id: 3 epochs, 4.5 s" in html
    assert "train/loss: 2 &rarr; 0.5" in html and "val/loss: 2.5 &rarr; 1.25" in html
    assert html.count("<polyline") == 2 and "&quot;lr&quot;: 0.001" in html
    assert "trained on 12 samples" in html
def test_learning_curves_and_line_chart(tmp_path):
    from facefactor.viz.report import learning_curves, line_chart_svg

    (tmp_path / "a").mkdir()
    (tmp_path / "a" / "log.csv").write_text("epoch,step,train/loss,eval/test_e_avd\n1,5,0.9,2.0\n2,10,0.5,1.5\n")
    (tmp_path / "0").mkdir()   # a second stage (written later): its epochs continue the count
    (tmp_path / "0" / "log.csv").write_text("epoch,step,eval/test_e_avd\n1,5,1.25\n")
    import os

    os.utime(tmp_path / "0" / "log.csv", ns=(2 * 10**18, 2 * 10**18))
    os.utime(tmp_path / "a" / "log.csv", ns=(10**18, 10**18))
    assert learning_curves(tmp_path) == [("test_e_avd", [1.0, 2.0, 3.0], [2.0, 1.5, 1.25])]
    assert learning_curves(tmp_path / "a" / "nothing") == []
    svg = line_chart_svg([("test", [1, 2, 3], [2.0, float("nan"), 1.0])], xlabel="epoch", ylabel="mm")
    assert svg.startswith("<svg") and svg.count("<polyline") == 1 and ">test<" in svg
    with pytest.raises(ValueError, match="no finite point"):
        line_chart_svg([("x", [1.0], [float("nan")])], xlabel="e", ylabel="mm")


def test_each_heatmap_figure_has_its_own_99th_percentile_scale(runs, tmp_path):
    """The best / median / worst heatmap of each run is coloured 0 to the 99th percentile of its own
    per-vertex errors (rounded up to two significant digits), recomputed here from the run's
    evaluation: not one scale over all runs."""
    from facefactor.data import Store
    from facefactor.models import load_model
    from facefactor.viz.report import load_or_evaluate

    out = tmp_path / "h.html"
    assert main(["report", str(runs["linear"]), str(runs["pca"]), "--store", str(runs["store"]),
                 "--out", str(out)]) == 0
    scales = [float(v) for v in re.findall(r"0 to ([0-9.]+) mm \(the 99th percentile of its per-vertex errors",
                                           out.read_text())]
    assert len(scales) == 2
    store = Store.open(runs["store"])
    for run, got in zip((runs["linear"], runs["pca"]), scales):
        model = load_model(run)
        doc, _ = load_or_evaluate(run, model, store)
        ps = doc["reconstruction"]["per_sample"]
        order = np.argsort(np.asarray(ps["e_avd"]), kind="stable")
        idx = np.asarray(ps["index"])[order[[0, len(order) // 2, -1]]]
        gt = np.array(store.vertices[idx], dtype=np.float64)
        with torch.no_grad():
            rec = model.decode(model.encode(torch.as_tensor(gt, dtype=torch.float32))).double().numpy()
        p99 = float(np.percentile(np.linalg.norm(rec - gt, axis=-1), 99))
        assert p99 <= got <= 1.1 * p99, (run, got, p99)  # p99 rounded up to two significant digits
    assert scales[0] != scales[1]  # the linear model's errors and PCA's are on different scales
