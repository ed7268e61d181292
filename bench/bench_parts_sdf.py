"""The parts-based implicit face model (Gu 2024, ch. 4) on the ``scape`` preset: Tables 4.1-4.2
(SCD and F-score, full face and per part, on held-out faces), the ablations (Table 4.5 per-part vs
global landmarks, Table 4.7 Laplacian vs affine-only swapping) and the disentanglement measure of
Fig. 4.18, against the ImFace-like and DeepSDF-like variants and the linear identity+expression
model.

Pipeline (cached under ``--work``):

1. a synthetic FaceScape-like store (``facefactor data synth scape``, ``--ids`` identities, the
   ICT face decimated to ``--decimate`` vertices); its test split holds out whole identities;
2. part-swap stores of training identities only (``write_swap_store``, sequential targets,
   Laplacian and affine-only blending), ``--pairs`` random (a, b) pairs of training neutrals;
3. SDF samples of all of them in one shared ball (``write_sdf_store``);
4. training (``train_run``: the CLI's path) of each variant with ``configs/parts-sdf-<profile>.yaml``;
5. for every held-out face (``--test-faces`` of them): codes fitted to its SDF samples with the
   network frozen (eq. 4.12), marching cubes at ``--resolution``, SCD / F-score against the
   registered face (``n`` samples each). Parts: a predicted point takes the part of its nearest
   point on the closed ground truth (points nearest to the lids that close the face are left out
   of every score); the ground-truth points are the face's own, by their triangle's part.
   The linear model reconstructs the registered test faces (a projection onto its bases), then
   the same scores;
6. disentanglement (parts model, Fig. 4.18): a training face's code moved by +/-3 sigma along the
   first principal component of one part's training codes; the mean displacement (distance of
   the base mesh's points to the moved mesh) inside that part over the mean outside it.

Run: ``.venv/bin/python bench/bench_parts_sdf.py --profile cpu``
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

REPO = Path(__file__).resolve().parents[1]

from facefactor.bench_results import format_table, write_result  # noqa: E402

RESULTS = Path(__file__).resolve().parent / "results"  # where write_result puts this script's JSON

PARTS = ("nose", "eyes", "mouth", "rest")
#: The thesis's Table 4.1 (FaceScape, SCD in mm): ours vs ImFace.
THESIS_SCD = {"parts": {"full": 0.598, "nose": 0.558}, "imface": {"full": 0.567, "nose": 0.578}}


def _log(msg: str) -> None:
    print(f"[{time.strftime('%H:%M:%S')}] {msg}", flush=True)


# -- data -----------------------------------------------------------------------------------
def build_data(work: Path, ids: int, decimate: int, pairs: int, counts: dict[str, int], seed: int,
               expressions: int = 0) -> dict[str, Any]:
    """The store, its split ``parts`` (``expressions`` scans per identity, the neutral first; 0:
    all), the part-swap stores of distinct (a, b) pairs of training neutrals and every SDF
    sample store, cached under ``work``."""
    from facefactor.data import Store
    from facefactor.data.sdf_store import SDFConfig, write_sdf_store
    from facefactor.data.splits import explicit_split, save_split
    from facefactor.data.swap import write_swap_store
    from facefactor.data.synth import SynthConfig, synthesize

    work.mkdir(parents=True, exist_ok=True)
    store_path = work / "scape"
    if not (store_path / "meta.json").is_file():
        _log(f"synth scape: {ids} identities, ~{decimate} vertices")
        synthesize(SynthConfig(preset="scape", ids=ids, seed=seed, decimate=decimate), store_path, overwrite=True)
    store = Store.open(store_path)
    split = store.split("default")
    expr = np.asarray(store.samples.expression)
    neutral_mask = np.asarray(store.samples.is_neutral)
    names = sorted(set(expr[~neutral_mask].tolist()))
    keep_expr = set(names if expressions <= 0 else names[:max(0, expressions - 1)])
    keep = neutral_mask | np.isin(expr, sorted(keep_expr))
    train = np.asarray(split.train)[keep[np.asarray(split.train)]]
    test = np.asarray(split.test)[keep[np.asarray(split.test)]]
    save_split(store_path, explicit_split(len(store), train, test, name="parts"), overwrite=True)
    train_ids = sorted({str(store.samples.identity[i]) for i in train})
    neutral = {str(store.samples.identity[i]): int(i) for i in np.flatnonzero(neutral_mask)}
    rng = np.random.default_rng(seed)
    pool = [neutral[n] for n in train_ids if n in neutral]
    every = [(a, b) for a in pool for b in pool if a != b]
    chosen = [every[k] for k in rng.permutation(len(every))[:pairs]]  # distinct ordered pairs
    out: dict[str, Any] = {"store": store_path, "split": "parts", "train": train, "test": test}
    sdf_main = work / "scape.sdf"
    cfg = SDFConfig(surface=counts["surface"], near=counts["near"], uniform=counts["uniform"], seed=seed)
    used = np.sort(np.concatenate([train, test]))
    if not (sdf_main / "meta.json").is_file():
        _log(f"sdf samples of {len(used)} faces")
        write_sdf_store(store, sdf_main, cfg, indices=used, overwrite=True)
    out["sdf"] = sdf_main
    ball = json.loads((sdf_main / "meta.json").read_text())["ball"]
    for blend in ("laplacian", "affine"):
        sp = work / f"swap-{blend}"
        if not (sp / "meta.json").is_file():
            _log(f"swap store ({blend}): {len(chosen)} pairs, sequential targets")
            write_swap_store(store, sp, chosen, blend=blend, sequential=True, template_indices=train,
                             overwrite=True)
        sd = work / f"swap-{blend}.sdf"
        if not (sd / "meta.json").is_file():
            _log(f"sdf samples of the {blend} swap store")
            write_sdf_store(Store.open(sp), sd, SDFConfig(surface=counts["surface"], near=counts["near"],
                                                          uniform=counts["uniform"], seed=seed,
                                                          center=tuple(ball["center"]), radius=ball["radius"]),
                            overwrite=True)
        out[f"swap_{blend}"] = sd
    return out


# -- training -------------------------------------------------------------------------------
VARIANTS = {
    "parts": ["network.variant=parts"],
    "imface": ["network.variant=imface"],
    "deepsdf": ["network.variant=deepsdf"],
    "parts-global-landmarks": ["network.variant=parts", "network.landmarks=global"],
    "parts-affine-swaps": ["network.variant=parts"],
}


def train_variant(name: str, data: dict[str, Any], work: Path, profile: str, extra: list[str]) -> tuple[Path, float]:
    """Train (or reuse: same profile and overrides) one variant; returns its run and training seconds."""
    from facefactor.workflow import train_run

    swap = data["swap_affine"] if name == "parts-affine-swaps" else data["swap_laplacian"]
    overrides = VARIANTS[name] + [f"data.swap_sdf={swap}"] + extra
    run = work / f"run-{profile}-{name}"
    key_file = work / f"run-{profile}-{name}.key.json"  # beside the run: a run holds only what train writes
    key = {"profile": profile, "overrides": overrides, "train": [int(i) for i in data["train"]]}
    if (run / "model.json").is_file() and key_file.is_file():
        if json.loads(key_file.read_text()) == key:
            doc = json.loads((run / "train_summary.json").read_text())
            return run, float(doc["train_time_s"])
    _log(f"train {name}: {' '.join(overrides)}")
    t0 = time.perf_counter()
    train_run("parts-sdf", data["sdf"], run, config_yaml=REPO / "configs" / f"parts-sdf-{profile}.yaml",
              overrides=overrides, split=data["split"], overwrite=True)
    key_file.write_text(json.dumps(key) + "\n")
    return run, time.perf_counter() - t0


# -- evaluation -----------------------------------------------------------------------------
class FaceScorer:
    """SCD / F-score of a predicted mesh against a registered face, full and per part."""

    def __init__(self, store: Any, n: int, seed: int = 0):
        from facefactor.geometry.sdf import close_holes

        self.store = store
        self.faces = np.asarray(store.faces)
        self.n = n
        self.seed = seed
        regions = np.asarray(store.regions)
        names = list(store.region_names)
        # a triangle's part: the part most of its corners carry
        lab = regions[self.faces]
        tri = np.array([np.bincount(r, minlength=len(names)).argmax() for r in lab])
        self.tri_part = np.array([names[t] for t in tri])
        self.close = close_holes
        self.vertex_part = np.array([names[r] for r in regions])

    def score(self, pred_v: np.ndarray, pred_f: np.ndarray, gt_v: np.ndarray) -> dict[str, float]:
        from facefactor.geometry.sampling import closest_points_on_mesh, sample_points, sample_surface
        from facefactor.metrics.surface import point_set_metrics

        rng = np.random.default_rng(self.seed)
        fi, bary = sample_surface(gt_v, self.faces, self.n, seed=rng)
        gt_pts = np.einsum("pk,pkc->pc", bary, gt_v[self.faces[fi]])
        gt_part = self.tri_part[fi]
        pred_pts = sample_points(pred_v, pred_f, self.n, seed=rng)
        cv, cf = self.close(gt_v, self.faces)
        proj = closest_points_on_mesh(pred_pts, cv, cf)
        on_face = proj.face_index < len(self.faces)
        pred_part = np.where(on_face, self.tri_part[np.minimum(proj.face_index, len(self.faces) - 1)], "lid")
        out: dict[str, float] = {}
        for part in ("full",) + PARTS:
            pm = on_face if part == "full" else pred_part == part
            gm = np.ones(len(gt_pts), bool) if part == "full" else gt_part == part
            if pm.sum() < 10 or gm.sum() < 10:
                out[f"scd_{part}"] = float("nan")
                out[f"f1_{part}"] = float("nan")
                continue
            r = point_set_metrics(pred_pts[pm], gt_pts[gm], taus=(1.0, 5.0))
            out[f"scd_{part}"] = float(r.scd)
            out[f"f1_{part}"] = float(r.fscore[0])
            out[f"f5_{part}"] = float(r.fscore[1])
        out["lid_share"] = float(1 - on_face.mean())
        return out


def test_faces(store: Any, k: int, seed: int, split: str = "parts") -> np.ndarray:
    test = np.asarray(store.split(split).test)
    rng = np.random.default_rng(seed)
    return np.sort(rng.choice(test, size=min(k, len(test)), replace=False))


def eval_variant(run: Path, data: dict[str, Any], faces: np.ndarray, scorer: FaceScorer, resolution: int,
                 fit_steps: int | None) -> tuple[list[dict[str, float]], float]:
    from facefactor.config import config_from_dict
    from facefactor.data.sdf_store import SDFStore
    from facefactor.models import load_model
    from facefactor.models.parts_sdf import PartsSdfConfig
    from facefactor.models.parts_sdf_train import _flat, fit_codes

    model = load_model(run)
    cfg_doc = json.loads((run / "config.json").read_text())
    cfg = config_from_dict(PartsSdfConfig, cfg_doc["config"])
    fit, loss = cfg.fit, cfg.loss
    if fit_steps is not None:
        fit.steps = fit_steps
    sdf = SDFStore.open(data["sdf"])
    row = {int(i): r for r, i in enumerate(sdf.indices)}
    rows, t0 = [], time.perf_counter()
    for i in faces:
        r = row[int(i)]
        s = _flat(sdf.surface_points[r], sdf.surface_normals[r], sdf.near_points[r], sdf.near_sdf[r],
                  sdf.uniform_points[r], sdf.uniform_sdf[r])
        codes, _ = fit_codes(model, s["points"], s["sdf"], s["normals"], s["surface"], fit, loss=loss, seed=int(i))
        try:
            v, f = model.extract_mesh(codes, resolution=resolution)
        except ValueError:
            rows.append({"face": int(i), "scd_full": float("nan")})
            continue
        gt = np.asarray(scorer.store.vertices[i], dtype=np.float64)
        rows.append({"face": int(i), **scorer.score(v, f, gt)})
    return rows, time.perf_counter() - t0


def eval_linear(data: dict[str, Any], work: Path, faces: np.ndarray, scorer: FaceScorer) -> tuple[list[dict[str, float]], float]:
    from facefactor.models import load_model
    from facefactor.workflow import train_run

    run = work / "run-linear"
    if not (run / "model.json").is_file():
        store = scorer.store
        train = np.asarray(data["train"])
        n_ids = len(set(np.asarray(store.samples.identity)[train].tolist()))
        # latent sizes capped by what the few training identities / expressions allow
        n_exp = len(set(np.asarray(store.samples.expression)[train].tolist()))
        train_run("linear", data["store"], run, overwrite=True, split=data["split"],
                  overrides=[f"latent_id={max(1, min(50, n_ids - 1))}", f"latent_exp={max(1, min(25, n_exp - 1))}"])
    model = load_model(run)
    t0 = time.perf_counter()
    verts = torch.as_tensor(np.asarray(scorer.store.vertices[faces]), dtype=torch.float32)
    with torch.no_grad():
        rec = model.reconstruct(verts).double().numpy()
    rows = [{"face": int(i), **scorer.score(rec[k], scorer.faces, np.asarray(scorer.store.vertices[i], float))}
            for k, i in enumerate(faces)]
    return rows, time.perf_counter() - t0


def disentanglement(run: Path, scorer: FaceScorer, faces: int = 2, components: int = 3,
                    sigma: float = 3.0) -> list[dict[str, float]]:
    """Fig. 4.18: one part's code moved by +/- ``sigma`` standard deviations along each of the
    first ``components`` principal directions of that part's training codes, the other codes
    fixed, on the neutrals of the first ``faces`` training identities; the mean motion of the
    surface points of that part over that of the others (:func:`facefactor.apps.parts.disentanglement`:
    the registered vertices moved onto the model's surface, then onto the moved surface)."""
    from facefactor.apps.parts import disentanglement as measure
    from facefactor.models import load_model
    from facefactor.models.parts_sdf_train import load_codes

    model = load_model(run)
    codes, names = load_codes(run / "train_codes.safetensors")
    store = scorer.store
    bases, seen = [], set()
    for k, name in enumerate(names):
        ident, expr = name.split("/", 1)
        if "+" in ident or ident in seen:
            continue
        row = store.indices(identity=ident, expression=expr)
        if len(row) and bool(store.samples.is_neutral[int(row[0])]):
            seen.add(ident)
            bases.append((codes[k:k + 1], np.asarray(store.vertices[int(row[0])], dtype=np.float64)))
        if len(bases) == faces:
            break
    part = np.array([p if p in PARTS[:3] else "rest" for p in scorer.vertex_part])
    return measure(model, codes, bases, part, sigma=sigma, components=components)


def _mean(rows: list[dict[str, float]], key: str) -> float:
    vals = [r[key] for r in rows if key in r and np.isfinite(r[key])]
    return float(np.mean(vals)) if vals else float("nan")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--profile", default="cpu", choices=("tiny", "cpu", "paper"))
    ap.add_argument("--work", type=Path, default=REPO / "runs" / "bench-parts-sdf")
    ap.add_argument("--ids", type=int, default=6)
    ap.add_argument("--decimate", type=int, default=3000)
    ap.add_argument("--pairs", type=int, default=8, help="distinct (a, b) pairs of training neutrals swapped")
    ap.add_argument("--expressions", type=int, default=0,
                    help="scans per identity used (the neutral and the first K-1 expressions; 0: all)")
    ap.add_argument("--surface", type=int, default=20000)
    ap.add_argument("--near", type=int, default=5000)
    ap.add_argument("--uniform", type=int, default=3000)
    ap.add_argument("--variants", default="parts,imface,deepsdf,parts-global-landmarks,parts-affine-swaps")
    ap.add_argument("--test-faces", type=int, default=6)
    ap.add_argument("--resolution", type=int, default=96)
    ap.add_argument("--samples", type=int, default=20000, help="surface samples per mesh for SCD / F-score")
    ap.add_argument("--fit-steps", type=int, default=None)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--tag", default="", help="suffix of the results files")
    ap.add_argument("--data-only", action="store_true", help="build (cache) the stores and stop")
    ap.add_argument("overrides", nargs="*", help="config overrides for every variant")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    t_all = time.perf_counter()
    from facefactor.data import Store

    data = build_data(args.work, args.ids, args.decimate, args.pairs,
                      {"surface": args.surface, "near": args.near, "uniform": args.uniform}, args.seed,
                      expressions=args.expressions)
    if args.data_only:
        _log(f"data under {args.work}: {len(data['train'])} training scans, {len(data['test'])} test scans")
        return 0
    store = Store.open(data["store"])
    scorer = FaceScorer(store, args.samples, args.seed)
    faces = test_faces(store, args.test_faces, args.seed)
    table, per_face, train_s = [], {}, {}
    runs = {}
    for name in [v for v in args.variants.split(",") if v]:
        run, secs = train_variant(name, data, args.work, args.profile, list(args.overrides))
        runs[name] = run
        train_s[name] = secs
        _log(f"eval {name} on {len(faces)} held-out faces")
        rows, eval_s = eval_variant(run, data, faces, scorer, args.resolution, args.fit_steps)
        per_face[name] = rows
        table.append({"model": name, "train_s": round(secs, 1), "eval_s": round(eval_s, 1),
                      **{f"scd_{p}": round(_mean(rows, f"scd_{p}"), 3) for p in ("full",) + PARTS},
                      **{f"f1_{p}": round(_mean(rows, f"f1_{p}"), 3) for p in ("full",) + PARTS},
                      "f5_full": round(_mean(rows, "f5_full"), 3), "lid_share": round(_mean(rows, "lid_share"), 3)})
        print(format_table(table[-1:]), flush=True)
    rows, eval_s = eval_linear(data, args.work, faces, scorer)
    per_face["linear"] = rows
    table.append({"model": "linear (id+exp, registered input)", "train_s": None, "eval_s": round(eval_s, 1),
                  **{f"scd_{p}": round(_mean(rows, f"scd_{p}"), 3) for p in ("full",) + PARTS},
                  **{f"f1_{p}": round(_mean(rows, f"f1_{p}"), 3) for p in ("full",) + PARTS},
                  "f5_full": round(_mean(rows, "f5_full"), 3), "lid_share": round(_mean(rows, "lid_share"), 3)})
    # the sampling floor: the registered face against an independent sampling of itself
    rows = [{"face": int(i), **scorer.score(np.asarray(store.vertices[i], float), scorer.faces,
                                            np.asarray(store.vertices[i], float))} for i in faces]
    per_face["floor"] = rows
    table.append({"model": "floor (ground truth resampled)", "train_s": None, "eval_s": None,
                  **{f"scd_{p}": round(_mean(rows, f"scd_{p}"), 3) for p in ("full",) + PARTS},
                  **{f"f1_{p}": round(_mean(rows, f"f1_{p}"), 3) for p in ("full",) + PARTS},
                  "f5_full": round(_mean(rows, "f5_full"), 3), "lid_share": round(_mean(rows, "lid_share"), 3)})
    print(format_table(table), flush=True)
    tag = f"_{args.tag}" if args.tag else ""
    params = {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()}
    params["test_faces"] = faces.tolist()
    write_result(f"parts_sdf_tables_{args.profile}{tag}", table, params=params,
                 wall_time_s=time.perf_counter() - t_all,
                 notes="SCD (mm, sum of the two directed means) and F-score at 1 mm (f1) / 5 mm (f5) on "
                       "held-out faces; parts by nearest point on the closed ground truth", out_dir=RESULTS)
    if "parts" in per_face:
        dis = disentanglement(runs["parts"], scorer)
        print(format_table(dis), flush=True)
        write_result(f"parts_sdf_disentanglement_{args.profile}{tag}", dis, params=params,
                     notes="+/-3 sigma along each of the first 3 principal components of one part's training codes "
                           "(2 training neutrals): mean motion of that part's surface points (registered vertices "
                           "projected onto the model's surface, then onto the moved one) over the other parts'",
                     out_dir=RESULTS)
    with open(args.work / f"per_face_{args.profile}{tag}.json", "w") as fh:
        json.dump(per_face, fh, indent=1, default=float)
    _log(f"done in {time.perf_counter() - t_all:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
