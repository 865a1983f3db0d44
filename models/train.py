"""The training loop: AdamW + CosineAnnealingWarmRestarts, gradient clipping, goal dropout,
an optional EMA of the weights, a fixed validation set, resumable full-state checkpoints and
a best checkpoint.

Resumption is exact on CPU: batch `step` comes from models.data.BatchOrder (a function of the
seed and the step), and the checkpoint holds the model, optimiser, scheduler and RNG states,
the running loss and the metric history, so a killed run that resumes from its latest
checkpoint continues the loss curve of an uninterrupted one.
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
from models.data import BatchOrder, MapReader, SplitData, batch_arrays
from models.inputs import scene_batch
from models.networks import BCMLP, InputShapes, LatentDiffusion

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


class Trainer:
    """Trains one model on a SplitData, checkpointing into `checkpoint_dir`.

    Args:
        model: a LatentDiffusion or BCMLP, freshly built (seeded) or about to be resumed.
        codec: the trajectory codec (saved in every checkpoint).
        lineage / preset / shapes: recorded in every checkpoint.
        on_metrics: called with each metric dict (step, loss, val_loss, lr, samples_per_s).
    """

    def __init__(self, model: nn.Module, model_config: ModelConfig, config: TrainConfig,
                 train: SplitData, val: SplitData | None, checkpoint_dir: Path,
                 codec: TorchTrajectoryCodec, shapes: InputShapes, lineage: dict[str, str],
                 preset: str, device: torch.device | str = "cpu",
                 on_metrics: Callable[[dict[str, Any]], None] | None = None) -> None:
        self.model = model.to(device)
        self.mcfg, self.cfg = model_config, config
        self.train, self.val = train, val
        self.dir = Path(checkpoint_dir)
        self.codec, self.shapes, self.lineage, self.preset = codec, shapes, lineage, preset
        self.device = torch.device(device)
        self.on_metrics = on_metrics
        self.order = BatchOrder(train, config.batch_size, config.seed)
        self.reader = MapReader(train)
        self.val_reader = MapReader(val) if val is not None else None
        self.val_set = (fixed_validation(val, model_config, config.val_samples, config.seed + 1)
                        if val is not None and len(val) else None)
        self.ema = (AveragedModel(self.model, multi_avg_fn=ema_update(config.ema_decay),
                                  use_buffers=True) if config.ema_decay > 0 else None)
        self.optimizer = torch.optim.AdamW(model.parameters(), lr=config.lr,
                                           weight_decay=config.weight_decay)
        self.scheduler = torch.optim.lr_scheduler.CosineAnnealingWarmRestarts(
            self.optimizer, T_0=config.restart_period, eta_min=config.eta_min)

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

    def _train_step(self, step: int) -> float:
        self.model.train()
        scene, target = self._batch(self.train, self.order.batch(step), self.reader)
        b = target["z_norm"].shape[0]
        drop = None
        if self.mcfg.goal != "none" and self.mcfg.goal_dropout > 0:
            drop = torch.rand(b, device=self.device) < self.mcfg.goal_dropout
        with torch.autocast(self.device.type, dtype=torch.bfloat16,
                            enabled=self.cfg.precision == "bf16"):
            loss = self._loss(self.model, scene, target, drop,
                              noise_draws=self.cfg.noise_draws)
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        nn.utils.clip_grad_norm_(self.model.parameters(), self.cfg.grad_clip_norm)
        self.optimizer.step()
        self.scheduler.step()
        if self.ema is not None:
            self.ema.update_parameters(self.model)
        return float(loss.detach())

    @torch.no_grad()
    def validation_loss(self) -> float | None:
        """Mean loss over the fixed validation set (eval mode, goal used, fixed draws)."""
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
        payload = self._payload(state.step)
        rng = {"torch": torch.get_rng_state()}
        if self.device.type == "cuda":
            rng["cuda"] = torch.cuda.get_rng_state(self.device)
        payload.update(optimizer=self.optimizer.state_dict(),
                       scheduler=self.scheduler.state_dict(), rng=rng,
                       history=state.history, best_val_loss=state.best_val_loss,
                       running_loss=[running[0], running[1]])
        if self.ema is not None:
            payload.update(train_model=self.model.state_dict(), ema=self.ema.state_dict())
        save_checkpoint(self.dir / LATEST, payload)

    def _resume(self) -> tuple[TrainResult, tuple[float, int]] | None:
        path = self.dir / LATEST
        if not path.exists():
            return None
        payload = load_checkpoint(path)
        check_matches(payload, path, self.mcfg, self.cfg)
        self.model.load_state_dict(payload["train_model" if self.ema else "model"])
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
    def run(self) -> TrainResult:
        """Train to config.steps (resuming from `checkpoint_dir/latest.pt` if present)."""
        self.dir.mkdir(parents=True, exist_ok=True)
        resumed = self._resume()
        state, (run_sum, run_n) = resumed or (TrainResult(0), (0.0, 0))
        if resumed:
            log.info("train: resuming from step %d (%s)", state.step, self.dir / LATEST)
        cfg = self.cfg
        t0, done_at_t0 = time.monotonic(), state.step
        last_t, last_step = t0, state.step
        while state.step < cfg.steps:
            run_sum += self._train_step(state.step)
            run_n += 1
            state.step += 1
            s = state.step
            is_last = s == cfg.steps
            validate = s % cfg.val_every == 0 or is_last
            if s % cfg.log_every == 0 or validate:
                now = time.monotonic()
                rate = (s - last_step) * self.order.batch_size / max(now - last_t, 1e-9)
                record = {"step": s, "loss": run_sum / max(run_n, 1),
                          "lr": self.scheduler.get_last_lr()[0], "samples_per_s": rate}
                if validate:
                    record["val_loss"] = self.validation_loss()
                    v = record["val_loss"]
                    if v is not None and (state.best_val_loss is None
                                          or v < state.best_val_loss):
                        state.best_val_loss = v
                        save_checkpoint(self.dir / BEST, self._payload(s))
                state.history.append(record)
                run_sum, run_n = 0.0, 0
                last_t, last_step = now, s
                self._report(record, t0, done_at_t0)
            if s % cfg.checkpoint_every == 0 or is_last:
                self._save_full(state, (run_sum, run_n))
        if state.best_val_loss is None and not (self.dir / BEST).exists():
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
