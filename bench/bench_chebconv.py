"""ChebConv speed on a fixed mesh topology, and CoMA's training throughput.

Table 1 times one Chebyshev convolution (K = 6, 16 -> 16 channels, batch 16) forward and
forward + backward, for

- ``facefactor``: :class:`facefactor.nn.ChebConv` (scaled Laplacian stored once; the recursion as
  sparse CSR x dense products on the batch laid out as (V, B * C));
- ``pyg``: PyTorch Geometric's ``ChebConv`` on the batch as one disjoint graph of B * V nodes (how
  PyG batches meshes), computing the same function (weights copied, same lambda_max), when
  ``torch_geometric`` is importable (it is not a facefactor dependency: install it elsewhere);
- ``pyg-node_dim``: the same PyG layer on the (B, V, C) tensor with one shared edge_index;
- ``dense``: the recursion with a dense (V, V) Laplacian (the reference; only for V <= 2100).

Table 2 trains CoMA (the paper's architecture, latent 75) on a procedural store of a ~2k-vertex
grid face with the shared Trainer, batch 16, and reports samples per second.

    python bench/bench_chebconv.py [--threads N] [--quick]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from facefactor.bench_results import format_table, write_result
from facefactor.geometry.laplacian import chebyshev_laplacian
from facefactor.geometry.topology import edges
from facefactor.nn import ChebConv

RESULTS = Path(__file__).resolve().parent / "results"  # where write_result puts this script's JSON

B, C_IN, C_OUT, K = 16, 16, 16, 6


def grid_mesh(n: int) -> tuple[np.ndarray, np.ndarray]:
    """An n x n grid, bulged like a face (mm), and its triangles."""
    u, v = np.meshgrid(np.linspace(-1, 1, n), np.linspace(-1, 1, n), indexing="ij")
    verts = np.stack([70 * u, 90 * v, 40 * np.exp(-2 * (u ** 2 + v ** 2))], -1).reshape(-1, 3)
    i, j = np.meshgrid(np.arange(n - 1), np.arange(n - 1), indexing="ij")
    a = (i * n + j).ravel()
    faces = np.concatenate([np.stack([a, a + n, a + 1], 1), np.stack([a + 1, a + n, a + n + 1], 1)])
    return verts, faces.astype(np.int64)


def meshes(quick: bool) -> list[tuple[str, np.ndarray, np.ndarray]]:
    import trimesh

    out = []
    for sub in (3,) if quick else (3, 5):
        m = trimesh.creation.icosphere(subdivisions=sub)
        out.append((f"icosphere{sub}", np.asarray(m.vertices) * 50, np.asarray(m.faces, dtype=np.int64)))
    out.insert(1, ("grid45", *grid_mesh(45)))
    return out


def timeit(fn, repeats: int) -> float:
    """Median seconds of ``fn()`` after two warm-up calls."""
    fn()
    fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def dense_cheb(lap: torch.Tensor, conv: ChebConv, x: torch.Tensor) -> torch.Tensor:
    terms = [x, lap @ x]
    for _ in range(2, conv.K):
        terms.append(2 * lap @ terms[-1] - terms[-2])
    return sum(t @ w for t, w in zip(terms, conv.weight)) + conv.bias


def layer_rows(quick: bool) -> tuple[list[dict], bool]:
    try:
        from torch_geometric.nn import ChebConv as PygChebConv
    except ImportError:
        PygChebConv = None
    rows = []
    repeats = 5 if quick else 10
    for name, verts, faces in meshes(quick):
        nv = len(verts)
        lap, lmax = chebyshev_laplacian(faces, nv)
        torch.manual_seed(0)
        conv = ChebConv(C_IN, C_OUT, K, lap)
        x = torch.randn(B, nv, C_IN)
        ref = conv(x).detach()
        impls = {"facefactor": lambda inp: conv(inp)}
        if nv <= 2100:
            dense = torch.from_numpy(lap.toarray()).float()
            impls["dense"] = lambda inp: dense_cheb(dense, conv, inp)
        if PygChebConv is not None:
            e = torch.from_numpy(edges(faces))
            ei = torch.cat([e, e.flip(0)], 1)  # both directions
            pyg = PygChebConv(C_IN, C_OUT, K, normalization="sym")
            with torch.no_grad():
                for k, lin in enumerate(pyg.lins):
                    lin.weight.copy_(conv.weight[k].T)
                pyg.bias.copy_(conv.bias)
            offsets = (torch.arange(B) * nv).repeat_interleave(ei.shape[1])
            ei_batch = ei.repeat(1, B) + offsets
            lam = torch.tensor(lmax, dtype=torch.float32)
            impls["pyg"] = lambda inp: pyg(inp.reshape(B * nv, C_IN), ei_batch, lambda_max=lam).view(B, nv, C_OUT)
            pyg_nd = PygChebConv(C_IN, C_OUT, K, normalization="sym", node_dim=-2)
            pyg_nd.load_state_dict(pyg.state_dict())
            impls["pyg-node_dim"] = lambda inp: pyg_nd(inp, ei, lambda_max=lam)
        for impl, fn in impls.items():
            try:
                with torch.no_grad():
                    err = float((fn(x) - ref).abs().max())
            except Exception as exc:  # noqa: BLE001 - a variant PyG does not support
                print(f"{name} {impl}: skipped ({type(exc).__name__}: {exc})", file=sys.stderr)
                continue
            xg = x.clone().requires_grad_(True)

            def fwd_bwd(fn=fn):
                xg.grad = None
                fn(xg).square().mean().backward()

            with torch.no_grad():
                t_fwd = timeit(lambda: fn(x), repeats)
            t_bwd = timeit(fwd_bwd, repeats)
            rows.append({"mesh": name, "V": nv, "impl": impl, "forward_ms": t_fwd * 1e3,
                         "fwd_bwd_ms": t_bwd * 1e3, "max_abs_diff": err})
    for row in rows:
        base = next(r for r in rows if r["mesh"] == row["mesh"] and r["impl"] == "facefactor")
        row["fwd_bwd_vs_facefactor"] = row["fwd_bwd_ms"] / base["fwd_bwd_ms"]
    return rows, PygChebConv is not None


def coma_rows(quick: bool) -> list[dict]:
    from facefactor.data import Store, StoreWriter
    from facefactor.models.coma import Coma, ComaConfig

    verts, faces = grid_mesh(45)
    n = 128 if quick else 256
    rng = np.random.default_rng(0)
    with tempfile.TemporaryDirectory() as tmp:
        with StoreWriter(Path(tmp) / "grid", name="grid", faces=faces, num_vertices=len(verts)) as w:
            for i in range(n):
                scale = rng.uniform(0.85, 1.15, size=3)
                bump = rng.normal(size=3) * 5 * np.exp(-((verts[:, :2] - rng.normal(size=2) * 30) ** 2).sum(1) / 400)[:, None]
                w.add(verts * scale + bump, identity=f"id{i // 8}", expression=f"e{i % 8}")
        store = Store.open(Path(tmp) / "grid")
        epochs = 2 if quick else 3
        cfg = ComaConfig(epochs=epochs, batch_size=16, progress=False, tensorboard=False, log_every=0)
        t0 = time.perf_counter()
        model = Coma.train_model(store, np.arange(n), cfg, Path(tmp) / "run")
        total = time.perf_counter() - t0
        import csv

        with open(Path(tmp) / "run" / "log.csv", newline="") as fh:
            log = list(csv.DictReader(fh))
    return [{"mesh": "grid45", "V": len(verts), "levels": str(model.config["level_vertices"]),
             "latent": cfg.latent, "batch": cfg.batch_size, "samples": n, "epochs": epochs,
             "samples_per_s": float(log[-1]["time/samples_per_s"]),
             "epoch_s": float(log[-1]["time/epoch_s"]), "total_with_setup_s": total,
             "parameters": sum(p.numel() for p in model.parameters())}]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=None, help="torch intra-op threads")
    parser.add_argument("--quick", action="store_true", help="fewer meshes and repeats")
    parser.add_argument("--no-write", action="store_true", help="print only, do not write bench/results")
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    t0 = time.perf_counter()
    layer, have_pyg = layer_rows(args.quick)
    print(f"ChebConv K={K}, {C_IN}->{C_OUT} channels, batch {B}, float32, {torch.get_num_threads()} threads")
    print(format_table(layer))
    sys.stdout.flush()
    coma = coma_rows(args.quick)
    print("\nCoMA training (shared Trainer, data from a store)")
    print(format_table(coma))
    if not args.no_write:
        pyg_version = None
        if have_pyg:
            import torch_geometric

            pyg_version = torch_geometric.__version__
        notes = ("facefactor vs PyTorch Geometric " + pyg_version if pyg_version else
                 "PyTorch Geometric not importable: facefactor vs the dense reference only")
        write_result("chebconv", layer + [{"mesh": r["mesh"], "V": r["V"], "impl": "coma-train",
                                           "samples_per_s": r["samples_per_s"]} for r in coma],
                     params={"B": B, "C_in": C_IN, "C_out": C_OUT, "K": K, "threads": torch.get_num_threads(),
                             "torch_geometric": pyg_version, "quick": args.quick, "coma": coma},
                     wall_time_s=time.perf_counter() - t0, notes=notes,
                     columns=["mesh", "V", "impl", "forward_ms", "fwd_bwd_ms", "max_abs_diff",
                              "fwd_bwd_vs_facefactor", "samples_per_s"], out_dir=RESULTS)


if __name__ == "__main__":
    main()
