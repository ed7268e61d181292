"""DR-VAE (Jiang et al. 2019) experiments 1-4 of issue 7 on synthetic ICT data, per profile.

Experiments (``--experiments 1,2,3,4``; each writes ``bench/results/dr_vae_<name>_<profile>.json``):

1. ``table1``: Table 1 on the ``fw`` preset: bilinear, linear (FLAME-style), CoMA AE (latent 75)
   and the four DR-VAE variants (full, w/o DR, w/o fusion, w/o both); E_avd, E_sed, E_id, E_exp
   mean and median (mm) on the test identities, and each mean's ratio to the bilinear model's
   of the same run (the paper's on FaceWarehouse: E_avd 0.475, E_sed 0.137, E_id 0.254,
   E_exp 0.074); whether DR beats Euclidean and fusion beats additive composition here.
2. ``table3``: Table 3, the full model trained without and with DR augmentation.
3. ``coma_extrapolation``: Table 2 / supplement Table 5 on the ``coma`` preset: leave-one-
   expression-out (the store's ``extrapolation-<expression>`` splits), DR-VAE with latents 4 + 4
   against the linear model with 8 + 8; E_avd mean and median per held-out expression.
4. ``latent_sizes``: supplement Table 4, DR-VAE with (identity/expression) latents 25/10, 50/25, 75/50.
5. ``composition_floor`` (a diagnostic, not in the paper; no training): the fw test faces rebuilt
   from their true identity and expression parts by additive composition in DR and in coordinates,
   i.e. what the ``w/o fusion`` variants would reach with perfect branches.

Profiles (``--profile``): ``quick`` (decimated topology, tiny widths, few epochs: a check that
everything runs, experiment 1 within ~20 min on 2 free cores), ``cpu`` (the numbers held against
the issue's targets; about 1,000 vertices, halved widths: size it with ``--estimate`` first) and
``paper`` (the paper's sizes and schedule at the ICT resolution, for a GPU). Latent sizes of the
linear baselines are capped at (training identities - 1), which the quick store needs.

Other modes:

- ``--estimate``: build the profile's stores, measure the forward + backward time per sample of
  every DR-VAE training phase at the profile's topology and widths, and print the predicted
  training time of each DR-VAE run (no training); writes ``dr_vae_estimate_<profile>.json``.
- ``--timing``: forward + backward time per sample of one branch of the paper's network (and of
  the fusion network) at 2,025 vertices (a 45 x 45 grid), 1 and 2 threads; ``dr_vae_timing.json``.

Stores and runs are cached under ``--work`` (default ``runs/bench-dr-vae``, git-ignored): a run is reused when
its method, config file and overrides are unchanged. Needs the ICT face (``$FACEFACTOR_ICT`` or
``<repo>/../shared/data/ict-face/ict_face.npz``).

Run: ``.venv/bin/python bench/bench_dr_vae.py --profile quick --experiments 1``
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

REPO = Path(__file__).resolve().parents[1]
RETRAIN = False  # --retrain

import facefactor.models.coma  # noqa: F401  (registers the models if the package does not yet)
import facefactor.models.dr_vae  # noqa: F401
from facefactor.bench_results import format_table, write_result

RESULTS = Path(__file__).resolve().parent / "results"  # where write_result puts this script's JSON

#: The paper's ratios to the bilinear model on FaceWarehouse (Table 1: Ours / Bilinear).
PAPER_RATIOS = {"e_avd": 0.472 / 0.993, "e_sed": 0.00333 / 0.0243, "e_id": 0.121 / 0.477, "e_exp": 0.0388 / 0.527}
ISSUE_TARGETS = {"e_avd": 0.475, "e_id": 0.254, "e_exp": 0.074}

PROFILES: dict[str, dict[str, Any]] = {
    "quick": {
        "fw": {"ids": 24, "decimate": 400},
        "coma": {"frames": 10, "decimate": 400},
        "dr_vae": "configs/dr-vae-quick.yaml",
        "coma_dr_vae": [],
        "coma_model": ["epochs=8", "channels=[16, 16, 32]", "factors=[4, 4, 4]", "optimizer.name=adam",
                       "optimizer.lr=1e-3", "optimizer.momentum=0.9", "optimizer.weight_decay=0.0",
                       "optimizer.schedule=constant", "progress=false", "log_every=0"],
        "folds": 2,
    },
    "cpu": {
        "fw": {"ids": 150, "decimate": 600},
        "coma": {"frames": 20, "decimate": 600},
        "dr_vae": "configs/dr-vae-cpu.yaml",
        "coma_dr_vae": ["augment=500", "epochs=6"],
        "coma_model": ["epochs=60", "channels=[16, 16, 16, 32]", "factors=[4, 4, 4, 2]", "progress=false",
                       "log_every=50"],
        "folds": 12,
    },
    "paper": {
        "fw": {"ids": 150, "decimate": None},
        "coma": {"frames": None, "decimate": None},
        "dr_vae": "configs/dr-vae.yaml",
        "coma_dr_vae": [],
        "coma_model": ["progress=false"],
        "folds": 12,
    },
}
DR_VARIANTS = {  # name -> overrides (Table 1's ablations)
    "dr-vae": [],
    "dr-vae w/o DR": ["representation=euclidean"],
    "dr-vae w/o fusion": ["fusion=additive"],
    "dr-vae w/o DR & fusion": ["representation=euclidean", "fusion=additive"],
}


# -- stores and runs ---------------------------------------------------------------------------
def ensure_store(work: Path, preset: str, spec: dict[str, Any]) -> Any:
    """The synthetic store of ``preset`` with the profile's sizes (made once, then reused)."""
    from facefactor.data import Store
    from facefactor.data.synth import SynthConfig, synthesize

    kw = {k: v for k, v in spec.items() if v is not None}
    name = preset + "".join(f"-{k}{v}" for k, v in sorted(kw.items()))
    path = work / "stores" / name
    if not (path / "meta.json").is_file():
        print(f"synthesising {name} ...", flush=True)
        synthesize(SynthConfig(preset=preset, source="ict", **kw), path, overwrite=True,
                   progress=lambda msg: print("  " + msg, flush=True))
    return Store.open(path)


def run_dir(work: Path, store: Any, method: str, config_yaml: str | None, overrides: list[str],
            split: str | None = None) -> Path:
    """Where the run of ``method`` with this config file, overrides and split lives (or will)."""
    yaml_text = (REPO / config_yaml).read_text() if config_yaml else ""
    key = hashlib.sha1(json.dumps([method, yaml_text, overrides, split]).encode()).hexdigest()[:10]
    return work / "runs" / Path(store.path).name / f"{method}-{key}"


def cached_run(work: Path, store: Any, method: str, config_yaml: str | None, overrides: list[str],
               split: str | None = None) -> Path | None:
    """The finished run of these settings, or None when it was not trained."""
    run = run_dir(work, store, method, config_yaml, overrides, split)
    return run if (run / "train_summary.json").is_file() else None


def ensure_run(work: Path, store: Any, method: str, config_yaml: str | None, overrides: list[str],
               split: str | None = None) -> tuple[Any, dict[str, Any]]:
    """Train ``method`` (or reuse an identical earlier run); returns (model, train summary)."""
    from common import cached_run

    from facefactor.models import load_model

    run, _ = cached_run(method, store.path, run_dir(work, store, method, config_yaml, overrides, split),
                        config_yaml=str(REPO / config_yaml) if config_yaml else None, overrides=overrides,
                        split=split, retrain=RETRAIN)
    summary = run / "train_summary.json"
    return load_model(run), json.loads(summary.read_text())


def metrics_row(name: str, doc: dict[str, Any], summary: dict[str, Any]) -> dict[str, Any]:
    rec, dec = doc["reconstruction"], doc.get("decomposition", {})

    def get(section: dict[str, Any], key: str, stat: str) -> float | None:
        return None if key not in section else float(section[key][stat])

    return {"model": name,
            "e_avd_mean": get(rec, "e_avd", "mean"), "e_avd_median": get(rec, "e_avd", "median"),
            "e_sed_mean": get(rec, "e_sed", "mean"), "e_sed_median": get(rec, "e_sed", "median"),
            "e_id_mean": get(dec, "e_id", "mean"), "e_id_median": get(dec, "e_id", "median"),
            "e_exp_mean": get(dec, "e_exp", "mean"), "e_exp_median": get(dec, "e_exp", "median"),
            "train_s": float(summary.get("train_time_s", float("nan")))}


def evaluate_run(model: Any, store: Any, split: str = "default") -> dict[str, Any]:
    from facefactor.metrics.protocol import evaluate

    return evaluate(model, store, split=split, generation=False)


def latent_caps(store: Any) -> tuple[int, int]:
    n_train_ids = len(np.unique(store.samples.identity[store.split("default").train]))
    return min(50, n_train_ids - 1), min(25, len(store.expressions()) - 1)


def add_ratios(rows: list[dict[str, Any]], base: dict[str, Any]) -> None:
    for row in rows:
        for key in ("e_avd", "e_sed", "e_id", "e_exp"):
            a, b = row.get(f"{key}_mean"), base.get(f"{key}_mean")
            row[f"{key}_ratio"] = None if a is None or not b else a / b


# -- experiments -------------------------------------------------------------------------------
def experiment_table1(prof: dict[str, Any], work: Path, variants: list[str] | None = None,
                      extra: list[str] | None = None,
                      skip_coma: bool = False) -> tuple[list[dict[str, Any]], str, dict[str, Any]]:
    store = ensure_store(work, "fw", prof["fw"])
    li, le = latent_caps(store)
    rows = []
    baselines = [("bilinear", "bilinear", None, [f"latent_id={li}", f"latent_exp={le}"]),
                 ("linear", "linear", None, [f"latent_id={li}", f"latent_exp={le}"])]
    if not skip_coma:
        baselines.append(("CoMA AE (75)", "coma", "configs/coma.yaml", ["latent=75", *prof["coma_model"]]))
    for name, method, yaml_path, overrides in baselines:
        model, summary = ensure_run(work, store, method, yaml_path, overrides)
        rows.append(metrics_row(name, evaluate_run(model, store), summary))
    n_base = len(rows)
    for name in variants or list(DR_VARIANTS):
        model, summary = ensure_run(work, store, "dr-vae", prof["dr_vae"],
                                    [f"latent_id={li}", f"latent_exp={le}", *DR_VARIANTS[name], *(extra or [])])
        rows.append(metrics_row(name, evaluate_run(model, store), summary))
    add_ratios(rows, rows[0])
    by = {r["model"]: r for r in rows}

    def beats(a: str, b: str, key: str = "e_avd_mean") -> bool | None:
        if a not in by or b not in by:
            return None  # that variant was not run
        return by[a][key] < by[b][key]

    def both(x: bool | None, y: bool | None) -> bool | None:
        return None if x is None and y is None else bool((x is None or x) and (y is None or y))

    full = by.get("dr-vae")
    checks = {
        "dr_beats_euclidean_e_avd": both(beats("dr-vae", "dr-vae w/o DR"),
                                         beats("dr-vae w/o fusion", "dr-vae w/o DR & fusion")),
        "fusion_beats_additive_e_avd": both(beats("dr-vae", "dr-vae w/o fusion"),
                                            beats("dr-vae w/o DR", "dr-vae w/o DR & fusion")),
        "fusion_beats_additive_e_exp": beats("dr-vae", "dr-vae w/o fusion", "e_exp_mean"),
        "paper_ratios_reached": None if full is None else {
            k: (full[f"{k}_ratio"] is not None and full[f"{k}_ratio"] <= v) for k, v in ISSUE_TARGETS.items()},
        "best_e_avd_ratio": min((r["e_avd_ratio"] for r in rows[n_base:]), default=None),
        "variants_run": variants or list(DR_VARIANTS),
        "extra_overrides": extra or [],
    }
    notes = (f"fw preset store {Path(store.path).name}, {len(store.split('default').train)} train / "
             f"{len(store.split('default').test)} test samples, latents {li}/{le}. Ratios are to the bilinear "
             f"model of this run; the paper's (FaceWarehouse): " +
             ", ".join(f"{k} {v:.3f}" for k, v in PAPER_RATIOS.items()) + f". Checks: {json.dumps(checks)}")
    return rows, notes, {"store": str(store.path), "latent_id": li, "latent_exp": le, "checks": checks}


def experiment_table3(prof: dict[str, Any], work: Path, extra: list[str] | None = None,
                      augments: list[int] | None = None) -> tuple[list[dict[str, Any]], str, dict[str, Any]]:
    """Table 3: the full model without and with DR augmentation (``augments``: the numbers of
    augmented identities, default 0 and the profile config's; more sizes make a curve)."""
    from facefactor.config import resolve_config
    from facefactor.models.dr_vae import DRVAEConfig

    store = ensure_store(work, "fw", prof["fw"])
    li, le = latent_caps(store)
    default = resolve_config(DRVAEConfig, REPO / prof["dr_vae"], []).augment
    rows = []
    for n_aug in augments or [0, default]:
        name = "original" if n_aug == 0 else f"DR-augmented ({n_aug})"
        overrides = [] if n_aug == default else [f"augment={n_aug}"]  # the default's run is table 1's
        model, summary = ensure_run(work, store, "dr-vae", prof["dr_vae"],
                                    [f"latent_id={li}", f"latent_exp={le}", *overrides, *(extra or [])])
        rows.append({"augment": n_aug, **metrics_row(name, evaluate_run(model, store), summary)})
    return (rows, f"full DR-VAE on {Path(store.path).name}, latents {li}/{le}; extra overrides {extra or []}",
            {"store": str(store.path), "extra_overrides": extra or []})


def experiment_coma(prof: dict[str, Any], work: Path, folds: int,
                    extra: list[str] | None = None) -> tuple[list[dict[str, Any]], str, dict[str, Any]]:
    store = ensure_store(work, "coma", prof["coma"])
    splits = [s for s in store.splits if s.startswith("extrapolation-")][:folds]
    rows = []
    for split in splits:
        row: dict[str, Any] = {"expression": split.split("-", 1)[1]}
        for name, method, yaml_path, overrides in (
                ("dr_vae", "dr-vae", prof["dr_vae"], ["latent_id=4", "latent_exp=4", *prof["coma_dr_vae"], *(extra or [])]),
                ("linear", "linear", None, ["latent_id=8", "latent_exp=8"])):
            model, _ = ensure_run(work, store, method, yaml_path, overrides, split=split)
            rec = evaluate_run(model, store, split)["reconstruction"]["e_avd"]
            row[f"{name}_mean"], row[f"{name}_median"] = float(rec["mean"]), float(rec["median"])
        rows.append(row)
    if rows:
        rows.append({"expression": "average", **{k: float(np.mean([r[k] for r in rows]))
                                                 for k in rows[0] if k != "expression"}})
    notes = (f"coma preset store {Path(store.path).name}; leave-one-expression-out over {len(splits)} of "
             f"{sum(s.startswith('extrapolation-') for s in store.splits)} expressions; E_avd in mm. "
             "DR-VAE expression targets: the sample's DR relative to its own neutral (§4.4). "
             f"DR-VAE overrides: {[*prof['coma_dr_vae'], *(extra or [])]}")
    return rows, notes, {"store": str(store.path), "folds": len(splits), "extra_overrides": extra or []}


def experiment_latents(prof: dict[str, Any], work: Path,
                       extra: list[str] | None = None) -> tuple[list[dict[str, Any]], str, dict[str, Any]]:
    store = ensure_store(work, "fw", prof["fw"])
    rows = []
    for li, le in ((25, 10), (50, 25), (75, 50)):
        model, summary = ensure_run(work, store, "dr-vae", prof["dr_vae"],
                                    [f"latent_id={li}", f"latent_exp={le}", *(extra or [])])
        rows.append(metrics_row(f"dr-vae ({li}/{le})", evaluate_run(model, store), summary))
    return (rows, f"full DR-VAE on {Path(store.path).name}; extra overrides {extra or []}",
            {"store": str(store.path), "extra_overrides": extra or []})


def fit_identity_codes(model: Any, neutrals: torch.Tensor, steps: int = 300, lr: float = 0.05) -> torch.Tensor:
    """z_id (B, L) minimising the L1 between the identity decoder's features and the neutrals'.

    Starts from the encoder's codes; Adam, the decoder's weights fixed. A probe of what the
    decoder can represent, apart from what the encoder infers.
    """
    from facefactor.models.dr_vae_losses import l1_loss

    with torch.no_grad():
        target = model.features(neutrals)
        z0 = model.id_branch.encode(target)[0]
    z = z0.clone().requires_grad_(True)
    opt = torch.optim.Adam([z], lr=lr)
    frozen = [p for p in model.id_branch.parameters() if p.requires_grad]
    for p in frozen:
        p.requires_grad_(False)
    for _ in range(steps):
        opt.zero_grad()
        loss = l1_loss(model.id_branch.decode(z), target)
        loss.backward()
        opt.step()
    for p in frozen:
        p.requires_grad_(True)
    return z.detach()


def experiment_floor(prof: dict[str, Any], work: Path,
                     extra: list[str] | None = None) -> tuple[list[dict[str, Any]], str, dict[str, Any]]:
    """What a perfect decomposition would reconstruct: the fw test faces from their true parts.

    The parts are the targets the branches learn: the subject's neutral (identity) and the mean over
    the training subjects of the face's expression (§4.1), composed additively (``w/o fusion``) in DR
    features (``DR(id) + DR(exp) - DR(mean)``, then the DR inverse at the face's true centroid) or in
    coordinates (``id + exp - mean``). The fusion network can only gain what additive composition
    loses here; the DR round trip of the faces themselves is the inverse's own floor.
    """
    from facefactor.config import resolve_config
    from facefactor.geometry.dr import IDENTITY_FEATURE, DRSolver
    from facefactor.metrics import per_vertex_error
    from facefactor.models.base import Codes
    from facefactor.models.dr_vae import DRVAEConfig

    store = ensure_store(work, "fw", prof["fw"])
    cfg = resolve_config(DRVAEConfig, REPO / prof["dr_vae"], [])
    split = store.split("default")
    samples = store.samples
    ident, expr = np.asarray(samples.identity), np.asarray(samples.expression).astype(str)
    neutral = np.asarray(samples.is_neutral, dtype=bool)
    train, test = np.sort(split.train), np.sort(split.test)
    verts = lambda rows: np.asarray(store.vertices[np.sort(rows)], dtype=np.float64)  # noqa: E731
    ref = verts(train[neutral[train]]).mean(axis=0)
    by_expression = store.group_means("expression", train)  # the mean training face of each expression
    exp_mean = dict(zip(by_expression.labels.astype(str), by_expression.means))
    test_neutrals = store.neutral_table(test).require("among the test faces")
    gt = verts(test)
    id_meshes = np.asarray(store.vertices[test_neutrals.row_neutral], dtype=np.float64)
    exp_meshes = np.stack([exp_mean[e] for e in expr[test]])
    solver = DRSolver(ref, store.faces, weights=cfg.dr_weights, inverse=cfg.dr_inverse,
                      gao_weight=cfg.dr_gao_weight)
    centroid = gt.mean(axis=1)
    t0 = time.perf_counter()
    f_gt, f_id, f_exp = (solver.features(v) for v in (gt, id_meshes, exp_meshes))
    candidates = {
        "DR round trip of the faces": solver.vertices(f_gt, centroid=centroid),
        "true parts, additive in DR (w/o fusion)": solver.vertices(f_id + f_exp - IDENTITY_FEATURE, centroid=centroid),
        "true parts, additive in coordinates (w/o DR & fusion)": id_meshes + exp_meshes - ref,
    }
    rows = []

    def add(name: str, pred: np.ndarray, target: np.ndarray = gt, **cols: Any) -> None:
        err = per_vertex_error(pred, target).mean(axis=1)
        rows.append({"reconstruction": name, **cols, "e_avd_mean": float(err.mean()),
                     "e_avd_median": float(np.median(err)), "e_avd_p95": float(np.percentile(err, 95))})

    for name, pred in candidates.items():
        add(name, pred, faces="test", part="face")
    # The trained variants of experiment 1 (cached runs only, same overrides), part by part: the
    # identity mesh against the subject's neutral, the expression mesh against the mean expression.
    li, le = latent_caps(store)
    seen_rows = train[::max(1, len(train) // len(test))]  # as many training faces as test faces
    seen_neutrals = store.neutral_table(train).require("among the training faces").of(ident[seen_rows])
    seen = (verts(seen_rows), np.asarray(store.vertices[seen_neutrals], dtype=np.float64),
            np.stack([exp_mean[e] for e in expr[seen_rows]]))
    for variant, overrides in DR_VARIANTS.items():
        run = cached_run(work, store, "dr-vae", prof["dr_vae"],
                         [f"latent_id={li}", f"latent_exp={le}", *overrides, *(extra or [])])
        if run is None:
            continue
        from facefactor.models import load_model

        model = load_model(run).eval()
        for faces_of, (v, vid, vexp) in (("test", (gt, id_meshes, exp_meshes)), ("train", seen)):
            with torch.no_grad():
                codes = model.encode(torch.as_tensor(v))
                add(variant, model.decode(codes).double().numpy(), v, faces=faces_of, part="face")
                add(variant, model.identity_mesh(codes).double().numpy(), vid, faces=faces_of,
                    part="identity mesh vs neutral")
                add(variant, model.expression_mesh(codes).double().numpy(), vexp, faces=faces_of,
                    part="expression mesh vs mean expression")
        # Can the identity decoder represent an unseen subject at all? Fit z_id to each test
        # neutral's features (decoder fixed), starting from the encoder's code.
        uniq = np.unique(ident[test], return_index=True)[1]
        z = fit_identity_codes(model, torch.as_tensor(id_meshes[uniq]))
        with torch.no_grad():
            fitted = model.identity_mesh(Codes(identity=z)).double().numpy()
        add(variant, fitted, id_meshes[uniq], faces="test neutrals",
            part="identity mesh, code fitted to the neutral (decoder only)")
    notes = (f"fw store {Path(store.path).name}: {len(test)} test faces of {len(test_neutrals.identities)} "
             "identities; expression "
             f"parts from {len(train)} training faces; DR inverse as configs ({cfg.dr_inverse}, gao weight "
             f"{cfg.dr_gao_weight}); trained variants with overrides {extra or []}; {time.perf_counter() - t0:.1f} s")
    return rows, notes, {"store": str(store.path), "extra_overrides": extra or []}


# -- timings -----------------------------------------------------------------------------------
def _grid(n: int) -> tuple[np.ndarray, np.ndarray]:
    u, v = np.meshgrid(np.linspace(-1, 1, n), np.linspace(-1, 1, n), indexing="ij")
    verts = np.stack([50 * u.ravel(), 60 * v.ravel(), 20 * np.exp(-(u.ravel() ** 2 + v.ravel() ** 2))], 1)
    faces = []
    for i in range(n - 1):
        for j in range(n - 1):
            a, b, c, d = i * n + j, i * n + j + 1, (i + 1) * n + j, (i + 1) * n + j + 1
            faces += [[a, c, b], [b, c, d]]
    return verts, np.asarray(faces, dtype=np.int64)


def _per_sample(fn: Any, batch: int, repeats: int) -> float:
    fn()  # warm-up
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best / batch


def phase_costs(model: Any, batch: int = 16, repeats: int = 2) -> dict[str, float]:
    """Seconds per sample of one forward + backward of each phase's loss (random features)."""
    from facefactor.models.dr_vae_losses import phase_loss

    g = torch.Generator().manual_seed(0)
    shape = (batch, model.num_vertices, model.channels_per_vertex)
    data = {k: torch.rand(shape, generator=g) * 1.8 - 0.9 for k in ("x", "id", "exp")}
    model.train()
    out = {}
    for phase in ("id", "exp", "fusion", "joint"):
        if phase == "fusion" and model.fusion_net is None:
            continue
        loss = phase_loss(phase)

        def step() -> None:
            model.zero_grad(set_to_none=True)
            loss(model, data, None)[0].backward()

        out[phase] = _per_sample(step, batch, repeats)
    return out


def timing(threads: list[int]) -> tuple[list[dict[str, Any]], str, dict[str, Any]]:
    from facefactor.geometry.laplacian import chebyshev_laplacian
    from facefactor.models.dr_vae import BranchVAE, FusionNet

    verts, faces = _grid(45)
    lap, _ = chebyshev_laplacian(faces, len(verts))
    rows = []
    for t in threads:
        torch.set_num_threads(t)
        for K in (3, 2):
            branch = BranchVAE(len(verts), 9, 50, lap, K=K, conv_out=3)
            fusion = FusionNet(len(verts), 9, lap, K=K)
            x = torch.randn(16, len(verts), 9)
            rows.append({"threads": t, "K": K, "vertices": len(verts),
                         "branch_ms": 1e3 * _per_sample(lambda: branch(x)[0].abs().mean().backward(), 16, 3),
                         "fusion_ms": 1e3 * _per_sample(lambda: fusion(x, x, x[0]).abs().mean().backward(), 16, 3)})
            print(rows[-1], flush=True)
    notes = ("forward + backward per sample (batch 16, best of 3) of one identity branch of the paper's network "
             "(ChebConv 9-128-64-64-64-3, FC 300, latent 50, FC 300 -> V x 9) and of the fusion network "
             "(18-256-128, 3 residual blocks, 64, 9) on a 45 x 45 grid mesh; a shared machine, so load inflates them")
    return rows, notes, {}


def estimate(prof: dict[str, Any], work: Path) -> tuple[list[dict[str, Any]], str, dict[str, Any]]:
    from facefactor.config import resolve_config
    from facefactor.models.dr_vae import DRVAE, DRVAEConfig

    rows = []
    for preset, folds in (("fw", 1), ("coma", prof["folds"])):
        store = ensure_store(work, preset, prof[preset])
        split = "default" if preset == "fw" else next(s for s in store.splits if s.startswith("extrapolation-"))
        n = len(store.split(split).train)
        mean = store.mean_face(store.split(split).train)
        for name, overrides in DR_VARIANTS.items():
            if preset == "coma" and name != "dr-vae":
                continue
            extra = prof["coma_dr_vae"] if preset == "coma" else []
            cfg = resolve_config(DRVAEConfig, REPO / prof["dr_vae"], [*overrides, *extra])
            model = DRVAE.build(mean, store.faces, cfg)
            costs = phase_costs(model)
            epochs = cfg.phase_epochs()
            sizes = {"id": n + cfg.augment, "exp": n, "fusion": n, "joint": n}
            total = sum(costs[p] * sizes[p] * epochs[p] for p in costs)
            rows.append({"store": Path(store.path).name, "variant": name, "vertices": store.num_vertices,
                         "train_samples": n, **{f"{p}_ms": 1e3 * c for p, c in costs.items()},
                         "run_estimate_min": total / 60, "runs": folds,
                         "total_estimate_min": total * folds / 60})
            print(rows[-1], flush=True)
    return rows, "predicted DR-VAE training time from measured per-sample phase costs (no data loading, no " \
                 "checkpoints); this machine's load at the time inflates them", {"config": prof["dr_vae"]}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--profile", choices=sorted(PROFILES), default="quick")
    parser.add_argument("--experiments", default="1,2,3,4",
                        help="comma-separated subset of 1,2,3,4 (5: the composition floor diagnostic)")
    parser.add_argument("--runs", "--work", dest="work", type=Path, default=REPO / "runs" / "bench-dr-vae",
                        help="stores and runs live here; a run is reused when its settings match")
    parser.add_argument("--retrain", action="store_true", help="train again even when a matching run exists")
    parser.add_argument("--folds", type=int, default=None, help="experiment 3: number of held-out expressions")
    parser.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's)")
    parser.add_argument("--estimate", action="store_true", help="predict training times only")
    parser.add_argument("--timing", action="store_true", help="time one branch at 2,025 vertices only")
    parser.add_argument("--no-save", action="store_true", help="do not write bench/results")
    parser.add_argument("--variants", default=None,
                        help="experiment 1: comma-separated DR-VAE variants (default all: " + ", ".join(DR_VARIANTS) + ")")
    parser.add_argument("--dr-overrides", nargs="*", default=[],
                        help="extra key=value for every DR-VAE run of every experiment (e.g. epochs=4)")
    parser.add_argument("--augment", default=None,
                        help="experiment 2: comma-separated numbers of augmented identities (default: 0 and the "
                             "config's)")
    parser.add_argument("--skip-coma", action="store_true", help="experiment 1: leave the CoMA AE row out")
    parser.add_argument("--tag", default=None, help="suffix of the result name (default: the profile)")
    args = parser.parse_args(argv)
    global RETRAIN
    RETRAIN = args.retrain
    if args.threads:
        torch.set_num_threads(args.threads)
    prof = PROFILES[args.profile]
    work = args.work
    jobs = []
    if args.timing:
        jobs.append(("dr_vae_timing", lambda: timing([1, 2])))
    elif args.estimate:
        jobs.append((f"dr_vae_estimate_{args.profile}", lambda: estimate(prof, work)))
    else:
        chosen = {int(x) for x in args.experiments.split(",") if x.strip()}
        unknown = chosen - {1, 2, 3, 4, 5}
        if unknown:
            parser.error(f"unknown experiments {sorted(unknown)}; expected 1, 2, 3, 4, 5")
        augments = None
        if args.augment:
            try:
                augments = [int(a) for a in args.augment.split(",") if a.strip()]
            except ValueError:
                augments = []
            if not augments or min(augments) < 0:
                parser.error(f"--augment: expected comma-separated counts >= 0, got {args.augment!r}")
        variants = None
        if args.variants:
            variants = [v.strip() for v in args.variants.split(",") if v.strip()]
            bad = [v for v in variants if v not in DR_VARIANTS]
            if bad:
                parser.error(f"unknown variants {bad}; expected some of {', '.join(DR_VARIANTS)}")
        table = {1: ("table1", lambda: experiment_table1(prof, work, variants, args.dr_overrides, args.skip_coma)),
                 2: ("table3", lambda: experiment_table3(prof, work, args.dr_overrides, augments)),
                 3: ("coma_extrapolation", lambda: experiment_coma(prof, work, args.folds or prof["folds"],
                                                                   args.dr_overrides)),
                 4: ("latent_sizes", lambda: experiment_latents(prof, work, args.dr_overrides)),
                 5: ("composition_floor", lambda: experiment_floor(prof, work, args.dr_overrides))}
        jobs += [(f"dr_vae_{table[k][0]}_{args.tag or args.profile}", table[k][1]) for k in sorted(chosen)]
    for name, fn in jobs:
        t0 = time.perf_counter()
        rows, notes, params = fn()
        wall = time.perf_counter() - t0
        print(f"\n## {name} ({wall:.0f} s)\n\n{format_table(rows)}\n\n{notes}\n", flush=True)
        if not args.no_save:
            write_result(name, rows, params={"profile": args.profile, **params}, wall_time_s=wall, notes=notes,
                         command=" ".join([".venv/bin/python", "bench/bench_dr_vae.py", *sys.argv[1:]]), out_dir=RESULTS)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
