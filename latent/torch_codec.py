"""The trajectory codec in torch: batched, differentiable, on any device and dtype.

Every step of :class:`latent.codec.TrajectoryCodec` is affine, so each direction is folded
(in float64, from the fitted parameters, see :func:`fold_affine`) into one affine map:

    encode:  z_norm = (x - enc_shift) @ enc_matrix + enc_offset      x: (..., 160) metres
    decode:  x = z_norm @ dec_matrix + dec_offset

``enc_shift`` is the PCA mean in metres, so the data is centred before the projection (this
keeps float32 rounding relative to the deviation from the mean, not to the position).
``dec_offset`` is the decoded trajectory of ``z_norm = 0``. The maps are registered buffers
(``.to(device)``, ``state_dict`` see them); inputs are cast to the module's dtype; gradients
flow through :meth:`TorchTrajectoryCodec.encode` and :meth:`TorchTrajectoryCodec.decode`
(cost guidance differentiates costs of decoded plans with respect to z_norm through it).

Precision: in float64 the module agrees with the numpy codec to ~1e-13. In float32 the floor
is float32 itself: on trajectories reaching ~200 m, decode agrees to ~5e-5 m (a few ulps of
the output, ~2e-7 relative) and encode to ~3e-5 in z_norm at worst on the last components,
whose whitening scales the rounding of the input up by 1/std.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, NamedTuple

import numpy as np
import torch
from torch import Tensor, nn

from latent.arrays import FUTURE_DIM, FUTURE_STEPS

if TYPE_CHECKING:
    from latent.codec import TrajectoryCodec


class AffineMaps(NamedTuple):
    """float64 arrays: ``enc_shift (160,)``, ``enc_matrix (160, k)``, ``enc_offset (k,)``,
    ``dec_matrix (k, 160)``, ``dec_offset (160,)``."""

    enc_shift: np.ndarray
    enc_matrix: np.ndarray
    enc_offset: np.ndarray
    dec_matrix: np.ndarray
    dec_offset: np.ndarray


def fold_affine(codec: TrajectoryCodec) -> AffineMaps:
    """The codec's two directions as affine maps, derived step by step in float64.

    With isotropic bounds (a, b), s = b - a; PCA mean m, components W (k, 160), std sigma
    (ones if not whitened); latent bounds (lo, hi):

        x_norm - m = (x - mu) * 2 / s,   mu = (m + 1) s / 2 + a         (mean in metres)
        z = (x_norm - m) @ W.T / sigma
        z_norm = z * 2 / (hi - lo) - (hi + lo) / (hi - lo)
    and back
        z = z_norm * (hi - lo) / 2 + (hi + lo) / 2
        x = ((z * sigma) @ W + m + 1) s / 2 + a
    """
    iso, pca, lr = codec.isotropic, codec.pca, codec.latent_range
    s = iso.max - iso.min
    sigma = np.sqrt(pca.explained_variance) if pca.whiten else np.ones(pca.n_components)
    w = pca.components
    half = (lr.max - lr.min) / 2.0
    mid = (lr.max + lr.min) / 2.0
    enc_shift = iso.denormalise(pca.mean)
    enc_matrix = w.T * (2.0 / s) / sigma / half
    enc_offset = -mid / half
    dec_matrix = (half * sigma)[:, None] * w * (s / 2.0)
    dec_offset = iso.denormalise(pca.inverse_transform(mid))
    return AffineMaps(enc_shift, enc_matrix, enc_offset, dec_matrix, dec_offset)


class TorchTrajectoryCodec(nn.Module):
    """Torch codec; buffers ``enc_shift``, ``enc_matrix``, ``enc_offset``, ``dec_matrix``,
    ``dec_offset`` (see :class:`AffineMaps`), all of the module's dtype."""

    enc_shift: Tensor
    enc_matrix: Tensor
    enc_offset: Tensor
    dec_matrix: Tensor
    dec_offset: Tensor

    def __init__(self, codec: TrajectoryCodec, dtype: torch.dtype = torch.float32) -> None:
        super().__init__()
        for name, value in fold_affine(codec)._asdict().items():
            self.register_buffer(name, torch.tensor(value, dtype=torch.float64).to(dtype))

    @classmethod
    def from_codec(
        cls, codec: TrajectoryCodec, device: torch.device | str | None = None, dtype: torch.dtype | None = None
    ) -> TorchTrajectoryCodec:
        return cls(codec, dtype=dtype or torch.float32).to(device)

    @classmethod
    def from_state_dict(cls, state: dict[str, Tensor],
                        dtype: torch.dtype = torch.float32) -> TorchTrajectoryCodec:
        """Rebuild from :meth:`state_dict` (e.g. stored in a checkpoint), without the fit."""
        module = cls.__new__(cls)
        nn.Module.__init__(module)
        for name in AffineMaps._fields:
            module.register_buffer(name, state[name].detach().to(torch.float64).to(dtype))
        return module

    @property
    def n_components(self) -> int:
        return int(self.enc_matrix.shape[1])

    def encode(self, future: Tensor) -> Tensor:
        """Metres ``(..., 80, 2)`` -> z_norm ``(..., k)``."""
        if tuple(future.shape[-2:]) != (FUTURE_STEPS, 2):
            raise ValueError(f"expected (..., {FUTURE_STEPS}, 2), got {tuple(future.shape)}")
        x = future.to(self.enc_matrix.dtype).reshape(*future.shape[:-2], FUTURE_DIM)
        return (x - self.enc_shift) @ self.enc_matrix + self.enc_offset

    def decode(self, z_norm: Tensor) -> Tensor:
        """z_norm ``(..., k)`` -> metres ``(..., 80, 2)``."""
        if z_norm.shape[-1] != self.n_components:
            raise ValueError(f"expected (..., {self.n_components}), got {tuple(z_norm.shape)}")
        x = z_norm.to(self.dec_matrix.dtype) @ self.dec_matrix + self.dec_offset
        return x.reshape(*z_norm.shape[:-1], FUTURE_STEPS, 2)

    def decode_delta(self, dz_norm: Tensor) -> Tensor:
        """How far a change of z_norm ``(..., k)`` moves the decoded trajectory: metres
        ``(..., 80, 2)`` (the decode map's linear part, without the offset)."""
        x = dz_norm.to(self.dec_matrix.dtype) @ self.dec_matrix
        return x.reshape(*dz_norm.shape[:-1], FUTURE_STEPS, 2)

    def reconstruct(self, future: Tensor) -> Tensor:
        """``decode(encode(future))``, ``(..., 80, 2)``."""
        return self.decode(self.encode(future))
