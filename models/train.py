"""The training loop: AdamW + CosineAnnealingWarmRestarts, gradient clipping, goal dropout,
an optional EMA of the weights, a fixed validation set, resumable full-state checkpoints and
a best checkpoint; one process, or several with torch.distributed (DistributedDataParallel).

Every step trains on the global batch BatchOrder gives for (seed, step), of the configured
batch size whatever the number of processes; rank r computes its contiguous slice
(models.data.InputPipeline) and DDP averages the gradients (each rank's loss is weighted so
that the average is the global batch's loss). Every random draw of a step (goal dropout,
timesteps, noise, dropout masks) comes from a generator seeded by (seed, step) and is drawn
for the global batch (models.draws), so the loss curve of N processes is that of one process
up to floating-point rounding. Only rank 0 keeps the EMA, computes the validation loss,
reports metrics and writes checkpoints.

Resumption is exact (same device, same number of processes): batch `step` and its draws are
functions of (seed, step), and the checkpoint holds the model, optimiser, scheduler (and
EMA) states, the running loss and the metric history, so a killed run that resumes from its
latest checkpoint continues the loss curve of an uninterrupted one. Another number of
processes resumes the same run too: its batches and draws are the same, its floating-point
sums are grouped differently (within rounding, not bit-exact).

Input path: the next batches are assembled in a background thread (models.prefetch), in
pinned host memory copied with non_blocking on CUDA; the step's loss stays on the device
until a metric line needs it (no per-step synchronisation).
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn
from torch.optim.swa_utils import AveragedModel

from latent.torch_codec import TorchTrajectoryCodec
from models.checkpoint import (check_matches, load_checkpoint, model_payload,
                               save_checkpoint)
from models.config import ModelConfig, TrainConfig
from models.data import BatchOrder, InputPipeline, MapReader, SplitData, batch_arrays
from models.distributed import Dist, all_sum, broadcast
from models.draws import BatchShard, batch_shard, step_generator
from models.inputs import scene_batch
from models.networks import BCMLP, InputShapes, LatentDiffusion
from models.prefetch import Prefetcher

log = logging.getLogger("pipelines")
LATEST, BEST = "latest.pt", "best.pt"


@dataclass
class ValidationSet:
    """A fixed validation batch set: positions, and for diffusion fixed (t, noise) draws."""

    positions: np.ndarray
    t: Tensor
    noise: Tensor


def fixed_validation(data: SplitData, config: ModelConfig, num: int, seed: int
                     ) -> ValidationSet:
    """The first `num` samples (0 = all) with (t, noise) drawn once from `seed`."""
    n = len(data) if num <= 0 else min(num, len(data))
    g = torch.Generator().manual_seed(seed)
    t = torch.randint(0, config.num_train_timesteps, (n,), generator=g)
    noise = torch.randn((n, config.latent_dim), generator=g)
    return ValidationSet(np.arange(n), t, noise)


def ema_update(decay: float) -> Callable[[list[Tensor], list[Tensor], Tensor], None]:
    """AveragedModel's multi_avg_fn: avg <- d avg + (1 - d) current with the warm-up
    d = min(decay, (1 + n) / (10 + n)) after n updates (early averages forget the random
    initialisation quickly)."""
    def update(averaged: list[Tensor], current: list[Tensor], n: Tensor) -> None:
        n_ = float(n)
        d = min(decay, (1 + n_) / (10 + n_))
        torch._foreach_lerp_(averaged, current, 1 - d)
    return update


@dataclass
class TrainResult:
    step: int
    history: list[dict[str, Any]] = field(default_factory=list)
    best_val_loss: float | None = None
    resumed_from: int = 0


def resolve_precision(precision: str, device: torch.device) -> str:
    """The precision of "auto": "bf16" on a CUDA device that supports it, else "fp32"."""
    if precision != "auto":
        return precision
    if device.type == "cuda" and torch.cuda.is_bf16_supported():
        return "bf16"
    return "fp32"


class StepLoss(nn.Module):
    """The training loss as a module's forward (what DistributedDataParallel wraps)."""

    def __init__(self, model: nn.Module, noise_draws: int) -> None:
        super().__init__()
        self.model, self.noise_draws = model, noise_draws

    def forward(self, scene: dict[str, Tensor], target: dict[str, Tensor],
                drop_goal: Tensor | None, t: Tensor | None, noise: Tensor | None) -> Tensor:
        return Trainer._loss(self.model, scene, target, drop_goal, t, noise, self.noise_draws)


class Trainer:
    """Trains one model on a SplitData, checkpointing into `checkpoint_dir`.

    Args:
        model: a LatentDiffusion or BCMLP, freshly built (seeded) or about to be resumed.
        codec: the trajectory codec (saved in every checkpoint).
        lineage / preset / shapes: recorded in every checkpoint.
        on_metrics: called with each metric dict (step, loss, val_loss, lr, samples_per_s);
            on rank 0 only.
        place: this process's rank and world size (models.distributed; the process group
            already joined when world_size > 1).
        compile_model: run the step's forward through torch.compile.
        prefetch: batches assembled ahead in the background thread (0: none).
    """

    def __init__(self, model: nn.Module, model_config: ModelConfig, config: TrainConfig,
                 train: SplitData, val: SplitData | None, checkpoint_dir: Path,
                 codec: TorchTrajectoryCodec, shapes: InputShapes, lineage: dict[str, str],
                 preset: str, device: torch.device | str = "cpu",
                 on_metrics: Callable[[dict[str, Any]], None] | None = None, *,
                 place: Dist = Dist(), compile_model: bool = False, prefetch: int = 2) -> None:
        self.device = torch.device(device)
        self.model = model.to(self.device)
        self.mcfg, self.cfg = model_config, config
        self.train, self.val = train, val
        self.dir = Path(checkpoint_dir)
        self.codec, self.shapes, self.lineage, self.preset = codec, shapes, lineage, preset
        self.on_metrics = on_metrics
        self.place, self.prefetch_depth = place, prefetch
        self.precision = resolve_precision(config.precision, self.device)
        self.order = BatchOrder(train, config.batch_size, config.seed)
        self.inputs = InputPipeline(train, self.order, model_config, place.rank,
                                    place.world_size, pin_memory=self.device.type == "cuda")
        self.val_reader = MapReader(val) if val is not None else None
        self.val_set = (fixed_validation(val, model_config, config.val_samples, config.seed + 1)
                        if val is not None and len(val) and place.is_main else None)
        self.ema = (AveragedModel(self.model, multi_avg_fn=ema_update(config.ema_decay),
                                  use_buffers=True)
                    if config.ema_decay > 0 and place.is_main else None)
        self.optimizer = torch.optim.AdamW(model.parameters(), lr=config.lr,
                                           weight_decay=config.weight_decay)
        self.scheduler = torch.optim.lr_scheduler.CosineAnnealingWarmRestarts(
            self.optimizer, T_0=config.restart_period, eta_min=config.eta_min)
        step_loss: nn.Module = StepLoss(self.model, config.noise_draws)
        if place.enabled:
            import inspect

            from torch.nn.parallel import DistributedDataParallel
            # the buffers (input statistics) are fixed: no sync in every forward (the
            # keyword's name changed in torch 2.13)
            no_sync = ("forward_sync_buffers" if "forward_sync_buffers" in
                       inspect.signature(DistributedDataParallel).parameters
                       else "broadcast_buffers")
            step_loss = DistributedDataParallel(
                step_loss, device_ids=[self.device] if self.device.type == "cuda" else None,
                find_unused_parameters=model_config.goal == "none",   # goal_mlp unused
                **{no_sync: False})
        self.step_loss = torch.compile(step_loss) if compile_model else step_loss
        self._prefetch: Prefetcher | None = None

    # -- one step --------------------------------------------------------------------------
    def _batch(self, data: SplitData, positions: np.ndarray, reader: MapReader
               ) -> tuple[dict[str, Tensor], dict[str, Tensor]]:
        arrays = batch_arrays(data, positions, reader)
        scene = scene_batch(arrays, slice(None), self.mcfg.goal, self.mcfg.num_map_polylines,
                            self.device)
        target = {k: torch.from_numpy(arrays[k]).to(self.device)
                  for k in ("z_norm", "future", "future_valid")}
        return scene, target

    @property
    def inference_model(self) -> nn.Module:
        """The weights validated, saved as best.pt and used for sampling: the EMA if any."""
        return self.model if self.ema is None else self.ema.module

    @staticmethod
    def _loss(model: nn.Module, scene: dict[str, Tensor], target: dict[str, Tensor],
              drop_goal: Tensor | None, t: Tensor | None = None,
              noise: Tensor | None = None, noise_draws: int = 1) -> Tensor:
        if isinstance(model, LatentDiffusion):
            return model.loss(scene, target["z_norm"], t=t, noise=noise,
                              drop_goal=drop_goal, noise_draws=noise_draws)
        assert isinstance(model, BCMLP)
        return model.loss(scene, target["future"], target["future_valid"],
                          drop_goal=drop_goal)

    def _draws(self, shard: BatchShard) -> tuple[Tensor | None, Tensor | None, Tensor | None]:
        """(drop_goal (b,), t (b M,), noise (b M, 16)) of this shard, drawn for the global
        batch from the step's generator (in this order; dropout masks follow)."""
        g, n, dev = shard.generator, shard.total, self.device
        drop = t = noise = None
        if self.mcfg.goal != "none" and self.mcfg.goal_dropout > 0:
            drop = shard.rows(torch.rand(n, generator=g, device=dev)) < self.mcfg.goal_dropout
        if self.mcfg.model == "diffusion":
            m = self.cfg.noise_draws
            t = shard.rows(torch.randint(0, self.mcfg.num_train_timesteps, (n * m,),
                                         generator=g, device=dev), m)
            noise = shard.rows(torch.randn((n * m, self.mcfg.latent_dim), generator=g,
                                           device=dev), m)
        return drop, t, noise

    def _train_step(self, step: int) -> Tensor:
        """One optimiser step on batch `step`; this rank's weighted loss (a 0-d tensor on
        the device: the mean over the ranks is the global batch's loss)."""
        assert self._prefetch is not None, "_train_step runs inside run()"
        self.model.train()
        batch = self._prefetch.get(step).to(self.device)
        shard = BatchShard(batch.lo, batch.hi, batch.total,
                           step_generator(self.cfg.seed, step, self.device))
        drop, t, noise = self._draws(shard)
        with batch_shard(shard), torch.autocast(self.device.type, dtype=torch.bfloat16,
                                                enabled=self.precision == "bf16"):
            loss = self.step_loss(batch.scene, batch.target, drop, t, noise) * batch.weight
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        nn.utils.clip_grad_norm_(self.model.parameters(), self.cfg.grad_clip_norm)
        self.optimizer.step()
        self.scheduler.step()
        if self.ema is not None:
            self.ema.update_parameters(self.model)
        return loss.detach()

    @torch.no_grad()
    def validation_loss(self) -> float | None:
        """Mean loss over the fixed validation set (eval mode, goal used, fixed draws); rank 0
        only (None elsewhere)."""
        if self.val_set is None or self.val is None or self.val_reader is None:
            return None
        model = self.inference_model.eval()
        total, count = 0.0, 0
        vs = self.val_set
        for start in range(0, len(vs.positions), 256):
            pos = vs.positions[start:start + 256]
            scene, target = self._batch(self.val, pos, self.val_reader)
            sl = slice(start, start + len(pos))
            loss = self._loss(model, scene, target, None, vs.t[sl].to(self.device),
                              vs.noise[sl].to(self.device))
            total += float(loss) * len(pos)
            count += len(pos)
        return total / count

    # -- checkpoints -----------------------------------------------------------------------
    def _payload(self, step: int) -> dict[str, Any]:
        return model_payload(self.inference_model, self.mcfg, self.cfg, self.shapes,
                             self.codec, self.lineage, self.preset, step)

    def _save_full(self, state: TrainResult, running: tuple[float, int]) -> None:
        """latest.pt (rank 0). `running`: (sum of the global batch losses since the last
        metric line, steps in it)."""
        payload = self._payload(state.step)
        rng = {"torch": torch.get_rng_state()}
        if self.device.type == "cuda":
            rng["cuda"] = torch.cuda.get_rng_state(self.device)
        payload.update(optimizer=self.optimizer.state_dict(),
                       scheduler=self.scheduler.state_dict(), rng=rng,
                       history=state.history, best_val_loss=state.best_val_loss,
                       running_loss=[running[0], running[1]],
                       world_size=self.place.world_size)
        if self.ema is not None:
            payload.update(train_model=self.model.state_dict(), ema=self.ema.state_dict())
        save_checkpoint(self.dir / LATEST, payload)

    def _resume(self) -> tuple[TrainResult, tuple[float, int]] | None:
        path = self.dir / LATEST
        payload = load_checkpoint(path) if self.place.is_main and path.exists() else None
        if self.place.enabled:   # rank 0's checkpoint to all (no shared filesystem needed)
            payload = broadcast(payload, self.place)
        if payload is None:
            return None
        check_matches(payload, path, self.mcfg, self.cfg)
        saved_world = int(payload.get("world_size", 1))
        if saved_world != self.place.world_size and self.place.is_main:
            log.warning("train: %s was written by %d process(es), this run has %d: the same "
                        "batches and draws, summed in another grouping (the curve continues "
                        "within floating-point rounding, not bit for bit)", path, saved_world,
                        self.place.world_size)
        self.model.load_state_dict(payload["train_model" if self.cfg.ema_decay > 0
                                           else "model"])
        if self.ema is not None:
            self.ema.load_state_dict(payload["ema"])
        self.optimizer.load_state_dict(payload["optimizer"])
        self.scheduler.load_state_dict(payload["scheduler"])
        torch.set_rng_state(payload["rng"]["torch"])
        if "cuda" in payload["rng"] and self.device.type == "cuda":
            torch.cuda.set_rng_state(payload["rng"]["cuda"], self.device)
        step = int(payload["step"])
        result = TrainResult(step, list(payload["history"]), payload["best_val_loss"], step)
        run_sum, run_n = payload["running_loss"]
        return result, (float(run_sum), int(run_n))

    # -- the loop --------------------------------------------------------------------------
    def _global_running(self, run_sum: Tensor) -> float:
        """The sum over the ranks' weighted losses, divided by the world size: the sum of
        the global batch losses (a collective: every rank calls it at the same step)."""
        return float(all_sum(run_sum, self.place)) / self.place.world_size

    def run(self) -> TrainResult:
        """Train to config.steps (resuming from `checkpoint_dir/latest.pt` if present)."""
        main = self.place.is_main
        if main:
            self.dir.mkdir(parents=True, exist_ok=True)
        resumed = self._resume()
        state, (start_sum, run_n) = resumed or (TrainResult(0), (0.0, 0))
        if resumed and main:
            log.info("train: resuming from step %d (%s)", state.step, self.dir / LATEST)
        cfg = self.cfg
        world = self.place.world_size
        # this rank's running sum of weighted losses; rank 0 carries the resumed part
        run_sum = torch.tensor(start_sum * world if main else 0.0, dtype=torch.float64,
                               device=self.device)
        t0, done_at_t0 = time.monotonic(), state.step
        last_t, last_step = t0, state.step
        with Prefetcher(self.inputs.host_batch, state.step, cfg.steps,
                        self.prefetch_depth) as self._prefetch:
            while state.step < cfg.steps:
                run_sum += self._train_step(state.step)
                run_n += 1
                state.step += 1
                s = state.step
                is_last = s == cfg.steps
                validate = s % cfg.val_every == 0 or is_last
                if s % cfg.log_every == 0 or validate:
                    loss = self._global_running(run_sum) / max(run_n, 1)
                    now = time.monotonic()
                    rate = (s - last_step) * self.order.batch_size / max(now - last_t, 1e-9)
                    record = {"step": s, "loss": loss,
                              "lr": self.scheduler.get_last_lr()[0], "samples_per_s": rate}
                    if validate and main:
                        record["val_loss"] = self.validation_loss()
                        v = record["val_loss"]
                        if v is not None and (state.best_val_loss is None
                                              or v < state.best_val_loss):
                            state.best_val_loss = v
                            save_checkpoint(self.dir / BEST, self._payload(s))
                    state.history.append(record)
                    run_sum.zero_()
                    run_n = 0
                    last_t, last_step = now, s
                    if main:
                        self._report(record, t0, done_at_t0)
                if s % cfg.checkpoint_every == 0 or is_last:
                    total = self._global_running(run_sum)
                    run_sum.fill_(total * world if main else 0.0)
                    if main:
                        self._save_full(state, (total, run_n))
        self._prefetch = None
        if main and state.best_val_loss is None and not (self.dir / BEST).exists():
            save_checkpoint(self.dir / BEST, self._payload(state.step))
        return state

    def _report(self, record: dict[str, Any], t0: float, done_at_t0: int) -> None:
        if self.on_metrics is not None:
            self.on_metrics(record)
        s = record["step"]
        elapsed = time.monotonic() - t0
        per_step = elapsed / max(s - done_at_t0, 1)
        eta = per_step * (self.cfg.steps - s)
        val = record.get("val_loss")
        log.info("train %s/%s [%s]: step %d/%d loss %.4f%s lr %.2e %.1f steps/s "
                 "(%.0f samples/s) ETA %s", self.mcfg.model, self.mcfg.goal, self.preset, s,
                 self.cfg.steps, record["loss"], "" if val is None else f" val {val:.4f}",
                 record["lr"], record["samples_per_s"] / self.order.batch_size,
                 record["samples_per_s"], _duration(eta))


def _duration(seconds: float) -> str:
    if not math.isfinite(seconds):
        return "?"
    m, s = divmod(int(seconds), 60)
    h, m = divmod(m, 60)
    return f"{h}h{m:02d}m" if h else f"{m}m{s:02d}s"
