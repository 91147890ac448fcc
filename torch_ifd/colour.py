r"""The orthonormal opponent colour space the denoiser and the noise models work in.

Luminance and two chroma axes (red–blue, green–magenta) by an orthonormal matrix, so white noise of
level :math:`\sigma` in RGB stays white with the same level, and the noise of each axis can be
modelled (:mod:`torch_ifd.noise`) and removed on its own. Other channel counts pass through.
"""
from __future__ import annotations

import torch

__all__ = ["opponent_matrix", "to_opponent", "from_opponent"]


def opponent_matrix(dtype: torch.dtype = torch.float64, device=None) -> torch.Tensor:
    r"""Orthonormal RGB → opponent transform (rows: luminance, red–blue, green–magenta).

    .. math:: M = \begin{pmatrix} 1/\sqrt3 & 1/\sqrt3 & 1/\sqrt3 \\ 1/\sqrt2 & 0 & -1/\sqrt2 \\
              1/\sqrt6 & -2/\sqrt6 & 1/\sqrt6 \end{pmatrix}, \qquad M M^\top = I,

    so white noise of level :math:`\sigma` in RGB stays white with the same level.
    """
    m = torch.tensor([[1.0, 1.0, 1.0], [1.0, 0.0, -1.0], [1.0, -2.0, 1.0]], dtype=torch.float64)
    return (m / m.norm(dim=1, keepdim=True)).to(dtype=dtype, device=device)


def to_opponent(image: torch.Tensor) -> torch.Tensor:
    """``(B, 3, H, W)`` RGB → opponent (:func:`opponent_matrix`); other channel counts pass through."""
    if image.shape[1] != 3:
        return image
    return torch.einsum("ij,bjhw->bihw", opponent_matrix(image.dtype, image.device), image)


def from_opponent(image: torch.Tensor) -> torch.Tensor:
    """Inverse of :func:`to_opponent` (the transpose of the orthonormal matrix)."""
    if image.shape[1] != 3:
        return image
    return torch.einsum("ji,bjhw->bihw", opponent_matrix(image.dtype, image.device), image)
