"""One leaderboard of every method, on held-out identities of ``fw`` in each data regime.

    python bench/bench_leaderboard.py --profile quick     # <= 15 min on 2 cores, 1 torch thread
    python bench/bench_leaderboard.py --profile cpu       # <= 3 h on 2 cores (resumable: runs are cached)
    python bench/bench_leaderboard.py --profile paper     # the papers' sizes; a GPU where one is at hand

Regimes (``facefactor data synth fw --identity ... --expression ...``, docs/data.md):
``linear`` (40 ICT modes, standard expressions), ``detailed`` (100 modes plus surface detail no
PCA spans), ``manifold`` (12 latent traits through a nonlinear map and part-wise bends) and
``corrective`` (linear identities, combination correctives and a wider jaw).

Every (method, variant) is trained by ``facefactor.workflow.train_run`` on the default split's
training identities and evaluated by ``facefactor.metrics.protocol.evaluate`` on its test
identities. ``E_avd_train`` is the same reconstruction error on a fixed seeded sample of training
faces (the generalisation gap). Every neural row is followed by an evaluation-only row of the same
run, variant ``"<variant> +refine=K"`` (K: the profile's ``refine``, 20 quick, 100 cpu and paper,
or ``--refine K``; ``--refine 0`` leaves them out):
E_avd, E_avd_med and E_avd_train from codes refined for K steps with the decoder frozen
(``evaluate(..., refine=K)``, facefactor.models.refine), nothing retrained; its decomposition
columns are null. Experiments (``--experiments``):

- ``table``: ``bench/results/leaderboard_<profile>.json``, one row per (regime, method, variant)
  with exactly the keys of ``COLUMNS``; the per-epoch logs of every neural run go to
  ``leaderboard_<profile>_curves.json`` (learning curves: ``eval/train_e_avd`` and
  ``eval/test_e_avd``, E_avd of 100 fixed training and 100 fixed test faces after every epoch,
  logged through ``facefactor.train.epoch_evaluation``);
- ``figures``: ``docs/figures/leaderboard_<profile>_{curves,sizes}_<regime>.svg`` from the JSON;
- ``sizes``: E_avd on the held-out identities against the number of training identities (the
  first N of the store's training identities; the test identities fixed), for the ``detailed`` and
  ``manifold`` regimes: ``leaderboard_<profile>_sizes.json``.

Runs are cached (``bench/common.py``: reused only when method, resolved config, store, split and
seed all match), so an interrupted profile continues where it stopped.
"""

from __future__ import annotations

import argparse
import csv
import json
import time
from pathlib import Path
from typing import Any

import numpy as np

from common import CACHE, ROOT, add_common_flags, apply_threads, cached_run, cached_store, selected

COLUMNS = ["regime", "method", "variant", "E_avd", "E_avd_med", "E_avd_train", "E_id", "E_exp", "E_dis",
           "AVD_neu", "rank1", "train_s", "epochs", "params"]
EXPERIMENTS = ("table", "sizes", "figures")
REGIMES = {
    "linear": {},
    "detailed": {"identity": "detailed", "id_modes": 100},
    "manifold": {"identity": "manifold", "id_modes": 100},
    "corrective": {"expression": "corrective"},
}
NEURAL = ("coma", "dr-vae", "vae-gan", "sae-cgan")
_ADAM = ["optimizer.name=adam", "optimizer.lr=1e-3", "optimizer.schedule=constant"]


def _methods(epochs: dict[str, list[str]], latent_id: str, tiny: bool, configs: dict[str, str] | None = None
             ) -> list[tuple[str, str, str | None, list[str]]]:
    """(method, variant, config file, overrides) of a profile. ``latent_id`` is filled in per store;
    ``configs`` names a profile's own config file of a method (else its tiny one, or the defaults)."""
    configs = configs or {}
    cfg = (lambda name: configs.get(name, f"configs/{name}-tiny.yaml")) if tiny else (lambda name: configs.get(name))
    dr_cfg = "configs/dr-vae-quick.yaml" if tiny else "configs/dr-vae-cpu.yaml"
    return [
        ("pca", "75", None, ["latent=75"]),
        # the CoMA paper's own setting (Ranjan et al. 2018, Table 2): an 8-d code against PCA-8
        ("pca", "8", None, ["latent=8"]),
        ("linear", "id+exp", None, [f"latent_id={latent_id}", "latent_exp=25"]),
        ("bilinear", "id x exp", None, [f"latent_id={latent_id}", "latent_exp=25"]),
        ("coma", "ae", cfg("coma"), epochs["coma"]),
        ("coma", "spiral", cfg("coma"), epochs["coma"] + ["backbone=spiral"]),
        ("coma", "ae latent=8", cfg("coma"), epochs["coma"] + ["latent=8"]),
        # the same at a longer budget with a cosine schedule (the paper trained 300 epochs)
        ("coma", "ae latent=8 long", cfg("coma"), epochs.get("coma-long", epochs["coma"]) + ["latent=8"]),
        ("coma", "residual=linear", cfg("coma"),
         # adamw: Adam's coupled L2 decays the zero-started residual to nothing (models/residual.py)
         # its own budget where the profile gives one: the residual learns slowly (docs/benchmarks.md)
         epochs.get("coma-residual", epochs["coma"])
         + ["residual=linear", "val_fraction=0.1", "val_by=identity", "optimizer.name=adamw"]),
        # not in the paper: an MLP head from the code to every vertex beside the decoder (models/coma.py)
        ("coma", "residual=linear mlp", cfg("coma"),
         epochs.get("coma-residual-mlp", epochs.get("coma-residual", epochs["coma"]))
         + ["residual=linear", "val_fraction=0.1", "val_by=identity", "optimizer.name=adamw", "residual_head=mlp"]),
        ("dr-vae", "full", dr_cfg, epochs["dr-vae"]),
        ("dr-vae", "w/o DR", dr_cfg, epochs["dr-vae"] + ["representation=euclidean"]),
        ("dr-vae", "residual=linear", dr_cfg,
         epochs["dr-vae"] + ["residual=linear", "val_fraction=0.1", "val_by=identity"]),
        ("dr-vae", "part_swap=0.5", dr_cfg, epochs["dr-vae"] + ["part_swap=0.5"]),
        # the thesis's model ("Ours", Gu 2024 Tables 3.1-3.3): no neutral ground truth, D_ID makes the
        # identity branch neutral; "-ne-gt -id-dis" is its D_ID ablation (Table 3.5), "+ne-gt +id-dis"
        # the variant trained on each identity's neutral ("Ours+ne-gt")
        ("vae-gan", "full", cfg("vae-gan"), epochs["vae-gan"] + ["neutral_gt=false", "id_dis=true"]),
        ("vae-gan", "+ne-gt +id-dis", cfg("vae-gan"), epochs["vae-gan"] + ["neutral_gt=true", "id_dis=true"]),
        ("vae-gan", "-ne-gt -id-dis", cfg("vae-gan"), epochs["vae-gan"] + ["neutral_gt=false", "id_dis=false"]),
        ("vae-gan", "residual=linear", cfg("vae-gan"),
         epochs["vae-gan"] + ["neutral_gt=true", "id_dis=true", "residual=linear", "val_fraction=0.1",
                              "val_by=identity"]),
        ("sae-cgan", "full", cfg("sae-cgan"), epochs["sae-cgan"]),
        ("sae-cgan", "residual=linear", cfg("sae-cgan"),
         epochs["sae-cgan"] + ["residual=linear", "val_fraction=0.1", "val_by=identity"]),
        # not in the paper: the class terms train the heads only (models/sae_cgan.py, class_grad)
        ("sae-cgan", "residual=linear heads", cfg("sae-cgan"),
         epochs["sae-cgan"] + ["residual=linear", "val_fraction=0.1", "val_by=identity", "class_grad=heads"]),
    ]


PROFILES: dict[str, dict[str, Any]] = {
    # 300 vertices, 24 identities (22 training, 2 test), tiny networks, 1-3 epochs: a check that
    # every method runs in every regime, not a result.
    "quick": {"store": {"ids": 24, "decimate": 300}, "tiny": True, "train_sample": 200, "refine": 20,
              "epochs": {"coma": ["epochs=3"], "dr-vae": ["epochs=1", "augment=0"],
                         "vae-gan": ["epochs=2", "dis_pretrain_epochs=1"],
                         "sae-cgan": ["epochs=10", "gan_epochs=20"]},
              "sizes": [5, 11, 22], "sizes_store": {"ids": 24, "decimate": 300},
              "only_regimes": {"coma ae latent=8 long": []}},
    # 600 vertices (bench_dr_vae's cpu store size), fw's 150 identities (140 training, 10 test:
    # 6,580 / 470 faces), the methods' own networks (configs/*.yaml; DR-VAE configs/dr-vae-cpu.yaml),
    # 1 torch thread. Sized from the measured costs of bench_dr_vae's cpu profile (DR-VAE at ~600
    # vertices: ~11 min per epoch of all four phases over 6,580 faces, loaded machine) and the quick
    # profile: per regime about 2 min of linear models, DR-VAE 2 x ~12 min at 1 epoch per phase,
    # CoMA ~5 min, VAE-GAN 2 x ~5 min, SAE-cGAN ~5 min: ~45 min, 4 regimes ~3 h. An estimate, not
    # a measurement: the data-size curve (``sizes``) runs beside it only for the linear models and
    # CoMA (``sizes_methods``).
    # VAE-GAN: configs/vae-gan-cpu.yaml (960 faces of joint training after 640 of D_ID pretraining,
    # ~11 min per run with D_ID under load: its measured costs are in that file); the D_ID ablation
    # runs on ``corrective`` only (``only_regimes``: "method variant" -> its regimes), where the
    # mean-face expression targets are wrong by construction, and "+ne-gt +id-dis" not at all.
    "cpu": {"store": {"ids": 150, "decimate": 600}, "tiny": False, "train_sample": 500, "refine": 100,
            "epochs": {"coma": ["epochs=8"] + _ADAM, "coma-residual": ["epochs=24"] + _ADAM,
                       "coma-long": ["epochs=40"] + _ADAM + ["optimizer.schedule=cosine"],
                       "coma-residual-mlp": ["epochs=24"] + _ADAM + ["optimizer.schedule=cosine", "loss=v2v"],
                       "dr-vae": ["epochs=1", "augment=0"],
                       "vae-gan": [], "sae-cgan": ["epochs=20", "gan_epochs=40"]},
            "configs": {"vae-gan": "configs/vae-gan-cpu.yaml"},
            "only_regimes": {"vae-gan -ne-gt -id-dis": ["corrective"], "vae-gan +ne-gt +id-dis": [],
                             "coma ae latent=8 long": ["corrective"]},
            "sizes": [35, 70, 140, 560], "sizes_store": {"ids": 600, "decimate": 600},
            # the data-size curve at the cpu profile: the closed forms and the two neural rows of
            # the table that beat them on corrective expressions (CoMA's MLP head on PCA-75,
            # SAE-cGAN's heads on linear 100+30), trained for the table's number of optimiser
            # steps at every size (``sizes_steps``: epochs x 140 / N, at least 1)
            "sizes_methods": ["pca:75", "pca:130", "linear", "bilinear", "coma:residual=linear mlp",
                              "sae-cgan:residual=linear heads"], "sizes_steps": 140,
            # early stopping ends a neural run 6 epochs (at 140 identities; scaled like the
            # epochs) after its best held-out epoch: the memorising runs stop, not only restore
            "sizes_overrides": ["patience=6"]},
    # the papers' sizes: the full narrow ICT face, default epochs of every method.
    "paper": {"store": {"ids": 150}, "tiny": False, "train_sample": 1000, "refine": 100,
              "epochs": {"coma": [], "dr-vae": [], "vae-gan": [], "sae-cgan": []},
              "sizes": [35, 70, 140, 560], "sizes_store": {"ids": 600}},
}


def _say(msg: str) -> None:
    print(f"[{time.strftime('%H:%M:%S')}] {msg}", flush=True)


def _store(regime: str, profile: str, workers: int, sizes: bool = False) -> Path:
    prof = PROFILES[profile]
    options = dict(prof["sizes_store" if sizes else "store"], **REGIMES[regime])
    tag = f"lb-fw-{regime}-{profile}" + ("-sizes" if sizes else "")
    path, secs = cached_store("fw", tag=tag, workers=workers, measure=True, **options)
    if secs is not None:
        _say(f"made {path} in {secs:.0f} s")
    return path


def _n_train_ids(store: Any, split: str = "default") -> int:
    return len(np.unique(store.samples.identity[store.split(split).train]))


def _sample(store: Any, part: str, n: int, seed: int = 0, split: str = "default") -> np.ndarray:
    """A fixed seeded sample of ``n`` faces of ``split``'s ``part``."""
    idx = np.asarray(getattr(store.split(split), part))
    return np.sort(np.random.default_rng(seed).choice(idx, size=min(n, len(idx)), replace=False))


def _error(model: Any, store: Any, pick: np.ndarray, refine: int = 0) -> float:
    """Mean E_avd (mm) of ``model``'s reconstructions of the faces ``pick`` (codes refined for
    ``refine`` steps with the decoder frozen when > 0)."""
    import torch

    from facefactor.metrics.reconstruction import per_vertex_error

    ref = next(iter(model.buffers()), None)
    dtype = ref.dtype if ref is not None and ref.is_floating_point() else torch.float32
    device = ref.device if ref is not None else torch.device("cpu")
    errs = []
    was = model.training
    model.eval()
    with torch.no_grad():
        for start in range(0, len(pick), 64):
            gt = np.asarray(store.vertices[pick[start:start + 64]], dtype=np.float64)
            rec = model.decode(model.encode(torch.as_tensor(gt, dtype=dtype, device=device), refine=refine))
            errs.append(per_vertex_error(rec.detach().cpu().double().numpy(), gt).mean(axis=1))
    model.train(was)
    return float(np.concatenate(errs).mean())


def _train_error(model: Any, store: Any, n: int, seed: int = 0, refine: int = 0, split: str = "default") -> float:
    """Mean E_avd on a fixed seeded sample of ``n`` training faces of ``split``."""
    return _error(model, store, _sample(store, "train", n, seed, split), refine=refine)


def _curve_hook(store: Any, n: int = 100) -> Any:
    """The per-epoch evaluation of the learning curves: E_avd of fixed training and test samples."""
    from facefactor.train import epoch_evaluation

    train, test = _sample(store, "train", n, seed=1), _sample(store, "test", n, seed=1)

    def both(model: Any) -> dict[str, float]:
        if not (hasattr(model, "encode") and hasattr(model, "decode")):
            return {}
        return {"train_e_avd": _error(model, store, train), "test_e_avd": _error(model, store, test)}

    return epoch_evaluation(both)


def _stat(section: dict[str, Any], key: str, stat: str = "mean") -> float | None:
    value = section.get(key)
    return None if value is None else float(value[stat])


def _epochs_of(run: Path) -> int | None:
    cfg = json.loads((run / "config.json").read_text()).get("config", {})
    return int(cfg["epochs"]) if "epochs" in cfg else None


def _stage_logs(run: Path) -> list[Path]:
    """``RUN/log.csv`` and the stage logs below it, in the order the stages ran."""
    return sorted(run.rglob("log.csv"), key=lambda p: (p.stat().st_mtime_ns, str(p)))


def _first_stage(run: Path) -> tuple[int | None, int | None]:
    """(epochs run, best epoch) of the first training stage of ``run`` (CoMA's only stage,
    SAE-cGAN's ``sae``), from its checkpoints; best epoch 0 is the starting model."""
    logs = _stage_logs(run)
    if not logs:
        return None, None
    ckpt = logs[0].parent / "checkpoints"

    def epoch(name: str) -> int | None:
        path = ckpt / f"{name}.json"
        return json.loads(path.read_text())["state"]["epoch"] if path.is_file() else None

    return epoch("last"), epoch("best")


def _curves(run: Path) -> list[dict[str, Any]]:
    """Every per-epoch row of ``RUN/log.csv`` (and of the stage logs below it)."""
    out = []
    for log in _stage_logs(run):
        with log.open(newline="") as fh:
            for row in csv.DictReader(fh):
                vals = {k: float(v) for k, v in row.items() if v not in ("", None) and _is_number(v)}
                out.append({"log": str(log.relative_to(run)), **vals})
    return out


def _is_number(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def _row(regime: str, method: str, variant: str, run: Path, store: Any, n_train: int) -> dict[str, Any]:
    from facefactor.metrics.protocol import evaluate
    from facefactor.models import load_model

    cached = run / "leaderboard_eval.json"
    key = (run / "bench_key.json").read_text()
    if cached.is_file() and json.loads(cached.read_text()).get("key") == key:
        return json.loads(cached.read_text())["row"]
    model = load_model(run)
    doc = evaluate(model, store, generation=False)
    rec, dec, recog = doc["reconstruction"], doc.get("decomposition", {}), doc.get("recognition", {})
    summary = json.loads((run / "train_summary.json").read_text())
    row = {"regime": regime, "method": method, "variant": variant,
           "E_avd": _stat(rec, "e_avd"), "E_avd_med": _stat(rec, "e_avd", "median"),
           "E_avd_train": _train_error(model, store, n_train),
           "E_id": _stat(dec, "e_id"), "E_exp": _stat(dec, "e_exp"), "E_dis": _stat(dec, "e_dis"),
           "AVD_neu": _stat(dec, "avd_neu"), "rank1": recog.get("rank1"),
           "train_s": float(summary["train_time_s"]), "epochs": _epochs_of(run),
           "params": int(summary["num_parameters"])}
    cached.write_text(json.dumps({"key": key, "row": row}) + "\n")
    return row


def _refined_row(plain: dict[str, Any], run: Path, store: Any, n_train: int, steps: int) -> dict[str, Any]:
    """The evaluation-only variant ``"<variant> +refine=K"`` of a trained run: the same model, its
    test (and training-sample) faces' codes refined for K steps with the decoder frozen
    (``evaluate(..., refine=K)``). Reconstruction only: the decomposition columns are null (they
    stay the encoder's, in the plain row). Cached in ``RUN/leaderboard_eval_refine.json``."""
    from facefactor.metrics.protocol import evaluate
    from facefactor.models import load_model

    cached = run / "leaderboard_eval_refine.json"
    key = (run / "bench_key.json").read_text()
    if cached.is_file():
        doc = json.loads(cached.read_text())
        if doc.get("key") == key and doc.get("steps") == steps:
            return doc["row"]
    model = load_model(run)
    doc = evaluate(model, store, generation=False, refine=steps)
    rec = doc["reconstruction_refined"]
    row = {**plain, "variant": f"{plain['variant']} +refine={steps}",
           "E_avd": _stat(rec, "e_avd"), "E_avd_med": _stat(rec, "e_avd", "median"),
           "E_avd_train": _train_error(model, store, n_train, refine=steps),
           "E_id": None, "E_exp": None, "E_dis": None, "AVD_neu": None, "rank1": None}
    cached.write_text(json.dumps({"key": key, "steps": steps, "row": row,
                                  "seconds_per_face": rec["seconds_per_mesh"]}) + "\n")
    return row


def _plan(n_ids: int, prof: dict[str, Any]) -> list[tuple[str, str, str | None, list[str]]]:
    """The rows of a profile for a store with ``n_ids`` training identities."""
    rows = _methods(prof["epochs"], str(min(50, n_ids - 1)), prof["tiny"], prof.get("configs"))
    if not prof["tiny"]:
        # the closed forms at the code size of SAE-cGAN's (100 + 30) and VAE-GAN's (64 + 64) models,
        # so that each neural row has a linear baseline of its own latent size
        rows[3:3] = [("pca", "130", None, ["latent=130"]),
                     ("linear", "100+30", None, [f"latent_id={min(100, n_ids - 1)}", "latent_exp=30"]),
                     ("linear", "64+64", None, [f"latent_id={min(64, n_ids - 1)}", "latent_exp=64"])]
    return rows


def table(args: argparse.Namespace, runs: Path) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
    from facefactor.data import Store
    from facefactor.models import available_models

    prof = PROFILES[args.profile]
    rows, curves = [], []
    for regime in args.regimes:
        store_path = _store(regime, args.profile, args.workers)
        store = Store.open(store_path)
        for method, variant, config, overrides in _plan(_n_train_ids(store), prof):
            if method not in available_models() or (args.methods and method not in args.methods):
                continue
            if args.variants and variant not in args.variants:
                continue
            if regime not in prof.get("only_regimes", {}).get(f"{method} {variant}", [regime]):
                continue
            run = runs / regime / f"{method}-{variant.replace(' ', '_').replace('/', '')}"
            t0 = time.perf_counter()
            with _curve_hook(store):
                cached_run(method, store_path, run, config_yaml=ROOT / config if config else None,
                           overrides=overrides, retrain=args.retrain, log=_say,
                           bench_files=("leaderboard_eval.json", "leaderboard_eval_refine.json"))
            row = _row(regime, method, variant, run, store, prof["train_sample"])
            rows.append(row)
            _say(f"{regime:10s} {method:9s} {variant:15s} E_avd {row['E_avd']:.3f} (train {row['E_avd_train']:.3f}) "
                 f"train {row['train_s']:.0f} s ({time.perf_counter() - t0:.0f} s with evaluation)")
            steps = prof.get("refine", 0) if args.refine is None else args.refine
            if method in NEURAL and steps:
                t1 = time.perf_counter()
                rrow = _refined_row(row, run, store, prof["train_sample"], steps)
                rows.append(rrow)
                per_face = json.loads((run / "leaderboard_eval_refine.json").read_text())["seconds_per_face"]
                _say(f"{regime:10s} {method:9s} {rrow['variant']:15s} E_avd {rrow['E_avd']:.3f} "
                     f"(train {rrow['E_avd_train']:.3f}) refinement {per_face:.3f} s per test face "
                     f"({time.perf_counter() - t1:.0f} s with the training sample)")
            if method in NEURAL:
                curves += [{"regime": regime, "method": method, "variant": variant, **c} for c in _curves(run)]
            _write(args, "leaderboard", rows)   # after every row: a killed profile keeps its rows
            _write_curves(args, curves)
    return rows, curves


def _size_splits(store_path: Path, sizes: list[int]) -> list[str]:
    """Splits ``ntrain-N`` of the store: the first N training identities, the default test part."""
    from facefactor._atomic import atomic_path
    from facefactor.data import Store

    store = Store.open(store_path)
    default = store.split("default")
    ident = np.asarray(store.samples.identity)
    order = list(dict.fromkeys(ident[default.train]))
    path = store_path / "splits.json"
    doc = json.loads(path.read_text())
    names = []
    for n in sizes:
        if n > len(order):
            raise SystemExit(f"sizes: {n} training identities asked, the store has {len(order)}")
        name = f"ntrain-{n}"
        keep = set(order[:n])
        train = [int(i) for i in default.train if ident[i] in keep]
        if doc.get(name, {}).get("train") != train:
            doc[name] = {"train": train, "test": [int(i) for i in default.test]}
        names.append(name)
    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps(doc) + "\n")
    return names


def _same_steps(overrides: list[str], n_ref: int, n: int) -> list[str]:
    """``overrides`` with ``epochs=E`` (and ``gan_epochs``, ``patience``) scaled to ``E * n_ref / n``
    (at least 1): with N training identities the run takes about as many optimiser steps as the
    table's run on ``n_ref`` (every identity has the same expressions), so the curve compares data,
    not compute."""
    out = []
    for o in overrides:
        key, _, value = o.partition("=")
        if key in ("epochs", "gan_epochs", "patience"):
            o = f"{key}={max(1, round(int(value) * n_ref / n))}"
        out.append(o)
    return out


#: rows of the table left out of a data-size curve whose profile names no ``sizes_methods``
_SIZES_SKIP = (("dr-vae", "w/o DR"), ("vae-gan", "-ne-gt -id-dis"), ("vae-gan", "+ne-gt +id-dis"),
               ("vae-gan", "residual=linear"), ("sae-cgan", "residual=linear"), ("coma", "residual=linear mlp"),
               ("sae-cgan", "residual=linear heads"))


def sizes(args: argparse.Namespace, runs: Path) -> list[dict[str, Any]]:
    from facefactor.data import Store
    from facefactor.metrics.protocol import evaluate
    from facefactor.models import load_model

    prof = PROFILES[args.profile]
    rows = []
    for regime in [r for r in ("detailed", "manifold") if r in args.regimes]:
        store_path = _store(regime, args.profile, args.workers, sizes=True)
        names = _size_splits(store_path, prof["sizes"])
        store = Store.open(store_path)
        for n, split in zip(prof["sizes"], names):
            for method, variant, config, overrides in _plan(n, prof):
                if args.methods and method not in args.methods:
                    continue
                if "sizes_methods" in prof:   # the profile names its rows ("method" or "method:variant")
                    if not {method, f"{method}:{variant}"} & set(prof["sizes_methods"]):
                        continue
                elif method == "pca" or (method, variant) in _SIZES_SKIP:
                    continue
                if method in NEURAL:
                    overrides = overrides + prof.get("sizes_overrides", [])
                if "sizes_steps" in prof:
                    overrides = _same_steps(overrides, prof["sizes_steps"], n)
                # one folder per (method, variant): the variants of a method must not share a run
                slug = variant.replace(" ", "_").replace("/", "")
                run = runs / f"{regime}-sizes" / f"{method}-{slug}-n{n}"
                cached_run(method, store_path, run, config_yaml=ROOT / config if config else None,
                           overrides=overrides, split=split, retrain=args.retrain, log=_say)
                doc = evaluate(load_model(run), store, split=split, generation=False)
                summary = json.loads((run / "train_summary.json").read_text())
                rows.append({"regime": regime, "method": method, "variant": variant, "n_train_ids": n,
                             "epochs": _epochs_of(run), **dict(zip(("epochs_run", "best_epoch"), _first_stage(run))),
                             "E_avd": _stat(doc["reconstruction"], "e_avd"),
                             "E_avd_train": _train_error(load_model(run), store, prof["train_sample"], split=split),
                             "train_s": float(summary["train_time_s"])})
                _say(f"sizes {regime} {method} n={n}: E_avd {rows[-1]['E_avd']:.3f}")
                _write(args, "leaderboard_sizes", rows, name="sizes")
    return rows


def _floors(args: argparse.Namespace) -> dict[str, Any]:
    from facefactor.data import Store

    out = {}
    for regime in args.regimes:
        path = CACHE / f"lb-fw-{regime}-{args.profile}"
        if (path / "meta.json").is_file():
            out[regime] = Store.open(path).meta["provenance"]["generator"].get("regime_report")
    return out


def _merged(experiment: str, rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """``rows`` over the rows already in ``bench/results/<experiment>.json`` with other (regime, method,
    variant) keys, so that a profile completed in parts (``--regimes`` / ``--methods`` subsets) keeps
    the rows of its earlier parts."""
    path = ROOT / "bench" / "results" / f"{experiment}.json"
    try:
        old = json.loads(path.read_text()).get("rows", [])
    except (OSError, ValueError):
        old = []
    key = lambda r: (r.get("regime"), r.get("method"), r.get("variant"), r.get("n_train_ids"))  # noqa: E731
    new = {key(r) for r in rows}
    return [r for r in old if key(r) not in new] + list(rows)


def _write(args: argparse.Namespace, what: str, rows: list[dict[str, Any]], name: str | None = None) -> None:
    from facefactor.bench_results import write_result

    experiment = f"{what}_{args.profile}" if name is None else f"leaderboard_{args.profile}_{name}"
    rows = _merged(experiment, rows)
    write_result(experiment, rows, params={"profile": args.profile, "sizes": PROFILES[args.profile],
                                           "regimes": args.regimes, "threads": args.threads,
                                           "regime_floors": _floors(args)},
                 wall_time_s=time.perf_counter() - args.t0,
                 columns=COLUMNS if what == "leaderboard" else None,
                 notes="E_* in mm on the test identities of the fw preset's default split; E_avd_train on a "
                       "fixed sample of training faces; null: the metric does not apply to the method",
                 out_dir=ROOT / "bench" / "results")


def figures(profile: str, out_dir: Path) -> list[Path]:
    """SVG figures of the learning curves and the data-size curve from the results JSON."""
    from facefactor.viz.report import line_chart_svg

    written = []
    res = ROOT / "bench" / "results"
    curves_path = res / f"leaderboard_{profile}_curves.json"
    if curves_path.is_file():
        rows = json.loads(curves_path.read_text())["rows"]
        for regime in dict.fromkeys(r["regime"] for r in rows):
            series, dashed = [], []
            for key in dict.fromkeys((r["method"], r["variant"]) for r in rows if r["regime"] == regime):
                mine = [r for r in rows if r["regime"] == regime and (r["method"], r["variant"]) == key]
                for col, is_train in (("eval/test_e_avd", False), ("eval/train_e_avd", True)):
                    pts = [r[col] for r in mine if col in r]
                    if pts:
                        series.append((f"{key[0]} {key[1]} {'train' if is_train else 'test'}",
                                       list(range(1, len(pts) + 1)), pts))
                        dashed.append(is_train)
            if series:
                path = out_dir / f"leaderboard_{profile}_curves_{regime}.svg"
                path.write_text(line_chart_svg(series, xlabel="epoch (all stages)", ylabel="E_avd (mm)",
                                               width=640, height=360, dashed=dashed) + "\n")
                written.append(path)
    sizes_path = res / f"leaderboard_{profile}_sizes.json"
    if sizes_path.is_file():
        rows = json.loads(sizes_path.read_text())["rows"]
        for regime in dict.fromkeys(r["regime"] for r in rows):
            series = []
            for key in dict.fromkeys((r["method"], r["variant"]) for r in rows if r["regime"] == regime):
                mine = sorted((r for r in rows if r["regime"] == regime and (r["method"], r["variant"]) == key),
                              key=lambda r: r["n_train_ids"])
                series.append((f"{key[0]} {key[1]}", [r["n_train_ids"] for r in mine], [r["E_avd"] for r in mine]))
            path = out_dir / f"leaderboard_{profile}_sizes_{regime}.svg"
            path.write_text(line_chart_svg(series, xlabel="training identities", ylabel="held-out E_avd (mm)",
                                           width=560, height=340) + "\n")
            written.append(path)
    return written


def _write_curves(args: argparse.Namespace, curves: list[dict[str, Any]]) -> None:
    from facefactor.bench_results import write_result

    runs = {(c["regime"], c["method"], c["variant"]) for c in curves}
    path = ROOT / "bench" / "results" / f"leaderboard_{args.profile}_curves.json"
    try:  # keep the curves of the runs of earlier parts (--regimes / --methods subsets)
        old = [c for c in json.loads(path.read_text()).get("rows", [])
               if (c.get("regime"), c.get("method"), c.get("variant")) not in runs]
    except (OSError, ValueError):
        old = []
    curves = old + list(curves)
    write_result(f"leaderboard_{args.profile}_curves", curves, params={"profile": args.profile},
                 wall_time_s=time.perf_counter() - args.t0,
                 notes="per-epoch rows of every neural run's log.csv files (stages in order): train/* losses, "
                       "eval/train_e_avd and eval/test_e_avd (E_avd in mm of 100 fixed training and 100 fixed "
                       "test faces after every epoch)",
                 out_dir=ROOT / "bench" / "results")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_common_flags(ap, sorted(PROFILES), experiments=EXPERIMENTS)
    ap.add_argument("--regimes", default=",".join(REGIMES), help="comma-separated subset of the regimes")
    ap.add_argument("--methods", default="", help="comma-separated subset of the methods (default: all)")
    ap.add_argument("--variants", default="", help="comma-separated subset of the variants, e.g. "
                    "'residual=linear,ae' (default: all of the selected methods)")
    ap.add_argument("--refine", type=int, default=None, metavar="K",
                    help="steps of the '+refine=K' rows of the neural runs (default: the profile's; 0: none)")
    args = ap.parse_args()
    args.t0 = time.perf_counter()
    args.regimes = [r for r in args.regimes.split(",") if r]
    args.methods = [m for m in args.methods.split(",") if m]
    args.variants = [v for v in args.variants.split(",") if v]
    apply_threads(args.threads)
    runs = args.runs or CACHE / f"leaderboard-{args.profile}"
    wanted = selected(args.experiments, EXPERIMENTS)
    from facefactor.bench_results import format_table

    if "table" in wanted:
        rows, curves = table(args, runs)
        print(format_table(rows, COLUMNS))
    if "sizes" in wanted:
        rows = sizes(args, runs)
        print(format_table(rows))
    if "figures" in wanted:
        out_dir = ROOT / "docs" / "figures"
        out_dir.mkdir(parents=True, exist_ok=True)
        for path in figures(args.profile, out_dir):
            print(f"wrote {path}")
    print(f"wall time {time.perf_counter() - args.t0:.0f} s")


if __name__ == "__main__":
    main()
