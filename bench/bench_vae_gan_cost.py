"""Where the VAE-GAN's training time goes (Gu 2024, ch. 3) on one store: per-batch costs of its parts.

    FACEFACTOR_BENCH_CACHE=... python bench/bench_vae_gan_cost.py --store $CACHE/lb-fw-corrective-cpu --batch 16

Times, on the store's training faces with the thesis's networks (the VaeGanConfig defaults: PointNet
64-128-1024 / 512-256, decoders 256, latents 64 + 64), forward and backward of the PointNet encoder,
the two MLP decoders, D_ID on one batch of pairs and on the joint step's two batches, the encoder's
last per-point layer (128 -> 1024 channels, batch norm, ReLU, max pool) alone, loading a batch of
pairs, and the whole joint step with and without D_ID and D_ID's pretraining step, each the mean
of ``--repeats`` calls after one warm-up. From them: the minutes of one pass over the training faces.
Results: ``bench/results/vae_gan_cost_<tag>.json``.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path
from typing import Any, Callable

import numpy as np

from common import ROOT, apply_threads


def _timer(repeats: int) -> Callable[[Callable[[], Any]], float]:
    def timed(fn: Callable[[], Any]) -> float:
        fn()
        t0 = time.perf_counter()
        for _ in range(repeats):
            fn()
        return (time.perf_counter() - t0) / repeats
    return timed


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--store", type=Path, required=True, help="a dataset store with neutrals and a default split")
    ap.add_argument("--batch", type=int, default=16, help="joint-training batch (D_ID pretraining: 32)")
    ap.add_argument("--repeats", type=int, default=3, help="timed calls per part after one warm-up")
    ap.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    ap.add_argument("--tag", default="cpu", help="results file suffix")
    args = ap.parse_args()
    apply_threads(args.threads)
    t_start = time.perf_counter()
    import os

    import torch

    from facefactor.bench_results import format_table, write_result
    from facefactor.data import Store
    from facefactor.models.vae_gan import VaeGan, VaeGanConfig
    from facefactor.models.vae_gan_losses import smoothness_laplacian
    from facefactor.models.vae_gan_train import (DiscriminatorPretrainStep, PairDataset, VaeGanStep,
                                                 _expression_targets)
    from facefactor.nn.pool import FixedSparseMatrix

    torch.manual_seed(0)
    store = Store.open(args.store)
    idx = np.asarray(store.split("default").train)
    cfg = VaeGanConfig(neutral_gt=False)
    model = VaeGan.build(store.mean_face(idx), store.faces, cfg).train()
    data = PairDataset(store.path, idx, np.asarray(store.samples.identity), _expression_targets(store, idx, cfg))
    b = args.batch

    def batch_of(n: int) -> dict[str, Any]:
        return torch.utils.data.default_collate([data[int(k)] for k in torch.randint(len(data), (n,))])

    batch, batch32 = batch_of(b), batch_of(32)
    x = model.normalize(batch["vertices"])
    z = torch.randn(b, cfg.latent_id)
    pair = torch.cat([x, x], -1)
    point = model.encoder.point_mlp
    h = point[:-3](x).detach().requires_grad_()  # the input of the last per-point layer (Linear, norm, ReLU)
    lap = FixedSparseMatrix(smoothness_laplacian(store.faces, store.num_vertices), dtype=torch.float32)

    class _Ctx:  # StepContext's optimize: zero, backward, step
        def __init__(self) -> None:
            self.model = model
            self.opts = {"gen": torch.optim.Adam(model.generator_parameters(), 1e-4),
                         "dis": torch.optim.Adam(model.discriminator.parameters(), 1e-4)}

        def optimize(self, name: str, loss: Any) -> None:
            self.opts[name].zero_grad(set_to_none=True)
            loss.backward()
            self.opts[name].step()

    ctx = _Ctx()
    with_dis = VaeGanStep(cfg.loss_weights(), lap, id_dis=True)
    without = VaeGanStep(VaeGanConfig(neutral_gt=False, id_dis=False).loss_weights(), lap, id_dis=False)
    timed = _timer(args.repeats)
    parts = [
        ("load a batch of pairs", b, lambda: batch_of(b)),
        ("encoder fwd", b, lambda: model.encoder(x)),
        ("encoder fwd+bwd", b, lambda: model.encoder(x).sum().backward()),
        ("encoder last point layer 128->1024 fwd+bwd", b, lambda: point[-3:](h).amax(1).sum().backward()),
        ("one decoder fwd+bwd", b, lambda: model.id_decoder(z).sum().backward()),
        ("D_ID fwd+bwd, B pairs", b, lambda: model.discriminator(pair).sum().backward()),
        ("D_ID fwd+bwd, 2B pairs", b, lambda: model.discriminator(torch.cat([pair, pair])).sum().backward()),
        ("joint step with D_ID", b, lambda: with_dis(ctx, batch)),
        ("joint step without D_ID", b, lambda: without(ctx, batch)),
        ("D_ID pretraining step", 32, lambda: DiscriminatorPretrainStep()(ctx, batch32)),
    ]
    rows = []
    for name, n, fn in parts:
        secs = timed(fn)
        rows.append({"part": name, "batch": n, "ms_per_batch": round(secs * 1e3, 1),
                     "ms_per_face": round(secs * 1e3 / n, 2)})
        print(f"{name:45s} {secs * 1e3:9.1f} ms", flush=True)
    per_face = {r["part"]: r["ms_per_face"] / 1e3 for r in rows}
    n = len(idx)
    epoch = {k: round(n * per_face[k] / 60, 1) for k in ("joint step with D_ID", "joint step without D_ID",
                                                          "D_ID pretraining step")}
    print(format_table(rows))
    print(f"{n} training faces: one pass {epoch} min; load {os.getloadavg()[0]:.1f}")
    write_result(f"vae_gan_cost_{args.tag}", rows,
                 params={"store": str(args.store), "batch": b, "repeats": args.repeats, "threads": args.threads,
                         "train_faces": n, "num_vertices": store.num_vertices, "minutes_per_pass": epoch,
                         "load_avg_1min_end": round(os.getloadavg()[0], 1)},
                 wall_time_s=time.perf_counter() - t_start,
                 notes="the thesis's networks (VaeGanConfig defaults), training mode; times under the load given",
                 out_dir=ROOT / "bench" / "results")


if __name__ == "__main__":
    main()
