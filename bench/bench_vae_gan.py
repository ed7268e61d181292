"""The PointNet VAE-GAN with an identity discriminator (Gu 2024, ch. 3; issue 8): experiments 1-3.

    .venv/bin/python bench/bench_vae_gan.py --experiment 2 --profile quick            # <= 20 min, 2 cores
    .venv/bin/python bench/bench_vae_gan.py --experiment all --profile cpu             # the numbers
    .venv/bin/python bench/bench_vae_gan.py --experiment 2 --profile paper --datasets scape   # GPU

Experiments, on the synthetic ``coma``, ``bu`` and ``scape`` presets (``facefactor data synth``;
splits as Gu §3.2.1: CoMA every 10th frame of each sequence to test, BU-3DFE the first identities
(10 of 100) to test, FaceScape 30% of identities to test):

1. Tables 3.1-3.4: E_rec (mean vertex distance of the reconstruction), E_dis (eq. 3.10) and
   AVD_neu (eq. 3.11) of "Ours+ne-gt" (neutral_gt=true) and "Ours" (neutral_gt=false), both with
   the identity discriminator, beside the linear and bilinear baselines and DR-VAE where it is
   registered; for the VAE-GAN also E_rec when the test faces come in as raw point clouds
   (``facefactor.models.vae_gan.point_cloud_errors``: V area-uniform surface points, no
   correspondence).
2. Tables 3.5-3.7: +/- identity discriminator x +/- neutral GT. The claims checked: without
   neutral GT the discriminator cuts E_dis by at least half (Gu: FaceScape 1.791 -> 0.765 mm,
   57%) and AVD_neu by about three quarters (12.020 -> 3.112), and E_dis then stays within
   1.35 x the with-GT model's (Gu: 1.34 FaceScape, 1.27 BU-3DFE).
3. Table 3.8: rank-1 identification by cosine similarity of z_id on the ``scape`` and ``bu`` test
   identities (gallery: each identity's neutral; probes: its expressive scans). Target >= 98.7%
   on ``scape`` without neutral GT (Gu: 98.66%).

Every model is trained with ``facefactor.workflow.train_run`` on ``configs/vae-gan-<dataset>.yaml``
(Gu §3.2.2's latents and lambdas) plus the profile's overrides, and evaluated with
``facefactor.metrics.protocol.evaluate``. Trained runs are kept under ``--runs`` (default
``runs/bench-vae-gan/<profile>``) and reused by later experiments unless ``--retrain``.

Profiles:

- ``quick``: ~300-vertex topology, few identities (CoMA 4 x 12 frames: frame 9 of 12 is expressive;
  with 10 frames every test frame is the neutral end of its sequence), narrow PointNets, 10 epochs:
  that it runs, not numbers to hold against the targets.
- ``cpu`` (the numbers held against the targets; measured, 1 torch thread, on the 2-core machine
  shared with other jobs): 500-vertex topology (decimated ICT face), FaceScape 100 identities x 20
  expressions (70 train / 30 test identities: 1,400 / 600 faces), BU-3DFE 40 identities x 25
  (36 / 4: 900 / 100); PointNets 32-64-256 with 128-wide heads, 256-wide decoders; D_ID pretrained
  5 epochs, joint training 14 epochs, Adam 1e-3 x0.7 every 4 epochs (generator and D_ID), Gu's
  batches (32 FaceScape, 8 BU-3DFE) and lambdas. Measured per epoch of the joint step with D_ID:
  FaceScape 25.6 s alone, 36-47 s beside two other jobs (pretraining 12.9 s alone); BU-3DFE 17.0 s
  alone (pretraining 6 s). The default datasets are ``scape,bu``: CoMA (12 x 12 sequences x 15
  frames, ~1,900 training faces) does not fit the 80-minute budget beside them (``--datasets
  coma`` runs it). DR-VAE is not trained in this profile (its own cpu profile takes ~30 min a
  dataset; see bench_dr_vae.py). ``--lambda3-scale 10 --tag l3x10 --reuse-runs
  runs/bench-vae-gan/cpu`` reruns the variants with D_ID at 10 x Gu's lambda3 (the variants
  without D_ID do not depend on it and are reused).
- ``paper``: Gu's sizes (CoMA 12 identities x 140 frames, BU-3DFE 100, FaceScape 847 at 4,547
  vertices) and the presets' widths and schedules.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from common import ROOT, cached_run, cached_store

from facefactor.bench_results import format_table, write_result
from facefactor.data import Store
from facefactor.metrics.protocol import evaluate
from facefactor.models import available_models, load_model
from facefactor.models import vae_gan  # noqa: F401  (registers "vae-gan")

RESULTS = Path(__file__).resolve().parent / "results"  # where write_result puts this script's JSON

DATASETS = ("coma", "bu", "scape")
LATENT = {"coma": 4, "bu": 40, "scape": 64}

_NARROW = ["encoder_point_channels=[32, 64, 128]", "encoder_head_channels=[64]", "decoder_hidden=[128]",
           "dis_point_channels=[32, 64, 128]", "dis_head_channels=[64]"]
_CPU = ["encoder_point_channels=[32, 64, 256]", "encoder_head_channels=[128]", "decoder_hidden=[256]",
        "dis_point_channels=[32, 64, 256]", "dis_head_channels=[128]"]
_FAST_ADAM = ["optimizer.lr=1e-3", "dis_optimizer.lr=1e-3"]
_LOOP = ["progress=false", "log_every=0", "tensorboard=false"]
# The whole schedule, spelled out: a partial override of a nested config (optimizer.lr=...) rebuilds it from
# OptimizerConfig's defaults (schedule "constant"), not from vae-gan's Gu defaults (facefactor.config).
_STEP_DECAY = [f"{opt}.{k}" for opt in ("optimizer", "dis_optimizer")
               for k in ("schedule=step", "gamma=0.7", "step_size=4")]

PROFILES: dict[str, dict[str, Any]] = {
    "quick": {
        "stores": {"coma": {"ids": 4, "frames": 12, "decimate": 300}, "bu": {"ids": 20, "decimate": 300},
                   "scape": {"ids": 20, "decimate": 300}},
        "overrides": _NARROW + _FAST_ADAM + _LOOP + [
            "epochs=10", "dis_pretrain_epochs=3", "batch_size=16", "optimizer.schedule=constant",
            "dis_optimizer.schedule=constant", "device=cpu"],
        "dr_vae_config": "dr-vae-quick.yaml",
    },
    "cpu": {
        "datasets": ("scape", "bu"),  # coma does not fit the 80-minute budget beside them (--datasets coma)
        "stores": {"coma": {"ids": 12, "frames": 15, "decimate": 500}, "bu": {"ids": 40, "decimate": 500},
                   "scape": {"ids": 100, "decimate": 500}},
        "overrides": _CPU + _FAST_ADAM + _LOOP + [
            "epochs=14", "dis_pretrain_epochs=5", "device=cpu"] + _STEP_DECAY,
        "dr_vae_config": None,  # DR-VAE's own cpu profile alone takes ~30 min a dataset: not trained here
    },
    "paper": {
        "stores": {"coma": {"ids": 12}, "bu": {"ids": 100}, "scape": {"ids": 847, "decimate": 4547}},
        "overrides": _LOOP,
        "dr_vae_config": "dr-vae.yaml",
    },
}

VARIANTS = {  # name -> overrides (Gu's Tables 3.5-3.7 naming)
    "+ne-gt +id-dis": ["neutral_gt=true", "id_dis=true"],
    "-ne-gt +id-dis": ["neutral_gt=false", "id_dis=true"],
    "+ne-gt -id-dis": ["neutral_gt=true", "id_dis=false"],
    "-ne-gt -id-dis": ["neutral_gt=false", "id_dis=false"],
}
# Gu's Tables 3.5-3.8 (mm; rank-1 share), for the printed comparison.
PAPER = {
    ("coma", "-ne-gt -id-dis"): {"E_dis": 1.439, "AVD_neu": 2.775, "E_rec": 0.686},
    ("coma", "-ne-gt +id-dis"): {"E_dis": 0.176, "AVD_neu": 1.528, "E_rec": 0.783},
    ("coma", "+ne-gt -id-dis"): {"E_dis": 0.016, "AVD_neu": 0.071, "E_rec": 0.669},
    ("coma", "+ne-gt +id-dis"): {"E_dis": 0.014, "AVD_neu": 0.065, "E_rec": 0.651},
    ("bu", "-ne-gt -id-dis"): {"E_dis": 1.211, "AVD_neu": 4.108, "E_rec": 1.469},
    ("bu", "-ne-gt +id-dis"): {"E_dis": 0.443, "AVD_neu": 2.429, "E_rec": 1.421, "rank1": 1.0},
    ("bu", "+ne-gt -id-dis"): {"E_dis": 0.345, "AVD_neu": 1.885, "E_rec": 1.509},
    ("bu", "+ne-gt +id-dis"): {"E_dis": 0.348, "AVD_neu": 1.894, "E_rec": 1.500, "rank1": 1.0},
    ("scape", "-ne-gt -id-dis"): {"E_dis": 1.791, "AVD_neu": 12.020, "E_rec": 1.187},
    ("scape", "-ne-gt +id-dis"): {"E_dis": 0.765, "AVD_neu": 3.112, "E_rec": 1.157, "rank1": 0.9866},
    ("scape", "+ne-gt -id-dis"): {"E_dis": 0.582, "AVD_neu": 1.927, "E_rec": 1.393},
    ("scape", "+ne-gt +id-dis"): {"E_dis": 0.569, "AVD_neu": 1.927, "E_rec": 1.370, "rank1": 0.9939},
}


class Bench:
    """Stores, trained runs and evaluations of one profile, each made once and cached."""

    def __init__(self, profile: str, runs: Path, retrain: bool, workers: int, extra: list[str] | None = None,
                 reuse_runs: Path | None = None, lambda3_scale: float = 1.0):
        self.profile, self.prof = profile, PROFILES[profile]
        self.runs, self.retrain, self.workers = runs, retrain, workers
        self.extra = list(extra or [])
        self.reuse_runs = reuse_runs
        self.lambda3_scale = float(lambda3_scale)
        self._stores: dict[str, Path] = {}
        self._evals: dict[tuple[str, str], dict[str, Any]] = {}

    def store(self, dataset: str) -> Path:
        if dataset not in self._stores:
            options = dict(self.prof["stores"][dataset])
            tag = f"vaegan-{dataset}-{self.profile}"
            print(f"[{self.profile}] store {dataset} {options} ...", file=sys.stderr, flush=True)
            self._stores[dataset], _ = cached_store(dataset, tag=tag, workers=self.workers, **options)
        return self._stores[dataset]

    def train(self, dataset: str, name: str, method: str, config: Path | None, overrides: list[str]) -> Path:
        run, _ = cached_run(method, self.store(dataset), self.runs / dataset / name.replace(" ", "_"),
                            config_yaml=config, overrides=overrides, retrain=self.retrain)
        return run

    def vae_gan(self, dataset: str, variant: str) -> Path:
        name = f"vae-gan {variant}"
        if self.reuse_runs is not None and "-id-dis" in variant:
            # Variants without D_ID do not depend on the D_ID settings (lambda3, dis_*) that --set changes
            # typically: take them from another set of runs when it has them.
            other = self.reuse_runs / dataset / name.replace(" ", "_")
            if (other / "model.json").is_file():
                return other
        config = ROOT / "configs" / f"vae-gan-{dataset}.yaml"
        extra = list(self.extra)
        if self.lambda3_scale != 1.0:  # Gu's lambda3 of this dataset (the preset's), scaled
            import yaml

            extra.append(f"lambda3={float(yaml.safe_load(config.read_text())['lambda3']) * self.lambda3_scale:g}")
        return self.train(dataset, name, "vae-gan", config, self.prof["overrides"] + VARIANTS[variant] + extra)

    def evaluation(self, dataset: str, name: str, run: Path) -> dict[str, Any]:
        key = (dataset, name)
        if key not in self._evals:
            cached = run / f"eval-{self.profile}.json"
            if cached.is_file() and not self.retrain:
                self._evals[key] = json.loads(cached.read_text())
            else:
                doc = evaluate(load_model(run), Store.open(self.store(dataset)), generation=False)
                train = json.loads((run / "train_summary.json").read_text())
                doc["train_time_s"] = train.get("train_time_s")
                cached.write_text(json.dumps(doc) + "\n")
                self._evals[key] = doc
        return self._evals[key]

    def row(self, dataset: str, name: str, run: Path) -> dict[str, Any]:
        doc = self.evaluation(dataset, name, run)
        rec, dec = doc["reconstruction"], doc.get("decomposition", {})
        return {
            "dataset": dataset, "model": name,
            "E_rec": rec["e_avd"]["mean"], "E_rec_med": rec["e_avd"]["median"],
            "E_dis": dec.get("e_dis", {}).get("mean"), "E_dis_med": dec.get("e_dis", {}).get("median"),
            "AVD_neu": dec.get("avd_neu", {}).get("mean"), "AVD_neu_std": dec.get("avd_neu", {}).get("std"),
            "AVD_neu_med": dec.get("avd_neu", {}).get("median"),
            "rank1": doc.get("recognition", {}).get("rank1"), "train_s": doc.get("train_time_s"),
        }


def _points_row(bench: Bench, dataset: str, run: Path) -> dict[str, Any]:
    """E_rec of the test faces encoded from raw surface point clouds (V points, no correspondence)."""
    from facefactor.models.vae_gan import point_cloud_errors

    store = Store.open(bench.store(dataset))
    test = store.split("default").test
    model = load_model(run)
    errs = point_cloud_errors(model, np.asarray(store.vertices[test], dtype=np.float64),
                              num_points=store.num_vertices, seed=0)
    return {"E_rec_points": float(errs["points"].mean()), "E_rec_points_med": float(np.median(errs["points"])),
            "id_gap_points": float(errs["identity_gap"].mean())}


def experiment1(bench: Bench, datasets: list[str]) -> tuple[list[dict[str, Any]], list[str], str]:
    rows = []
    for ds in datasets:
        for variant in ("+ne-gt +id-dis", "-ne-gt +id-dis"):
            run = bench.vae_gan(ds, variant)
            row = bench.row(ds, f"vae-gan {variant}", run)
            row.update(_points_row(bench, ds, run))
            row.update({f"paper_{k}": v for k, v in PAPER.get((ds, variant), {}).items() if k != "rank1"})
            rows.append(row)
        store = Store.open(bench.store(ds))
        train_idx = store.split("default").train
        n_ids = len(set(store.samples.identity[train_idx]))
        n_exp = len(set(store.samples.expression[train_idx]))
        lat = LATENT[ds]
        baselines = [("linear", "linear", None, [f"latent_id={min(lat, n_ids - 1)}", f"latent_exp={lat}"]),
                     ("bilinear", "bilinear", None,  # the core tensor's ranks: identities x expressions
                      [f"latent_id={min(lat, n_ids - 1)}", f"latent_exp={min(lat, n_exp)}"])]
        if "dr-vae" in available_models() and bench.prof.get("dr_vae_config"):
            cfg = ROOT / "configs" / bench.prof["dr_vae_config"]
            baselines.append(("dr-vae", "dr-vae", cfg if cfg.is_file() else None, []))
        for name, method, cfg, overrides in baselines:
            try:
                rows.append(bench.row(ds, name, bench.train(ds, name, method, cfg, overrides)))
            except Exception as err:  # a baseline that does not run here is reported, not fatal
                rows.append({"dataset": ds, "model": name, "note": f"failed: {type(err).__name__}: {err}"})
    cols = ["dataset", "model", "E_rec", "E_rec_med", "E_dis", "E_dis_med", "AVD_neu", "AVD_neu_std", "AVD_neu_med",
            "E_rec_points", "E_rec_points_med", "id_gap_points", "train_s", "paper_E_rec", "paper_E_dis",
            "paper_AVD_neu", "note"]
    notes = ("mm. E_rec: mean vertex distance of reconstructions of the test faces; E_dis: Gu eq. 3.10 over "
             "expressive test faces; AVD_neu: Gu eq. 3.11 against the true neutral; E_rec_points: the same faces "
             "encoded from V area-uniform surface points; id_gap_points: distance between the identity shapes "
             "extracted from points and from vertices; paper_*: Gu's Tables 3.1-3.7 on the real datasets")
    return rows, cols, notes


def experiment2(bench: Bench, datasets: list[str]) -> tuple[list[dict[str, Any]], list[str], str]:
    rows = []
    for ds in datasets:
        got = {}
        for variant in VARIANTS:
            row = bench.row(ds, f"vae-gan {variant}", bench.vae_gan(ds, variant))
            row.update({f"paper_{k}": v for k, v in PAPER.get((ds, variant), {}).items() if k != "rank1"})
            rows.append(row)
            got[variant] = row

        def ratio(a: str, b: str, key: str) -> float | None:
            x, y = got[a].get(key), got[b].get(key)
            return x / y if x is not None and y else None

        cut_dis = ratio("-ne-gt +id-dis", "-ne-gt -id-dis", "E_dis")
        cut_avd = ratio("-ne-gt +id-dis", "-ne-gt -id-dis", "AVD_neu")
        vs_gt = ratio("-ne-gt +id-dis", "+ne-gt +id-dis", "E_dis")
        rows.append({"dataset": ds, "model": "claims",
                     "E_dis": cut_dis, "AVD_neu": cut_avd, "E_dis_vs_gt": vs_gt,
                     "holds": f"E_dis halved: {cut_dis is not None and cut_dis <= 0.5}; "
                              f"E_dis <= 1.35 x with-GT: {vs_gt is not None and vs_gt <= 1.35}; "
                              f"AVD_neu cut by 3/4: {cut_avd is not None and cut_avd <= 0.25}"})
    cols = ["dataset", "model", "E_dis", "E_dis_med", "AVD_neu", "AVD_neu_std", "AVD_neu_med", "E_rec", "E_rec_med",
            "E_dis_vs_gt", "paper_E_dis", "paper_AVD_neu", "paper_E_rec", "holds"]
    notes = ("mm. Rows 'claims': E_dis and AVD_neu columns hold the ratio (+id-dis)/(-id-dis) without neutral GT "
             "(Gu FaceScape: 0.43 and 0.26), E_dis_vs_gt the ratio of E_dis without to with neutral GT, both with "
             "the discriminator (Gu: 1.34 FaceScape, 1.27 BU-3DFE). Targets: <= 0.5 and <= 1.35.")
    return rows, cols, notes


def experiment3(bench: Bench, datasets: list[str]) -> tuple[list[dict[str, Any]], list[str], str]:
    rows = []
    for ds in [d for d in datasets if d in ("scape", "bu")]:
        for variant in VARIANTS:
            doc = bench.evaluation(ds, f"vae-gan {variant}", bench.vae_gan(ds, variant))
            rec = doc.get("recognition", {})
            rows.append({"dataset": ds, "model": f"vae-gan {variant}", "rank1": rec.get("rank1"),
                         "n_gallery": rec.get("n_gallery"), "n_probes": rec.get("n_probes"),
                         "paper_rank1": PAPER.get((ds, variant), {}).get("rank1"),
                         "target": 0.987 if (ds, variant) == ("scape", "-ne-gt +id-dis") else None,
                         "note": doc.get("unsupported", {}).get("rank1")})
    cols = ["dataset", "model", "rank1", "n_gallery", "n_probes", "target", "paper_rank1", "note"]
    notes = ("rank-1 identification share by cosine similarity of z_id; gallery: the neutral of each test identity, "
             "probes: its expressive faces (facefactor.metrics.protocol). Gu Table 3.8: FaceScape 98.66%, "
             "BU-3DFE 100% ('Ours', without neutral GT).")
    return rows, cols, notes


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--experiments", "--experiment", dest="experiment", choices=("1", "2", "3", "all"), default="all")
    ap.add_argument("--profile", choices=sorted(PROFILES), default="quick")
    ap.add_argument("--datasets", default=None,
                    help="comma-separated subset of coma,bu,scape (default: the profile's, else all three)")
    ap.add_argument("--runs", type=Path, default=None, help="run directories (default runs/bench-vae-gan/PROFILE)")
    ap.add_argument("--retrain", action="store_true", help="train and evaluate again even if runs exist")
    ap.add_argument("--workers", type=int, default=2, help="processes for making the synthetic stores")
    ap.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    ap.add_argument("--no-save", action="store_true", help="print only; do not write bench/results")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="extra vae-gan config override for every variant (repeatable), e.g. lambda3=0.05")
    ap.add_argument("--lambda3-scale", type=float, default=1.0,
                    help="multiply each dataset's lambda3 (Gu's, from configs/vae-gan-<dataset>.yaml) by this")
    ap.add_argument("--tag", default="", help="suffix of the runs directory and of the results names")
    ap.add_argument("--reuse-runs", type=Path, default=None,
                    help="take the -id-dis variants from these runs when present (they ignore the D_ID settings)")
    args = ap.parse_args()
    if args.threads:
        import torch

        torch.set_num_threads(args.threads)
    default = PROFILES[args.profile].get("datasets", DATASETS)
    datasets = [d for d in (args.datasets or ",".join(default)).split(",") if d]
    unknown = sorted(set(datasets) - set(DATASETS))
    if unknown:
        ap.error(f"unknown dataset(s) {unknown}; expected a subset of {','.join(DATASETS)}")
    tag = f"-{args.tag}" if args.tag else ""
    bench = Bench(args.profile, args.runs or ROOT / "runs" / "bench-vae-gan" / f"{args.profile}{tag}", args.retrain,
                  args.workers, extra=args.set, reuse_runs=args.reuse_runs, lambda3_scale=args.lambda3_scale)
    experiments = ("1", "2", "3") if args.experiment == "all" else (args.experiment,)
    for exp in experiments:
        t0 = time.perf_counter()
        rows, cols, notes = {"1": experiment1, "2": experiment2, "3": experiment3}[exp](bench, datasets)
        wall = time.perf_counter() - t0
        print(f"\nvae-gan experiment {exp}, profile {args.profile} ({wall:.0f} s; models trained once and shared "
              f"between experiments)")
        print(format_table(rows, [c for c in cols if any(c in r for r in rows)]))
        if not args.no_save:
            stores = {ds: {**PROFILES[args.profile]["stores"][ds], "path": str(bench.store(ds))} for ds in datasets}
            # A subset of the profile's datasets gets its own results file, never overwriting the full one.
            subset = "" if set(datasets) == set(default) else "_" + "_".join(datasets)
            path = write_result(f"vae_gan_exp{exp}_{args.profile}{tag.replace('-', '_')}{subset}", rows,
                                wall_time_s=wall,
                                columns=cols,
                                params={"profile": args.profile, "datasets": datasets, "stores": stores,
                                        "overrides": PROFILES[args.profile]["overrides"] + args.set,
                                        "reuse_runs": str(args.reuse_runs) if args.reuse_runs else None,
                                        "lambda3_scale": args.lambda3_scale,
                                        # training time of the runs in this table (trained once, possibly by an
                                        # earlier invocation: wall_time_s is then only this one's evaluation)
                                        "train_time_s_sum": sum(r.get("train_s") or 0.0 for r in rows),
                                        "threads": args.threads or None, "runs": str(bench.runs)},
                                notes=notes, out_dir=RESULTS)
            print(f"wrote {path}")


if __name__ == "__main__":
    main()
