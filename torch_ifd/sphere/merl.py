"""MERL measured BRDFs (Matusik et al. 2003): the binary format, reading, writing, evaluation.

File layout (little-endian): three ``int32`` dimensions ``(n_θh, n_θd, n_φd)`` (``(90, 90, 180)`` in the
database), then ``3 * n_θh * n_θd * n_φd`` ``float64`` values, all red, then all green, then all blue,
each stored divided by its channel scale ``(1/1500, 1.15/1500, 1.66/1500)``; within a channel the
``φd`` index runs fastest, then ``θd``, then ``θh``. Indexing (as in the reference ``BRDFRead.cpp``):
``i_θh = floor(n_θh sqrt(θh / (π/2)))`` (non-linear, dense near the specular peak),
``i_θd = floor(n_θd θd / (π/2))``, ``i_φd = floor(n_φd φd / π)`` with ``φd`` folded into ``[0, π)`` by
reciprocity; all clamped to the table. Negative entries mark missing samples and are read as 0.
The half/difference angles follow Rusinkiewicz (1998).

References
----------
W. Matusik, H. Pfister, M. Brand, L. McMillan, "A Data-Driven Reflectance Model", SIGGRAPH 2003.
S. Rusinkiewicz, "A New Change of Variables for Efficient BRDF Representation", EGWR 1998.
"""
from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Tuple, Union

import numpy as np
import torch

from .._checks import check_real
from .brdf import BRDF

__all__ = ["MERL", "read_merl", "write_merl", "merl_table_from_brdf", "half_diff_angles", "directions_from_half_diff", "MERL_SCALES", "MERL_DIMS"]

MERL_SCALES = (1.0 / 1500.0, 1.15 / 1500.0, 1.66 / 1500.0)
MERL_DIMS = (90, 90, 180)
_MAX_DIM = 4096


def read_merl(path: Union[str, os.PathLike]) -> torch.Tensor:
    """Read a MERL ``.binary`` file into a ``(3, n_θh, n_θd, n_φd)`` float64 tensor of BRDF values.

    Raises ``ValueError`` for a truncated file, a file with trailing bytes, or implausible dimensions.
    """
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"path: no such MERL file: {str(p)!r}")
    size = p.stat().st_size
    with open(p, "rb") as f:
        head = f.read(12)
    if len(head) < 12:
        raise ValueError(f"MERL file {str(p)!r} is truncated: {size} bytes, the header alone needs 12")
    dims = np.frombuffer(head, dtype="<i4")
    if (dims <= 0).any() or (dims > _MAX_DIM).any():
        raise ValueError(f"MERL file {str(p)!r} has invalid dimensions {dims.tolist()} (each must be in 1..{_MAX_DIM})")
    n = int(np.prod(dims.astype(np.int64)))
    expected = 12 + 3 * n * 8
    # the declared size is checked against the file's before anything is read or allocated
    if size != expected:
        raise ValueError(
            f"MERL file {str(p)!r} is malformed: dimensions {dims.tolist()} need {expected} bytes, the file has {size}"
            + (" (truncated)" if size < expected else " (trailing data)")
        )
    raw = p.read_bytes()
    if len(raw) != expected:  # changed while being read
        raise ValueError(f"MERL file {str(p)!r} changed size while being read ({len(raw)} bytes, {expected} expected)")
    data = np.frombuffer(raw[12:], dtype="<f8").reshape(3, *dims.tolist()).copy()
    if not np.isfinite(data).all():
        raise ValueError(f"MERL file {str(p)!r} holds NaN or Inf values")
    scales = np.asarray(MERL_SCALES).reshape(3, 1, 1, 1)
    return torch.from_numpy(np.where(data < 0, 0.0, data) * scales)


def write_merl(path: Union[str, os.PathLike], table: torch.Tensor, missing: torch.Tensor = None) -> None:
    """Write a ``(3, n_θh, n_θd, n_φd)`` table of BRDF values in the MERL binary format.

    ``missing`` (bool, same spatial shape) marks samples stored as -1 (missing), as in the database.
    """
    t = torch.as_tensor(table, dtype=torch.float64)
    if t.dim() != 4 or t.shape[0] != 3:
        raise ValueError(f"table must have shape (3, n_theta_h, n_theta_d, n_phi_d), got {tuple(t.shape)}")
    data = t.numpy() / np.asarray(MERL_SCALES).reshape(3, 1, 1, 1)
    if missing is not None:
        data = np.where(np.asarray(missing)[None], -1.0, data)
    with open(path, "wb") as f:
        f.write(np.asarray(t.shape[1:], dtype="<i4").tobytes())
        f.write(np.ascontiguousarray(data, dtype="<f8").tobytes())


def half_diff_angles(wi: torch.Tensor, wo: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Rusinkiewicz angles ``(θh, θd, φd)`` of local directions ``(..., 3)``."""
    h = wi + wo
    h = h / h.norm(dim=-1, keepdim=True).clamp_min(1e-30)
    th = torch.acos(h[..., 2].clamp(-1, 1))
    ph = torch.atan2(h[..., 1], h[..., 0])
    x, y, z = wi.unbind(-1)
    cp, sp = torch.cos(ph), torch.sin(ph)
    x1, y1 = x * cp + y * sp, -x * sp + y * cp  # rotate by -φh about the normal
    ct, st = torch.cos(th), torch.sin(th)
    x2, z2 = x1 * ct - z * st, x1 * st + z * ct  # then by -θh about the binormal
    td = torch.acos(z2.clamp(-1, 1))
    pd = torch.atan2(y1, x2)
    return th, td, pd


def directions_from_half_diff(th, td, pd):
    """Inverse of :func:`half_diff_angles` with φh = 0: local ``wi, wo``."""
    d = torch.stack([torch.sin(td) * torch.cos(pd), torch.sin(td) * torch.sin(pd), torch.cos(td)], -1)
    ct, st = torch.cos(th), torch.sin(th)
    wi = torch.stack([d[..., 0] * ct + d[..., 2] * st, d[..., 1], -d[..., 0] * st + d[..., 2] * ct], -1)
    h = torch.stack([st, torch.zeros_like(st), ct], -1)
    wo = 2 * (wi * h).sum(-1, keepdim=True) * h - wi
    return wi, wo


def merl_table_from_brdf(brdf: BRDF, dims: Tuple[int, int, int] = MERL_DIMS):
    """Sample an analytic BRDF at the MERL bin centres; returns ``(table (3, *dims), missing (*dims))``.

    Bin centres: ``θh = ((i+½)/n_θh)² π/2``, ``θd = (j+½)/n_θd · π/2``, ``φd = (k+½)/n_φd · π``.
    Samples with either direction below the surface are flagged missing.
    """
    a, b, c = dims
    th = ((torch.arange(a, dtype=torch.float64) + 0.5) / a) ** 2 * (math.pi / 2)
    td = (torch.arange(b, dtype=torch.float64) + 0.5) / b * (math.pi / 2)
    pd = (torch.arange(c, dtype=torch.float64) + 0.5) / c * math.pi
    TH, TD, PD = torch.meshgrid(th, td, pd, indexing="ij")
    wi, wo = directions_from_half_diff(TH, TD, PD)
    rho = brdf.eval(wi, wo).expand(*TH.shape, 3) if brdf.channels == 1 else brdf.eval(wi, wo)
    missing = (wi[..., 2] <= 0) | (wo[..., 2] <= 0)
    return rho.permute(3, 0, 1, 2).contiguous(), missing


class MERL(BRDF):
    """A measured isotropic BRDF in the MERL format, evaluated by nearest-bin lookup (like ``BRDFRead.cpp``).

    Parameters
    ----------
    source : path or Tensor
        A MERL ``.binary`` file, or a ``(3, n_θh, n_θd, n_φd)`` table of BRDF values.
    lobe_width : float
        Narrowest angular feature (radians) assumed when projecting view slices (quadrature hint).
    """

    channels = 3
    smooth = False  # nearest-bin lookups jump between bins: slices are projected on the uniform grid

    def __init__(self, source, lobe_width: float = 0.1):
        if isinstance(source, torch.Tensor):
            table = source.to(torch.float64)
            if table.dim() != 4 or table.shape[0] != 3:
                raise ValueError(f"source table must have shape (3, n_theta_h, n_theta_d, n_phi_d), got {tuple(table.shape)}")
        else:
            table = read_merl(source)
        self.table = table
        self.dims = tuple(table.shape[1:])
        self._lobe = check_real(lobe_width, "lobe_width", minimum=1e-3, maximum=2.0)

    def lobe_width(self, param=None):
        return self._lobe

    def __repr__(self):
        return f"MERL(dims={self.dims})"

    def _eval(self, wi, wo, param):
        wi, wo = torch.broadcast_tensors(wi, wo)
        th, td, pd = half_diff_angles(wi, wo)
        a, b, c = self.dims
        pd = torch.where(pd < 0, pd + math.pi, pd)
        i = torch.floor(a * torch.sqrt((th / (math.pi / 2)).clamp_min(0))).long().clamp(0, a - 1)
        j = torch.floor(td / (math.pi / 2) * b).long().clamp(0, b - 1)
        k = torch.floor(pd / math.pi * c).long().clamp(0, c - 1)
        flat = (i * b + j) * c + k
        tab = self.table.reshape(3, -1).to(device=wi.device, dtype=wi.dtype)
        return tab[:, flat].movedim(0, -1)
