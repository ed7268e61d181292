"""Entry of the torchrun test: ``torchrun ... trainer_worker.py ddp RUN_DIR`` trains the toy model."""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import torch  # noqa: E402

from facefactor.train import distributed  # noqa: E402
from trainer_toy import make_trainer  # noqa: E402


def main() -> None:
    mode, run_dir = sys.argv[1], Path(sys.argv[2])
    torch.set_num_threads(1)
    if mode == "ddp":
        info = distributed.setup(backend="gloo")
        try:
            make_trainer(run_dir, epochs=3, batch_size=8, n=36).fit()
        finally:
            distributed.cleanup()
        print(f"rank {info.rank} of {info.world_size} done")
    else:
        raise SystemExit(f"unknown mode {mode}")


if __name__ == "__main__":
    main()
