"""The StateEncoder: the scene (ego history, agents, map, goal) -> one embedding (B, d_model).

    ego history (B, 11, 6)    -> 1D CNN over time      -> 1 token
    agents      (B, A, 11)    -> MLP per agent         -> A tokens   (masked by agents_valid)
    map         (B, P, K, 17) -> MLP per polyline      -> P tokens   (masked by map_valid)
    goal        (B, G, 2)     -> MLP over its points   -> 1 token    (or the "no goal" token)
    + a learned type embedding per entity kind, a learned [CLS] token in front
    -> a pre-norm transformer encoder (models.transformer) with key-padding masks
    -> the [CLS] output

Traffic lights reach the encoder through the map polylines' signal channels (has_signal,
stop / caution / go, raw state at the current step). Every input is standardised with
per-channel statistics of the training split, held as buffers (they travel with the weights).
Invalid entities are zeroed and masked out of attention, so their values cannot change the
output.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
import torch
from torch import Tensor, nn

from models.config import ModelConfig
from models.draws import current_shard
from models.inputs import NORMALISED
from models.transformer import TransformerEncoder

EGO, AGENT, MAP, GOAL = range(4)
GOAL_MODES = ("use", "drop", "zero")
"""use: the goal token from the goal; drop: the learned no-goal embedding (goal dropout's
path); zero: the goal embedding set to zero (the paper's no-goal ablation)."""


def _trim(valid: Tensor, values: Tensor) -> tuple[Tensor, Tensor]:
    """Drop the trailing entity slots that no sample of the batch uses: they are masked out
    of attention anyway, so the output is unchanged and the transformer runs on fewer
    tokens (entities are stored nearest first, padding last). valid (B, E), values (B, E, ...).
    Within a models.draws.BatchShard nothing is dropped: the caller trimmed the slots over
    the global batch, which every process of the step must see alike."""
    if current_shard() is not None:
        return valid, values
    used = valid.any(dim=0).nonzero()
    n = int(used.max()) + 1 if len(used) else 1
    return valid[:, :n], values[:, :n]


def _mlp(d_in: int, d: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(d_in, d), nn.GELU(), nn.Linear(d, d))


class StateEncoder(nn.Module):
    """Scene batch (see models.inputs) -> scene embedding (B, d_model)."""

    def __init__(self, config: ModelConfig, num_map_points: int, map_channels: int = 17,
                 agent_channels: int = 11, ego_channels: int = 6, goal_points: int = 5,
                 stats: Mapping[str, np.ndarray] | None = None) -> None:
        super().__init__()
        d = config.d_model
        self.config = config
        self.ego_cnn = nn.Sequential(
            nn.Conv1d(ego_channels + 1, d, kernel_size=3, padding=1), nn.GELU(),
            nn.Conv1d(d, d, kernel_size=3, padding=1), nn.GELU())
        self.ego_out = nn.Linear(d, d)
        self.agent_mlp = _mlp(agent_channels, d)
        self.map_mlp = _mlp(num_map_points * map_channels, d)
        self.goal_mlp = _mlp(goal_points * 3, d)
        self.no_goal = nn.Parameter(torch.zeros(d))
        self.type_embedding = nn.Embedding(4, d)
        self.cls = nn.Parameter(torch.zeros(d))
        nn.init.normal_(self.no_goal, std=0.02)
        nn.init.normal_(self.cls, std=0.02)
        self.transformer = TransformerEncoder(d, config.num_heads, config.ff_dim,
                                              config.num_layers, config.dropout)
        channels = {"ego_history": ego_channels, "agents": agent_channels,
                    "map": map_channels, "goal": 2}
        for name in NORMALISED:
            c = channels[name]
            mean = torch.zeros(c) if stats is None else torch.as_tensor(stats[f"{name}_mean"])
            std = torch.ones(c) if stats is None else torch.as_tensor(stats[f"{name}_std"])
            self.register_buffer(f"{name}_mean", mean.float().reshape(c))
            self.register_buffer(f"{name}_std", std.float().reshape(c))

    def _standardise(self, name: str, x: Tensor, valid: Tensor) -> Tensor:
        mean, std = getattr(self, f"{name}_mean"), getattr(self, f"{name}_std")
        return (x - mean) / std * valid.unsqueeze(-1).to(x.dtype)

    def forward(self, batch: Mapping[str, Tensor], goal_mode: str = "use",
                drop_goal: Tensor | None = None) -> Tensor:
        """Scene embedding (B, d_model).

        Args:
            batch: a scene batch (models.inputs.scene_batch).
            goal_mode: "use", "drop" or "zero" (GOAL_MODES), for the whole batch.
            drop_goal: (B,) bool, samples whose goal is replaced by the no-goal embedding
                (goal dropout in training); combined with goal_mode "use".
        """
        if goal_mode not in GOAL_MODES:
            raise ValueError(f"goal_mode must be one of {GOAL_MODES}, got {goal_mode!r}")
        ego_valid = batch["ego_history_valid"]
        ego = self._standardise("ego_history", batch["ego_history"], ego_valid)
        ego = torch.cat([ego, ego_valid.unsqueeze(-1).to(ego.dtype)], dim=-1)    # (B, 11, 7)
        ego_tok = self.ego_out(self.ego_cnn(ego.transpose(1, 2)).amax(dim=-1))  # (B, d)

        agents_valid, agents = _trim(batch["agents_valid"], batch["agents"])
        agents = self._standardise("agents", agents, agents_valid)
        agent_tok = self.agent_mlp(agents) * agents_valid.unsqueeze(-1)       # (B, A', d)

        map_valid, points = _trim(batch["map_valid"], batch["map"])
        points = self._standardise("map", points, map_valid.unsqueeze(-1))
        map_tok = self.map_mlp(points.flatten(2)) * map_valid.unsqueeze(-1)    # (B, P', d)

        goal_tok = self._goal_token(batch, goal_mode, drop_goal)              # (B, d)

        b = ego_tok.shape[0]
        te = self.type_embedding.weight
        tokens = torch.cat([
            self.cls.expand(b, 1, -1),
            (ego_tok + te[EGO]).unsqueeze(1),
            agent_tok + te[AGENT],
            map_tok + te[MAP],
            (goal_tok + te[GOAL]).unsqueeze(1),
        ], dim=1)
        always = torch.ones(b, 2, dtype=torch.bool, device=tokens.device)
        valid = torch.cat([always, agents_valid.bool(), map_valid.bool(), always[:, :1]], 1)
        out = self.transformer(tokens, ~valid)
        return out[:, 0]

    def _goal_token(self, batch: Mapping[str, Tensor], goal_mode: str,
                    drop_goal: Tensor | None) -> Tensor:
        b = batch["ego_history"].shape[0]
        no_goal = self.no_goal.expand(b, -1)
        if self.config.goal == "none" or goal_mode == "drop":
            return no_goal
        valid = batch["goal_valid"]
        goal = self._standardise("goal", batch["goal"], valid)
        goal = torch.cat([goal, valid.unsqueeze(-1).to(goal.dtype)], dim=-1).flatten(1)
        token = self.goal_mlp(goal)
        if goal_mode == "zero":
            return torch.zeros_like(token)
        if drop_goal is not None:
            token = torch.where(drop_goal.unsqueeze(-1), no_goal, token)
        return token
