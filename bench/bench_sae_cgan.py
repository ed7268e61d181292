"""The SAE + conditional GAN of Taherkhani et al. 2023 (3DFaceCAM, shape part; issue 9): experiments 1-4.

    .venv/bin/python bench/bench_sae_cgan.py --profile quick            # <= 20 min, 1 thread
    .venv/bin/python bench/bench_sae_cgan.py --profile cpu              # the numbers (about 75 min, 1 thread)
    .venv/bin/python bench/bench_sae_cgan.py --profile paper --threads 0   # the paper's sizes, for a GPU

Experiments (every model trained by ``facefactor.workflow.train_run``):

1. Table 1 on the ``scape`` preset: DIV, DIV-ID, DIV-EXP (normalised by the training data, which
   is 1) and SP (mm, nearest training mesh) of ``sae-cgan`` with one-hot and with Gaussian z_id at
   expression intensity levels 1, 5, 10 (``scale_expression``: neutral + level x (code - neutral)),
   beside the linear identity + expression model sampled from its Gaussian priors and the CoMA
   autoencoder sampled from a Gaussian fitted to its training codes
   (``facefactor.metrics.generation.generation_metrics``). Targets: SP below the linear model's;
   DIV-EXP rising with the level.
2. Table 2 on the ``fw`` preset: E_avd mean / median of the test faces (the shared protocol),
   beside bilinear and linear (50 + 25) trained on the same store in the same run. Target:
   E_avd <= 0.295 x bilinear's (the paper: 0.293 against 0.993 on FaceWarehouse).
3. Controllability on ``fw`` with ``condition=au``: for every test (held-out) identity, its
   neutral is encoded and ``condition_au`` gives it the expression of each of its test samples'
   true AU weight vector (the store's "au" label, the effective weights the generator used); the
   error is E_avd against that true sample. Beside it: the SAE's own reconstruction of the target
   (a floor), linear AU blendshapes (least squares on the training offsets from each identity's
   neutral, applied to the test neutral) and the neutral itself (no expression). Then single-AU
   sweeps (AU27 jawOpen, AU12 smile, AU45 blink, AU6 + AU12) 0..1 on the test neutrals, the true
   faces made by the synthetic generator (``facefactor.data.synth``, the store's own config and
   decimation) for the same identity and weights.
4. Silhouette scores (``facefactor.metrics.clusters``) of the identity and expression codes of the
   SAE and of the same network trained without the class losses (plain AE: id_weight = exp_weight
   = 0), on the ``scape`` training and test samples, and t-SNE pictures (Fig. 3 style, 20
   identities x 20 expressions) in ``docs/figures/sae_tsne.png``.

Profiles (``cpu`` sizes chosen from a measured SAE step of 5.5 ms/sample at 2,020 vertices with
512-256 encoders and 1.1 ms/sample at 500 vertices, on one loaded core):

- ``quick``: ~300-vertex stores (scape 20 identities, fw 20 identities), latent 32 / 12,
  128-wide nets, few epochs: that it runs, not numbers.
- ``cpu``: scape 100 identities at ~500 vertices, fw 150 identities at 2,020 vertices; the paper's
  latent 100 / 30 with 512-256 encoders; scape 120 epochs, fw 40 (class) and 20 (au) epochs,
  GAN 300 epochs; Adam 1e-3 with a cosine schedule.
- ``paper``: the full narrow ICT face (6,706 vertices), scape 847 identities, fw 150;
  ``configs/sae-cgan.yaml`` (latent 100 / 30, 200 SAE + 300 GAN epochs).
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

from common import ROOT, cached_run, cached_store

from facefactor.bench_results import format_table, write_result
from facefactor.data import Store
from facefactor.metrics.clusters import silhouette_score
from facefactor.metrics.generation import generation_metrics
from facefactor.metrics.protocol import evaluate
from facefactor.models import Codes, load_model
from facefactor.models import sae_cgan  # noqa: F401  (registers "sae-cgan")

RESULTS = Path(__file__).resolve().parent / "results"  # where write_result puts this script's JSON

_LOOP = ["progress=false", "log_every=0", "tensorboard=false"]
_COSINE = ["optimizer.name=adam", "optimizer.lr=1e-3", "optimizer.schedule=cosine", "optimizer.min_lr=1e-5"]
_COMA_FAST = ["optimizer.name=adam", "optimizer.lr=1e-3", "optimizer.weight_decay=0",
              "optimizer.schedule=cosine", "optimizer.min_lr=1e-5"]
_PAPER_ARCH = ["latent_id=100", "latent_exp=30", "encoder_hidden=[512, 256]", "decoder_hidden=[256, 512]",
               "gen_hidden=[256, 256]", "dis_hidden=[256, 256]", "noise_dim=64", "id_code_dim=64"]

PROFILES: dict[str, dict[str, Any]] = {
    "quick": {
        "scape": ("vaegan-scape-quick", {"ids": 20, "decimate": 300}),
        "fw": ("sae-fw-quick", {"ids": 20, "decimate": 300, "id_modes": 40}),
        "config": None,
        "sae": _LOOP + _COSINE + [
            "device=cpu", "latent_id=32", "latent_exp=12", "encoder_hidden=[128]", "decoder_hidden=[128]",
            "gen_hidden=[64, 64]", "dis_hidden=[64, 64]", "noise_dim=16", "id_code_dim=16", "batch_size=16",
            "gan_batch_size=32"],
        "scape_epochs": ["epochs=40", "gan_epochs=100"],
        "fw_epochs": ["epochs=10", "gan_epochs=20"],
        "au_epochs": ["epochs=10", "gan_epochs=60"],
        "coma": _LOOP + _COMA_FAST + ["device=cpu", "latent=44", "epochs=2", "factors=[4, 4, 2, 2]"],
        "n_pairs": 1000, "n_sp": 200, "tsne_iter": 500, "sweep_ids": 1,
    },
    "cpu": {
        "scape": ("vaegan-scape-cpu", {"ids": 100, "decimate": 500}),
        "fw": ("fw-cpu", {"id_modes": 40, "decimate": 2000}),
        "config": None,
        "sae": _LOOP + _COSINE + _PAPER_ARCH + ["device=cpu", "batch_size=32", "gan_batch_size=64"],
        "scape_epochs": ["epochs=120", "gan_epochs=300"],
        "fw_epochs": ["epochs=40", "gan_epochs=50"],
        "au_epochs": ["epochs=20", "gan_epochs=200"],
        "coma": _LOOP + _COMA_FAST + ["device=cpu", "latent=130", "epochs=8", "factors=[4, 4, 2, 2]"],
        "n_pairs": 10000, "n_sp": 1000, "tsne_iter": 1000, "sweep_ids": 10,
    },
    "paper": {
        "scape": ("scape-narrow", {}),
        "fw": ("fw-narrow-m40", {"id_modes": 40}),
        "config": ROOT / "configs" / "sae-cgan.yaml",
        "sae": _LOOP + ["device=auto"],
        "scape_epochs": [],
        "fw_epochs": [],
        "au_epochs": [],
        "coma": _LOOP + _COMA_FAST + ["device=auto", "latent=130", "epochs=30"],
        "n_pairs": 10000, "n_sp": 1000, "tsne_iter": 1000, "sweep_ids": 10,
    },
}
LEVELS = (1.0, 5.0, 10.0)
# Taherkhani et al. 2023, Table 1 (FaceScape) and Table 2 (FaceWarehouse).
PAPER_T1 = {
    ("onehot", 1.0): (0.77, 0.81, 0.37, 0.84), ("onehot", 5.0): (0.76, 0.78, 1.13, 0.86),
    ("onehot", 10.0): (0.77, 0.76, 2.03, 0.94), ("gaussian", 1.0): (0.75, 0.75, 0.8, 0.84),
    ("gaussian", 5.0): (0.86, 0.74, 3.83, 0.86), ("gaussian", 10.0): (1.26, 0.73, 7.86, 0.94),
    "3DMM": (0.72, 0.59, 0.57, 2.30), "CoMA": (0.69, 0.52, 0.58, 2.47),
}
PAPER_T2 = {"sae-cgan": (0.293, 0.279), "bilinear": (0.993, 0.998), "linear": (0.882, 0.905)}
SWEEPS = {  # name -> the store columns set to t
    "AU27 jawOpen": ("jawOpen",),
    "AU12 smile": ("mouthSmile_L", "mouthSmile_R"),
    "AU45 blink": ("eyeBlink_L", "eyeBlink_R"),
    "AU6+AU12 happy": ("cheekSquint_L", "cheekSquint_R", "mouthSmile_L", "mouthSmile_R"),
}
SWEEP_T = (0.0, 0.25, 0.5, 0.75, 1.0)


# -- samplers over the FaceModel interface -----------------------------------------------------------
class AtIntensity:
    """``sae-cgan`` sampling uniformly random identity and expression classes at one intensity.

    ``mode="code"``: the generated expression code is scaled about the neutral code
    (``scale_expression``); ``mode="condition"``: the expression condition c_exp given to G_exp is
    multiplied by the level instead (the paper does not say which it extrapolates).
    """

    def __init__(self, model: Any, level: float, mode: str = "code"):
        self.model, self.level, self.mode = model, float(level), mode
        self.capabilities = model.capabilities

    def supports(self, capability: str) -> bool:
        return self.model.supports(capability)

    def sample(self, n: int, generator: torch.Generator | None = None) -> Codes:
        m = self.model
        with torch.no_grad():
            ids = torch.randint(len(m.identity_names), (n,), generator=generator)
            exps = torch.randint(len(m.expression_names), (n,), generator=generator)
            if self.mode == "code":
                return m.generate_codes(ids, exps, self.level, n, generator)
            noise = torch.randn(n, m.noise_dim, generator=generator)
            return m.destandardize(m.generate_std(noise, m.id_table[ids], self.level * m.exp_condition(exps)))

    def decode(self, codes: Codes) -> torch.Tensor:
        with torch.no_grad():
            return self.model.decode(codes)


class GaussianLatent:
    """An autoencoder (one code, e.g. CoMA) sampled from a full-covariance Gaussian fitted to its
    codes of the training meshes."""

    capabilities = frozenset({"sample"})

    def __init__(self, model: Any, train_verts: np.ndarray, batch: int = 128):
        self.model = model
        with torch.no_grad():
            z = torch.cat([model.encode(torch.as_tensor(np.asarray(train_verts[s:s + batch]),
                                                         dtype=torch.float32)).latent
                           for s in range(0, len(train_verts), batch)]).double()
        self.mean = z.mean(0)
        cov = torch.cov(z.T) + 1e-6 * torch.eye(z.shape[1], dtype=z.dtype)
        self.factor = torch.linalg.cholesky(cov)

    def supports(self, capability: str) -> bool:
        return capability in self.capabilities

    def sample(self, n: int, generator: torch.Generator | None = None) -> Codes:
        e = torch.randn(n, self.mean.shape[0], generator=generator, dtype=torch.float64)
        return Codes(latent=(self.mean + e @ self.factor.T).float())

    def decode(self, codes: Codes) -> torch.Tensor:
        with torch.no_grad():
            return self.model.decode(codes)


# -- the bench ------------------------------------------------------------------------------------------
class Bench:
    """Stores and trained runs of one profile, each made once and reused (``--retrain`` redoes)."""

    def __init__(self, profile: str, runs: Path, retrain: bool, workers: int):
        self.profile, self.prof = profile, PROFILES[profile]
        self.runs, self.retrain, self.workers = runs, retrain, workers
        self.train_s: dict[str, float] = {}

    def store_path(self, dataset: str) -> Path:
        tag, options = self.prof[dataset]
        path, made = cached_store(dataset, tag=tag, workers=self.workers, **options)
        if made is not None:
            print(f"[{self.profile}] made store {path} in {made:.0f} s", file=sys.stderr, flush=True)
        return path

    def store(self, dataset: str) -> Store:
        return Store.open(self.store_path(dataset))

    def train(self, dataset: str, name: str, method: str, overrides: list[str], config: Path | None = None) -> Path:
        run, _ = cached_run(method, self.store_path(dataset), self.runs / dataset / name, config_yaml=config,
                            overrides=overrides, retrain=self.retrain)
        summary = json.loads((run / "train_summary.json").read_text())
        self.train_s[f"{dataset}/{name}"] = summary.get("train_time_s")
        print(f"[{self.profile}] {dataset} {name}: trained in {summary.get('train_time_s'):.0f} s",
              file=sys.stderr, flush=True)
        return run

    def sae(self, dataset: str, name: str, extra: list[str], epochs_key: str) -> Path:
        return self.train(dataset, name, "sae-cgan", self.prof["sae"] + self.prof[epochs_key] + extra,
                          self.prof["config"])

    def n_train_ids(self, dataset: str) -> int:
        store = self.store(dataset)
        return len(set(store.samples.identity[store.split("default").train]))


def _train_arrays(store: Store) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    idx = np.asarray(store.split("default").train)
    return (idx, store.vertices[idx], np.asarray(store.samples.identity)[idx].astype(str),
            np.asarray(store.samples.expression)[idx].astype(str))


def experiment1(bench: Bench) -> tuple[list[dict[str, Any]], list[str], str]:
    store = bench.store("scape")
    _, train_v, train_id, train_exp = _train_arrays(store)
    prof = bench.prof
    rows: list[dict[str, Any]] = []

    def metrics(model: Any) -> dict[str, Any]:
        t0 = time.perf_counter()
        g = generation_metrics(model, train_v, train_id, train_exp, n_pairs=prof["n_pairs"],
                               n_specificity=prof["n_sp"], seed=0)
        return {"DIV": g.div_norm, "DIV-ID": g.div_id_norm, "DIV-EXP": g.div_exp_norm, "SP": g.sp.value,
                "DIV_mm": g.div, "DIV-ID_mm": g.div_id, "DIV-EXP_mm": g.div_exp, "eval_s": time.perf_counter() - t0}

    for z_id in ("onehot", "gaussian"):
        model = load_model(bench.sae("scape", f"sae-{z_id}", [f"z_id={z_id}"], "scape_epochs"))
        model.eval()
        for level in LEVELS:
            row = {"model": f"sae-cgan ({z_id})", "level": level, **metrics(AtIntensity(model, level))}
            p = PAPER_T1[(z_id, level)]
            row.update({"paper_DIV": p[0], "paper_DIV-ID": p[1], "paper_DIV-EXP": p[2], "paper_SP": p[3]})
            rows.append(row)
        for level in LEVELS[1:]:
            rows.append({"model": f"sae-cgan ({z_id}), c_exp x level", "level": level,
                         **metrics(AtIntensity(model, level, mode="condition"))})
    n_ids = bench.n_train_ids("scape")
    lin = load_model(bench.train("scape", "linear", "linear", [f"latent_id={min(100, n_ids - 1)}", "latent_exp=30"]))
    p = PAPER_T1["3DMM"]
    rows.append({"model": "linear id+exp (Gaussian priors)", **metrics(lin), "paper_DIV": p[0],
                 "paper_DIV-ID": p[1], "paper_DIV-EXP": p[2], "paper_SP": p[3]})
    try:
        coma = load_model(bench.train("scape", "coma", "coma", prof["coma"]))
        coma.eval()
        p = PAPER_T1["CoMA"]
        rows.append({"model": "CoMA AE (Gaussian on codes)", **metrics(GaussianLatent(coma, train_v)),
                     "paper_DIV": p[0], "paper_DIV-ID": p[1], "paper_DIV-EXP": p[2], "paper_SP": p[3]})
    except Exception as err:  # reported, not fatal
        rows.append({"model": "CoMA AE", "note": f"failed: {type(err).__name__}: {err}"})
    sp_lin = next(r["SP"] for r in rows if r["model"].startswith("linear"))
    for z_id in ("onehot", "gaussian"):
        mine = [r for r in rows if r["model"] == f"sae-cgan ({z_id})"]
        cond = mine[:1] + [r for r in rows if r["model"] == f"sae-cgan ({z_id}), c_exp x level"]
        rising = all(a["DIV-EXP"] < b["DIV-EXP"] for a, b in zip(mine[:-1], mine[1:]))
        rising_c = all(a["DIV-EXP"] < b["DIV-EXP"] for a, b in zip(cond[:-1], cond[1:]))
        rows.append({"model": f"claims ({z_id})", "SP": mine[0]["SP"] / sp_lin,
                     "note": f"SP(level 1) / SP(linear) = {mine[0]['SP'] / sp_lin:.3f} "
                             f"(< 1: {mine[0]['SP'] < sp_lin}); DIV-EXP rising 1 -> 5 -> 10: {rising} "
                             f"(code scaled), {rising_c} (c_exp scaled)"})
    cols = ["model", "level", "DIV", "DIV-ID", "DIV-EXP", "SP", "DIV_mm", "DIV-ID_mm", "DIV-EXP_mm",
            "paper_DIV", "paper_DIV-ID", "paper_DIV-EXP", "paper_SP", "eval_s", "note"]
    notes = (f"scape store {store.path} ({len(store)} meshes, {store.num_vertices} vertices, {n_ids} training "
             f"identities). DIV*: normalised by the training data's statistic (training data = 1); *_mm raw; SP: "
             f"mean E_avd to the nearest training mesh (mm); n_pairs={prof['n_pairs']}, n_specificity={prof['n_sp']}. "
             "Level: expression intensity (neutral + level x (code - neutral)); rows 'c_exp x level': the "
             "expression condition of G_exp multiplied by the level instead. paper_*: Taherkhani Table 1 on "
             "FaceScape (3DMM row beside linear). Claims rows: SP column holds SP(level 1)/SP(linear).")
    return rows, cols, notes


def experiment2(bench: Bench) -> tuple[list[dict[str, Any]], list[str], str]:
    store = bench.store("fw")
    n_ids = bench.n_train_ids("fw")
    plan = [("sae-cgan", lambda: bench.sae("fw", "sae-onehot", ["z_id=onehot"], "fw_epochs")),
            ("bilinear", lambda: bench.train("fw", "bilinear", "bilinear", [f"latent_id={min(50, n_ids)}", "latent_exp=25"])),
            ("linear", lambda: bench.train("fw", "linear", "linear", [f"latent_id={min(50, n_ids - 1)}", "latent_exp=25"]))]
    train_idx = np.asarray(store.split("default").train)[::10]  # every 10th: bilinear encodes ~10 meshes/s

    def train_avd(model: Any, batch: int = 256) -> float:
        """Mean E_avd of the reconstructions of the training meshes (the generalisation gap's other side)."""
        total = 0.0
        with torch.no_grad():
            for s in range(0, train_idx.size, batch):
                v = torch.as_tensor(np.array(store.vertices[train_idx[s:s + batch]]), dtype=torch.float32)
                total += float((model.decode(model.encode(v)) - v).norm(dim=-1).mean(-1).sum())
        return total / train_idx.size

    rows = []
    for name, make in plan:
        run = make()
        model = load_model(run)
        model.eval()
        doc = evaluate(model, store, generation=False)
        rec, dec = doc["reconstruction"], doc.get("decomposition", {})
        p = PAPER_T2[name]
        rows.append({"model": name, "E_avd": rec["e_avd"]["mean"], "E_avd_med": rec["e_avd"]["median"],
                     "E_avd_train": train_avd(model),
                     "E_id": dec.get("e_id", {}).get("mean"), "E_exp": dec.get("e_exp", {}).get("mean"),
                     "rank1": doc.get("recognition", {}).get("rank1"),
                     "train_s": json.loads((run / "train_summary.json").read_text()).get("train_time_s"),
                     "paper_E_avd": p[0], "paper_E_avd_med": p[1]})
    bil = next(r for r in rows if r["model"] == "bilinear")
    for r in rows:
        r["E_avd/bilinear"] = r["E_avd"] / bil["E_avd"]
        r["paper_ratio"] = r["paper_E_avd"] / PAPER_T2["bilinear"][0]
    sae = rows[0]
    rows.append({"model": "claim", "E_avd/bilinear": sae["E_avd/bilinear"],
                 "note": f"E_avd <= 0.295 x bilinear: {sae['E_avd/bilinear'] <= 0.295} "
                         f"(needed {0.295 * bil['E_avd']:.4f} mm, got {sae['E_avd']:.4f})"})
    cols = ["model", "E_avd", "E_avd_med", "E_avd/bilinear", "E_avd_train", "E_id", "E_exp", "rank1", "train_s",
            "paper_E_avd", "paper_E_avd_med", "paper_ratio", "note"]
    notes = (f"fw store {store.path} ({store.num_vertices} vertices), {n_ids} training identities, test = the "
             "held-out identities (shared protocol); E_avd_train: the same on every 10th training mesh. mm. paper_*: Taherkhani Table 2 on FaceWarehouse (FLAME as "
             "'linear').")
    return rows, cols, notes


def _down_matrix(store: Store, source: Any) -> Any:
    cfg = store.meta["provenance"]["generator"]["config"]
    if not cfg.get("decimate"):
        return None
    import scipy.sparse as sp

    from facefactor.geometry.decimation import decimate, sampling_matrices

    cv, cf = decimate(source.template, source.faces, cfg["decimate"])
    if not np.array_equal(np.asarray(cf), store.faces):
        raise ValueError(f"re-decimating the ICT template does not give the faces of {store.path}")
    down, _ = sampling_matrices(source.template, source.faces, cv, cf)
    return sp.csr_matrix(down)


def _au_setup(bench: Bench) -> dict[str, Any]:
    """The AU-conditioned model, the store's arrays and linear AU blendshapes fitted on training."""
    store = bench.store("fw")
    model = load_model(bench.sae("fw", "sae-au", ["condition=au", "z_id=onehot"], "au_epochs"))
    model.eval()
    samples = store.samples
    ident = np.asarray(samples.identity).astype(str)
    neutral = np.asarray(samples.is_neutral, dtype=bool)
    au = np.asarray(store.labels("au"), dtype=np.float64)
    spl = store.split("default")
    train, test = np.asarray(spl.train), np.asarray(spl.test)
    verts = store.vertices

    # linear AU blendshapes: offsets from each identity's neutral, least squares on the AU weights
    neu_of = {i: int(store.neutral_index(i)) for i in np.unique(ident)}
    tr = train[~neutral[train]]
    offs = (np.asarray(verts[tr], np.float64) - np.asarray(verts[[neu_of[i] for i in ident[tr]]], np.float64))
    A = au[tr]
    basis = np.linalg.solve(A.T @ A + 1e-6 * np.eye(A.shape[1]), A.T @ offs.reshape(len(tr), -1))  # (K, 3V)

    return {"store": store, "model": model, "ident": ident, "neutral": neutral, "au": au, "test": test,
            "verts": verts, "neu_of": neu_of, "basis": basis, "test_ids": sorted(set(ident[test]))}


def _avd(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.linalg.norm(np.asarray(a, np.float64) - np.asarray(b, np.float64), axis=-1).mean(-1)


def _t32(x: np.ndarray) -> torch.Tensor:
    return torch.as_tensor(np.array(x), dtype=torch.float32)


def experiment3(bench: Bench, s: dict[str, Any]) -> tuple[list[dict[str, Any]], list[str], str]:
    store, model, ident, neutral, au, test = s["store"], s["model"], s["ident"], s["neutral"], s["au"], s["test"]
    verts, neu_of, basis, test_ids = s["verts"], s["neu_of"], s["basis"], s["test_ids"]
    avd, t32 = _avd, _t32
    errs: dict[str, list[np.ndarray]] = {k: [] for k in ("cgan", "recon", "linear", "neutral")}
    with torch.no_grad():
        for i in test_ids:
            rows_i = test[(ident[test] == i) & ~neutral[test]]
            nv = np.asarray(verts[neu_of[i]])
            gt = np.asarray(verts[rows_i])
            codes = model.encode(t32(nv[None]))
            codes = codes.with_(identity=codes.identity.expand(len(rows_i), -1),
                                expression=codes.expression.expand(len(rows_i), -1))
            pred = model.decode(model.condition_au(codes, t32(au[rows_i]))).numpy()
            errs["cgan"].append(avd(pred, gt))
            errs["recon"].append(avd(model.decode(model.encode(t32(gt))).numpy(), gt))
            errs["linear"].append(avd(nv[None] + (au[rows_i] @ basis).reshape(gt.shape), gt))
            errs["neutral"].append(avd(np.broadcast_to(nv, gt.shape), gt))
    names = {"cgan": "sae-cgan condition_au (neutral's identity code + true AU vector)",
             "recon": "SAE reconstruction of the target (floor)",
             "linear": "linear AU blendshapes (least squares on training)",
             "neutral": "the identity's neutral (no expression)"}
    rows = []
    for k, v in errs.items():
        e = np.concatenate(v)
        rows.append({"method": names[k], "E_avd": float(e.mean()), "E_avd_med": float(np.median(e)), "n": int(e.size)})
    cols = ["method", "E_avd", "E_avd_med", "n"]
    notes = (f"fw store {store.path}; {len(test_ids)} held-out identities, every non-neutral test sample; mm. "
             "The identity code comes from the encoded neutral; condition_au runs G_exp with zero noise and the "
             "identity head's soft class posterior as the identity condition (held-out identities have no class).")
    return rows, cols, notes


def experiment3_sweep(bench: Bench, s: dict[str, Any]) -> tuple[list[dict[str, Any]], list[str], str]:
    """Single-AU sweeps on the test neutrals against the generator's true faces."""
    from facefactor.data.synth import ICTSource

    store, model, verts, neu_of, basis, test_ids = (s["store"], s["model"], s["verts"], s["neu_of"], s["basis"],
                                                    s["test_ids"])
    avd, t32 = _avd, _t32

    cfg = store.meta["provenance"]["generator"]["config"]
    source = ICTSource(region=cfg["region"], id_modes=cfg["id_modes"])
    columns = store.label_columns("au")
    if list(columns) != list(source.shape_names):
        raise ValueError(f"{store.path}: 'au' columns differ from the ICT source's shape names")
    down = _down_matrix(store, source)
    coeffs = np.asarray(store.labels("identity_coeffs"), np.float64)
    sweep: dict[tuple[str, float], dict[str, list[float]]] = {}
    for i in test_ids[: bench.prof["sweep_ids"]]:
        rig = source.rig(coeffs[neu_of[i]])
        nv = np.asarray(verts[neu_of[i]], np.float64)
        with torch.no_grad():
            base = model.encode(t32(nv[None]))
        for name, cols_on in SWEEPS.items():
            W = np.zeros((len(SWEEP_T), len(columns)))
            for c in cols_on:
                W[:, columns.index(c)] = SWEEP_T
            true = source.pose(rig, W)
            if down is not None:
                true = np.stack([down @ v for v in true])
            with torch.no_grad():
                codes = base.with_(identity=base.identity.expand(len(SWEEP_T), -1),
                                   expression=base.expression.expand(len(SWEEP_T), -1))
                pred = model.decode(model.condition_au(codes, t32(W))).numpy().astype(np.float64)
            lin = nv[None] + (W @ basis).reshape(true.shape)
            for k, t in enumerate(SWEEP_T):
                d = sweep.setdefault((name, t), {"cgan": [], "linear": [], "true_motion": [], "cgan_motion": [],
                                                 "gen_vs_store_neutral": []})
                d["cgan"].append(float(avd(pred[k], true[k])))
                d["linear"].append(float(avd(lin[k], true[k])))
                d["true_motion"].append(float(avd(true[k], true[0])))
                d["cgan_motion"].append(float(avd(pred[k], pred[0])))
                d["gen_vs_store_neutral"].append(float(avd(true[0], nv)))
    sweep_rows = [{"AU": name, "t": t, "E_avd cGAN": float(np.mean(d["cgan"])),
                   "E_avd linear": float(np.mean(d["linear"])), "true motion": float(np.mean(d["true_motion"])),
                   "cGAN motion": float(np.mean(d["cgan_motion"])),
                   "check: regenerated neutral vs store": float(np.max(d["gen_vs_store_neutral"]))}
                  for (name, t), d in sweep.items()]
    sweep_cols = ["AU", "t", "E_avd cGAN", "E_avd linear", "true motion", "cGAN motion",
                  "check: regenerated neutral vs store"]
    notes = (f"fw store {store.path}; the first {min(len(test_ids), bench.prof['sweep_ids'])} held-out identities; "
             "mm. True faces: facefactor.data.synth's ICT source posed with the swept effective weights (store "
             "config, decimation redone); the model gets the same weights as its AU vector via condition_au on "
             "the encoded neutral. Motion: E_avd from the t = 0 face. Last column: the regenerated neutral vs the "
             "store's (checks the regeneration).")
    return sweep_rows, sweep_cols, notes


def _codes(model: Any, verts: Any, batch: int = 256) -> tuple[np.ndarray, np.ndarray]:
    zi, ze = [], []
    with torch.no_grad():
        for s in range(0, len(verts), batch):
            c = model.encode(torch.as_tensor(np.asarray(verts[s:s + batch]), dtype=torch.float32))
            zi.append(c.identity.numpy())
            ze.append(c.expression.numpy())
    return np.concatenate(zi).astype(np.float64), np.concatenate(ze).astype(np.float64)


def _palette(k: int) -> np.ndarray:
    """k distinct RGB colours (HSV hues evenly spaced, two value levels alternating)."""
    h = np.arange(k) / k
    v = np.where(np.arange(k) % 2, 0.65, 0.95)
    s = np.full(k, 0.85)
    i = np.floor(h * 6).astype(int) % 6
    f = h * 6 - np.floor(h * 6)
    p, q, t = v * (1 - s), v * (1 - f * s), v * (1 - (1 - f) * s)
    rgb = np.choose(i[None], [np.stack(x) for x in ((v, t, p), (q, v, p), (p, v, t), (p, q, v), (t, p, v), (v, p, q))])
    return (rgb.T * 255).astype(np.uint8)


def _scatter_panel(y: np.ndarray, labels: np.ndarray, title: str, size: int = 300) -> np.ndarray:
    from facefactor.viz import draw_text

    img = np.full((size + 20, size, 3), 255, np.uint8)
    draw_text(img, title, (4, 4), scale=1)
    _, inv = np.unique(labels, return_inverse=True)
    colors = _palette(int(inv.max()) + 1)
    lo, hi = y.min(0), y.max(0)
    xy = (y - lo) / np.maximum(hi - lo, 1e-12) * (size - 12) + 6
    r = 2
    for (px, py), c in zip(xy.astype(int), inv):
        img[20 + py - r:20 + py + r + 1, px - r:px + r + 1] = colors[c]
    img[19, :] = 200
    img[:, -1] = 200
    return img


def experiment4(bench: Bench, figure: Path | None) -> tuple[list[dict[str, Any]], list[str], str]:
    from facefactor.viz import save_png
    from facefactor.viz.tsne import tsne

    store = bench.store("scape")
    sae = load_model(bench.sae("scape", "sae-onehot", ["z_id=onehot"], "scape_epochs"))
    ae = load_model(bench.sae("scape", "plain-ae", ["id_weight=0", "exp_weight=0", "gan_epochs=1"], "scape_epochs"))
    spl = store.split("default")
    ident = np.asarray(store.samples.identity).astype(str)
    expr = np.asarray(store.samples.expression).astype(str)
    rows = []
    codes = {}
    for name, model in (("SAE", sae), ("plain AE", ae)):
        model.eval()
        for part in ("train", "test"):
            idx = np.asarray(getattr(spl, part))
            zi, ze = _codes(model, store.vertices[idx])
            codes[(name, part)] = (zi, ze, idx)
            rows.append({"model": name, "samples": f"{part} ({len(idx)})",
                         "id code by identity": silhouette_score(zi, ident[idx]),
                         "exp code by expression": silhouette_score(ze, expr[idx]),
                         "id code by expression": silhouette_score(zi, expr[idx]),
                         "exp code by identity": silhouette_score(ze, ident[idx])})
    cols = ["model", "samples", "id code by identity", "exp code by expression", "id code by expression",
            "exp code by identity"]
    if figure is not None:
        t0 = time.perf_counter()
        panels = []
        for name in ("SAE", "plain AE"):
            zi, ze, idx = codes[(name, "train")]
            keep_ids = sorted(set(ident[idx]))[:20]
            sel = np.isin(ident[idx], keep_ids)
            for what, z, lab in (("expression", ze, expr[idx]), ("identity", zi, ident[idx])):
                y = tsne(z[sel], perplexity=30.0 if sel.sum() > 100 else 5.0, seed=0, n_iter=bench.prof["tsne_iter"])
                panels.append(((what, name), _scatter_panel(y, lab[sel], f"{what} codes, {name}")))
        order = [("expression", "SAE"), ("expression", "plain AE"), ("identity", "SAE"), ("identity", "plain AE")]
        p = dict(panels)
        top = np.concatenate([p[order[0]], p[order[1]]], axis=1)
        bottom = np.concatenate([p[order[2]], p[order[3]]], axis=1)
        save_png(figure, np.concatenate([top, bottom], axis=0))
        print(f"[{bench.profile}] t-SNE figure {figure} ({figure.stat().st_size // 1024} KB, "
              f"{time.perf_counter() - t0:.0f} s)", file=sys.stderr, flush=True)
    notes = ("Mean silhouette (Euclidean) of the scape codes grouped by label; plain AE: the same network and "
             "schedule with id_weight = exp_weight = 0. Disentangled codes: high on the diagonal pairs (id code by "
             "identity, exp code by expression), near 0 or below on the crossed ones. Figure: t-SNE (perplexity "
             "30) of the training codes of the first 20 identities x all expressions; expression panels coloured "
             "by expression, identity panels by identity.")
    return rows, cols, notes


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--profile", choices=sorted(PROFILES), default="quick")
    ap.add_argument("--experiments", default="1,2,3,4", help="comma-separated subset of 1,2,3,4")
    ap.add_argument("--runs", type=Path, default=None, help="run directories (default runs/bench-sae-cgan/PROFILE)")
    ap.add_argument("--retrain", action="store_true", help="train again even if runs exist")
    ap.add_argument("--workers", type=int, default=1, help="processes for making a missing synthetic store")
    ap.add_argument("--threads", type=int, default=1, help="torch threads (0: torch's default)")
    ap.add_argument("--figure", type=Path, default=None,
                    help="t-SNE PNG (default docs/figures/sae_tsne.png; quick: in the runs directory)")
    ap.add_argument("--no-save", action="store_true", help="print only; do not write bench/results")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    runs = args.runs or ROOT / "runs" / "bench-sae-cgan" / args.profile
    bench = Bench(args.profile, runs, args.retrain, args.workers)
    figure = args.figure or (runs / "sae_tsne.png" if args.profile == "quick" else ROOT / "docs" / "figures" / "sae_tsne.png")
    figure.parent.mkdir(parents=True, exist_ok=True)
    t_all = time.perf_counter()
    params = {"profile": args.profile, "threads": args.threads or None, "runs": str(runs),
              "stores": {k: PROFILES[args.profile][k] for k in ("scape", "fw")},
              "sae_overrides": PROFILES[args.profile]["sae"],
              "epochs": {k: PROFILES[args.profile][k] for k in ("scape_epochs", "fw_epochs", "au_epochs")},
              "coma_overrides": PROFILES[args.profile]["coma"]}

    def report(key: str, title: str, rows: list, cols: list, notes: str, wall: float) -> None:
        print(f"\n{title}, profile {args.profile} ({wall:.0f} s)")
        print(format_table(rows, [c for c in cols if any(c in r for r in rows)]))
        if not args.no_save:
            path = write_result(f"sae_cgan_{key}_{args.profile}", rows, wall_time_s=wall, columns=cols,
                                params={**params, "train_s": dict(bench.train_s)}, notes=notes, out_dir=RESULTS)
            print(f"wrote {path}", flush=True)

    for exp in [e for e in args.experiments.split(",") if e]:
        t0 = time.perf_counter()
        if exp == "1":
            rows, cols, notes = experiment1(bench)
            report("table1", "sae-cgan experiment 1 (Table 1, scape)", rows, cols, notes, time.perf_counter() - t0)
        elif exp == "2":
            rows, cols, notes = experiment2(bench)
            report("table2", "sae-cgan experiment 2 (Table 2, fw)", rows, cols, notes, time.perf_counter() - t0)
        elif exp == "3":
            setup = _au_setup(bench)
            rows, cols, notes = experiment3(bench, setup)
            report("au", "sae-cgan experiment 3 (AU control, fw, held-out identities)", rows, cols, notes,
                   time.perf_counter() - t0)
            t1 = time.perf_counter()
            try:
                rows, cols, notes = experiment3_sweep(bench, setup)
            except Exception as err:  # the generator's geometry failing should not lose the rest
                print(f"experiment 3 sweep failed: {type(err).__name__}: {err}", file=sys.stderr, flush=True)
            else:
                report("au_sweep", "sae-cgan experiment 3 (single-AU sweeps)", rows, cols, notes,
                       time.perf_counter() - t1)
        elif exp == "4":
            rows, cols, notes = experiment4(bench, figure)
            report("silhouette", "sae-cgan experiment 4 (silhouettes, scape)", rows, cols, notes,
                   time.perf_counter() - t0)
        else:
            ap.error(f"unknown experiment {exp!r}; expected a subset of 1,2,3,4")
    print(f"\nwall time {time.perf_counter() - t_all:.0f} s", flush=True)


if __name__ == "__main__":
    main()
