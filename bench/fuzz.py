"""Longer fuzz campaigns of every reader (the suite runs a fixed few hundred inputs per reader).

Two engines over the same targets and checks (facefactor._testing.fuzz: a library error naming the
file, or success, within the time and memory bounds; anything else is a finding):

- ``--engine mutate`` (default): the seeded mutator of the suite, ``--inputs`` per target;
  deterministic, so a count can be reproduced.
- ``--engine atheris``: coverage-guided (atheris 3, libFuzzer's engine over Python line coverage),
  one child process per target for ``--seconds``; it keeps inputs that reach new lines, which finds
  deeper paths than blind mutation. Chosen over hypothesis, whose byte strategies are not guided
  by coverage and whose shrinking buys nothing here (a finding is already one small file).

Usage::

    python bench/fuzz.py --inputs 20000                    # every target, mutator
    python bench/fuzz.py --engine atheris --seconds 120    # every target, coverage-guided
    python bench/fuzz.py --targets ply obj --inputs 5000

Prints a table (inputs tried, successes, library errors, findings per target) and writes
bench/results/fuzz_<engine>.json with the findings' inputs (hex) for replay.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from facefactor._testing import fuzz as fuzzlib

ROOT = Path(__file__).resolve().parent.parent
CORPUS = ROOT / "tests" / "fuzz" / "corpus"  # the suite's committed seeds


def _mutate_campaign(names: list[str], inputs: int, seed: int, memory: bool) -> dict[str, dict]:
    rows = {}
    for name in names:
        target = fuzzlib.targets(CORPUS)[name]
        with tempfile.TemporaryDirectory(prefix=f"fuzz-{name}-") as d:
            t0 = time.perf_counter()
            out = fuzzlib.fuzz(target, inputs, seed, Path(d), memory=memory)
        rows[name] = {"tried": out.tried, "ok": out.ok, "library_errors": out.library_errors,
                      "findings": out.findings, "seconds": time.perf_counter() - t0}
        _print_row(name, rows[name])
    return rows


def _atheris_child(name: str, seconds: float, report: Path) -> None:
    """Run atheris on one target in this process (it never returns: the report is written as it goes)."""
    import atheris

    with atheris.instrument_imports(include=["facefactor"]):  # coverage of the project's code only
        import facefactor._safetensors  # noqa: F401
        import facefactor.data.importers  # noqa: F401
        import facefactor.data.store  # noqa: F401
        import facefactor.io  # noqa: F401
        import facefactor.models  # noqa: F401
        import facefactor.models.base  # noqa: F401
        import facefactor.train.checkpoint  # noqa: F401
    target = fuzzlib.targets(CORPUS)[name]
    folder = Path(tempfile.mkdtemp(prefix=f"fuzz-{name}-"))
    stats = {"tried": 0, "ok": 0, "library_errors": 0, "findings": []}
    deadline = time.monotonic() + seconds

    def flush() -> None:
        report.write_text(json.dumps(stats))

    def one(data: bytes) -> None:
        kind, detail = fuzzlib.run_one(target, data, folder, memory=False)
        stats["tried"] += 1
        if kind == "ok":
            stats["ok"] += 1
        elif kind == "library":
            stats["library_errors"] += 1
        elif len(stats["findings"]) < 50:
            stats["findings"].append({"target": name, "input": data[:4096].hex(), "detail": detail})
        if stats["tried"] % 200 == 0:
            flush()
        if time.monotonic() > deadline:
            flush()
            os._exit(0)

    corpus = Path(tempfile.mkdtemp(prefix=f"fuzz-corpus-{name}-"))
    for i, data in enumerate(fuzzlib.seeds(target)):
        (corpus / f"seed{i}").write_bytes(data)
    flush()
    atheris.Setup([sys.argv[0], str(corpus), "-max_len=65536", "-rss_limit_mb=4096", "-timeout=10"], one)
    atheris.Fuzz()


def _atheris_campaign(names: list[str], seconds: float) -> dict[str, dict]:
    rows = {}
    for name in names:
        with tempfile.TemporaryDirectory() as d:
            report = Path(d) / "report.json"
            t0 = time.perf_counter()
            proc = subprocess.run([sys.executable, __file__, "--_child", name, "--seconds", str(seconds),
                                   "--_report", str(report)], capture_output=True, text=True,
                                  timeout=seconds + 300)
            row = json.loads(report.read_text()) if report.exists() else {"tried": 0, "ok": 0,
                                                                           "library_errors": 0, "findings": []}
            if proc.returncode not in (0,):  # libFuzzer stops on a crash of its own (e.g. a Python exception)
                row["findings"].append({"target": name, "input": "", "detail": f"atheris exit {proc.returncode}: "
                                        + proc.stderr[-2000:]})
        row["seconds"] = time.perf_counter() - t0
        rows[name] = row
        _print_row(name, row)
    return rows


def _print_row(name: str, row: dict) -> None:
    print(f"{name:16s} {row['tried']:9d} {row['ok']:8d} {row['library_errors']:10d} {len(row['findings']):9d} "
          f"{row['seconds']:8.1f}", flush=True)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--engine", choices=("mutate", "atheris"), default="mutate")
    parser.add_argument("--targets", nargs="*", default=None, help="default: all")
    parser.add_argument("--inputs", type=int, default=5000, help="mutations per target (mutate)")
    parser.add_argument("--seconds", type=float, default=60.0, help="seconds per target (atheris)")
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--no-memory", action="store_true", help="skip the tracemalloc bound (faster)")
    parser.add_argument("--_child", default=None, help=argparse.SUPPRESS)
    parser.add_argument("--_report", type=Path, default=None, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args._child:  # before torch: the child instruments the project's imports
        _atheris_child(args._child, args.seconds, args._report)
        return 0
    import torch

    torch.set_num_threads(1)
    names = args.targets or list(fuzzlib.targets(CORPUS))
    print(f"{'target':16s} {'inputs':>9s} {'ok':>8s} {'lib errors':>10s} {'findings':>9s} {'seconds':>8s}")
    t0 = time.perf_counter()
    if args.engine == "mutate":
        rows = _mutate_campaign(names, args.inputs, args.seed, not args.no_memory)
    else:
        rows = _atheris_campaign(names, args.seconds)
    total = {k: sum(r[k] for r in rows.values()) for k in ("tried", "ok", "library_errors")}
    total["findings"] = sum(len(r["findings"]) for r in rows.values())
    print(f"{'total':16s} {total['tried']:9d} {total['ok']:8d} {total['library_errors']:10d} "
          f"{total['findings']:9d} {time.perf_counter() - t0:8.1f}")
    out = ROOT / "bench" / "results" / f"fuzz_{args.engine}.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"engine": args.engine, "command": " ".join(sys.argv), "total": total,
                               "targets": rows}, indent=1) + "\n")
    print(f"wrote {out}")
    return 1 if total["findings"] else 0


if __name__ == "__main__":
    sys.exit(main())
