"""What can a network add to the linear model on new faces? The diagnosis behind ``residual=linear``.

    python bench/bench_residual.py --profile cpu          # the leaderboard's cpu stores, ~15 min
    python bench/bench_residual.py --profile quick        # its quick stores, ~1 min

For each regime of the leaderboard (the same cached stores, ``bench/bench_leaderboard.py``) and the
default split's training / held-out identities:

- ``PCA-L``: the closed-form model a residual method starts from (L = 75, the leaderboard's code
  size), and ``PCA-(L+E)``: the linear floor if the extra E components were free;
- ``+MLP``: the best case of a residual decoder: an MLP from the (standardised) PCA-L code to the
  next E principal coefficients, its last layer zero (so epoch 0 is PCA-L), trained with Adam on
  the mean vertex distance (mm) of the training faces, evaluated after every epoch on training and
  held-out faces. A decoder-only residual of the code: the information is the PCA code itself,
  so anything it gains on held-out faces is nonlinear structure that generalises across
  identities; anything it gains only on training faces is memorisation of the training identities.

The table gives, per regime, PCA-L and PCA-(L+E) errors, the MLP's training and held-out errors
after the last epoch (``ratio``: held-out over PCA-L's), and its best held-out epoch (chosen on the
held-out faces themselves: an optimistic bound, labelled as such); ``bench/results/residual_<profile>.json``.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path
from typing import Any

import numpy as np

from common import CACHE, ROOT, add_common_flags, apply_threads, selected

PROFILES: dict[str, dict[str, Any]] = {
    "quick": {"store": "quick", "latent": 8, "extra": 40, "epochs": 10, "hidden": 128},
    "cpu": {"store": "cpu", "latent": 75, "extra": 400, "epochs": 40, "hidden": 512},
}
REGIMES = ("linear", "detailed", "manifold", "corrective")
COLUMNS = ["regime", "n_train_ids", "latent", "extra", "pca_train", "pca_test", "pca_big_test", "mlp_train",
           "mlp_test_last", "mlp_test_best", "mlp_best_epoch", "ratio", "train_s"]


def _err(a: np.ndarray, b: np.ndarray) -> float:
    """Mean E_avd (mm) of flat (N, 3V) arrays (the protocol's per-vertex error)."""
    from facefactor.metrics.reconstruction import per_vertex_error

    return float(per_vertex_error(a.reshape(len(a), -1, 3), b.reshape(len(b), -1, 3)).mean())


def diagnose(store_path: Path, latent: int, extra: int, epochs: int, hidden: int, seed: int = 0,
             log: Any = print) -> dict[str, Any]:
    """PCA-L, PCA-(L+E) and the MLP residual on one store (default split)."""
    import torch

    from facefactor.data import Store

    torch.manual_seed(seed)
    store = Store.open(store_path)
    split = store.split("default")
    tr, te = np.asarray(split.train), np.asarray(split.test)
    x = np.asarray(store.vertices[np.sort(tr)], dtype=np.float64).reshape(len(tr), -1)
    t = np.asarray(store.vertices[np.sort(te)], dtype=np.float64).reshape(len(te), -1)
    mean = x.mean(0)
    _, _, vt = np.linalg.svd(x - mean, full_matrices=False)
    extra = min(extra, vt.shape[0] - latent)
    base, more = vt[:latent].T, vt[latent:latent + extra].T
    zx, zt = (x - mean) @ base, (t - mean) @ base
    big = vt[:latent + extra].T
    row = {"regime": None, "n_train_ids": int(len(np.unique(store.samples.identity[tr]))), "latent": latent,
           "extra": extra, "pca_train": _err(x, mean + zx @ base.T), "pca_test": _err(t, mean + zt @ base.T),
           "pca_big_test": _err(t, mean + ((t - mean) @ big) @ big.T)}
    sd = zx.std(0) + 1e-12
    net = torch.nn.Sequential(torch.nn.Linear(latent, hidden), torch.nn.SiLU(), torch.nn.Linear(hidden, hidden),
                              torch.nn.SiLU(), torch.nn.Linear(hidden, extra))
    torch.nn.init.zeros_(net[-1].weight)
    torch.nn.init.zeros_(net[-1].bias)
    f32 = lambda a: torch.tensor(a, dtype=torch.float32)  # noqa: E731
    z_train, z_test, basis = f32(zx / sd), f32(zt / sd), f32(more)
    target = f32((x - mean) @ more)  # the coefficients PCA-L leaves out
    start_x, start_t = mean + zx @ base.T, mean + zt @ base.T
    opt = torch.optim.Adam(net.parameters(), lr=1e-3)
    best, best_epoch, t0 = row["pca_test"], 0, time.perf_counter()
    gen = torch.Generator().manual_seed(seed)
    for epoch in range(1, epochs + 1):
        perm = torch.randperm(len(z_train), generator=gen)
        for i in range(0, len(perm), 64):
            j = perm[i:i + 64]
            diff = ((net(z_train[j]) - target[j]) @ basis.T).view(len(j), -1, 3)
            loss = diff.norm(dim=-1).mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
        with torch.no_grad():
            on_train = _err(x, start_x + net(z_train).double().numpy() @ more.T)
            on_test = _err(t, start_t + net(z_test).double().numpy() @ more.T)
        if on_test < best:
            best, best_epoch = on_test, epoch
        log(f"  epoch {epoch:3d}: train {on_train:.4f} mm, held-out {on_test:.4f} mm")
    row.update(mlp_train=on_train, mlp_test_last=on_test, mlp_test_best=best, mlp_best_epoch=best_epoch, ratio=on_test / row["pca_test"],
               train_s=time.perf_counter() - t0)
    return row


def main() -> None:
    from facefactor.bench_results import format_table, write_result

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    add_common_flags(ap, list(PROFILES), default_profile="quick")
    ap.add_argument("--regimes", default=",".join(REGIMES), help="comma-separated subset of the regimes")
    ap.add_argument("--suffix", default="", help="store tag suffix, e.g. '-sizes' for the leaderboard's 600-id stores")
    args = ap.parse_args()
    apply_threads(args.threads)
    prof = PROFILES[args.profile]
    rows, t0 = [], time.perf_counter()
    for regime in selected(args.regimes, REGIMES):
        path = CACHE / f"lb-fw-{regime}-{prof['store']}{args.suffix}"
        if not (path / "meta.json").is_file():
            raise SystemExit(f"{path}: no store; run bench/bench_leaderboard.py --profile {args.profile} first")
        print(f"{regime}: {path}", flush=True)
        row = diagnose(path, prof["latent"], prof["extra"], prof["epochs"], prof["hidden"])
        row["regime"] = regime
        rows.append(row)
    print(format_table(rows, COLUMNS))
    write_result(f"residual_{args.profile}{args.suffix}", rows, params={**prof, "suffix": args.suffix},
                 wall_time_s=time.perf_counter() - t0, columns=COLUMNS, out_dir=ROOT / "bench" / "results",
                 notes="MLP residual decoder from the standardised PCA-L code to the next E principal "
                       "coefficients; ratio from the last epoch; mlp_test_best is chosen on the held-out "
                       "faces (optimistic; epoch 0 = PCA-L).")


if __name__ == "__main__":
    main()
