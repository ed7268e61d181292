"""The viewer's HTTP server: a fixed set of static files and a small JSON API over :class:`ViewerApp`.

Routes (nothing else is served; every other path is 404):

=========================  ======  ===========================================================
``/``                      GET     the page (``static/index.html``)
``/static/viewer.js|css``  GET     the page's own script and style
``/vendor/three/...``      GET     ``three.module.js``, ``three.core.js``, ``OrbitControls.js``
                                   from the npm package ``three`` installed at set-up
``/api/info``              GET     runs, codes, sliders, stores, the upload cap
``/api/topology?run=K``    GET     the triangles of run K's model
``/api/upload?run=K&name=``POST    raw bytes of an .obj/.ply file -> ``{"token"}``
``/api/compute``           POST    JSON view request -> meshes and heatmaps
``/api/download``          POST    JSON view request -> the edited mesh as an OBJ attachment
=========================  ======  ===========================================================

Static files are looked up by the exact request path in a table built at start (and read into
memory then), so no part of a URL ever becomes a file-system path: ``/static/../../x``,
``%2e%2e`` and the like are simply not in the table. Runs, stores and uploads are named by number
or token. An upload's ``Content-Length`` is checked against the cap before its body is read
(413 otherwise); JSON bodies are capped at 1 MiB. When bound to a loopback address, requests whose
``Host`` is not a loopback name are refused (403), against DNS rebinding. Every error is a JSON
``{"error": message}`` with status 400 (bad input), 403, 404, 411, 413 or 500, never a dropped
connection or a traceback.

Arrays travel as ``{"dtype": "f4" | "u1" | "u4", "shape": [...], "b64": base64 of the
little-endian bytes}``: vertices as float32 (enough for display; downloads are written from the
float64 vertices by :func:`facefactor.io.write_mesh`).
"""

from __future__ import annotations

import base64
import ipaddress
import json
import os
import sys
import threading
import traceback
from http import HTTPStatus
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from typing import Any
from urllib.parse import parse_qs, urlsplit

import numpy as np

from facefactor.viz.viewer.session import ViewerApp

__all__ = ["THREE_VERSION", "THREE_ENV", "ViewerServer", "find_three", "make_server", "encode_array",
           "static_files"]

#: The version of the npm package ``three`` that set-up installs (Makefile ``THREE_VERSION``).
THREE_VERSION = "0.187.0"
#: Environment variable naming the directory of the npm package ``three`` (its package.json).
THREE_ENV = "FACEFACTOR_THREE"
_STATIC = Path(__file__).parent / "static"
_MAX_JSON_BYTES = 1 << 20
_CONTENT_TYPES = {".html": "text/html; charset=utf-8", ".js": "text/javascript; charset=utf-8",
                  ".css": "text/css; charset=utf-8"}


def default_three_dir() -> Path:
    """Where ``make setup`` installs three.js: ``<venv>/share/facefactor-viewer/node_modules/three``."""
    return Path(sys.prefix) / "share" / "facefactor-viewer" / "node_modules" / "three"


def find_three(directory: str | os.PathLike | None = None) -> Path:
    """The directory of the npm package ``three``: ``directory``, else ``$FACEFACTOR_THREE``, else
    :func:`default_three_dir`.

    Raises:
        FileNotFoundError: no three.js there, with how to install it.
    """
    d = Path(directory or os.environ.get(THREE_ENV) or default_three_dir())
    needed = [d / "package.json", d / "build" / "three.module.js", d / "build" / "three.core.js",
              d / "examples" / "jsm" / "controls" / "OrbitControls.js"]
    missing = [p for p in needed if not p.is_file()]
    if missing:
        raise FileNotFoundError(
            f"three.js not found: no {missing[0]}. The viewer's page needs the npm package three; install it "
            f"with `make setup`, or `npm install --prefix {default_three_dir().parent.parent} three@{THREE_VERSION}`, "
            f"or set {THREE_ENV} to the directory of an installed npm package three")
    return d


def static_files(three_dir: str | os.PathLike | None = None) -> dict[str, tuple[str, bytes]]:
    """The table of served files: URL path -> (content type, bytes), read now."""
    three = find_three(three_dir)
    table = {"/": _STATIC / "index.html", "/static/viewer.js": _STATIC / "viewer.js",
             "/static/viewer.css": _STATIC / "viewer.css",
             "/vendor/three/three.module.js": three / "build" / "three.module.js",
             "/vendor/three/three.core.js": three / "build" / "three.core.js",
             "/vendor/three/OrbitControls.js": three / "examples" / "jsm" / "controls" / "OrbitControls.js"}
    return {url: (_CONTENT_TYPES[p.suffix], p.read_bytes()) for url, p in table.items()}


def encode_array(a: np.ndarray, dtype: str) -> dict[str, Any]:
    """``{"dtype", "shape", "b64"}`` of an array cast to ``dtype`` ("f4", "u1" or "u4"), little-endian."""
    arr = np.ascontiguousarray(np.asarray(a).astype("<" + dtype if dtype != "u1" else "u1"))
    return {"dtype": dtype, "shape": list(arr.shape), "b64": base64.b64encode(arr.tobytes()).decode("ascii")}


def _compute_json(result: dict[str, Any]) -> dict[str, Any]:
    return {"meshes": {k: encode_array(v, "f4") for k, v in result["meshes"].items()},
            "colors": {k: encode_array(v, "u1") for k, v in result["colors"].items()},
            "vmax": result["vmax"], "face": result["face"], "expression": result["expression"],
            "summary": result["summary"]}


def _is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


class _HTTPError(Exception):
    def __init__(self, status: HTTPStatus, message: str):
        super().__init__(message)
        self.status = status


class ViewerServer(ThreadingHTTPServer):
    """A threading HTTP server over a :class:`ViewerApp` (see the module docstring).

    Attributes:
        app: the viewer's state and computations.
        url: ``http://host:port/`` it serves on.
    """

    daemon_threads = True
    allow_reuse_address = True

    def __init__(self, app: ViewerApp, host: str = "127.0.0.1", port: int = 0,
                 three_dir: str | os.PathLike | None = None, verbose: bool = False):
        self.app = app
        self.files = static_files(three_dir)
        self.verbose = verbose
        super().__init__((host, int(port)), _Handler)
        self.port = int(self.server_address[1])
        self.loopback = _is_loopback(host)
        shown = f"[{host}]" if ":" in host else host
        self.url = f"http://{shown}:{self.port}/"

    def host_allowed(self, header: str | None) -> bool:
        """Whether a request's ``Host`` header is acceptable (any when not bound to loopback)."""
        if not self.loopback:
            return True
        if not header:
            return False
        name = header.rsplit(":", 1)[0] if not header.endswith("]") else header
        return _is_loopback(name)

    def start_background(self) -> threading.Thread:
        """Serve in a daemon thread (tests); stop with ``shutdown()`` then ``server_close()``."""
        t = threading.Thread(target=self.serve_forever, name="facefactor-viewer", daemon=True)
        t.start()
        return t


class _Handler(BaseHTTPRequestHandler):
    server: ViewerServer
    server_version = "facefactor-viewer"
    sys_version = ""
    protocol_version = "HTTP/1.1"

    def log_message(self, format: str, *args: Any) -> None:  # noqa: A002 - BaseHTTPRequestHandler API
        if self.server.verbose:
            super().log_message(format, *args)

    # -- responses -------------------------------------------------------------------------------
    def _send(self, status: int, body: bytes, content_type: str, headers: dict[str, str] | None = None) -> None:
        self.send_response(status)
        self.send_header("Content-Type", content_type)
        self.send_header("Content-Length", str(len(body)))
        self.send_header("X-Content-Type-Options", "nosniff")
        self.send_header("X-Frame-Options", "DENY")
        self.send_header("Referrer-Policy", "no-referrer")
        self.send_header("Cache-Control", "no-store")
        for k, v in (headers or {}).items():
            self.send_header(k, v)
        if self.close_connection:
            self.send_header("Connection", "close")
        self.end_headers()
        if self.command != "HEAD":
            self.wfile.write(body)

    def _json(self, status: int, doc: Any) -> None:
        self._send(status, json.dumps(doc).encode("utf-8"), "application/json")

    def _error(self, status: int, message: str) -> None:
        self._json(status, {"error": message})

    def _query(self) -> dict[str, str]:
        q = parse_qs(urlsplit(self.path).query, keep_blank_values=True)
        return {k: v[-1] for k, v in q.items()}

    def _run_id(self) -> int:
        value = self._query().get("run", "")
        try:
            return int(value)
        except ValueError:
            raise _HTTPError(HTTPStatus.BAD_REQUEST, f"run: expected an integer id, got {value!r}") from None

    def _length(self, cap: int) -> int:
        text = self.headers.get("Content-Length")
        if text is None:
            self.close_connection = True
            raise _HTTPError(HTTPStatus.LENGTH_REQUIRED, "the request needs a Content-Length")
        try:
            n = int(text)
        except ValueError:
            self.close_connection = True
            raise _HTTPError(HTTPStatus.BAD_REQUEST, f"bad Content-Length {text!r}") from None
        if n < 0:
            self.close_connection = True
            raise _HTTPError(HTTPStatus.BAD_REQUEST, f"bad Content-Length {text!r}")
        if n > cap:
            self.close_connection = True  # the body is not read
            raise _HTTPError(HTTPStatus.REQUEST_ENTITY_TOO_LARGE,
                             f"upload of {n} bytes is over the cap of {cap} bytes "
                             f"({cap / 2**20:g} MiB; facefactor serve --max-upload-mb)")
        return n

    def _body_json(self) -> Any:
        n = self._length(_MAX_JSON_BYTES)
        try:
            return json.loads(self.rfile.read(n) or b"null")
        except (json.JSONDecodeError, UnicodeDecodeError) as err:
            raise _HTTPError(HTTPStatus.BAD_REQUEST, f"request body is not valid JSON ({err})") from None

    # -- dispatch --------------------------------------------------------------------------------
    def _handle(self, routes: dict[str, Any]) -> None:
        try:
            if not self.server.host_allowed(self.headers.get("Host")):
                self.close_connection = True
                raise _HTTPError(HTTPStatus.FORBIDDEN, "this viewer answers only requests addressed to "
                                 "localhost / 127.0.0.1")
            path = urlsplit(self.path).path
            handler = routes.get(path)
            if handler is None:
                raise _HTTPError(HTTPStatus.NOT_FOUND, f"not found: {path}")
            handler()
        except _HTTPError as err:
            self._fail(err.status, str(err))
        except (ValueError, TypeError, KeyError, OSError) as err:
            text = str(err.args[0]) if isinstance(err, KeyError) and err.args else str(err)
            self._fail(HTTPStatus.BAD_REQUEST, " ".join(text.split()) or type(err).__name__)
        except Exception as err:  # noqa: BLE001 - a bug in a model must not kill the server
            if self.server.verbose:
                traceback.print_exc()
            self._fail(HTTPStatus.INTERNAL_SERVER_ERROR, f"internal error: {type(err).__name__}: {err}")

    def _fail(self, status: int, message: str) -> None:
        if self.command == "POST":  # the body may be unread: do not reuse the connection
            self.close_connection = True
        self._error(status, message)

    def do_GET(self) -> None:  # noqa: N802 - BaseHTTPRequestHandler API
        routes: dict[str, Any] = {url: (lambda u=url: self._static(u)) for url in self.server.files}
        routes["/api/info"] = lambda: self._json(HTTPStatus.OK, self.server.app.info())
        routes["/api/topology"] = self._topology
        self._handle(routes)

    do_HEAD = do_GET

    def do_POST(self) -> None:  # noqa: N802
        self._handle({"/api/upload": self._upload, "/api/compute": self._compute, "/api/download": self._download})

    def _static(self, url: str) -> None:
        ctype, body = self.server.files[url]
        self._send(HTTPStatus.OK, body, ctype)

    def _topology(self) -> None:
        faces = self.server.app.topology(self._run_id())
        self._json(HTTPStatus.OK, {"faces": encode_array(faces, "u4"),
                                   "num_vertices": self.server.app.run(self._run_id()).model.num_vertices})

    def _upload(self) -> None:
        run_id = self._run_id()
        n = self._length(self.server.app.max_upload_bytes)
        data = self.rfile.read(n)
        name = self._query().get("name") or self.headers.get("X-Filename") or "upload"
        self._json(HTTPStatus.OK, self.server.app.add_upload(run_id, name, data))

    def _compute(self) -> None:
        self._json(HTTPStatus.OK, _compute_json(self.server.app.compute(self._body_json())))

    def _download(self) -> None:
        name, data = self.server.app.download(self._body_json())
        self._send(HTTPStatus.OK, data, "model/obj", {"Content-Disposition": f'attachment; filename="{name}"'})


def make_server(app: ViewerApp, host: str = "127.0.0.1", port: int = 0,
                three_dir: str | os.PathLike | None = None, verbose: bool = False) -> ViewerServer:
    """A :class:`ViewerServer` bound to ``host:port`` (port 0: a free one), not yet serving.

    Raises:
        FileNotFoundError: three.js is not installed (see :func:`find_three`).
        OSError: the address cannot be bound.
    """
    return ViewerServer(app, host, port, three_dir=three_dir, verbose=verbose)
