"""Reproducible training runs: seeds fixed, the exact command and data recorded, a JSON log.

A run writes its weights to `-o PATH` and, beside them, `PATH.run.json`: the command line, the
mapdb version and git commit, torch version and thread count, seeds, every source file with its
sha256, the pair and training confs, and one entry per epoch (training loss, validation
metrics), rewritten after each epoch so an interrupted run keeps its log. The weights file holds
{"conf", "state_dict", "run"} and loads through `mapdb.models.sascm.load` like any head.
"""

from __future__ import annotations

import json
import logging
import platform
import subprocess
import sys
import time
from dataclasses import asdict
from pathlib import Path
from typing import Optional, Sequence

import numpy as np

from mapdb.errors import InputError
from mapdb.train import pairs as pairs_mod

logger = logging.getLogger(__name__)


def git_commit() -> Optional[str]:
    try:
        out = subprocess.run(["git", "rev-parse", "HEAD"], cwd=Path(__file__).resolve().parent,
                             capture_output=True, text=True, timeout=5)
        return out.stdout.strip() or None
    except (OSError, subprocess.SubprocessError):
        return None


def describe_places(places: Sequence[pairs_mod.Place]) -> list[dict]:
    from mapdb.weights import file_sha256

    return [{"name": p.name, "frac": list(p.frac),
             "dates": [{"path": str(d), "sha256": file_sha256(d)} for d in p.dates]}
            for p in places]


class RunLog:
    """The JSON record of one run, rewritten on every `add`."""

    def __init__(self, path: Path, record: dict) -> None:
        self.path = Path(path)
        self.record = {**record, "epochs": []}
        self.t0 = time.perf_counter()
        self.write()

    def add(self, entry: dict) -> None:
        self.record["epochs"].append(entry)
        self.write()

    def finish(self, **extra) -> None:
        import resource

        cpu = resource.getrusage(resource.RUSAGE_SELF)
        self.record.update(extra, wall_seconds=round(time.perf_counter() - self.t0, 1),
                           process_cpu_seconds=round(cpu.ru_utime + cpu.ru_stime, 1))
        self.write()

    def write(self) -> None:
        tmp = self.path.with_suffix(self.path.suffix + ".tmp")
        tmp.write_text(json.dumps(self.record, indent=1, default=str))
        tmp.replace(self.path)


def base_record(kind: str, seed: int, command: Optional[Sequence[str]] = None) -> dict:
    import torch

    from mapdb import __version__

    return {"kind": kind, "command": list(command if command is not None else sys.argv),
            "mapdb": __version__, "git_commit": git_commit(), "torch": torch.__version__,
            "torch_threads": torch.get_num_threads(), "python": platform.python_version(),
            "seed": seed, "started_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}


def seed_all(seed: int) -> None:
    import random

    import torch

    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)


def _start(output: Path, overwrite: bool, seed: int, sources: Sequence[str],
           val_sources: Sequence[str], data_root: Optional[Path]):
    """(output, training places, validation places) of a run about to start: the output is
    refused when it exists (unless `overwrite`), every random generator seeded."""
    output = Path(output)
    if output.exists() and not overwrite:
        raise InputError(f"{output} exists; pass --overwrite to replace it")
    seed_all(seed)
    places = pairs_mod.resolve_sources(sources, data_root)
    val_places = pairs_mod.resolve_sources(val_sources, data_root) if val_sources else []
    return output, places, val_places


def cached_dataset(places, conf: pairs_mod.PairConf, backbone, backbone_sha: str, seed: int,
                   cache_dir: Optional[Path]) -> pairs_mod.Dataset:
    """`pairs.build_dataset`, reused from `cache_dir` when the same places, conf, seed and
    backbone made it before."""
    key = pairs_mod.dataset_key(places, conf, seed, backbone_sha)
    path = Path(cache_dir) / f"pairs-{key}.npz" if cache_dir else None
    if path is not None and path.is_file():
        logger.info("pairs from cache %s", path)
        return pairs_mod.Dataset.load(path)
    t = time.perf_counter()
    ds = pairs_mod.build_dataset(places, conf, backbone, seed)
    ds.info["build_seconds"] = round(time.perf_counter() - t, 1)
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        ds.save(path)
    return ds


def train_sascm(sources: Sequence[str], output: Path, val_sources: Sequence[str] = (),
                pair_conf: Optional[pairs_mod.PairConf] = None, train_conf=None,
                preset: str = "xfeat", weights: Optional[Path] = None,
                cache_dir: Optional[Path] = None, data_root: Optional[Path] = None,
                overwrite: bool = False, init: Optional[Path] = None,
                command: Optional[Sequence[str]] = None) -> dict:
    """`mapdb train sascm`: pairs from `sources` (validation from `val_sources`), a fresh head
    (or `init`) trained on the frozen backbone `preset`'s dense features, saved to `output`
    with its run record at `output`.run.json. Returns the run record."""
    import torch

    from mapdb import extract
    from mapdb.models import sascm as sascm_model
    from mapdb.train import sascm

    pair_conf = pair_conf or pairs_mod.PairConf()
    train_conf = train_conf or sascm.TrainConf()
    output, places, val_places = _start(output, overwrite, train_conf.seed, sources,
                                        val_sources, data_root)
    overlap = {str(d) for p in places for d in p.dates} & {str(d) for p in val_places
                                                          for d in p.dates}
    if overlap and any(p.frac == (0.0, 0.0, 1.0, 1.0) for p in val_places):
        logger.warning("validation shares files with training: %s", sorted(overlap))
    backbone, info = extract.load_backbone(preset, weights)
    sha = info["weights_sha256"] or "random"
    t0 = time.perf_counter()
    train_ds = cached_dataset(places, pair_conf, backbone, sha, train_conf.seed, cache_dir)
    val_ds = cached_dataset(val_places, pair_conf, backbone, sha, train_conf.seed + 1,
                            cache_dir) if val_places else None
    data_seconds = round(time.perf_counter() - t0, 1)
    head = sascm_model.load(init, pretrained=True) if init else \
        sascm.identity_init(sascm_model.load(pretrained=False), seed=train_conf.seed)
    rec = base_record("sascm", train_conf.seed, command)
    rec.update(backbone=info, data={"train": describe_places(places),
                                    "val": describe_places(val_places),
                                    "train_pairs": train_ds.info, "val_pairs":
                                    val_ds.info if val_ds is not None else None},
               pair_conf=asdict(pair_conf), train_conf=asdict(train_conf), head_conf=head.conf,
               data_seconds=data_seconds)
    log = RunLog(output.with_name(output.name + ".run.json"), rec)
    t1 = time.perf_counter()
    entries = sascm.train(head, train_ds, val_ds, train_conf, log=log.add)
    train_seconds = round(time.perf_counter() - t1, 1)
    final = {}
    if val_ds is not None:  # the whole validation set, trained head vs training-free SoftMNN
        final = {"trained": sascm.evaluate(val_ds, head),
                 "training_free": sascm.evaluate(val_ds, None)}
        groups = sorted({g.split(":")[0] for g in val_ds.group})
        for g in groups if len(groups) > 1 else []:
            sub = _subset(val_ds, np.array([s.split(":")[0] == g for s in val_ds.group]))
            final[g] = {"trained": sascm.evaluate(sub, head),
                        "training_free": sascm.evaluate(sub, None)}
    output.parent.mkdir(parents=True, exist_ok=True)
    torch.save({"conf": head.conf, "state_dict": head.state_dict(),
                "run": {"steps": entries[-1]["step"], "train_seconds": train_seconds,
                        "seed": train_conf.seed}}, output)
    log.finish(train_seconds=train_seconds, steps=entries[-1]["step"], validation=final,
               output=str(output))
    return log.record


def _subset(ds: pairs_mod.Dataset, keep: np.ndarray) -> pairs_mod.Dataset:
    return pairs_mod.Dataset(ds.frames, ds.tiles, ds.pair_frame[keep], ds.pair_tile[keep],
                             ds.label[keep], ds.truth[keep], ds.group[keep], ds.info)


def train_fine(sources: Sequence[str], output: Path, val_sources: Sequence[str] = (),
               n_pairs: int = 200, n_val: int = 40, warp_conf=None, train_conf=None,
               data_root: Optional[Path] = None, overwrite: bool = False,
               command: Optional[Sequence[str]] = None) -> dict:
    """`mapdb train fine`: the official XFeat network fine-tuned on synthetic warps (and
    cross-date pairs) of `sources`, validated on warps of `val_sources` (with the official
    weights' metrics at step 0); saved to `output` (an XFeat state dict, strict-loadable) with
    `output`.run.json. Returns the run record."""
    import torch

    from mapdb.models import xfeat
    from mapdb.train import fine

    warp_conf = warp_conf or fine.WarpConf()
    train_conf = train_conf or fine.FineTrainConf()
    output, places, val_places = _start(output, overwrite, train_conf.seed, sources,
                                        val_sources, data_root)
    rng = np.random.default_rng(train_conf.seed)
    t0 = time.perf_counter()
    crops = fine.map_crops(places, max(1, n_pairs // 4), warp_conf, rng)
    if not crops:
        raise InputError(f"no {warp_conf.crop_px} px crops fit the sources; give larger GeoTIFFs")
    train_pairs = fine.make_pairs(crops, n_pairs, warp_conf, rng)
    val_pairs = []
    if val_places:
        vrng = np.random.default_rng(train_conf.seed + 1)
        vcrops = fine.map_crops(val_places, max(1, n_val // 2), warp_conf, vrng)
        val_pairs = fine.make_pairs(vcrops, n_val, warp_conf, vrng) if vcrops else []
    model = xfeat.load(pretrained=True)
    rec = base_record("fine", train_conf.seed, command)
    rec.update(data={"train": describe_places(places), "val": describe_places(val_places),
                     "train_pairs": len(train_pairs), "val_pairs": len(val_pairs)},
               warp_conf=asdict(warp_conf), train_conf=asdict(train_conf),
               data_seconds=round(time.perf_counter() - t0, 1))
    log = RunLog(output.with_name(output.name + ".run.json"), rec)
    t1 = time.perf_counter()
    entries = fine.train(model, train_pairs, val_pairs, train_conf, log=log.add)
    output.parent.mkdir(parents=True, exist_ok=True)
    torch.save(model.state_dict(), output)
    kept = next((e["step"] for e in entries if e.get("kept")), entries[-1]["step"])
    log.finish(train_seconds=round(time.perf_counter() - t1, 1), steps=entries[-1]["step"],
               kept_step=kept, output=str(output))
    return log.record


def validate_head(head_path: Optional[Path], val_sources: Sequence[str],
                  pair_conf: Optional[pairs_mod.PairConf] = None, seed: int = 0,
                  preset: str = "xfeat", cache_dir: Optional[Path] = None,
                  data_root: Optional[Path] = None) -> dict:
    """Trained head (`head_path`) vs the training-free path on the validation pairs a
    `train_sascm` run with the same seed and pair conf used (from `cache_dir` when cached):
    whole set and per place."""
    from mapdb import extract
    from mapdb.models import sascm as sascm_model
    from mapdb.train import sascm

    places = pairs_mod.resolve_sources(val_sources, data_root)
    backbone, info = extract.load_backbone(preset)
    ds = cached_dataset(places, pair_conf or pairs_mod.PairConf(), backbone,
                        info["weights_sha256"] or "random", seed + 1, cache_dir)
    head = sascm_model.load(head_path) if head_path else None
    out = {"all": {"trained": sascm.evaluate(ds, head) if head else None,
                   "training_free": sascm.evaluate(ds, None)}}
    for g in sorted({s.split(":")[0] for s in ds.group}):
        sub = _subset(ds, np.array([s.split(":")[0] == g for s in ds.group]))
        out[g] = {"trained": sascm.evaluate(sub, head) if head else None,
                  "training_free": sascm.evaluate(sub, None)}
    return out
