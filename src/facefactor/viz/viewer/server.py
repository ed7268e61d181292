"""The viewer's HTTP server: a fixed set of static files and a small JSON API over :class:`ViewerApp`.

Routes (nothing else is served; every other path is 404):

=========================  ======  ===========================================================
``/``                      GET     the page (``static/index.html``)
``/static/viewer.js|css``  GET     the page's own script and style
``/vendor/three/...``      GET     ``three.module.js``, ``three.core.js``, ``OrbitControls.js``
                                   from the npm package ``three`` installed at set-up
``/api/info``              GET     runs, codes, sliders, stores, the upload cap
``/api/topology?run=K``    GET     the triangles of run K's model
``/api/upload?run=K&name=``POST    raw bytes of a face file (``&scan=1``: or of a raw scan, to be
                                   fitted) -> ``{"token", "kind"}``
``/api/fit?token=T``       GET     how far the fit of an uploaded scan is (state, iteration)
``/api/compute``           POST    JSON view request -> meshes and heatmaps
``/api/download``          POST    JSON view request -> the edited mesh as an OBJ attachment
=========================  ======  ===========================================================

Static files are looked up by the exact request path in a table built at start (and read into
memory then), so no part of a URL ever becomes a file-system path: ``/static/../../x``,
``%2e%2e`` and the like are simply not in the table. Runs, stores and uploads are named by number
or token. An upload's ``Content-Length`` is checked against the cap before its body is read
(413 otherwise); JSON bodies are capped at 1 MiB and :data:`MAX_JSON_DEPTH` levels of nesting.

Who may ask. When bound to a loopback address, the ``Host`` header must be exactly this server's
``host:port`` (``localhost``, ``127.0.0.1`` or ``[::1]``), against DNS rebinding (403 otherwise).
Every POST must carry the session token of the page (``X-Facefactor-Token``; the page has it in a
``<meta>``, which another origin cannot read, and a custom header makes a browser preflight a
cross-origin request, which is never answered), an ``Origin``, when sent, equal to ``http://`` +
Host, and JSON bodies the type ``application/json`` (415 otherwise): another web page cannot
upload or compute through the user's browser (CSRF).

Load. Connections wait in one selector thread until they send something (idle ones are closed
after ``idle_timeout``), then a bounded queue feeds a fixed pool of workers; a full queue is
answered 503 at once, the listen backlog is 256, every request must be read within its deadline,
one request per connection; a client that vanishes is counted, not printed.

Every error is a JSON ``{"error": message}`` with status 400 (bad input), 403, 404, 411, 413,
415, 503 or 500, never a dropped connection or a traceback. An uploaded scan is fitted in the
app's own fitting thread, not in a request's worker (:class:`ViewerApp`): the upload answers at
once, a full fitting queue is a 503, and the page polls ``/api/fit``.

Arrays travel as ``{"dtype": "f4" | "u1" | "u4", "shape": [...], "b64": base64 of the
little-endian bytes}``: vertices as float32 (enough for display; downloads are written from the
float64 vertices by :func:`facefactor.io.write_mesh`).
"""

from __future__ import annotations

import base64
import io
import ipaddress
import json
import os
import queue
import secrets
import selectors
import socket
import socketserver
import sys
import threading
import time
import traceback
from http import HTTPStatus
from http.server import BaseHTTPRequestHandler
from pathlib import Path
from typing import Any
from urllib.parse import parse_qs, urlsplit

import numpy as np

from facefactor.viz.viewer.session import ViewerApp, ViewerBusy

__all__ = ["THREE_VERSION", "THREE_ENV", "ViewerServer", "find_three", "make_server", "encode_array",
           "static_files"]

#: The version of the npm package ``three`` that set-up installs (Makefile ``THREE_VERSION``).
THREE_VERSION = "0.187.0"
#: Environment variable naming the directory of the npm package ``three`` (its package.json).
THREE_ENV = "FACEFACTOR_THREE"
_STATIC = Path(__file__).parent / "static"
_MAX_JSON_BYTES = 1 << 20
#: The deepest nesting of arrays and objects a JSON request may have.
MAX_JSON_DEPTH = 32
#: Bytes per second an upload must at least arrive at (its read deadline grows by size / this).
MIN_UPLOAD_RATE = 256 * 1024
#: The header that carries the session token on every state-changing request.
TOKEN_HEADER = "X-Facefactor-Token"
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


def static_files(three_dir: str | os.PathLike | None = None, token: str = "") -> dict[str, tuple[str, bytes]]:
    """The table of served files: URL path -> (content type, bytes), read now; the page carries the
    session ``token`` (its ``<meta name="facefactor-token">``), which a page of another origin
    cannot read."""
    three = find_three(three_dir)
    table = {"/": _STATIC / "index.html", "/static/viewer.js": _STATIC / "viewer.js",
             "/static/viewer.css": _STATIC / "viewer.css",
             "/vendor/three/three.module.js": three / "build" / "three.module.js",
             "/vendor/three/three.core.js": three / "build" / "three.core.js",
             "/vendor/three/OrbitControls.js": three / "examples" / "jsm" / "controls" / "OrbitControls.js"}
    files = {url: (_CONTENT_TYPES[p.suffix], p.read_bytes()) for url, p in table.items()}
    ctype, page = files["/"]
    files["/"] = (ctype, page.replace(b"{{FACEFACTOR_TOKEN}}", token.encode("ascii")))
    return files


def encode_array(a: np.ndarray, dtype: str) -> dict[str, Any]:
    """``{"dtype", "shape", "b64"}`` of an array cast to ``dtype`` ("f4", "u1" or "u4"), little-endian."""
    arr = np.ascontiguousarray(np.asarray(a).astype("<" + dtype if dtype != "u1" else "u1"))
    return {"dtype": dtype, "shape": list(arr.shape), "b64": base64.b64encode(arr.tobytes()).decode("ascii")}


def _compute_json(result: dict[str, Any]) -> dict[str, Any]:
    return {"meshes": {k: encode_array(v, "f4") for k, v in result["meshes"].items()},
            "colors": {k: encode_array(v, "u1") for k, v in result["colors"].items()},
            "vmax": result["vmax"], "face": result["face"], "expression": result["expression"],
            "summary": result["summary"],
            **({"scan": encode_array(result["scan"], "f4")} if result.get("scan") is not None else {})}


def _json_depth(doc: Any) -> int:
    """The nesting depth of a parsed JSON document (iteratively: no recursion on hostile input)."""
    deepest, stack = 0, [(doc, 1)]
    while stack:
        node, d = stack.pop()
        if isinstance(node, (list, dict)):
            deepest = max(deepest, d)
            if deepest > MAX_JSON_DEPTH:
                return deepest
            stack.extend((c, d + 1) for c in (node.values() if isinstance(node, dict) else node))
    return deepest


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


class _Pending:
    """A connection being read by the selector thread: its bytes so far and its deadline."""

    __slots__ = ("address", "buf", "need", "deadline", "started")

    def __init__(self, address: Any, deadline: float):
        self.address = address
        self.buf = bytearray()
        self.need: int | None = None  # the request's total size, once its head is in
        self.deadline = deadline
        self.started = False


def _content_length(head: bytes) -> int | None:
    """The ``Content-Length`` of a request head (None: absent or unreadable; the handler answers)."""
    for line in head.split(b"\r\n")[1:]:
        name, _, value = line.partition(b":")
        if name.strip().lower() == b"content-length":
            try:
                n = int(value.strip())
            except ValueError:
                return None
            return n if n >= 0 else None
    return None


class ViewerServer(socketserver.TCPServer):
    """An HTTP server over a :class:`ViewerApp` that holds under load (see the module docstring).

    One thread accepts connections and reads them, without blocking, in a selector: a connection
    costs a file descriptor and its bytes so far, never a thread. Only a request read whole (head
    and body, within ``read_timeout`` seconds, an upload's body getting more in proportion to its
    size, :data:`MIN_UPLOAD_RATE`) goes to a bounded queue served by a fixed pool of ``workers``
    threads, so idle, half-sent and slow connections cannot hold a worker; they are closed at their
    deadline (``idle_timeout`` for one that sends nothing). A full queue, more than ``max_pending``
    connections or more than ``max_buffered`` bytes read ahead are answered 503 at once. One
    request per connection (``Connection: close``).

    Attributes:
        app: the viewer's state and computations.
        url: ``http://host:port/`` it serves on.
        token: the session token that the page carries and every POST must send in
            ``X-Facefactor-Token``.
        stats: counts of requests served, 503s, connections closed idle or timed out, disconnects.
    """

    allow_reuse_address = True
    request_queue_size = 256  # the listen backlog
    max_head_bytes = 65536

    def __init__(self, app: ViewerApp, host: str = "127.0.0.1", port: int = 0,
                 three_dir: str | os.PathLike | None = None, verbose: bool = False, *,
                 workers: int = 8, queue_size: int = 64, max_pending: int = 4096,
                 read_timeout: float = 10.0, idle_timeout: float = 30.0, max_buffered: int = 256 << 20):
        if min(workers, queue_size, max_pending, max_buffered) < 1 or read_timeout <= 0 or idle_timeout <= 0:
            raise ValueError("viewer: workers, queue_size, max_pending, max_buffered and the timeouts "
                             "must be positive")
        self.app = app
        self.token = secrets.token_urlsafe(24)
        self.files = static_files(three_dir, token=self.token)
        self.verbose = verbose
        self.read_timeout = float(read_timeout)
        self.idle_timeout = float(idle_timeout)
        self.max_pending = int(max_pending)
        self.max_buffered = int(max_buffered)
        self.max_body = max(int(app.max_upload_bytes), _MAX_JSON_BYTES)
        if ":" in host:
            self.address_family = socket.AF_INET6
        super().__init__((host, int(port)), _Handler)
        self.port = int(self.server_address[1])
        self.loopback = _is_loopback(host)
        shown = f"[{host}]" if ":" in host else host
        self.url = f"http://{shown}:{self.port}/"
        names = {shown} | ({"localhost", "127.0.0.1", "[::1]"} if self.loopback else set())
        self.allowed_hosts = frozenset(f"{n}:{self.port}" for n in names) | (
            frozenset(names) if self.port == 80 else frozenset())
        self._queue: queue.Queue = queue.Queue(maxsize=int(queue_size))
        self._selector = selectors.DefaultSelector()
        self._pending: dict[socket.socket, _Pending] = {}
        self._buffered = 0
        self._lock = threading.Lock()
        self._new: list[tuple[socket.socket, Any]] = []
        self._stopping = threading.Event()
        self.stats = {"served": 0, "rejected_503": 0, "idle_closed": 0, "timed_out": 0, "disconnects": 0}
        self._threads = [threading.Thread(target=self._worker, name=f"facefactor-viewer-{i}", daemon=True)
                         for i in range(int(workers))]
        self._threads.append(threading.Thread(target=self._read_loop, name="facefactor-viewer-read", daemon=True))
        for t in self._threads:
            t.start()

    # -- Host and Origin -------------------------------------------------------------------------
    def host_allowed(self, header: str | None) -> bool:
        """Whether a request's ``Host`` header is exactly this server's ``host:port`` (on loopback:
        ``localhost``, ``127.0.0.1`` or ``[::1]`` with this port); any host when not bound to loopback."""
        if not self.loopback:
            return bool(header)
        return bool(header) and header in self.allowed_hosts

    def origin_allowed(self, origin: str | None, host: str | None) -> bool:
        """Whether a request's ``Origin`` (when sent) is this page's own: ``http://`` + its Host."""
        return origin is None or (host is not None and origin == f"http://{host}")

    # -- connections -----------------------------------------------------------------------------
    def process_request(self, request: socket.socket, client_address: Any) -> None:
        """Hand a new connection to the read loop (called by ``serve_forever``'s thread)."""
        with self._lock:
            self._new.append((request, client_address))

    def _reject(self, sock: socket.socket, status: str = "503 Service Unavailable",
                message: str = "the viewer is busy; try again") -> None:
        if status.startswith("503"):
            self.stats["rejected_503"] += 1
        body = json.dumps({"error": message}).encode()
        head = (f"HTTP/1.1 {status}\r\nContent-Type: application/json\r\nContent-Length: {len(body)}\r\n"
                "Retry-After: 1\r\nConnection: close\r\n\r\n").encode()
        try:
            sock.setblocking(False)
            for _ in range(64):  # read what the client has sent, so that closing is not a reset
                if not sock.recv(65536):
                    break
        except OSError:
            pass
        try:
            sock.setblocking(True)
            sock.settimeout(0.5)
            sock.sendall(head + body)
            sock.shutdown(socket.SHUT_WR)
        except OSError:
            pass
        self.shutdown_request(sock)

    def _drop(self, sock: socket.socket) -> _Pending | None:
        p = self._pending.pop(sock, None)
        if p is not None:
            self._buffered -= len(p.buf)
            try:
                self._selector.unregister(sock)
            except (KeyError, ValueError):
                pass
        return p

    def _read_loop(self) -> None:
        """Read connections without blocking until a request is whole; close late ones."""
        while not self._stopping.is_set():
            with self._lock:
                new, self._new = self._new, []
            now = time.monotonic()
            for sock, address in new:
                if len(self._pending) >= self.max_pending:
                    self._reject(sock)
                    continue
                sock.setblocking(False)
                self._pending[sock] = _Pending(address, now + self.idle_timeout)
                self._selector.register(sock, selectors.EVENT_READ)
            try:
                events = self._selector.select(timeout=0.02) if self._pending else []
            except (OSError, ValueError):
                events = []
            if not self._pending:
                self._stopping.wait(0.01)
            for key, _ in events:
                self._read_some(key.fileobj)
            now = time.monotonic()
            for sock in [s for s, p in self._pending.items() if now > p.deadline]:
                p = self._drop(sock)
                self.stats["timed_out" if p.started else "idle_closed"] += 1
                if p.started:
                    self._reject(sock, "408 Request Timeout", "the request was not sent in time")
                else:
                    self.shutdown_request(sock)

    def _read_some(self, sock: socket.socket) -> None:
        p = self._pending[sock]
        try:
            chunk = sock.recv(65536)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:
            chunk = b""
        if not chunk:  # the client went away
            self._drop(sock)
            self.stats["disconnects"] += 1
            self.shutdown_request(sock)
            return
        if self._buffered + len(chunk) > self.max_buffered:
            self._drop(sock)
            self._reject(sock)
            return
        if not p.started:
            p.started = True
            p.deadline = time.monotonic() + self.read_timeout
        before = len(p.buf)
        p.buf += chunk
        self._buffered += len(chunk)
        if p.need is None:
            end = p.buf.find(b"\r\n\r\n", max(0, before - 3))
            if end < 0:
                if len(p.buf) > self.max_head_bytes:  # the handler answers 431 / 414 from what it has
                    p.need = len(p.buf)
                else:
                    return
            else:
                n = _content_length(bytes(p.buf[:end]))
                p.need = end + 4 + (n if n is not None and n <= self.max_body else 0)
                if n is not None and n <= self.max_body:
                    p.deadline += n / MIN_UPLOAD_RATE
        if len(p.buf) >= p.need:
            self._drop(sock)
            try:
                self._queue.put_nowait((sock, p.address, bytes(p.buf)))
            except queue.Full:
                self._reject(sock)

    def _worker(self) -> None:
        while True:
            item = self._queue.get()
            if item is None:
                return
            sock, address, data = item
            try:
                sock.setblocking(True)
                sock.settimeout(self.read_timeout)
                self._handler_class(sock, address, self, data)
                self.stats["served"] += 1
            except OSError:  # the client went away: nothing to say
                self.stats["disconnects"] += 1
            except Exception:  # noqa: BLE001 - one request's bug must not stop a worker
                self.handle_error(sock, address)
            finally:
                self.shutdown_request(sock)

    _handler_class: Any = None

    def handle_error(self, request: Any, client_address: Any) -> None:
        """A traceback only with ``verbose`` (a vanished client is not an error)."""
        if self.verbose:
            traceback.print_exc()

    def server_close(self) -> None:
        self._stopping.set()
        for _ in self._threads:
            try:
                self._queue.put_nowait(None)
            except queue.Full:
                break
        for sock in list(self._pending):
            self._drop(sock)
            self.shutdown_request(sock)
        super().server_close()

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

    def __init__(self, request: socket.socket, client_address: Any, server: ViewerServer, data: bytes):
        self._data = data  # the whole request, read by the server's read loop
        super().__init__(request, client_address, server)

    def setup(self) -> None:
        super().setup()
        self.rfile = io.BytesIO(self._data)

    def handle(self) -> None:
        """One request per connection: a worker never waits on a kept-alive socket."""
        self.close_connection = True
        self.handle_one_request()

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
        self.close_connection = True
        self.send_header("Connection", "close")
        try:
            self.end_headers()
            if self.command != "HEAD":
                self.wfile.write(body)
        except OSError:  # the client went away (BrokenPipe, ConnectionReset): nothing to tell it
            self.server.stats["disconnects"] += 1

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

    def _read_body(self, n: int) -> bytes:
        """The ``n`` bytes of the body (already read by the server's read loop)."""
        data = self.rfile.read(n)
        if len(data) < n:
            self.close_connection = True
            raise _HTTPError(HTTPStatus.BAD_REQUEST, f"the body ended after {len(data)} of {n} bytes")
        return data

    def _body_json(self) -> Any:
        ctype = (self.headers.get("Content-Type") or "").split(";")[0].strip().lower()
        if ctype != "application/json":
            raise _HTTPError(HTTPStatus.UNSUPPORTED_MEDIA_TYPE,
                             f"expected a Content-Type of application/json, got {ctype or '(none)'!r}")
        n = self._length(_MAX_JSON_BYTES)
        try:
            doc = json.loads(self._read_body(n) or b"null")
        except (json.JSONDecodeError, UnicodeDecodeError) as err:
            raise _HTTPError(HTTPStatus.BAD_REQUEST, f"request body is not valid JSON ({err})") from None
        except RecursionError:
            raise _HTTPError(HTTPStatus.BAD_REQUEST,
                             f"request body is nested deeper than {MAX_JSON_DEPTH} levels") from None
        if _json_depth(doc) > MAX_JSON_DEPTH:
            raise _HTTPError(HTTPStatus.BAD_REQUEST, f"request body is nested deeper than {MAX_JSON_DEPTH} levels")
        return doc

    # -- dispatch --------------------------------------------------------------------------------
    def _handle(self, routes: dict[str, Any]) -> None:
        try:
            host = self.headers.get("Host")
            if not self.server.host_allowed(host):
                raise _HTTPError(HTTPStatus.FORBIDDEN, "this viewer answers only requests addressed to "
                                 f"its own address ({self.server.url}: localhost / 127.0.0.1 and its port)")
            if self.command == "POST":
                self._check_same_origin(host)
            path = urlsplit(self.path).path
            handler = routes.get(path)
            if handler is None:
                raise _HTTPError(HTTPStatus.NOT_FOUND, f"not found: {path}")
            handler()
        except _HTTPError as err:
            self._fail(err.status, str(err))
        except ViewerBusy as err:
            self._fail(HTTPStatus.SERVICE_UNAVAILABLE, str(err))
        except MemoryError:
            self._fail(HTTPStatus.REQUEST_ENTITY_TOO_LARGE, "the request needs more memory than the viewer has")
        except (ValueError, TypeError, KeyError, OSError) as err:
            text = str(err.args[0]) if isinstance(err, KeyError) and err.args else str(err)
            self._fail(HTTPStatus.BAD_REQUEST, " ".join(text.split()) or type(err).__name__)
        except Exception as err:  # noqa: BLE001 - a bug in a model must not kill the server
            if self.server.verbose:
                traceback.print_exc()
            self._fail(HTTPStatus.INTERNAL_SERVER_ERROR, f"internal error: {type(err).__name__}: {err}")

    def _check_same_origin(self, host: str | None) -> None:
        """A state-changing request must come from the viewer's own page: an ``Origin`` (when the
        browser sends one) equal to ``http://`` + Host, no cross-site ``Sec-Fetch-Site``, and the
        page's session token (which forces a CORS preflight from any other origin, never answered)."""
        origin = self.headers.get("Origin")
        if not self.server.origin_allowed(origin, host):
            raise _HTTPError(HTTPStatus.FORBIDDEN, f"cross-origin request refused (Origin {origin!r})")
        site = self.headers.get("Sec-Fetch-Site")
        if site is not None and site not in ("same-origin", "none"):
            raise _HTTPError(HTTPStatus.FORBIDDEN, f"cross-site request refused (Sec-Fetch-Site {site!r})")
        token = self.headers.get(TOKEN_HEADER) or ""
        if not secrets.compare_digest(token.encode("utf-8", "replace"), self.server.token.encode("ascii")):
            raise _HTTPError(HTTPStatus.FORBIDDEN, f"missing or wrong session token ({TOKEN_HEADER}; the "
                             "viewer's page carries it)")

    def _fail(self, status: int, message: str) -> None:
        self.close_connection = True  # the body may be unread: never reuse the connection
        self._error(status, message)

    def do_GET(self) -> None:  # noqa: N802 - BaseHTTPRequestHandler API
        routes: dict[str, Any] = {url: (lambda u=url: self._static(u)) for url in self.server.files}
        routes["/api/info"] = lambda: self._json(HTTPStatus.OK, self.server.app.info())
        routes["/api/topology"] = self._topology
        routes["/api/fit"] = self._fit_status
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

    def _fit_status(self) -> None:
        self._json(HTTPStatus.OK, self.server.app.fit_status(self._query().get("token", "")))

    def _upload(self) -> None:
        run_id = self._run_id()
        n = self._length(self.server.app.max_upload_bytes)
        data = self._read_body(n)
        name = self._query().get("name") or self.headers.get("X-Filename") or "upload"
        scan = self._query().get("scan", "0")
        if scan not in ("0", "1"):
            raise _HTTPError(HTTPStatus.BAD_REQUEST, f"scan: expected 0 or 1, got {scan!r}")
        self._json(HTTPStatus.OK, self.server.app.add_upload(run_id, name, data, scan=scan == "1"))

    def _compute(self) -> None:
        self._json(HTTPStatus.OK, _compute_json(self.server.app.compute(self._body_json())))

    def _download(self) -> None:
        name, data = self.server.app.download(self._body_json())
        self._send(HTTPStatus.OK, data, "model/obj", {"Content-Disposition": f'attachment; filename="{name}"'})


ViewerServer._handler_class = _Handler


def make_server(app: ViewerApp, host: str = "127.0.0.1", port: int = 0,
                three_dir: str | os.PathLike | None = None, verbose: bool = False, **limits: Any) -> ViewerServer:
    """A :class:`ViewerServer` bound to ``host:port`` (port 0: a free one), not yet serving.

    Raises:
        FileNotFoundError: three.js is not installed (see :func:`find_three`).
        OSError: the address cannot be bound.
    """
    return ViewerServer(app, host, port, three_dir=three_dir, verbose=verbose, **limits)
