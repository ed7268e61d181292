"""The crash test of tests/data/test_crash.py with more seeds: SIGKILL at random moments of
``data synth``, ``data import`` and ``train`` (pca, and a neural method that checkpoints), then the
same command again; counts how often the kill landed, the re-run produced the identical output,
or the re-run was refused with one line (and that nothing half-written was taken for valid).

Usage::

    python bench/crash.py --seeds 20

Prints the counts per command and writes bench/results/crash.json.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import sys
import tempfile
import time
from pathlib import Path

from facefactor._testing import crash

ROOT = Path(__file__).resolve().parent.parent


class _Capture:
    """``readouterr().err`` over what ``main`` printed to stderr since the last call."""

    def __init__(self) -> None:
        self.buf = io.StringIO()

    def readouterr(self):
        text = self.buf.getvalue()
        self.buf.seek(0)
        self.buf.truncate(0)
        return type("R", (), {"err": text, "out": ""})()


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seeds", type=int, default=10)
    parser.add_argument("--neural", default="coma", help="a neural method for the train command ('' to skip)")
    parser.add_argument("--only", nargs="*", default=None, help="commands to run (default: all)")
    args = parser.parse_args()
    import torch

    from facefactor.cli.main import main as cli
    from facefactor.data.synth import SynthConfig, synthesize

    torch.set_num_threads(1)
    seeds = tuple(range(100, 100 + args.seeds))
    cap = _Capture()
    results = {}
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="facefactor-crash-") as d, contextlib.redirect_stderr(cap.buf):
        root = Path(d)
        store = synthesize(SynthConfig(preset="fw", source="procedural", ids=3, resolution=24), root / "store",
                           progress=lambda m: None)
        assert cli(["data", "export", str(store), str(root / "exported")]) == 0
        commands = {
            "synth": lambda out: ["data", "synth", "fw", str(out), "--source", "procedural", "--ids", "2",
                                  "--resolution", "24"],
            "import": lambda out: ["data", "import", "manifest", str(root / "exported" / "manifest.csv"), str(out),
                                   "--quiet"],
            "train pca": lambda out: ["train", "pca", str(store), "--out", str(out), "latent=3"],
        }
        digests = {"synth": crash.store_digest, "import": crash.store_digest, "train pca": crash.run_digest}
        if args.neural:
            commands[f"train {args.neural}"] = lambda out: ["train", args.neural, str(store), "--out", str(out),
                                                            "epochs=3"]
            digests[f"train {args.neural}"] = crash.run_digest
        for name, argv in commands.items():
            if args.only and name not in args.only:
                continue
            sub = root / name.replace(" ", "-")
            sub.mkdir()
            results[name] = crash.crash_trials(sub, name.replace(" ", "-"), argv, digests[name], cap, seeds,
                                                exact=not name.startswith(f"train {args.neural}"))
            sys.__stdout__.write(f"{name:14s} {json.dumps(results[name])}\n")
    wall = time.perf_counter() - t0
    out = ROOT / "bench" / "results" / "crash.json"
    out.write_text(json.dumps({"command": " ".join(sys.argv), "seeds": len(seeds), "results": results,
                               "wall_s": round(wall, 1)}, indent=1) + "\n")
    print(f"wall {wall:.1f} s; wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
