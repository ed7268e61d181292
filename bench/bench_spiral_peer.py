"""facefactor's CoMA (``backbone=spiral`` and ``cheb``) beside SpiralNet++'s published autoencoder.

    python bench/bench_spiral_peer.py --profile cpu --peer PEER --shim SHIM   # ~50 min at load 4, 2 processes
    python bench/bench_spiral_peer.py --profile cpu                           # facefactor's side only
    python bench/bench_spiral_peer.py --profile quick --peer PEER --shim SHIM # 300 vertices, ~1 min

(``PEER``, an external checkout of SpiralNet++, and ``SHIM``, its ``torch_scatter`` stand-in:
how to make both is in docs/benchmarks.md, "CoMA with backbone=spiral beside SpiralNet++'s
published code".) At ``cpu`` the peer trains for 900 s beside facefactor's spiral row (26
epochs), then the cheb row runs; ``quick`` is a smoke check (three levels, widths 8-8-16).

The leaderboard's ``linear`` store of the profile (``bench/bench_leaderboard.py``, same cache: the
``fw`` preset decimated to 600 vertices, 140 training / 10 test identities at ``cpu``), and one
recipe for every row, SpiralNet++'s for CoMA data (Gong et al. 2019, their reconstruction code):
widths 32-32-32-64 (the decoder mirrors them), latent 75 (the leaderboard's), spirals of 9, no
dilation, four levels decimated by 4, Adam lr 1e-3 decayed by 0.99 per epoch, batch 32, no weight
decay, L1 loss of the coordinates normalised per vertex by the training mean and std.

- facefactor: ``coma`` with ``configs/coma.yaml`` and :data:`RECIPE` overrides, ``backbone=spiral``
  and ``backbone=cheb`` (ChebConv K = 6, the CoMA paper's layer), trained by facefactor's trainer for
  the profile's epochs (sized to the profile's budget) and evaluated by the protocol.
- the peer (``--peer PEER --shim SHIM``): SpiralNet++'s own ``reconstruction.AE`` and training step
  (``reconstruction.train_eval.train``), imported from an external checkout ``PEER`` (its
  ``conv/`` and ``reconstruction/``; nothing of it lives in this repository), with ``SHIM`` on the
  import path for what is not installable here (``torch_scatter.scatter_add`` as ``index_add_``).
  It gets facefactor's mesh hierarchy of the same training mean (``mesh_hierarchy``: the peer's
  QSlim down-sampling needs psbody-mesh) and facefactor's spiral sequences (``spiral_sequences``:
  the peer's need openmesh), with the peer's rule where a spiral runs out (the vertex's nearest
  neighbours instead), its normalisation (training mean, unbiased std) and seed (1). It trains
  until its summed epoch times reach the profile's budget, in a second process started beside
  facefactor's first row, so that both see the same machine load.

Both sides log after every epoch the E_avd (mm, ``facefactor.metrics.reconstruction
.per_vertex_error``) of every test face and of the leaderboard's sample of training faces (500 at
``cpu``). The table gives, at the budget (the last epoch whose summed training time, evaluations
excluded, is within it), the epochs, training seconds, held-out and training E_avd, and the whole
run's epochs and last held-out E_avd (facefactor's: the protocol's, ``facefactor.metrics.protocol``).
facefactor's rows train a few epochs past the budget, so that the peer runs beside them throughout.
``bench/results/spiral_peer_<profile>.json`` and ``..._curves.json`` (the per-epoch rows).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from common import CACHE, ROOT, add_common_flags, apply_threads, cached_run
from bench_leaderboard import PROFILES as LB, _curves, _error, _sample, _stat, _store

#: SpiralNet++'s reconstruction recipe on CoMA data, as facefactor overrides of configs/coma.yaml.
RECIPE = ["channels=[32,32,32,64]", "latent=75", "batch_size=32", "factors=[4,4,4,4]", "activation=elu",
          "optimizer.name=adam", "optimizer.lr=1e-3", "optimizer.weight_decay=0",
          "optimizer.schedule=exponential", "optimizer.gamma=0.99", "spiral_length=9", "spiral_dilation=1",
          "loss=l1", "val_fraction=0"]
METHODS = {"facefactor spiral": ["backbone=spiral"], "facefactor cheb": ["backbone=cheb"]}
PEER = "SpiralNet++ (peer)"
PROFILES: dict[str, dict[str, Any]] = {
    "quick": {"regime": "linear", "epochs": 2, "budget_s": 4.0, "channels": "[8,8,16]", "factors": "[4,4,4]"},
    # epochs: a little more than facefactor's rows train in budget_s on the project CPU machine
    # (shared), so that the peer, which stops at the budget, runs beside them for all of it
    "cpu": {"regime": "linear", "epochs": 26, "budget_s": 900.0},
}
COLUMNS = ["method", "epochs", "train_s", "E_avd", "E_avd_train", "epochs_run", "E_avd_end"]


def _recipe(prof: dict[str, Any]) -> list[str]:
    own = [k for k in ("channels", "factors") if k in prof]  # the quick profile's smaller hierarchy
    out = [o for o in RECIPE if o.split("=", 1)[0] not in own]
    return out + [f"{k}={prof[k]}" for k in own] + [f"epochs={prof['epochs']}"]


def _listed(prof: dict[str, Any], key: str) -> list[int]:
    text = prof.get(key) or next(o for o in RECIPE if o.startswith(f"{key}=")).split("=", 1)[1]
    return [int(c) for c in text.strip("[]").split(",")]


def _at_budget(curve: list[dict[str, Any]], budget: float) -> dict[str, Any]:
    """Epoch, summed training seconds, held-out and training E_avd of the last epoch whose summed
    training time is within ``budget`` (the first epoch if none is)."""
    spent, best = 0.0, None
    for row in curve:
        spent += float(row["time/epoch_s"])
        if spent > budget and best is not None:
            break
        best = {"epochs": int(row["epoch"]), "train_s": spent, "E_avd": float(row["eval/test_e_avd"]),
                "E_avd_train": float(row["eval/train_e_avd"])}
    return best or {}


def _hook(store: Any, test: np.ndarray, pick: np.ndarray) -> Any:
    """After every epoch: E_avd of every test face and of the training sample (the table's)."""
    from facefactor.train import epoch_evaluation

    return epoch_evaluation(lambda model: {"train_e_avd": _error(model, store, pick),
                                           "test_e_avd": _error(model, store, test)})


# -- the peer ------------------------------------------------------------------------------------
def _peer_key(peer: Path, store_path: Path, prof: dict[str, Any]) -> dict[str, Any]:
    digest = hashlib.sha256()
    for rel in ("conv/spiralconv.py", "reconstruction/network.py", "reconstruction/train_eval.py"):
        digest.update((peer / rel).read_bytes())
    return {"peer_sha256": digest.hexdigest(), "store": str(store_path.resolve()), "budget_s": prof["budget_s"],
            "channels": _listed(prof, "channels"), "factors": _listed(prof, "factors"), "latent": 75, "max_epochs": 300,
            "evaluation": "every test face and the training sample, per epoch"}


def _peer_inputs(store: Any, train: np.ndarray, factors: list[int], spiral_length: int = 9):
    """Facefactor's hierarchy and spirals of the training mean, as the peer's AE takes them."""
    import torch
    from scipy.spatial import cKDTree

    from facefactor.geometry.decimation import mesh_hierarchy
    from facefactor.geometry.spirals import spiral_sequences
    from facefactor.models.coma_train import normalization_stats

    mean, _ = normalization_stats(store.vertices, train)
    hier = mesh_hierarchy(mean, np.array(store.faces, dtype=np.int64), factors)
    sizes = hier.num_vertices
    spirals, knn_rows = [], []
    for k in range(len(sizes) - 1):
        table = spiral_sequences(hier[k].faces, spiral_length, sizes[k], strict=False)
        short = np.flatnonzero((table < 0).any(axis=1))
        if short.size:  # the peer's rule for a spiral that runs out: the vertex's nearest neighbours
            _, nn = cKDTree(hier[k].verts).query(hier[k].verts[short], k=spiral_length)
            table[short] = nn
        spirals.append(torch.as_tensor(table, dtype=torch.int64))
        knn_rows.append(int(short.size))

    def sparse(m: Any) -> Any:
        coo = m.tocoo()
        idx = torch.as_tensor(np.vstack([coo.row, coo.col]), dtype=torch.int64)
        return torch.sparse_coo_tensor(idx, torch.as_tensor(coo.data, dtype=torch.float32), coo.shape).coalesce()

    return spirals, [sparse(m) for m in hier.down_matrices], [sparse(m) for m in hier.up_matrices], sizes, knn_rows


def _peer_run(peer: Path, shim: Path, store_path: Path, prof: dict[str, Any], out: Path,
              key: dict[str, Any], train_sample: int) -> dict[str, Any]:
    """Train SpiralNet++'s AE with its recipe for the profile's budget; the result document."""
    import torch
    from types import SimpleNamespace

    from facefactor.data import Store
    from facefactor.metrics.reconstruction import per_vertex_error

    sys.path[:0] = [str(shim), str(peer)]
    from reconstruction.network import AE  # noqa: E402 - the peer's, from PEER
    from reconstruction.train_eval import train as peer_train  # noqa: E402

    store = Store.open(store_path)
    split = store.split("default")
    train = np.sort(np.asarray(split.train))
    spirals, downs, ups, sizes, knn_rows = _peer_inputs(store, train, _listed(prof, "factors"))
    x = torch.as_tensor(np.asarray(store.vertices[train], dtype=np.float32))
    mean, std = x.mean(0), x.std(0)  # the peer's MeshData: torch's (unbiased) std, no floor
    torch.manual_seed(1)  # the peer's default --seed
    model = AE(3, _listed(prof, "channels"), 75, spirals, downs, ups)
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-3, weight_decay=0)
    scheduler = torch.optim.lr_scheduler.StepLR(optimizer, 1, gamma=0.99)
    data = torch.utils.data.DataLoader(torch.utils.data.TensorDataset((x - mean) / std), batch_size=32,
                                       shuffle=True)

    class Loader:  # the peer's loop reads batch.x
        def __iter__(self):
            return (SimpleNamespace(x=b[0]) for b in data)

        def __len__(self):
            return len(data)

    def error(pick: np.ndarray) -> float:
        model.eval()
        errs = []
        with torch.no_grad():
            for s in range(0, len(pick), 64):
                gt = np.asarray(store.vertices[pick[s:s + 64]], dtype=np.float32)
                pred = model((torch.as_tensor(gt) - mean) / std) * std + mean
                errs.append(per_vertex_error(pred.double().numpy(), gt.astype(np.float64)).mean(axis=1))
        return float(np.concatenate(errs).mean())

    test, pick = np.sort(np.asarray(split.test)), _sample(store, "train", train_sample, seed=0)
    curve, spent, t_all = [], 0.0, time.perf_counter()
    for epoch in range(1, 301):
        t0 = time.perf_counter()
        loss = peer_train(model, optimizer, Loader(), "cpu")
        seconds = time.perf_counter() - t0
        scheduler.step()
        spent += seconds
        curve.append({"epoch": epoch, "train/loss": loss, "time/epoch_s": seconds,
                      "eval/train_e_avd": error(pick), "eval/test_e_avd": error(test)})
        print(f"[{time.strftime('%H:%M:%S')}] peer epoch {epoch}: loss {loss:.4f} {seconds:.0f} s  "
              f"E_avd train {curve[-1]['eval/train_e_avd']:.3f} test {curve[-1]['eval/test_e_avd']:.3f}", flush=True)
        if spent + spent / epoch > prof["budget_s"]:  # the next epoch would overrun the budget
            break
    doc = {"epochs": len(curve), "train_s": spent, "wall_s": time.perf_counter() - t_all,
           "E_avd": curve[-1]["eval/test_e_avd"], "E_avd_train": curve[-1]["eval/train_e_avd"],
           "params": int(sum(p.numel() for p in model.parameters())), "level_vertices": [int(s) for s in sizes],
           "spiral_rows_knn": knn_rows, "curve": curve, "key": key}
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_suffix(".tmp")
    tmp.write_text(json.dumps(doc, indent=1) + "\n")
    tmp.replace(out)
    return doc


# -- the table -----------------------------------------------------------------------------------
def main() -> None:
    from facefactor.bench_results import format_table, write_result
    from facefactor.data import Store
    from facefactor.metrics.protocol import evaluate
    from facefactor.models import load_model

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_common_flags(ap, sorted(PROFILES), experiments=("table",))
    ap.add_argument("--peer", type=Path, default=None,
                    help="an external checkout of SpiralNet++ (github.com/sw-gong/spiralnet_plus): runs the peer")
    ap.add_argument("--shim", type=Path, default=None, help="directory with the torch_scatter stand-in (docs)")
    ap.add_argument("--sides", default="facefactor,peer", help="comma-separated subset of facefactor,peer")
    ap.add_argument("--methods", default=",".join(METHODS), help=f"facefactor rows, subset of {','.join(METHODS)}")
    ap.add_argument("--set", dest="extra", action="append", default=[], metavar="KEY=VALUE",
                    help="one more override of facefactor's rows (repeatable; e.g. deterministic=false); "
                         "use its own --runs directory and --tag")
    ap.add_argument("--tag", default="", help="suffix of the results' names (spiral_peer_<profile>_<tag>.json)")
    args = ap.parse_args()
    t0 = time.perf_counter()
    apply_threads(args.threads)
    prof = PROFILES[args.profile]
    runs = args.runs or CACHE / f"spiral-peer-{args.profile}"
    store_path = _store(prof["regime"], args.profile, args.workers)
    sides = {s.strip() for s in args.sides.split(",") if s.strip()}
    want_peer = "peer" in sides and args.peer is not None
    if "peer" in sides and args.peer is not None and args.shim is None:
        raise SystemExit("bench_spiral_peer: --peer needs --shim (the torch_scatter stand-in, see the docs)")
    peer_out, peer_proc, peer_doc = runs / "peer" / "result.json", None, None
    if want_peer:
        key = _peer_key(args.peer, store_path, prof)
        cached = json.loads(peer_out.read_text()) if peer_out.is_file() and not args.retrain else None
        if cached is not None and cached.get("key") == key:
            peer_doc = cached
        elif sides == {"peer"}:  # the second process (or a peer-only run)
            _peer_run(args.peer, args.shim, store_path, prof, peer_out, key, LB[args.profile]["train_sample"])
            return
        else:  # beside facefactor's first row, so both see the same load
            peer_out.parent.mkdir(parents=True, exist_ok=True)
            cmd = [sys.executable, str(Path(__file__).resolve()), "--profile", args.profile, "--sides", "peer",
                   "--peer", str(args.peer), "--shim", str(args.shim), "--threads", str(args.threads),
                   "--runs", str(runs)] + (["--retrain"] if args.retrain else [])
            peer_proc = subprocess.Popen(cmd, stdout=(runs / "peer" / "log.txt").open("w"), stderr=subprocess.STDOUT)
            print(f"[{time.strftime('%H:%M:%S')}] peer started (pid {peer_proc.pid}, log {runs / 'peer' / 'log.txt'})",
                  flush=True)
    store = Store.open(store_path)
    pick = _sample(store, "train", LB[args.profile]["train_sample"], seed=0)
    test = np.sort(np.asarray(store.split("default").test))
    rows, curves = [], []
    if "facefactor" in sides:
        for method in [m.strip() for m in args.methods.split(",") if m.strip()]:
            if method not in METHODS:
                raise SystemExit(f"--methods: unknown {method!r}; expected a subset of {','.join(METHODS)}")
            run = runs / method.split()[-1]
            with _hook(store, test, pick):
                cached_run("coma", store_path, run, config_yaml=ROOT / "configs" / "coma.yaml",
                           overrides=_recipe(prof) + METHODS[method] + args.extra, retrain=args.retrain,
                           log=lambda m: print(m, flush=True))
            model = load_model(run)
            doc = evaluate(model, store, generation=False)
            curve = [c for c in _curves(run) if "eval/test_e_avd" in c]
            label = " ".join([method] + args.extra)
            rows.append({"method": label, **_at_budget(curve, prof["budget_s"]), "epochs_run": len(curve),
                         "E_avd_end": _stat(doc["reconstruction"], "e_avd"),
                         "params": int(sum(p.numel() for p in model.parameters()))})
            curves += [{"method": label, **{k: c[k] for k in ("epoch", "time/epoch_s", "eval/train_e_avd",
                                                                "eval/test_e_avd")}} for c in curve]
            print(f"[{time.strftime('%H:%M:%S')}] {method}: {rows[-1]}", flush=True)
    if peer_proc is not None:
        if peer_proc.wait() != 0:
            raise SystemExit(f"bench_spiral_peer: the peer's process failed (see {runs / 'peer' / 'log.txt'})")
        peer_doc = json.loads(peer_out.read_text())
    if peer_doc is not None:
        rows.insert(0, {"method": PEER, **_at_budget(peer_doc["curve"], prof["budget_s"]),
                        "epochs_run": peer_doc["epochs"], "E_avd_end": peer_doc["E_avd"], "params": peer_doc["params"]})
        curves = [{"method": PEER, **{k: c[k] for k in ("epoch", "time/epoch_s", "eval/train_e_avd",
                                                        "eval/test_e_avd")}} for c in peer_doc["curve"]] + curves
    print(format_table(rows, COLUMNS + ["params"]))
    params = {"profile": args.profile, **prof, "recipe": _recipe(prof) + args.extra, "store": str(store_path),
              "threads": args.threads, "peer": str(args.peer) if args.peer else None,
              "peer_spiral_rows_knn": peer_doc.get("spiral_rows_knn") if peer_doc else None}
    notes = ("at the budget (the last epoch whose summed training time, evaluations excluded, is within budget_s): "
             "epochs, train_s, E_avd (mm, every test face of the default split, per_vertex_error) and E_avd_train "
             "(the leaderboard's sample of training faces); epochs_run / E_avd_end: the whole run (facefactor: "
             "the protocol's E_avd of its last model)")
    name = f"spiral_peer_{args.profile}" + (f"_{args.tag}" if args.tag else "")
    write_result(name, rows, params=params, wall_time_s=time.perf_counter() - t0,
                 columns=COLUMNS + ["params"], notes=notes, out_dir=ROOT / "bench" / "results")
    write_result(f"{name}_curves", curves, params=params, wall_time_s=time.perf_counter() - t0,
                 notes="per epoch: E_avd (mm) of every test face and of the leaderboard's sample of training faces",
                 out_dir=ROOT / "bench" / "results")


if __name__ == "__main__":
    main()
