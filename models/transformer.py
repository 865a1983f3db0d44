"""A pre-norm transformer encoder (the StateEncoder's 2 layers), written out so that it reads
top to bottom and runs fast on CPUs.

Each block is x + Dropout(SelfAttention(LN(x))), then x + Dropout(FF(LN(x))) with
FF = Linear(d, ff) -> GELU -> Dropout -> Linear(ff, d), as nn.TransformerEncoderLayer with
norm_first=True and activation="gelu"; attention probabilities get dropout too. Padding
tokens are masked out of the keys, so they cannot change any valid token's output.

Why not nn.TransformerEncoder: on CPU its dropout draws one Bernoulli sample per element
from the Mersenne twister, which is slow; this encoder's forward + backward in training is
1.36-1.61x faster (three runs of benchmarks/bench_transformer.py).
:func:`fast_dropout` draws 16 random bits per element (four per 64-bit draw) and drops an
element when they are below round(p 2^16): the same distribution up to p's rounding to
1/65536, from the same seeded torch generator, so runs stay reproducible and resumable.
In training the masks come from the step's generator and are drawn for the whole global
batch (models.draws.BatchShard), so that they do not depend on how the batch is split over
processes.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from models.draws import current_shard

_INT64_MIN, _INT64_MAX = -2 ** 63, 2 ** 63 - 1


class _MaskScale(torch.autograd.Function):
    """x with the `drop` entries zeroed, times `scale`; the same for the gradient. One new
    tensor per direction (the zeroing and the scaling run in place on it)."""

    @staticmethod
    def forward(ctx, x: Tensor, drop: Tensor, scale: float) -> Tensor:
        ctx.save_for_backward(drop)
        ctx.scale = scale
        return x.masked_fill(drop, 0.0).mul_(scale)

    @staticmethod
    def backward(ctx, grad: Tensor) -> tuple[Tensor, None, None]:
        (drop,) = ctx.saved_tensors
        return grad.masked_fill(drop, 0.0).mul_(ctx.scale), None, None


def fast_dropout(x: Tensor, p: float, training: bool) -> Tensor:
    """Inverted dropout with probability p (as F.dropout), from 16-bit random draws."""
    if not training or p == 0.0:
        return x
    shard = current_shard()
    if shard is None:
        n = x.numel()
        words = torch.randint(_INT64_MIN, _INT64_MAX, ((n + 3) // 4,), dtype=torch.int64,
                              device=x.device)
        bits = words.view(torch.int16)[:n].view(x.shape)
    else:  # the global batch's masks, this shard's rows (models.draws)
        if x.shape[0] != shard.hi - shard.lo:
            raise ValueError(f"dropout input has {x.shape[0]} rows, the batch shard "
                             f"{shard.hi - shard.lo}")
        shape = (shard.total, *x.shape[1:])
        n = math.prod(shape)
        words = torch.randint(_INT64_MIN, _INT64_MAX, ((n + 3) // 4,), dtype=torch.int64,
                              device=x.device, generator=shard.generator)
        bits = shard.rows(words.view(torch.int16)[:n].view(shape))
    drop = bits < int(round(p * 65536)) - 32768
    return _MaskScale.apply(x, drop, 1.0 / (1.0 - p))


class SelfAttention(nn.Module):
    def __init__(self, d_model: int, num_heads: int, dropout: float) -> None:
        super().__init__()
        self.num_heads, self.dropout = num_heads, dropout
        self.qkv = nn.Linear(d_model, 3 * d_model)
        self.out = nn.Linear(d_model, d_model)

    def forward(self, x: Tensor, key_padding: Tensor) -> Tensor:
        """x (B, L, d), key_padding (B, L) True where a token is padding -> (B, L, d)."""
        b, length, d = x.shape
        q, k, v = self.qkv(x).view(b, length, 3, self.num_heads, d // self.num_heads
                                   ).permute(2, 0, 3, 1, 4)           # 3 x (B, H, L, d/H)
        scores = q @ k.transpose(-2, -1) / math.sqrt(d // self.num_heads)
        scores = scores.masked_fill(key_padding[:, None, None, :], float("-inf"))
        probs = fast_dropout(scores.softmax(dim=-1), self.dropout, self.training)
        return self.out((probs @ v).transpose(1, 2).reshape(b, length, d))


class EncoderBlock(nn.Module):
    def __init__(self, d_model: int, num_heads: int, ff_dim: int, dropout: float) -> None:
        super().__init__()
        self.dropout = dropout
        self.norm1, self.norm2 = nn.LayerNorm(d_model), nn.LayerNorm(d_model)
        self.attention = SelfAttention(d_model, num_heads, dropout)
        self.ff1, self.ff2 = nn.Linear(d_model, ff_dim), nn.Linear(ff_dim, d_model)

    def forward(self, x: Tensor, key_padding: Tensor) -> Tensor:
        drop = self.dropout if self.training else 0.0
        x = x + fast_dropout(self.attention(self.norm1(x), key_padding), drop, self.training)
        h = fast_dropout(F.gelu(self.ff1(self.norm2(x))), drop, self.training)
        return x + fast_dropout(self.ff2(h), drop, self.training)


class TransformerEncoder(nn.Module):
    """num_layers EncoderBlocks and a final LayerNorm; (B, L, d), (B, L) -> (B, L, d)."""

    def __init__(self, d_model: int, num_heads: int, ff_dim: int, num_layers: int,
                 dropout: float) -> None:
        super().__init__()
        self.blocks = nn.ModuleList(EncoderBlock(d_model, num_heads, ff_dim, dropout)
                                    for _ in range(num_layers))
        self.norm = nn.LayerNorm(d_model)

    def forward(self, x: Tensor, key_padding: Tensor) -> Tensor:
        for block in self.blocks:
            x = block(x, key_padding)
        return self.norm(x)
