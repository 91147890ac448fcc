r"""The paper's multi-level Gaussian dictionary (Section 4.1), as a matrix-free separable operator.

Level ``l`` holds displaced copies of the unit-integral isotropic Gaussian

.. math:: G_{\sigma_l}(y) = \frac{1}{2\pi\sigma_l^2} \exp\!\left(-\frac{|y|^2}{2\sigma_l^2}\right),
          \qquad \sigma_{l+1} = \sigma_l / 2,

whose centres lie on a uniform grid of spacing ``h_l = spacing * sigma_l`` (the paper's Nyquist
density is ``spacing = 1``: ``2^l x 2^l`` points over the support when ``sigma_l = 2^{-l}`` of it).
The grid is symmetric about the kernel centre (the origin is always an atom), so symmetric filters
get symmetric fits.

**Rasterisation.** An atom is the continuous Gaussian *point sampled* at pixel centres. For
``sigma >= 0.8`` px its samples sum to ``1 + O(exp(-2 pi^2 sigma^2))`` (< 4e-6), i.e. an atom at an integer
offset equals, to that accuracy, the discrete unit-sum sampled Gaussian the prefilter convolves the
image with, and correlating an image with the rasterised fit equals the IFD output for a constant
transform. That is why the finest level defaults to ``sigma >= 0.8`` px (``min_sigma``).

**Operator.** Gaussians are separable, so with ``B^x_l[i, j] = g_{\sigma_l}(x_i - c^x_j)`` (1D
samples) the image of the level's coefficient grid ``X_l`` is ``B^y_l X_l (B^x_l)^T`` and the adjoint
of a residual ``R`` is ``(B^y_l)^T R B^x_l``: the dictionary never exists as a dense matrix (a
257 x 257 kernel with a fine level would need > 10^9 entries), products cost O(K n) per level.
Atoms whose footprint sees negligible filter energy are pruned by a mask per level.
"""
from __future__ import annotations

import math
from typing import List, Sequence

import torch

__all__ = ["GaussianDictionary", "choose_level_sigmas", "energy_extent"]


def _gauss1d(d: torch.Tensor, sigma: float) -> torch.Tensor:
    return torch.exp(-0.5 * (d / sigma) ** 2) / (math.sqrt(2.0 * math.pi) * sigma)


def energy_extent(kernel: torch.Tensor, rel: float = 1e-6) -> tuple:
    """Half extents ``(ex, ey)`` in pixels of the box holding every pixel with ``|g| > rel * max|g|``."""
    Ky, Kx = kernel.shape
    a = kernel.abs()
    keep = a > rel * a.max()
    ys, xs = torch.nonzero(keep, as_tuple=True)
    ex = float((xs - Kx // 2).abs().max())
    ey = float((ys - Ky // 2).abs().max())
    return ex, ey


def detail_scale(kernel: torch.Tensor) -> float:
    r"""Finest detail of a kernel: ``1 / sqrt(2 * lambda_max(Cov_omega))`` of its power spectrum.

    ``Cov_omega`` is the second-moment matrix of the angular frequency (rad/px) weighted by
    ``|ĝ(omega)|^2``. For a Gaussian of widths ``(sigma_u, sigma_v)`` it returns ``min(sigma_u, sigma_v)``
    exactly, for its second derivative ``sigma / sqrt(5)``; sharp-edged kernels give small values.
    """
    Ky, Kx = kernel.shape
    n = 2 * max(Ky, Kx)
    spec = torch.fft.fft2(kernel, s=(n, n)).abs() ** 2
    w = torch.fft.fftfreq(n, dtype=torch.float64) * 2.0 * math.pi
    wy, wx = torch.meshgrid(w, w, indexing="ij")
    total = spec.sum()
    cxx = (spec * wx * wx).sum() / total
    cyy = (spec * wy * wy).sum() / total
    cxy = (spec * wx * wy).sum() / total
    lam = 0.5 * (cxx + cyy) + torch.sqrt(0.25 * (cxx - cyy) ** 2 + cxy**2)
    moment = float(1.0 / torch.sqrt(2.0 * lam))
    # heavy spectral tails (sharp edges: disks, boxes, lines) are invisible to the second moment:
    # also take the radius omega_0 outside which only a fraction eps of the energy lies, and the
    # width sqrt(ln(1/eps)) / omega_0 (>= sigma_v for a Gaussian, whose tail is exp(-omega^2 sigma^2))
    eps = 1e-6
    radius = torch.sqrt(wx * wx + wy * wy).flatten()
    order = torch.argsort(radius, descending=True)
    tail = torch.cumsum(spec.flatten()[order], 0) / total
    k = int(torch.searchsorted(tail, torch.tensor(eps, dtype=tail.dtype)))
    omega0 = float(radius[order][min(k, len(order) - 1)])
    tail_width = math.sqrt(math.log(1.0 / eps)) / max(omega0, 1e-12)
    return min(moment, tail_width)


def spatial_scale(kernel: torch.Tensor) -> float:
    """Largest standard deviation ``sqrt(lambda_max)`` of the spatial second moments of ``|g|``."""
    Ky, Kx = kernel.shape
    a = kernel.abs()
    y = torch.arange(Ky, dtype=torch.float64)[:, None] - Ky // 2
    x = torch.arange(Kx, dtype=torch.float64)[None, :] - Kx // 2
    m = a.sum()
    mx, my = (a * x).sum() / m, (a * y).sum() / m
    cxx = (a * (x - mx) ** 2).sum() / m
    cyy = (a * (y - my) ** 2).sum() / m
    cxy = (a * (x - mx) * (y - my)).sum() / m
    lam = 0.5 * (cxx + cyy) + torch.sqrt(0.25 * (cxx - cyy) ** 2 + cxy**2)
    return float(torch.sqrt(lam))


# Band-pass (signed) kernels such as Gaussian derivatives have spectra ~ |omega|^n G(omega): the
# spectral moment sees their high-frequency weighting and reports sigma/sqrt(3) (first derivative) or
# sigma/sqrt(5) (second), finer than the atoms they are best built from, unless the detail comes
# from the Gaussian profile across (a derivative along the long axis). decompose2d therefore fits
# signed kernels with both anchors (1x and SIGNED_FACTOR x) and keeps the better fit. Measured on
# Gaussian derivatives (64 terms, image domain): the 1.4x anchor gains 5-15 dB where it wins
# (e.g. yy of 4x2 px: 55 -> 65 dB, y of 8x2: 56 -> 67 dB).
SIGNED_FACTOR = 1.4


def is_signed(kernel: torch.Tensor) -> bool:
    """Whether a kernel has significant negative lobes (a derivative-like, band-pass filter)."""
    return bool(kernel.min() < -1e-3 * kernel.abs().max())


def choose_level_sigmas(
    kernel: torch.Tensor,
    levels=None,
    min_sigma: float = 0.8,
    signed_factor: float = 1.0,
) -> List[float]:
    """Level sigmas (coarse to fine, halving per level) for a kernel or a ``(P, K, K)`` stack of kernels.

    The finest level is anchored at the kernel's finest detail (:func:`detail_scale`, times
    ``signed_factor`` for kernels with negative lobes, at least ``min_sigma``; the finest over the
    members of a stack), so e.g. a Gaussian of width ``sigma_v`` across is fitted by atoms of exactly
    that width; coarser levels double up to half the largest
    spatial standard deviation (at least two levels). ``levels`` overrides: an int keeps that many
    levels from the finest up, a sequence gives the sigmas explicitly.
    """
    if levels is not None and not isinstance(levels, int):
        return sorted((float(s) for s in levels), reverse=True)
    stack = kernel if kernel.dim() == 3 else kernel[None]
    finest = min(max(min_sigma, signed_factor * detail_scale(k) if is_signed(k) else detail_scale(k)) for k in stack)
    cap = max(2.0 * finest, 0.5 * max(spatial_scale(k) for k in stack))
    sig = [finest]
    if isinstance(levels, int):
        for _ in range(levels - 1):
            sig.append(sig[-1] * 2.0)
    else:
        while sig[-1] * 2.0 <= cap * 1.0001:
            sig.append(sig[-1] * 2.0)
    return sorted(sig, reverse=True)


class GaussianDictionary:
    """Multi-level displaced Gaussians on a fitting grid, with matrix-free products.

    Parameters
    ----------
    grid_shape : (int, int)
        ``(Hy, Hx)`` odd size of the fitting grid (pixel centres, origin at the centre).
    level_sigmas : sequence of float
        Mother-kernel sigma per level (pixels).
    extent : (float, float)
        Half extents ``(ex, ey)`` in pixels of the box where atom centres may lie.
    spacing : float
        Grid spacing of level ``l`` in units of ``sigma_l``.
    masks : list of Tensor, optional
        Boolean ``(n_y, n_x)`` masks of the atoms kept per level (all atoms when omitted).

    Attributes
    ----------
    num_atoms : int
        Number of active atoms ``n``; coefficient vectors are ``(..., n)``.
    offsets : Tensor
        ``(n, 2)`` float64 atom centres ``(x, y)`` in pixels.
    levels : Tensor
        ``(n,)`` int64 level index of each atom.
    """

    def __init__(self, grid_shape, level_sigmas: Sequence[float], extent, spacing: float = 1.0, masks=None,
                 device=None, dtype=torch.float64):
        self.grid_shape = (int(grid_shape[0]), int(grid_shape[1]))
        self.level_sigmas = [float(s) for s in level_sigmas]
        self.spacing = float(spacing)
        self.dtype = dtype
        Hy, Hx = self.grid_shape
        py = torch.arange(Hy, dtype=torch.float64) - Hy // 2
        px = torch.arange(Hx, dtype=torch.float64) - Hx // 2
        ex, ey = extent
        self.centres = []  # per level: (cy, cx) 1D
        self.Bx, self.By = [], []
        for sigma in self.level_sigmas:
            h = self.spacing * sigma
            nx, ny = int(math.floor(ex / h + 1e-9)), int(math.floor(ey / h + 1e-9))
            cx = torch.arange(-nx, nx + 1, dtype=torch.float64) * h
            cy = torch.arange(-ny, ny + 1, dtype=torch.float64) * h
            self.centres.append((cy, cx))
            self.Bx.append(_gauss1d(px[:, None] - cx[None, :], sigma).to(device=device, dtype=dtype))
            self.By.append(_gauss1d(py[:, None] - cy[None, :], sigma).to(device=device, dtype=dtype))
        self.set_masks(masks)

    # ------------------------------------------------------------------ structure
    def set_masks(self, masks=None) -> None:
        """Select the active atoms of each level (boolean ``(n_y, n_x)`` per level)."""
        if masks is None:
            masks = [torch.ones(len(cy), len(cx), dtype=torch.bool) for cy, cx in self.centres]
        self.masks = [m.cpu() for m in masks]
        self.index = [torch.nonzero(m.flatten(), as_tuple=True)[0].to(self.Bx[0].device) for m in self.masks]
        sizes = [len(i) for i in self.index]
        self.slices = []
        start = 0
        for n in sizes:
            self.slices.append(slice(start, start + n))
            start += n
        self.num_atoms = start
        offs, levs = [], []
        for l, ((cy, cx), m) in enumerate(zip(self.centres, self.masks)):
            yy, xx = torch.meshgrid(cy, cx, indexing="ij")
            offs.append(torch.stack([xx[m], yy[m]], dim=-1))
            levs.append(torch.full((int(m.sum()),), l, dtype=torch.int64))
        self.offsets = torch.cat(offs) if offs else torch.zeros(0, 2, dtype=torch.float64)
        self.levels = torch.cat(levs) if levs else torch.zeros(0, dtype=torch.int64)

    def correlate_levels(self, image: torch.Tensor) -> List[torch.Tensor]:
        """Full-grid adjoint per level: ``(B^y_l)^T R B^x_l`` for ``image`` of shape ``(..., Hy, Hx)``."""
        image = image.to(self.Bx[0])
        return [By.T @ image @ Bx for By, Bx in zip(self.By, self.Bx)]

    def prune(self, kernel: torch.Tensor, rel: float) -> None:
        """Keep atoms whose correlation with ``|kernel|`` (or ``max_p |kernel_p|``) exceeds ``rel`` of the maximum."""
        a = kernel.abs()
        if a.dim() == 3:
            a = a.max(dim=0).values
        corr = self.correlate_levels(a)
        # compare atoms of all levels on the same footing: correlation with unit-L2 atoms
        normed = []
        for c, By, Bx in zip(corr, self.By, self.Bx):
            normed.append(c / torch.outer(By.norm(dim=0), Bx.norm(dim=0)))
        top = max(float(c.max()) for c in normed)
        self.set_masks([c.cpu() > rel * top for c in normed])

    # ------------------------------------------------------------------ operators
    def apply(self, x: torch.Tensor) -> torch.Tensor:
        """``A x``: coefficients ``(..., n)`` -> image ``(..., Hy, Hx)``."""
        lead = x.shape[:-1]
        out = torch.zeros(*lead, *self.grid_shape, dtype=x.dtype, device=x.device)
        for l, (By, Bx) in enumerate(zip(self.By, self.Bx)):
            ny, nx = By.shape[1], Bx.shape[1]
            if len(self.index[l]) == 0:
                continue
            X = torch.zeros(*lead, ny * nx, dtype=x.dtype, device=x.device)
            X[..., self.index[l]] = x[..., self.slices[l]]
            X = X.reshape(*lead, ny, nx)
            # pick the cheaper association order
            if ny <= nx:
                out = out + By @ (X @ Bx.T)
            else:
                out = out + (By @ X) @ Bx.T
        return out

    def adjoint(self, r: torch.Tensor) -> torch.Tensor:
        """``A^T r``: image ``(..., Hy, Hx)`` -> coefficients ``(..., n)``."""
        parts = []
        for l, (By, Bx) in enumerate(zip(self.By, self.Bx)):
            if len(self.index[l]) == 0:
                continue
            ny, nx = By.shape[1], Bx.shape[1]
            if ny <= nx:
                C = By.T @ (r @ Bx)
            else:
                C = (By.T @ r) @ Bx
            parts.append(C.reshape(*C.shape[:-2], ny * nx)[..., self.index[l]])
        return torch.cat(parts, dim=-1)

    def column_norms(self) -> torch.Tensor:
        """``(n,)`` L2 norm of each active atom on the fitting grid."""
        parts = [torch.outer(By.norm(dim=0), Bx.norm(dim=0)).flatten()[self.index[l]]
                 for l, (By, Bx) in enumerate(zip(self.By, self.Bx))]
        return torch.cat(parts)

    def column_sums(self) -> torch.Tensor:
        """``(n,)`` sum of each active atom's samples on the fitting grid (~1 away from the border)."""
        parts = [torch.outer(By.sum(dim=0), Bx.sum(dim=0)).flatten()[self.index[l]]
                 for l, (By, Bx) in enumerate(zip(self.By, self.Bx))]
        return torch.cat(parts)

    def columns(self, atoms: torch.Tensor) -> torch.Tensor:
        """Dense ``(Hy * Hx, s)`` matrix of the selected active atoms (indices into ``0..n-1``)."""
        atoms = atoms.to(torch.int64).cpu()
        cols = torch.empty(self.grid_shape[0] * self.grid_shape[1], len(atoms), dtype=self.dtype,
                           device=self.Bx[0].device)
        for l, (By, Bx) in enumerate(zip(self.By, self.Bx)):
            sl = self.slices[l]
            sel = ((atoms >= sl.start) & (atoms < sl.stop)).nonzero(as_tuple=True)[0]
            if len(sel) == 0:
                continue
            flat = self.index[l].cpu()[atoms[sel] - sl.start]
            nx = Bx.shape[1]
            iy, ix = flat // nx, flat % nx
            cols[:, sel.to(cols.device)] = (By[:, iy.to(By.device)][:, None, :] * Bx[:, ix.to(Bx.device)][None, :, :]).reshape(
                -1, len(sel)
            )
        return cols
