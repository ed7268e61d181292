"""Tests of the viewer's logic and HTTP server without a browser (facefactor.viz.viewer, ``facefactor serve``)."""

from __future__ import annotations

import http.client
import json
import urllib.error
import urllib.request
from pathlib import Path

import numpy as np
import pytest
import torch

from facefactor.cli.main import main
from facefactor.models.base import CapabilityError, Codes, FaceModel, register_model

_NX, _NY = 5, 4  # the grid of the part-code toy model


@register_model("_viewer_toy_parts")
class _ToyParts(FaceModel):
    """``x = mean + B [c_id, c_exp, c_nose]`` with B (3V, 6) orthonormal: identity, expression and a nose code."""

    capabilities = frozenset({"reconstruct", "disentangle", "parts"})

    def __init__(self, config):
        super().__init__(config)
        v = int(config["num_vertices"])
        self.register_buffer("faces_buf", torch.zeros(int(config["num_faces"]), 3, dtype=torch.int64))
        self.register_buffer("mean", torch.zeros(v, 3, dtype=torch.float64))
        self.register_buffer("basis", torch.zeros(3 * v, 6, dtype=torch.float64))

    def encode(self, verts):
        c = (verts.double() - self.mean).reshape(verts.shape[0], -1) @ self.basis
        return Codes(identity=c[:, 0:2], expression=c[:, 2:4], parts={"nose": c[:, 4:6]})

    def _mesh(self, c):
        return self.mean + (c @ self.basis.T).reshape(c.shape[0], -1, 3)

    def decode(self, codes):
        return self._mesh(torch.cat([codes.identity, codes.expression, codes.parts["nose"]], dim=1))

    def identity_mesh(self, codes):
        z = torch.zeros_like(codes.identity)
        return self._mesh(torch.cat([codes.identity, z, z], dim=1))

    def expression_mesh(self, codes):
        z = torch.zeros_like(codes.expression)
        return self._mesh(torch.cat([z, codes.expression, z], dim=1))


def _grid_faces(nx: int = _NX, ny: int = _NY) -> np.ndarray:
    i, j = np.meshgrid(np.arange(nx - 1), np.arange(ny - 1), indexing="ij")
    a = (i * ny + j).ravel()
    return np.concatenate([np.stack([a, a + ny, a + 1], 1), np.stack([a + 1, a + ny, a + ny + 1], 1)]).astype(np.int64)


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """A tiny procedural store, a linear and a PCA run on it, and a store of another topology."""
    from facefactor.data.synth import SynthConfig, synthesize
    from facefactor.workflow import train_run

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    root = tmp_path_factory.mktemp("viewer")
    store = root / "store"
    synthesize(SynthConfig(preset="fw", source="procedural", ids=10, resolution=24), store, progress=lambda m: None)
    other = root / "other"
    synthesize(SynthConfig(preset="fw", source="procedural", ids=3, resolution=26), other, progress=lambda m: None)
    linear = train_run("linear", store, root / "run-linear", overrides=["latent_id=6", "latent_exp=8"])
    pca = train_run("pca", store, root / "run-pca", overrides=["latent=8"])
    yield {"root": root, "store": store, "other": other, "linear": linear, "pca": pca}
    torch.set_num_threads(threads)


@pytest.fixture(scope="module")
def app(runs):
    from facefactor.viz.viewer import ViewerApp

    return ViewerApp([runs["linear"], runs["pca"]], [runs["store"], runs["other"]], max_upload_bytes=200_000,
                     n_directions=3)


@pytest.fixture(scope="module")
def fake_three(tmp_path_factory):
    """A stand-in for the npm package three (the server's routing does not care what the JS says)."""
    d = tmp_path_factory.mktemp("three")
    for rel in ("package.json", "build/three.module.js", "build/three.core.js",
                "examples/jsm/controls/OrbitControls.js"):
        (d / rel).parent.mkdir(parents=True, exist_ok=True)
        (d / rel).write_text("{}" if rel.endswith(".json") else f"// fake {rel}\nexport {{}};\n")
    return d


@pytest.fixture(scope="module")
def server(app, fake_three):
    from facefactor.viz.viewer import make_server

    srv = make_server(app, "127.0.0.1", 0, three_dir=fake_three)
    srv.start_background()
    yield srv
    srv.shutdown()
    srv.server_close()


def _store_face(store, i):
    from facefactor.data import Store

    return np.asarray(Store.open(store).vertices[i], dtype=np.float64)


def _obj_bytes(tmp_path, verts, faces) -> bytes:
    from facefactor.io import write_mesh

    return write_mesh(tmp_path / "f.obj", verts, faces).read_bytes()


def _pca_reference(codes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """std and directions of codes (N, L) from the eigenvectors of their sample covariance (naive)."""
    c = codes - codes.mean(axis=0)
    cov = c.T @ c / (len(codes) - 1)
    w, v = np.linalg.eigh(cov)
    order = np.argsort(w)[::-1]
    return np.sqrt(np.clip(w[order], 0, None)), v[:, order].T


# ---------------------------------------------------------------------------------------------
# The logic


def test_info_lists_runs_codes_and_stores(app, runs):
    info = app.info()
    lin, pca = info["runs"]
    assert (lin["method"], pca["method"]) == ("linear", "pca")
    assert [f["name"] for f in lin["factors"]] == ["identity", "expression"]
    assert [f["name"] for f in pca["factors"]] == ["latent"]
    assert all(f["directions"] == 3 and len(f["std"]) == 3 for f in lin["factors"])
    assert lin["transfer"] and lin["intensity"] and not pca["transfer"] and not pca["intensity"]
    assert lin["stores"] == [0] and pca["stores"] == [0]  # the other store has another topology
    assert [s["name"] for s in info["stores"]] == ["store", "other"]
    assert info["max_upload_bytes"] == 200_000 and len(info["colorbar"]) == 11


def test_slider_directions_are_the_pca_of_the_training_identity_codes(app, runs):
    from facefactor.data import Store

    run = app.runs[0]
    store = Store.open(runs["store"])
    _, train = store.resolve(None, "train")
    train = np.asarray(train)
    s = store.samples
    firsts = {}
    for i in train:  # one neutral per training identity, by a plain loop
        if s.is_neutral[i] and s.identity[i] not in firsts:
            firsts[s.identity[i]] = i
    x = torch.as_tensor(np.asarray(store.vertices[sorted(firsts.values())]), dtype=torch.float32)
    codes = run.model.encode(x).identity.double().numpy()
    std, dirs = _pca_reference(codes)
    st = run.stats["identity"]
    np.testing.assert_allclose(st.std[:3], std[:3], rtol=1e-4)
    for k in range(3):  # directions up to sign
        assert abs(abs(float(st.directions[k] @ dirs[k])) - 1.0) < 1e-4


def test_compute_edits_along_principal_directions(app, runs):
    run = app.runs[0]
    model = run.model
    req = {"run": 0, "face": {"store": 0, "index": 7},
           "edits": {"identity": [0.0, 1.5], "expression": [-1.0, 0.0, 0.5]}}
    out = app.compute(req)
    x = _store_face(runs["store"], 7)
    with torch.no_grad():
        codes = model.encode(torch.as_tensor(x[None], dtype=torch.float32))
        ident, expr = codes.identity.double().numpy()[0], codes.expression.double().numpy()[0]
        si, se = run.stats["identity"], run.stats["expression"]
        ident = ident + 1.5 * si.std[1] * si.directions[1]
        expr = expr - 1.0 * se.std[0] * se.directions[0] + 0.5 * se.std[2] * se.directions[2]
        edited = codes.with_(identity=torch.as_tensor(ident[None], dtype=torch.float32),
                             expression=torch.as_tensor(expr[None], dtype=torch.float32))
        want = model.decode(edited).double().numpy()[0]
        recon = model.reconstruct(torch.as_tensor(x[None], dtype=torch.float32)).double().numpy()[0]
        want_id = model.identity_mesh(edited).double().numpy()[0]
        want_ex = model.expression_mesh(edited).double().numpy()[0]
    m = out["meshes"]
    assert list(m) == ["input", "reconstruction", "edited", "identity", "expression"]
    np.testing.assert_array_equal(m["input"], x)
    np.testing.assert_allclose(m["edited"], want, atol=1e-3)
    np.testing.assert_allclose(m["reconstruction"], recon, atol=1e-4)
    np.testing.assert_allclose(m["identity"], want_id, atol=1e-3)
    np.testing.assert_allclose(m["expression"], want_ex, atol=1e-3)
    assert np.abs(m["edited"] - m["reconstruction"]).max() > 1.0  # the edit moved the face (mm)
    err = np.array([np.sqrt(sum((m["reconstruction"][v, c] - x[v, c]) ** 2 for c in range(3)))
                    for v in range(len(x))])
    np.testing.assert_allclose(out["error"], err, atol=1e-9)
    assert out["summary"]["e_avd"] == pytest.approx(err.mean())
    assert out["colors"]["edited"].dtype == np.uint8 and out["colors"]["edited"].shape == (len(x), 3)
    assert out["vmax"] >= max(out["error"].max(), out["change"].max())
    # no edit: the edited face is the reconstruction
    plain = app.compute({"run": 0, "face": {"store": 0, "index": 7}, "edits": {"identity": [0, 0]}})
    np.testing.assert_array_equal(plain["meshes"]["edited"], plain["meshes"]["reconstruction"])


def test_compute_transfer_and_intensity_match_the_apps(app, runs):
    from facefactor.apps.transfer import transfer_expression

    a, b = _store_face(runs["store"], 3), _store_face(runs["store"], 40)
    out = app.compute({"run": 0, "face": {"store": 0, "index": 3}, "expression": {"store": 0, "index": 40},
                       "intensity": 0.5})
    want = transfer_expression(app.runs[0].model, a[None], b[None], intensity=0.5).double().numpy()[0]
    np.testing.assert_allclose(out["meshes"]["edited"], want, atol=1e-4)
    assert out["expression"].startswith("store#40 (")
    neg = app.compute({"run": 0, "face": {"store": 0, "index": -1}})  # negative index from the end
    assert neg["face"].startswith(f"store#{len(app.stores[0].store) - 1} (")


def test_compute_refuses_what_a_model_cannot_do(app):
    with pytest.raises(CapabilityError, match="does not disentangle"):
        app.compute({"run": 1, "face": {"store": 0, "index": 0}, "expression": {"store": 0, "index": 1}})
    with pytest.raises(CapabilityError, match="no expression code"):
        app.compute({"run": 1, "face": {"store": 0, "index": 0}, "intensity": 0.5})
    with pytest.raises(CapabilityError, match="no 'identity' code; its codes: latent"):
        app.compute({"run": 1, "face": {"store": 0, "index": 0}, "edits": {"identity": [1.0]}})
    out = app.compute({"run": 1, "face": {"store": 0, "index": 0}, "edits": {"latent": [1.0]}})
    assert list(out["meshes"]) == ["input", "reconstruction", "edited"]


@pytest.mark.parametrize("request_, match", [
    ({"run": 5, "face": {"store": 0, "index": 0}}, "no run 5"),
    ({"run": "0", "face": {"store": 0, "index": 0}}, "run: expected an integer"),
    ({"run": 0, "face": {"store": 9, "index": 0}}, "no store 9"),
    ({"run": 0, "face": {"store": 1, "index": 0}}, r"vertices, but model 'linear' has \d+ vertices"),
    ({"run": 0, "face": {"store": 0, "index": 10**6}}, "out of range"),
    ({"run": 0, "face": {"upload": "nope"}}, "unknown upload"),
    ({"run": 0, "face": "store#0"}, "expected"),
    ({"run": 0, "face": {"store": 0, "index": 0}, "intensity": "x"}, "intensity: expected a number"),
    ({"run": 0, "face": {"store": 0, "index": 0}, "edits": {"identity": [0, 0, 0, 1]}}, "4 amounts, but the viewer offers 3 principal directions"),
    ({"run": 0, "face": {"store": 0, "index": 0}, "edits": {"identity": 1}}, "list of amounts"),
])
def test_compute_bad_requests(app, request_, match):
    with pytest.raises(ValueError, match=match):
        app.compute(request_)


def test_uploads_use_the_strict_readers(app, runs, tmp_path):
    from facefactor.data import Store

    st = Store.open(runs["store"])
    x = _store_face(runs["store"], 12)
    up = app.add_upload(0, "C:\\faces\\mine.OBJ", _obj_bytes(tmp_path, x, st.faces))
    assert up["name"] == "mine.OBJ" and up["vertices"] == st.num_vertices
    a = app.compute({"run": 0, "face": {"upload": up["token"]}, "edits": {"expression": [1.0]}})
    b = app.compute({"run": 0, "face": {"store": 0, "index": 12}, "edits": {"expression": [1.0]}})
    np.testing.assert_allclose(a["meshes"]["edited"], b["meshes"]["edited"], atol=1e-9)
    assert a["face"] == "mine.OBJ"
    other = Store.open(runs["other"])
    wrong = _obj_bytes(tmp_path, np.asarray(other.vertices[0], np.float64), other.faces)
    with pytest.raises(ValueError, match=rf"^other\.obj: {other.num_vertices} vertices, but model 'linear' has "
                                         rf"{st.num_vertices} vertices"):
        app.add_upload(0, "other.obj", wrong)
    with pytest.raises(ValueError, match=r"^broken\.obj:1: "):
        app.add_upload(0, "broken.obj", b"v 1.0 2.0\nf 1 2 3\n")
    with pytest.raises(ValueError, match=r"expected an \.obj or \.ply mesh file, got suffix '\.stl'"):
        app.add_upload(0, "x.stl", b"solid x\n")
    with pytest.raises(ValueError, match="over the upload cap of 200000 bytes"):
        app.add_upload(0, "big.obj", b"#" * 200_001)
    assert not list(tmp_path.glob("facefactor-upload-*"))


def test_download_writes_the_edited_mesh(app, runs, tmp_path):
    from facefactor.io import read_mesh

    req = {"run": 0, "face": {"store": 0, "index": 5}, "edits": {"identity": [2.0]}}
    name, data = app.download(req)
    assert name.endswith(".obj") and "/" not in name
    (tmp_path / "d.obj").write_bytes(data)
    mesh = read_mesh(tmp_path / "d.obj")
    np.testing.assert_array_equal(mesh.vertices, app.compute(req)["meshes"]["edited"])
    np.testing.assert_array_equal(mesh.faces, app.topology(0))


# ---------------------------------------------------------------------------------------------
# HTTP


def _get(server, path, headers=None):
    conn = http.client.HTTPConnection("127.0.0.1", server.port, timeout=20)
    conn.request("GET", path, headers=headers or {})
    r = conn.getresponse()
    body = r.read()
    conn.close()
    return r.status, r.getheader("Content-Type"), body


def _announce_gigabyte(server, path: str) -> tuple[int, str]:
    """POST headers announcing a 1 GB body (never sent): the status and error of the answer."""
    conn = http.client.HTTPConnection("127.0.0.1", server.port, timeout=20)
    try:
        conn.putrequest("POST", path)
        conn.putheader("X-Facefactor-Token", server.token)
        conn.putheader("Content-Length", str(10**9))
        conn.endheaders()
        r = conn.getresponse()
        return r.status, json.loads(r.read())["error"]
    finally:
        conn.close()


def _post(server, path, body: bytes, content_type="application/json", headers=None, token=True):
    h = {"Content-Type": content_type, **({"X-Facefactor-Token": server.token} if token else {}), **(headers or {})}
    req = urllib.request.Request(server.url.rstrip("/") + path, data=body, headers=h)
    try:
        with urllib.request.urlopen(req, timeout=30) as r:
            return r.status, r.headers, r.read()
    except urllib.error.HTTPError as err:
        return err.code, err.headers, err.read()


def test_server_serves_the_page_and_api(server):
    status, ctype, body = _get(server, "/")
    assert status == 200 and ctype.startswith("text/html") and b'id="view"' in body
    status, ctype, body = _get(server, "/vendor/three/three.module.js")
    assert status == 200 and b"fake build/three.module.js" in body
    status, ctype, body = _get(server, "/api/info")
    assert status == 200 and ctype == "application/json" and len(json.loads(body)["runs"]) == 2
    status, _, body = _get(server, "/api/topology?run=0")
    doc = json.loads(body)
    assert doc["faces"]["dtype"] == "u4" and doc["faces"]["shape"][1] == 3
    assert json.loads(_get(server, "/api/topology?run=x")[2])["error"].startswith("run: expected an integer")
    status, _, body = _post(server, "/api/compute", json.dumps({"run": 0, "face": {"store": 0, "index": 2}}).encode())
    doc = json.loads(body)
    assert status == 200 and set(doc["meshes"]) == {"input", "reconstruction", "edited", "identity", "expression"}
    v = np.frombuffer(__import__("base64").b64decode(doc["meshes"]["input"]["b64"]), "<f4").reshape(-1, 3)
    np.testing.assert_allclose(v, server.app.compute({"run": 0, "face": {"store": 0, "index": 2}})["meshes"]["input"],
                               atol=1e-4)


@pytest.mark.parametrize("path", [
    "/static/../session.py", "/static/%2e%2e/session.py", "/static/..%2fsession.py", "/../../etc/passwd",
    "/vendor/three/../package.json", "/vendor/three/../../three/package.json", "//etc/passwd",
    "/static/viewer.js/../../__init__.py", "/static/", "/static", "/index.html/..", "/api/../static/viewer.js",
    "/%2e%2e/%2e%2e/etc/passwd", "/static\\..\\session.py",
])
def test_server_path_traversal_is_404(server, runs, path):
    status, ctype, body = _get(server, path)
    assert status == 404 and ctype == "application/json"
    assert json.loads(body)["error"].startswith("not found")
    assert b"import" not in body and b"root:" not in body


def test_server_serves_nothing_of_runs_or_stores(server, runs):
    for p in (runs["linear"] / "model.json", runs["store"] / "meta.json", runs["linear"] / "config.json"):
        status, _, body = _get(server, str(p))
        assert status == 404 and b"format_version" not in body and b"num_vertices" not in body


def test_server_refuses_foreign_host_headers(server):
    status, _, body = _get(server, "/api/info", headers={"Host": "evil.example:80"})
    assert status == 403 and "localhost" in json.loads(body)["error"]
    assert _get(server, "/api/info", headers={"Host": f"localhost:{server.port}"})[0] == 200


def test_server_upload_errors_are_messages(server, runs, tmp_path):
    status, _, body = _post(server, "/api/upload?run=0&name=broken.obj", b"v 1 2 3\nf 1 2 9\n",
                            "application/octet-stream")
    msg = json.loads(body)["error"]
    assert status == 400 and msg.startswith("broken.obj:2: ")
    from facefactor.data import Store

    other = Store.open(runs["other"])
    data = _obj_bytes(tmp_path, np.asarray(other.vertices[0], np.float64), other.faces)
    status, _, body = _post(server, "/api/upload?run=0&name=o.obj", data, "application/octet-stream")
    assert status == 400 and f"{other.num_vertices} vertices, but model 'linear' has" in json.loads(body)["error"]
    # a body over the cap is refused from its Content-Length, before it is sent
    status, error = _announce_gigabyte(server, "/api/upload?run=0&name=big.obj")
    assert status == 413 and "over the cap of 200000 bytes" in error
    conn = http.client.HTTPConnection("127.0.0.1", server.port, timeout=20)
    conn.putrequest("POST", "/api/upload?run=0&name=x.obj")
    conn.putheader("X-Facefactor-Token", server.token)
    conn.endheaders()  # no Content-Length
    r = conn.getresponse()
    assert r.status == 411
    conn.close()
    status, _, body = _post(server, "/api/compute", b"{not json")
    assert status == 400 and "not valid JSON" in json.loads(body)["error"]
    status, _, body = _post(server, "/api/compute", json.dumps({"run": 1, "face": {"store": 0, "index": 0},
                                                                "expression": {"store": 0, "index": 1}}).encode())
    assert status == 400 and "does not disentangle" in json.loads(body)["error"]
    assert _get(server, "/api/info")[0] == 200  # still serving


def test_server_download_is_an_obj_attachment(server, tmp_path):
    from facefactor.io import read_mesh

    req = {"run": 0, "face": {"store": 0, "index": 4}, "edits": {"expression": [0.0, -2.0]}}
    status, headers, body = _post(server, "/api/download", json.dumps(req).encode())
    assert status == 200 and headers["Content-Type"] == "model/obj"
    assert headers["Content-Disposition"].startswith('attachment; filename="') and ".obj" in headers["Content-Disposition"]
    (tmp_path / "d.obj").write_bytes(body)
    np.testing.assert_array_equal(read_mesh(tmp_path / "d.obj").vertices, server.app.compute(req)["meshes"]["edited"])


# ---------------------------------------------------------------------------------------------
# Hardening: who may ask, what a request may hold, load


@pytest.mark.parametrize("host", ["127.0.0.1:8765@evil.com", "localhost:evil", "localhost", "127.0.0.1",
                                  "evil.example", "127.0.0.1:1@127.0.0.1", "localhost.evil.com:{port}",
                                  "127.0.0.1:{port}.evil.com", "127.0.0.1:0{port}", ""])
def test_server_host_must_be_exactly_its_own(server, host):
    status, _, body = _get(server, "/api/info", headers={"Host": host.format(port=server.port)})
    assert status == 403 and "its own address" in json.loads(body)["error"]


def test_server_host_variants_of_its_own_address(server):
    for host in (f"localhost:{server.port}", f"127.0.0.1:{server.port}"):
        assert _get(server, "/api/info", headers={"Host": host})[0] == 200


def test_server_refuses_cross_origin_and_tokenless_posts(server):
    req = json.dumps({"run": 0, "face": {"store": 0, "index": 0}}).encode()
    status, _, body = _post(server, "/api/compute", req, token=False)
    assert status == 403 and "session token" in json.loads(body)["error"]
    status, _, body = _post(server, "/api/compute", req, headers={"X-Facefactor-Token": "x" * 32})
    assert status == 403 and "session token" in json.loads(body)["error"]
    status, _, body = _post(server, "/api/compute", req, headers={"Origin": "http://evil.example"})
    assert status == 403 and "cross-origin" in json.loads(body)["error"]
    status, _, body = _post(server, "/api/compute", req, headers={"Origin": "null"})
    assert status == 403 and "cross-origin" in json.loads(body)["error"]
    status, _, body = _post(server, "/api/compute", req, headers={"Sec-Fetch-Site": "cross-site"})
    assert status == 403 and "cross-site" in json.loads(body)["error"]
    # the "simple request" a foreign form can send: text/plain, no token
    status, _, body = _post(server, "/api/compute", req, "text/plain", token=False)
    assert status == 403
    status, _, body = _post(server, "/api/compute", req, "text/plain")
    assert status == 415 and "application/json" in json.loads(body)["error"]
    status, _, body = _post(server, "/api/upload?run=0&name=a.obj", b"v 0 0 0\n", "application/octet-stream",
                            token=False)
    assert status == 403
    # the page's own origin, with its token, is served
    status, _, _ = _post(server, "/api/compute", req, headers={"Origin": server.url.rstrip("/")})
    assert status == 200
    # the page carries the token; nothing else does
    page = _get(server, "/")[2]
    assert f'<meta name="facefactor-token" content="{server.token}">'.encode() in page
    assert server.token.encode() not in _get(server, "/api/info")[2]


def test_server_json_depth_and_hostile_uploads_are_4xx(server):
    deep = b"[" * 100_000 + b"]" * 100_000
    status, _, body = _post(server, "/api/compute", deep)
    assert status == 400 and "nested deeper than 32" in json.loads(body)["error"]
    status, _, body = _post(server, "/api/compute", b'{"a":' * 40 + b"1" + b"}" * 40)
    assert status == 400 and "nested deeper than 32" in json.loads(body)["error"]
    ply = b"ply\nformat binary_little_endian 1.0\nelement vertex 3\nproperty float x\nproperty float y\n" \
          b"property float z\nelement face 1000000000000\nproperty list uchar int vertex_indices\nend_header\n" \
          + b"\0" * 36 + b"\x03" + b"\0" * 12
    status, _, body = _post(server, "/api/upload?run=0&name=huge.ply", ply, "application/octet-stream")
    assert status == 400 and "huge.ply" in json.loads(body)["error"]
    assert _get(server, "/api/info")[0] == 200


def _load_server(app, fake_three, **limits):
    from facefactor.viz.viewer import make_server

    srv = make_server(app, "127.0.0.1", 0, three_dir=fake_three, **limits)
    srv.start_background()
    return srv


def test_server_holds_under_load(app, fake_three, capfd):
    """500 idle and 20 slow-upload connections, then 200 computes over 50 client threads: every answer
    is 200 or 503, no thread per connection, no traceback, and the server answers at once afterwards."""
    import socket
    import threading
    import time
    from concurrent.futures import ThreadPoolExecutor

    srv = _load_server(app, fake_three, workers=4, queue_size=32, read_timeout=1.0, idle_timeout=5.0)
    try:
        threads_before = threading.active_count()
        idle = [socket.create_connection(("127.0.0.1", srv.port), timeout=5) for _ in range(500)]
        slow = []
        for _ in range(20):  # half-sent uploads: headers promise 100 kB, 10 bytes arrive
            c = socket.create_connection(("127.0.0.1", srv.port), timeout=5)
            c.sendall(f"POST /api/upload?run=0&name=s.obj HTTP/1.1\r\nHost: 127.0.0.1:{srv.port}\r\n"
                      f"X-Facefactor-Token: {srv.token}\r\nContent-Length: 100000\r\n\r\nv 0 0 0\n".encode())
            slow.append(c)
        half = []
        for _ in range(20):  # half-sent heads
            c = socket.create_connection(("127.0.0.1", srv.port), timeout=5)
            c.sendall(b"GET /api/info HTTP/1.1\r\nHost: 127.0")
            half.append(c)
        assert threading.active_count() - threads_before < 5  # connections cost no threads
        body = json.dumps({"run": 0, "face": {"store": 0, "index": 1}}).encode()

        def one(i):  # a polite client: retry a 503 after a pause, at most 100 times; every 4th a compute
            got = []
            for _ in range(100):
                try:
                    got.append(_post(srv, "/api/compute", body)[0] if i % 4 == 0 else _get(srv, "/api/info")[0])
                except (ConnectionError, OSError) as err:  # a reset would be a failure of the server
                    got.append(f"{type(err).__name__}: {err}")
                if got[-1] != 503:
                    break
                time.sleep(0.1)
            return got

        t0 = time.monotonic()
        with ThreadPoolExecutor(50) as pool:
            answers = list(pool.map(one, range(200)))
        wall = time.monotonic() - t0
        statuses = [s for a in answers for s in a]
        assert set(statuses) <= {200, 503}, sorted(set(map(str, statuses)))
        assert [a[-1] for a in answers] == [200] * 200
        deadline = time.monotonic() + 3.0  # the stalled reads are cut at their deadline (1 s + 0.4 s)
        while srv.stats["timed_out"] < 40 and time.monotonic() < deadline:
            time.sleep(0.05)
        assert srv.stats["timed_out"] == 40
        slow_answer = slow[0].recv(1000)
        assert slow_answer.startswith(b"HTTP/1.1 408 ")
        t0 = time.monotonic()
        status, _, _ = _get(srv, "/api/info")
        latency = time.monotonic() - t0
        assert status == 200 and latency < 1.0  # with 500 idle connections still open
        for c in idle + slow + half:
            c.close()
    finally:
        srv.shutdown()
        srv.server_close()
    out = capfd.readouterr()
    assert "Traceback" not in out.err and "BrokenPipe" not in out.err
    with capfd.disabled():
        print(f"\nviewer load: 200 requests (50 computes, 150 info) over 50 clients in {wall:.2f} s, "
              f"{statuses.count(503)} answers 503 (retried), others all 200; 500 idle + 20 slow uploads + "
              f"20 half heads open, 40 cut at their deadline; then /api/info in {latency * 1000:.0f} ms")


def test_server_is_quiet_when_clients_vanish(app, fake_three, capfd):
    import socket
    import time

    srv = _load_server(app, fake_three, workers=2)
    try:
        req = json.dumps({"run": 0, "face": {"store": 0, "index": 1}}).encode()
        for _ in range(30):  # send a compute and hang up before the answer
            c = socket.create_connection(("127.0.0.1", srv.port), timeout=5)
            c.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, b"\1\0\0\0\0\0\0\0")
            c.sendall(f"POST /api/compute HTTP/1.1\r\nHost: 127.0.0.1:{srv.port}\r\nContent-Type: application/json"
                      f"\r\nX-Facefactor-Token: {srv.token}\r\nContent-Length: {len(req)}\r\n\r\n".encode() + req)
            c.close()  # SO_LINGER 0: a reset
        time.sleep(0.5)
        assert _get(srv, "/api/info")[0] == 200
    finally:
        srv.shutdown()
        srv.server_close()
    err = capfd.readouterr().err
    assert "Traceback" not in err and "Broken" not in err and "reset" not in err.lower()


# ---------------------------------------------------------------------------------------------
# Set-up and CLI


def test_find_three_says_how_to_install(tmp_path, monkeypatch):
    from facefactor.viz.viewer import find_three

    monkeypatch.setenv("FACEFACTOR_THREE", str(tmp_path / "none"))
    with pytest.raises(FileNotFoundError, match="three.js not found.*npm install --prefix .* three@0.187.0"):
        find_three()


def test_serve_cli(runs, fake_three, monkeypatch, capsys):
    import argparse

    from facefactor.cli.main import build_parser
    from facefactor.cli.serve import build_server

    args = build_parser().parse_args(["serve", str(runs["linear"]), "--store", str(runs["store"])])
    assert (args.host, args.port, args.max_upload_mb) == ("127.0.0.1", 8765, 20.0)
    monkeypatch.setenv("FACEFACTOR_THREE", str(fake_three))
    ns = argparse.Namespace(**{**vars(args), "port": 0, "max_upload_mb": 0.5})
    srv = build_server(ns)
    try:
        assert srv.loopback and srv.url.startswith("http://127.0.0.1:") and srv.app.max_upload_bytes == 2**19
    finally:
        srv.server_close()
    assert main(["serve", str(runs["root"] / "nope")]) == 1
    err = capsys.readouterr().err
    assert err.startswith("facefactor: error:") and "nope" in err and err.count("\n") == 1
    with pytest.raises(SystemExit) as exc:
        main(["serve", str(runs["linear"]), "--max-upload-mb", "0"])
    assert exc.value.code == 2
    assert "--max-upload-mb" in capsys.readouterr().err


def test_three_version_matches_the_makefile():
    import re

    from facefactor.viz.viewer import THREE_VERSION

    makefile = (Path(__file__).resolve().parents[2] / "Makefile").read_text()
    assert re.search(r"^THREE_VERSION := (\S+)$", makefile, flags=re.M).group(1) == THREE_VERSION


@pytest.fixture(scope="module")
def parts_run(tmp_path_factory):
    """A saved part-code toy model (no config.json) and a store of its faces."""
    from facefactor.data import StoreWriter

    root = tmp_path_factory.mktemp("viewer-parts")
    v, faces = _NX * _NY, _grid_faces()
    model = _ToyParts({"num_vertices": v, "num_faces": len(faces)})
    rng = np.random.default_rng(3)
    gx, gy = np.meshgrid(np.arange(_NX) * 10.0, np.arange(_NY) * 10.0, indexing="ij")
    model.mean.copy_(torch.as_tensor(np.stack([gx.ravel(), gy.ravel(), np.zeros(v)], 1)))
    model.basis.copy_(torch.as_tensor(np.linalg.qr(rng.normal(size=(3 * v, 6)))[0]))
    model.faces_buf.copy_(torch.as_tensor(faces))
    run = model.save(root / "run")
    with StoreWriter(root / "store", name="toy", faces=faces, num_vertices=v) as w:
        for i in range(4):
            ident = rng.normal(scale=5.0, size=2)
            for e in range(3):
                c = np.concatenate([ident, rng.normal(scale=3.0, size=2) * (e > 0), rng.normal(scale=2.0, size=2)])
                w.add(model._mesh(torch.as_tensor(c[None]))[0].numpy(), identity=f"id{i}", expression=f"e{e}",
                      is_neutral=e == 0)
        w.add_split("default", train=np.arange(3, 12), test=np.arange(3))
    return {"run": run, "store": root / "store", "model": model}


def test_part_codes_get_sliders(parts_run):
    from facefactor.viz.viewer import ViewerApp

    app = ViewerApp([parts_run["run"]], [parts_run["store"]])
    run = app.runs[0]
    assert run.factors == ["identity", "expression", "nose"]
    factors = {f["name"]: f for f in app.info()["runs"][0]["factors"]}
    assert factors["nose"]["directions"] == 2
    # no config.json: the directions come from the viewer's store
    assert all(str(parts_run["store"]) in f["source"] for f in factors.values())
    base = app.compute({"run": 0, "face": {"store": 0, "index": 4}})
    out = app.compute({"run": 0, "face": {"store": 0, "index": 4}, "edits": {"nose": [0.0, -1.5]}})
    st = run.stats["nose"]
    step = np.concatenate([np.zeros(4), -1.5 * st.std[1] * st.directions[1]])
    want = base["meshes"]["edited"] + (parts_run["model"].basis.numpy() @ step).reshape(-1, 3)
    np.testing.assert_allclose(out["meshes"]["edited"], want, atol=1e-9)
    # a nose edit leaves the identity and expression meshes as they were
    np.testing.assert_allclose(out["meshes"]["identity"], base["meshes"]["identity"], atol=1e-9)
    np.testing.assert_allclose(out["meshes"]["expression"], base["meshes"]["expression"], atol=1e-9)


def test_no_statistics_means_no_sliders_and_a_reason(parts_run, tmp_path):
    from facefactor.viz.viewer import ViewerApp

    app = ViewerApp([parts_run["run"]])  # no store, no config.json
    info = app.info()["runs"][0]
    assert all(f["directions"] == 0 and "config.json" in f["why"] for f in info["factors"])
    face = _upload_face(app, parts_run, tmp_path)
    assert app.compute({"run": 0, "face": face, "edits": {"nose": [0.0]}})["face"] == "toy.obj"
    with pytest.raises(ValueError, match="nose: no principal directions"):
        app.compute({"run": 0, "face": face, "edits": {"nose": [1.0]}})


def _upload_face(app, parts_run, tmp_path):
    from facefactor.data import Store

    st = Store.open(parts_run["store"])
    data = _obj_bytes(tmp_path, np.asarray(st.vertices[2], np.float64), st.faces)
    return {"upload": app.add_upload(0, "toy.obj", data)["token"]}


def test_lazy_app_opens_before_the_directions_and_ends_with_the_same(runs, app):
    from facefactor.viz.viewer import ViewerApp

    lazy = ViewerApp([runs["linear"], runs["pca"]], [runs["store"], runs["other"]], n_directions=3, lazy=True)
    first = lazy.info()
    # one step per code: linear's identity and expression, PCA's latent
    assert set(first["loading"]) == {"done", "total", "text"} and first["loading"]["total"] == 3
    # the view works while (or after) the directions are computed
    out = lazy.compute({"run": 0, "face": {"store": 0, "index": 4}})
    np.testing.assert_allclose(out["meshes"]["reconstruction"],
                               app.compute({"run": 0, "face": {"store": 0, "index": 4}})["meshes"]["reconstruction"])
    assert lazy.wait_ready(120) and lazy.info()["ready"]
    for r_lazy, r in zip(lazy.info()["runs"], app.info()["runs"]):
        for f_lazy, f in zip(r_lazy["factors"], r["factors"]):  # equal up to float32 rounding
            assert {k: v for k, v in f_lazy.items() if k != "std"} == {k: v for k, v in f.items() if k != "std"}
            np.testing.assert_allclose(f_lazy["std"], f["std"], rtol=1e-5)


def test_faces_by_name_and_separate_heatmap_scales(app, runs):
    from facefactor.data import Store

    store = Store.open(runs["store"])
    i = int(np.flatnonzero((np.asarray(store.samples.identity) == "id0002")
                           & (np.asarray(store.samples.expression) == "smile"))[0])
    by_name = app.compute({"run": 0, "face": {"store": 0, "index": "id0002/smile"}})
    by_index = app.compute({"run": 0, "face": {"store": 0, "index": i}})
    np.testing.assert_array_equal(by_name["meshes"]["input"], by_index["meshes"]["input"])
    assert by_name["face"] == by_index["face"] and "(id0002, smile)" in by_name["face"]
    with pytest.raises(ValueError, match="no identity 'nobody'"):
        app.compute({"run": 0, "face": {"store": 0, "index": "nobody/smile"}})
    edited = app.compute({"run": 0, "face": {"store": 0, "index": i}, "edits": {"identity": [3.0]}})
    s = edited["summary"]
    assert s["vmax_reconstruction"] >= s["e_max"] and s["vmax_edited"] >= s["change_max"]
    assert s["vmax_edited"] > s["vmax_reconstruction"]
    assert edited["vmax"] == max(s["vmax_reconstruction"], s["vmax_edited"])


# -- raw scans: uploaded, fitted, then edited from the fitted codes ---------------------------------


def _npy_bytes(points: np.ndarray) -> bytes:
    import io

    buf = io.BytesIO()
    np.save(buf, np.asarray(points, np.float64))
    return buf.getvalue()


@pytest.fixture(scope="module")
def held_out_scan(runs):
    """A held-out face of the store (default split's test part) as a raw scan: 4000 uniform surface
    points, 0.2 mm noise, moved by a random similarity; and the surface distance of the same points
    to the model's own encoding of the true registered face (the floor a fit should reach)."""
    from facefactor.data import Store
    from facefactor.data.scans import make_raw_scan
    from facefactor.geometry import MeshProjector
    from facefactor.models import load_model

    st = Store.open(runs["store"])
    i = int(st.split("default").test[0])
    truth = np.asarray(st.vertices[i], np.float64)
    scan = make_raw_scan(truth, st.faces, n_points=4000, noise=0.2, max_rotation=15, max_translation=20, seed=2)
    model = load_model(runs["linear"])
    with torch.no_grad():
        enc = model.decode(model.encode(torch.as_tensor(truth[None], dtype=torch.float32)))[0].double().numpy()
    floor = MeshProjector(enc, st.faces).project(scan.from_scan(scan.points), k=4, exact=False).distance.mean()
    return {"scan": scan, "truth": truth, "floor": float(floor), "faces": st.faces}


def test_scan_upload_is_fitted_then_edited_and_transferred_from_its_codes(app, runs, held_out_scan):
    from facefactor.apps.edit import edit_codes
    from facefactor.apps.transfer import transfer_codes
    from facefactor.apps.inputs import to_model
    from facefactor.geometry import MeshProjector

    sc = held_out_scan["scan"]
    up = app.add_upload(0, "scan.npy", _npy_bytes(sc.points), scan=True)
    assert up["kind"] == "scan" and up["points"] == 4000 and up["fit"]["state"] in ("queued", "running", "done")
    status = app.wait_fit(up["token"], timeout=120)
    assert status["state"] == "done", status
    assert status["iteration"] == status["iterations"] == 15
    fit = status["summary"]
    # as close to the scan as the model's own encoding of the true registered face, or closer
    assert fit["points"] == 4000 and fit["mean_residual_mm"] <= held_out_scan["floor"], (fit, held_out_scan["floor"])
    view = app.compute({"run": 0, "face": {"upload": up["token"]}})
    assert list(view["meshes"]) == ["fitted", "edited", "identity", "expression"]
    assert view["face"] == "scan.npy" and view["summary"]["fit"]["mean_residual_mm"] == fit["mean_residual_mm"]
    # the scan's points come in the model's frame: their distances to the fitted face are the residuals
    pts = view["scan"]
    assert pts.shape == (4000, 3) and view["colors"]["scan"].shape == (4000, 3)
    dist = MeshProjector(view["meshes"]["fitted"], held_out_scan["faces"]).project(pts, k=4, exact=False).distance
    np.testing.assert_allclose(dist, view["error"], atol=1e-4)  # float32 decoding
    assert view["error"].mean() == pytest.approx(fit["mean_residual_mm"])
    # no edit: the edited face is the fitted one (the view starts from the fitted codes, not encode)
    np.testing.assert_allclose(view["meshes"]["edited"], view["meshes"]["fitted"], atol=1e-5)
    model, codes = app.runs[0].model, app._uploads[up["token"]].codes
    with torch.no_grad():
        want = model.decode(edit_codes(codes, "identity", app.runs[0].stats["identity"], 1, 2.0))[0].double().numpy()
        edited = app.compute({"run": 0, "face": {"upload": up["token"]}, "edits": {"identity": [2.0]}})
        np.testing.assert_allclose(edited["meshes"]["edited"], want, atol=1e-5)
        assert edited["summary"]["change_mean"] > 0.1
        y = _store_face(runs["store"], 7)
        want = model.decode(transfer_codes(model, codes, model.encode(to_model(model, y[None]))))[0].double().numpy()
        moved = app.compute({"run": 0, "face": {"upload": up["token"]}, "expression": {"store": 0, "index": 7}})
        np.testing.assert_allclose(moved["meshes"]["edited"], want, atol=1e-5)
        # a fitted scan lends its expression too
        lent = app.compute({"run": 0, "face": {"store": 0, "index": 7}, "expression": {"upload": up["token"]}})
        want = model.decode(transfer_codes(model, model.encode(to_model(model, y[None])), codes))[0].double().numpy()
        np.testing.assert_allclose(lent["meshes"]["edited"], want, atol=1e-5)
    # the download is the edited fitted face in the model's topology
    from facefactor.io import read_mesh
    import tempfile

    name, data = app.download({"run": 0, "face": {"upload": up["token"]}, "edits": {"identity": [2.0]}})
    with tempfile.TemporaryDirectory() as tmp:
        (Path(tmp) / name).write_bytes(data)
        np.testing.assert_allclose(read_mesh(Path(tmp) / name).vertices, edited["meshes"]["edited"], atol=1e-5)
    with pytest.raises(ValueError, match="was fitted with run run-linear; upload it again to fit it with run run-pca"):
        app.compute({"run": 1, "face": {"upload": up["token"]}})


def test_scan_upload_errors_are_one_clear_message(app, runs, tmp_path, monkeypatch):
    from facefactor.data import Store

    with pytest.raises(ValueError, match=r"^bad\.xyz:2: expected numbers x y z, got '1 oops 3'"):
        app.add_upload(0, "bad.xyz", b"0 0 0\n1 oops 3\n", scan=True)
    with pytest.raises(ValueError, match=r"^bad\.npy: not a numeric \.npy array"):
        app.add_upload(0, "bad.npy", b"\x93NUMPY garbage", scan=True)
    with pytest.raises(ValueError, match=r"^few\.xyz: scan: expected points of shape \(P, 3\) with P >= 4, got \(3, 3\)"):
        app.add_upload(0, "few.xyz", b"0 0 0\n1 0 0\n0 1 0\n", scan=True)
    with pytest.raises(ValueError, match=r"expected a scan file, a mesh or a point cloud .*got suffix '\.stl'"):
        app.add_upload(0, "x.stl", b"solid x\n", scan=True)
    with pytest.raises(ValueError, match="over the upload cap of 200000 bytes"):
        app.add_upload(0, "big.xyz", b"#" * 200_001, scan=True)
    # without the scan flag a point cloud or another topology is refused, saying how to fit it
    with pytest.raises(ValueError, match=r"expected an \.obj or \.ply mesh file, got suffix '\.xyz'; upload a point "
                                         "cloud as a raw scan"):
        app.add_upload(0, "p.xyz", b"0 0 0\n1 0 0\n0 1 0\n1 1 1\n")
    other = Store.open(runs["other"])
    wrong = _obj_bytes(tmp_path, np.asarray(other.vertices[0], np.float64), other.faces)
    with pytest.raises(ValueError, match="a different topology.*; or upload it as a raw scan to fit the model to it"):
        app.add_upload(0, "other.obj", wrong)
    # a fit past its deadline ends with the reason, which the view then names
    monkeypatch.setattr(app, "fit_timeout", 1e-9)
    up = app.add_upload(0, "other.obj", wrong, scan=True)
    status = app.wait_fit(up["token"], timeout=60)
    assert status["state"] == "failed" and "took longer than 1e-09 s" in status["error"]
    with pytest.raises(ValueError, match="took longer than"):
        app.compute({"run": 0, "face": {"upload": up["token"]}})
    with pytest.raises(ValueError, match="unknown scan"):
        app.fit_status("nope")
    # a full fitting queue is ViewerBusy (the server's 503)
    from facefactor.viz.viewer import ViewerBusy

    def full(item):
        raise __import__("queue").Full

    monkeypatch.setattr(app._fit_queue, "put_nowait", full)
    with pytest.raises(ViewerBusy, match="fitting 0 scans already"):
        app.add_upload(0, "other.obj", wrong, scan=True)
    assert not list(tmp_path.glob("facefactor-upload-*"))


def test_server_scan_upload_fit_and_errors(server, held_out_scan, monkeypatch):
    sc = held_out_scan["scan"]
    text = "\n".join(" ".join(f"{v:.4f}" for v in p) for p in sc.points[:3000]).encode()
    status, _, body = _post(server, "/api/upload?run=0&name=scan.xyz&scan=1", text, "application/octet-stream")
    up = json.loads(body)
    assert status == 200 and up["kind"] == "scan" and up["points"] == 3000
    for _ in range(600):
        status, _, body = _get(server, f"/api/fit?token={up['token']}")
        doc = json.loads(body)
        assert status == 200 and doc["state"] in ("queued", "running", "done"), doc
        if doc["state"] == "done":
            break
        __import__("time").sleep(0.1)
    assert doc["state"] == "done" and doc["summary"]["mean_residual_mm"] <= held_out_scan["floor"]
    status, _, body = _post(server, "/api/compute", json.dumps({"run": 0, "face": {"upload": up["token"]}}).encode())
    view = json.loads(body)
    assert status == 200 and list(view["meshes"]) == ["fitted", "edited", "identity", "expression"]
    assert view["scan"]["dtype"] == "f4" and view["scan"]["shape"] == [3000, 3]
    assert view["summary"]["fit"]["points"] == 3000 and set(view["colors"]) == {"scan", "edited"}
    # a malformed scan: one clear message, 400
    status, _, body = _post(server, "/api/upload?run=0&name=bad.xyz&scan=1", b"1 2 3\n4 5\n",
                            "application/octet-stream")
    assert status == 400 and json.loads(body) == {"error": "bad.xyz:2: expected at least 3 numbers (x y z) per "
                                                           "point, got 2: '4 5'"}
    status, _, body = _post(server, "/api/upload?run=0&name=s.xyz&scan=yes", b"1 2 3\n", "application/octet-stream")
    assert status == 400 and "scan: expected 0 or 1" in json.loads(body)["error"]
    # an oversized scan: 413, sent whole or refused from its Content-Length before it is sent
    status, _, body = _post(server, "/api/upload?run=0&name=big.npy&scan=1", b"\0" * 200_001,
                            "application/octet-stream")
    assert status == 413 and "over the cap of 200000 bytes" in json.loads(body)["error"]
    status, error = _announce_gigabyte(server, "/api/upload?run=0&name=big.npy&scan=1")
    assert status == 413 and "over the cap of 200000 bytes" in error
    status, _, body = _get(server, "/api/fit?token=nope")
    assert status == 400 and "unknown scan" in json.loads(body)["error"]

    def full(item):
        raise __import__("queue").Full

    monkeypatch.setattr(server.app._fit_queue, "put_nowait", full)
    status, headers, body = _post(server, "/api/upload?run=0&name=scan.xyz&scan=1", text, "application/octet-stream")
    assert status == 503 and "fitting 0 scans already" in json.loads(body)["error"]
    assert _get(server, "/api/info")[0] == 200  # still serving


def test_an_uploaded_face_lends_its_expression_without_deadlock(app, runs, tmp_path):
    """The expression face may be an upload (compute took the app's lock, then the upload's: a
    threading.Lock taken twice hung the request and every later one)."""
    import threading

    from facefactor.data import Store

    st = Store.open(runs["store"])
    tok = app.add_upload(0, "e.obj", _obj_bytes(tmp_path, _store_face(runs["store"], 9), st.faces))["token"]
    out: dict = {}
    t = threading.Thread(target=lambda: out.update(app.compute({"run": 0, "face": {"store": 0, "index": 2},
                                                                "expression": {"upload": tok}})), daemon=True)
    t.start()
    t.join(60)
    assert not t.is_alive(), "compute hung on an uploaded expression face"
    want = app.compute({"run": 0, "face": {"store": 0, "index": 2}, "expression": {"store": 0, "index": 9}})
    np.testing.assert_allclose(out["meshes"]["edited"], want["meshes"]["edited"], atol=1e-9)
    assert out["expression"] == "e.obj"
