"""`pipelines run train`: one model (the diffusion planner, or the BC-MLP baseline) trained on
the features and latents artifacts.

Inputs: the newest latents artifact (or `--from latents@FP`), the features and pca
artifacts it was built from. Trains on the `training` split's samples (by default those
whose 80 future steps are all valid: the latents of the others encode interpolated or held
positions), validates on a fixed set of `validation` samples with fixed (t, noise) draws.
Checkpoints go to the artifact's staging folder, so a killed run resumes from the latest
one. The artifact holds `best.pt` (lowest validation loss), `last.pt` (the full final
state), `metrics.jsonl`, `loss_curve.png` and, when tensorboard is installed, `tensorboard/`.

Several processes: `torchrun --nproc-per-node N -m pipelines run train ...` (and torchrun's
rendezvous options across machines). Every rank reads the artifacts; rank 0 alone takes the
artifact's lock, writes checkpoints, metrics and the artifact, and tells the others (a
broadcast) whether the artifact was a cache hit and when it is committed. The fingerprint
does not depend on the number of processes (the global batch is train.batch_size whatever
it is); the manifest's counts record world_size and backend. Under `torchrun ... pipelines
run all` (or `data`, `evaluate`) the other stages run in rank 0 alone (pipelines.ranks).
"""

from __future__ import annotations

import json
import logging
import tempfile
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
import zarr

from latent.codec import TrajectoryCodec
from latent.torch_codec import TorchTrajectoryCodec
from models.checkpoint import CheckpointError
from models.config import ModelConfig, TrainConfig, preset
from models import distributed
from models.data import gather_rows, load_split_data, map_memory_budget
from models.inputs import input_statistics
from models.networks import InputShapes, build_model, parameter_count
from models.train import BEST, LATEST, Trainer
from pipelines import selection
from pipelines.artifacts import ArtifactWriter, Manifest
from pipelines.config import ConfigError
from pipelines.stages import latents as latents_stage
from pipelines.stages import pca as pca_stage
from pipelines.stages import samples
from pipelines.stages.base import RunContext, StageError, build_artifact

STAGE = "train"
SCHEMA_VERSION = 1
TRAIN_SPLIT, VAL_SPLIT = "training", "validation"
log = logging.getLogger("pipelines")

VARIANTS = {
    "diffusion_route": {"model": "diffusion", "goal": "route"},
    "diffusion_endpoint": {"model": "diffusion", "goal": "endpoint"},
    "bc_mlp": {"model": "bc_mlp", "goal": "route"},
}
"""The models the evaluate stage's experiments use (`pipelines run all` trains them all)."""


def resolve_config(section: dict[str, Any]) -> dict[str, Any]:
    """[train] -> the full resolved configuration (the preset expanded, overrides applied)."""
    model, train = preset(section["preset"], section["model"], section["goal"],
                          section["goal_dropout"])
    overrides = {k: section[k] for k in ("steps", "batch_size", "checkpoint_every",
                                         "noise_draws") if section[k] > 0}
    if section["ema_decay"] >= 0:
        overrides["ema_decay"] = section["ema_decay"]
    if section["prediction"] != "preset":
        model = replace(model, prediction=section["prediction"])
    if section["latent_scale"] > 0:
        model = replace(model, latent_scale=section["latent_scale"])
    if section["metre_weighting"] >= 0:
        model = replace(model, metre_weighting=section["metre_weighting"])
    train = TrainConfig.from_dict({**train.to_dict(), **overrides, "seed": section["seed"],
                                   "precision": section["precision"]})
    if train.val_every > train.steps:
        train = TrainConfig.from_dict({**train.to_dict(), "val_every": train.steps})
    return {"preset": section["preset"], "model": model.to_dict(), "train": train.to_dict(),
            "complete_only": section["complete_only"], "device": section["device"],
            "compile": section["compile"]}


def run_variants(ctx: RunContext, variants: dict[str, dict[str, str]] | None = None
                 ) -> list[tuple[Manifest, bool]]:
    """Train every variant (default: VARIANTS, what the evaluate experiments need), each the
    [train] table with its model and goal overridden."""
    results = []
    for over in (variants or VARIANTS).values():
        section = {**ctx.section(STAGE), **over}
        results.append(run(replace(ctx, config={**ctx.config, STAGE: section})))
    return results


def check_config(section: dict[str, Any]) -> None:
    try:
        resolve_config(section)
    except ValueError as e:
        raise ConfigError(f"train: {e}") from None


def upstream(ctx: RunContext) -> tuple[Manifest, Manifest, Manifest]:
    """(latents, features, pca) manifests to train on; a one-line error when they disagree."""
    store = ctx.store
    if "latents" not in ctx.upstream and samples.FEATURES_STAGE in ctx.upstream:
        features = ctx.upstream_manifest(samples.FEATURES_STAGE)
        built = [m for m in store.list_stage(latents_stage.STAGE)
                 if m.inputs.get(samples.FEATURES_STAGE) == features.fingerprint]
        if not built:
            raise StageError(f"{features.ref} has no latents artifact: run `pipelines run "
                             f"stats`, `pca` and `latents` on it first")
        lat = built[-1]
    else:
        lat = ctx.upstream_manifest(latents_stage.STAGE)
    features = samples.features_of(store, lat)
    pca = store.resolve(f"{pca_stage.STAGE}@{lat.inputs[pca_stage.STAGE]}")
    if pca_stage.STAGE in ctx.upstream:
        chosen = ctx.upstream_manifest(pca_stage.STAGE)
        if chosen.fingerprint != pca.fingerprint:
            raise StageError(f"{lat.ref} was encoded with {pca.ref}, not {chosen.ref}: run "
                             f"`pipelines run latents --from {chosen.ref}` first")
    if samples.FEATURES_STAGE in ctx.upstream:
        chosen = ctx.upstream_manifest(samples.FEATURES_STAGE)
        if chosen.fingerprint != features.fingerprint:
            raise StageError(f"{lat.ref} was built from {features.ref}, not {chosen.ref}")
    return lat, features, pca


def _device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cuda" and not torch.cuda.is_available():
        raise StageError("train.device = 'cuda' but no CUDA device is available")
    return torch.device(name)


def join_ranks(section: dict[str, Any]) -> tuple[distributed.Dist, torch.device]:
    """This process's rank (joining torchrun's process group where there are several, with
    the backend of the device [train] names) and its device. The same call in every stage
    and in `pipelines run`: the group is made once."""
    config = resolve_config(section)
    return distributed.init(distributed.from_env(), _device(config["device"]),
                            section["dist_timeout_s"])


def _latents(ctx: RunContext, lat: Manifest, split: str) -> tuple[np.ndarray, np.ndarray]:
    root = ctx.store.path(latents_stage.STAGE, lat.fingerprint) / latents_stage.STORE
    group = zarr.open_group(root / split, mode="r")
    return np.asarray(group["z_norm"][...]), np.asarray(group["complete"][...])


def load_data(ctx: RunContext, lat: Manifest, features: Manifest, split: str,
              model: ModelConfig, complete_only: bool, keep: np.ndarray | None = None,
              map_budget: int | None = None, spill_dir: str | None = None):
    """(SplitData, number excluded as incomplete) of one split; ``keep``: (N,) bool, the
    samples of a selection (None: all); the map in memory when it fits `map_budget` bytes
    (None: models.data.map_memory_budget())."""
    z, complete = _latents(ctx, lat, split)
    group = samples.open_split(ctx.store, features, split)
    select = complete if complete_only else np.ones(len(z), bool)
    keep = np.ones(len(z), bool) if keep is None else keep
    select = select & keep
    data = load_split_data(group, z, select, model.num_map_polylines, map_budget, spill_dir)
    return data, int(keep.sum() - select.sum())  # excluded among the kept samples


def _stats_arrays(data) -> dict[str, np.ndarray]:
    n = min(len(data), 50_000)
    arrays = {k: v[:n] for k, v in data.small.items()}
    if data.map_in_memory is not None:
        arrays["map"], arrays["map_valid"] = (a[:n] for a in data.map_in_memory)
    else:
        p = data.num_map_polylines or data.map_group["map"].shape[1]
        rows = data.rows[:n]
        arrays["map"] = gather_rows(data.map_group["map"], rows, p)
        arrays["map_valid"] = gather_rows(data.map_group["map_valid"], rows, p)
    return arrays


def run(ctx: RunContext) -> tuple[Manifest, bool]:
    section = ctx.section(STAGE)
    config = resolve_config(section)
    lat, features, pca = upstream(ctx)
    inputs = {latents_stage.STAGE: lat.fingerprint, samples.FEATURES_STAGE: features.fingerprint,
              pca_stage.STAGE: pca.fingerprint}
    names = samples.splits(ctx.store, features)
    if TRAIN_SPLIT not in names:
        raise StageError(f"{features.ref} has no {TRAIN_SPLIT!r} split (it has {names})")
    chosen = selection.resolve(ctx.store, section.get("selection", ""), features,
                               "train.selection")
    if chosen is not None:
        inputs[selection.STAGE] = chosen[0].fingerprint
    place, device = join_ranks(section)
    job = _Job(ctx, section, config, lat, features, pca, names, place, device,
               None if chosen is None else chosen[1])
    if not place.is_main:
        return _follow(job, inputs)
    started = []

    def build(writer: ArtifactWriter) -> dict:
        started.append(True)
        return _train(job, writer)

    manifest, hit = build_artifact(ctx, STAGE, SCHEMA_VERSION, config, inputs, build)
    if not started:      # a cache hit: nothing was trained, the other ranks return too
        distributed.broadcast({"hit": manifest.fingerprint}, place)
    else:
        distributed.broadcast({"done": manifest.fingerprint}, place)
    return manifest, hit


@dataclass(frozen=True)
class _Job:
    ctx: RunContext
    section: dict[str, Any]
    config: dict[str, Any]
    lat: Manifest
    features: Manifest
    pca: Manifest
    names: list[str]
    place: distributed.Dist
    device: torch.device
    rows: Any = None               # the selection's rows (None: every sample)


def _keep(rows, split: str, features: Manifest, required: bool) -> np.ndarray | None:
    """The selection's mask of a split (None: no selection, or none of its samples is in
    that split and ``required`` is false: the whole split is used)."""
    if rows is None:
        return None
    n = int(features.counts.get("samples_by_split", {}).get(split, 0))
    mask = selection.split_mask(rows, split, n)
    if not mask.any():
        if required:
            raise StageError(f"train.selection has no {split!r} sample of {features.ref}")
        return None
    return mask


def _follow(job: _Job, inputs: dict[str, str]) -> tuple[Manifest, bool]:
    """A rank other than 0: train beside rank 0 (writing nothing) unless it found the
    artifact committed; return the artifact rank 0 committed."""
    message = distributed.broadcast(None, job.place)
    if "train" in message:
        _fit(job, Path(message["train"]))
        message = distributed.broadcast(None, job.place)
    fp = message.get("hit") or message["done"]
    return job.ctx.store.load_manifest(STAGE, fp), "hit" in message


@dataclass
class _Fitted:
    trainer: Trainer
    result: Any
    mcfg: ModelConfig
    n_params: int
    train_samples: int
    excluded: int
    val_samples: int
    val_excluded: int


def _fit(job: _Job, ckpt_dir: Path, on_metrics=None) -> _Fitted:
    """Load the data, build the model and train it (every rank)."""
    ctx, config, place = job.ctx, job.config, job.place
    mcfg = ModelConfig.from_dict(config["model"])
    tcfg = TrainConfig.from_dict(config["train"])
    codec = TrajectoryCodec.load(ctx.store.path(pca_stage.STAGE, job.pca.fingerprint)
                                 / pca_stage.CODEC_DIR)
    if codec.n_components != mcfg.latent_dim:
        raise StageError(f"{job.pca.ref} has {codec.n_components} components; the model "
                         f"expects {mcfg.latent_dim}")
    budget = map_memory_budget(job.section["map_memory_share"], place.local_world_size)
    spill = job.section["map_spill_dir"]
    spill = None if spill == "none" else (spill or tempfile.gettempdir())
    train, excluded = load_data(ctx, job.lat, job.features, TRAIN_SPLIT, mcfg,
                                config["complete_only"],
                                _keep(job.rows, TRAIN_SPLIT, job.features, True), budget,
                                spill)
    if len(train) == 0:
        raise StageError(f"{job.features.ref}: zero training samples ({excluded} excluded as "
                         f"incomplete futures; set train.complete_only = false to use them)")
    val, val_excluded = (load_data(ctx, job.lat, job.features, VAL_SPLIT, mcfg, True,
                                   _keep(job.rows, VAL_SPLIT, job.features, False), budget,
                                   spill)
                         if VAL_SPLIT in job.names and place.is_main else (None, 0))
    map_shape = samples.open_split(ctx.store, job.features, TRAIN_SPLIT)["map"].shape
    shapes = InputShapes(map_points=int(map_shape[2]), map_channels=int(map_shape[3]))
    torch.manual_seed(tcfg.seed)
    model = build_model(mcfg, shapes, input_statistics(_stats_arrays(train), mcfg.goal,
                                                       mcfg.num_map_polylines),
                        (codec.isotropic.min, codec.isotropic.max), codec.metres_per_unit())
    n_params = parameter_count(model)
    if place.is_main:
        log.info("train: %s/%s, %s configuration, %d parameters, %d training samples "
                 "(%d excluded: incomplete future), %d validation samples, device %s, "
                 "%d process(es)%s, map %s", mcfg.model, mcfg.goal, config["preset"],
                 n_params, len(train), excluded, 0 if val is None else len(val), job.device,
                 place.world_size, f" ({place.backend})" if place.enabled else "",
                 "spilled to a local uncompressed file" if train.map_spilled else
                 "in memory" if train.map_in_memory is not None else "streamed")
    lineage = {"features": job.features.fingerprint, "latents": job.lat.fingerprint,
               "pca": job.pca.fingerprint}
    trainer = Trainer(model, mcfg, tcfg, train, val, ckpt_dir,
                      TorchTrajectoryCodec.from_codec(codec, dtype=torch.float64), shapes,
                      lineage, config["preset"], job.device, on_metrics, place=place,
                      compile_model=config["compile"], prefetch=job.section["prefetch"])
    try:
        result = trainer.run()
    except CheckpointError as e:
        raise StageError(str(e)) from None
    return _Fitted(trainer, result, mcfg, n_params, len(train), excluded,
                   0 if val is None else len(val), val_excluded)


def _train(job: _Job, writer: ArtifactWriter) -> dict:
    """Rank 0: train (with the other ranks) into the staging folder, write the artifact."""
    ckpt_dir = writer.partial_path("checkpoints")
    metrics_path = writer.partial_path("metrics.jsonl")
    if not (ckpt_dir / LATEST).exists():
        metrics_path.unlink(missing_ok=True)
    distributed.broadcast({"train": str(ckpt_dir)}, job.place)

    def on_metrics(record: dict) -> None:
        with open(metrics_path, "a") as f:
            f.write(json.dumps(record) + "\n")

    fitted = _fit(job, ckpt_dir, on_metrics)
    result, mcfg, config = fitted.result, fitted.mcfg, job.config
    out = writer.out_dir
    (out / BEST).write_bytes((ckpt_dir / BEST).read_bytes())
    (out / "last.pt").write_bytes((ckpt_dir / LATEST).read_bytes())
    with open(out / "metrics.jsonl", "w") as f:
        for record in result.history:
            f.write(json.dumps(record) + "\n")
    _figures(result.history, out, f"{mcfg.model}/{mcfg.goal} ({config['preset']})")
    rates = [r["samples_per_s"] for r in result.history[1:]] or \
        [r["samples_per_s"] for r in result.history]
    last = result.history[-1] if result.history else {}
    place = job.place
    return {"model": mcfg.model, "goal": mcfg.goal, "preset": config["preset"],
            "parameters": fitted.n_params, "steps": result.step,
            "train_samples": fitted.train_samples, "excluded_incomplete": fitted.excluded,
            "val_samples": fitted.val_samples, "val_excluded_incomplete": fitted.val_excluded,
            "final_loss": last.get("loss"), "final_val_loss": last.get("val_loss"),
            "best_val_loss": result.best_val_loss,
            "median_samples_per_s": float(np.median(rates)) if rates else None,
            "resumed_from_step": result.resumed_from, "device": str(job.device),
            "world_size": place.world_size, "backend": place.backend,
            "precision": fitted.trainer.precision,
            "map_in_memory": fitted.trainer.train.map_in_memory is not None
            and not fitted.trainer.train.map_spilled,
            "map_spilled": fitted.trainer.train.map_spilled}


def _figures(history: list[dict], out: Path, title: str) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    ax.plot([r["step"] for r in history], [r["loss"] for r in history], label="training")
    val = [(r["step"], r["val_loss"]) for r in history if r.get("val_loss") is not None]
    if val:
        ax.plot(*zip(*val), "o-", label="validation (fixed t, noise)")
    ax.set_xlabel("step")
    ax.set_ylabel("loss")
    ax.set_yscale("log")
    ax.set_title(title)
    ax.legend()
    fig.tight_layout()
    fig.savefig(out / "loss_curve.png", dpi=100)
    plt.close(fig)
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError:  # tensorboard is optional
        return
    tb = SummaryWriter(str(out / "tensorboard"))
    for r in history:
        for key in ("loss", "val_loss", "lr", "samples_per_s"):
            if r.get(key) is not None:
                tb.add_scalar(key, r[key], r["step"])
    tb.close()
