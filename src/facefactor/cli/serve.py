"""``facefactor serve RUN [RUN ...] [--store STORE] [--host 127.0.0.1] [--port P]``: the browser viewer
(facefactor.viz.viewer)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from facefactor.cli._command import add_command
from facefactor.cli._types import positive_float as _positive_float
from facefactor.cli._types import positive_int as _positive_int

__all__ = ["register", "build_server"]

DEFAULT_PORT = 8765


def _upload_mb(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number of MiB, got {text!r}") from None
    if not 0 < value <= 4096:
        raise argparse.ArgumentTypeError(f"expected more than 0 and at most 4096 MiB, got {text!r}")
    return value


def build_server(args: argparse.Namespace):
    """The :class:`facefactor.viz.viewer.ViewerServer` of parsed ``serve`` arguments (not yet serving)."""
    from facefactor.viz.viewer import ViewerApp, make_server

    if not 0 <= args.port <= 65535:
        raise ValueError(f"--port: expected 0 to 65535, got {args.port}")
    app = ViewerApp(args.runs, args.store or [], max_upload_bytes=int(args.max_upload_mb * 2**20),
                    n_directions=args.directions, progress=lambda msg: print(msg, flush=True),
                    lazy=getattr(args, "lazy", True), fit_timeout=getattr(args, "fit_timeout", 120.0))
    return make_server(app, args.host, args.port, verbose=args.verbose)


def _run(args: argparse.Namespace) -> int:
    """Serve a page where you pick a run, load a face from a store or upload an OBJ/PLY (or a raw
    scan, any mesh or point cloud, which the run's model is fitted to), see input,
    reconstruction, edited, identity and expression meshes side by side, move sliders along each
    code's principal directions, change the expression intensity, take the expression of a second
    face, toggle the error heatmap and download the edited face as OBJ."""
    server = build_server(args)
    if not server.loopback:
        print(f"facefactor: warning: serving on {args.host}, not a loopback address: anyone who can reach "
              "this machine can use the viewer", file=sys.stderr)
    print(f"facefactor viewer on {server.url} (Ctrl-C stops it)", flush=True)
    try:
        server.serve_forever()
    except KeyboardInterrupt:
        print("facefactor: viewer stopped", file=sys.stderr)
    finally:
        server.server_close()
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = add_command(sub, "serve", _run, "the browser viewer: load, decompose, edit, transfer and download faces")
    p.add_argument("runs", nargs="+", type=Path, metavar="RUN", help="run directories")
    p.add_argument("--store", action="append", type=Path, default=None, metavar="STORE",
                   help="a dataset store to load faces from (repeatable)")
    p.add_argument("--host", default="127.0.0.1",
                   help="address to bind (default 127.0.0.1; anything else exposes the viewer)")
    p.add_argument("--port", type=int, default=DEFAULT_PORT, help=f"port (default {DEFAULT_PORT}; 0: a free one)")
    p.add_argument("--max-upload-mb", type=_upload_mb, default=20.0, metavar="N",
                   help="largest accepted upload in MiB (default 20)")
    p.add_argument("--fit-timeout", type=_positive_float, default=120.0, metavar="S",
                   help="longest fit of an uploaded raw scan, seconds (default 120); longer ones are stopped")
    p.add_argument("--directions", type=_positive_int, default=5, metavar="K",
                   help="sliders per code: its first K principal directions (default 5)")
    p.add_argument("--verbose", action="store_true", help="log each request")
