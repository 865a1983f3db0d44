"""Checkpoints: plain dicts of tensors and JSON-able values, written atomically and loaded
with ``torch.load(weights_only=True)`` (nothing unpickles arbitrary objects).

A checkpoint holds:

    format             FORMAT
    model_config       ModelConfig.to_dict()        train_config   TrainConfig.to_dict()
    shapes             InputShapes fields           preset         the preset's name
    model              the inference weights' state_dict (the EMA's when training kept one;
                       the input statistics and schedule included)
    codec              TorchTrajectoryCodec state_dict (float64): metres <-> z_norm
    lineage            {"features": fp, "latents": fp, "pca": fp}: the artifacts trained on
    step               optimiser steps done
    and, in a full (resumable) checkpoint: optimizer, scheduler, rng, history, best_val_loss,
    running_loss, and with an EMA train_model (the raw weights) and ema (AveragedModel's state)
"""

from __future__ import annotations

import os
from dataclasses import asdict
from pathlib import Path
from typing import Any

import torch
from torch import nn

from latent.torch_codec import TorchTrajectoryCodec
from models.config import ModelConfig, TrainConfig
from models.networks import InputShapes, build_model

FORMAT = "efficient-virtuoso.checkpoint/1"


class CheckpointError(Exception):
    """A checkpoint that cannot be used (unreadable, another format, another config)."""


def save_checkpoint(path: str | os.PathLike, payload: dict[str, Any]) -> Path:
    """Write `payload` to `path` atomically (temporary file, fsync, rename)."""
    path = Path(path)
    tmp = path.with_name(f".tmp.{path.name}.{os.getpid()}")
    torch.save(payload, tmp)
    with open(tmp, "rb") as f:
        os.fsync(f.fileno())
    os.replace(tmp, path)
    return path


def load_checkpoint(path: str | os.PathLike) -> dict[str, Any]:
    """Read a checkpoint with weights_only=True; CheckpointError (one line) if unusable."""
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except FileNotFoundError:
        raise CheckpointError(f"{path}: no such checkpoint") from None
    except Exception as e:  # torch raises several types for a damaged or foreign file
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise CheckpointError(f"{path}: not a readable checkpoint ({first})") from None
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise CheckpointError(f"{path}: not a {FORMAT} checkpoint")
    return payload


def check_matches(payload: dict[str, Any], path: str | os.PathLike, model: ModelConfig,
                  train: TrainConfig | None = None) -> None:
    """CheckpointError naming the first differing key when the checkpoint's configuration
    is not `model` (and `train`)."""
    pairs = [("model_config", model.to_dict(), ModelConfig().to_dict())]
    if train is not None:
        pairs.append(("train_config", train.to_dict(), TrainConfig().to_dict()))
    for section, expected, defaults in pairs:
        stored = {**defaults, **payload.get(section, {})}  # keys added later: defaults
        for key in sorted(set(expected) | set(stored)):
            if stored.get(key) != expected.get(key):
                raise CheckpointError(
                    f"{path}: checkpoint from another config: {section}.{key} is "
                    f"{stored.get(key)!r}, this run has {expected.get(key)!r}")


def model_payload(model: nn.Module, model_config: ModelConfig, train_config: TrainConfig,
                  shapes: InputShapes, codec: TorchTrajectoryCodec, lineage: dict[str, str],
                  preset: str, step: int) -> dict[str, Any]:
    """The weights-only part of a checkpoint (what evaluation needs)."""
    return {"format": FORMAT, "model_config": model_config.to_dict(),
            "train_config": train_config.to_dict(), "shapes": asdict(shapes),
            "preset": preset, "model": model.state_dict(),
            "codec": {k: v.detach().cpu() for k, v in codec.state_dict().items()},
            "lineage": dict(lineage), "step": int(step)}


def restore_model(payload: dict[str, Any], device: torch.device | str = "cpu"
                  ) -> tuple[nn.Module, TorchTrajectoryCodec]:
    """(model in eval mode, codec) from a checkpoint payload."""
    config = ModelConfig.from_dict(payload["model_config"])
    model = build_model(config, InputShapes(**payload["shapes"]))
    model.load_state_dict(payload["model"])
    codec = TorchTrajectoryCodec.from_state_dict(payload["codec"], dtype=torch.float64)
    return model.to(device).eval(), codec.to(device)
