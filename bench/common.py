"""Helpers shared by the bench scripts: cached synthetic stores, timing."""

from __future__ import annotations

import os
import time
from pathlib import Path

CACHE = Path(os.environ.get("FACEFACTOR_BENCH_CACHE", Path.home() / ".cache" / "facefactor" / "bench"))


def cached_store(preset: str, *, tag: str | None = None, workers: int = 2, rebuild: bool = False,
                 **options) -> tuple[Path, float | None]:
    """A synthetic store in the bench cache (made once); returns (path, seconds it took or None)."""
    from facefactor.data.synth import SynthConfig, synthesize

    config = SynthConfig(preset=preset, **options)
    name = tag or "-".join([preset] + [f"{k}{v}" for k, v in sorted(options.items())])
    path = CACHE / name
    if path.exists() and not rebuild:
        return path, None
    t0 = time.perf_counter()
    synthesize(config, path, workers=workers, overwrite=True)
    return path, time.perf_counter() - t0
