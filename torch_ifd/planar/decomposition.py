r"""The fitted decomposition of a 2D filter (:class:`Decomposition2d`): its data, evaluation and storage.

A decomposition writes a filter ``g`` (canonical frame, pixel units) as ``s`` displaced
unit-integral Gaussians, :math:`g(y) \approx \sum_i w_i G_{\sigma_{l_i}}(y - o_i)`. This module
holds the type that the fitter (:mod:`torch_ifd.planar.decompose`) produces and the filter
(:mod:`torch_ifd.planar.filter`) reads, so that neither depends on the other, and the constants both
agree on: the lookup interpolations and the fitter's version.
"""
from __future__ import annotations

import math
import pickle
from pathlib import Path
from typing import Optional, Union

import torch

from .._checks import check_int, check_real

__all__ = ["Decomposition2d", "INTERPOLATIONS", "check_interpolation", "FITTER_VERSION", "FITTER_VERSIONS",
           "SAVE_FORMAT", "SAVE_VERSION", "ATOM_FOOTPRINT"]

#: Version of the fitting procedure; cached or packaged decompositions hash it into their file
#: names (:data:`torch_ifd.decomposition_cache.FITTER_VERSIONS`), so a change of the fitter never
#: serves stale fits. 2: moment-constrained final debias.
FITTER_VERSION = 2
#: the version field of the decomposition specs, per fitter (the family fitter counts its own
#: versions); bump one when that fitter's output changes and rebuild the packaged files
#: (``python tools/build_decompositions.py``)
FITTER_VERSIONS = {"decompose2d": f"decompose2d/{FITTER_VERSION}", "decompose2d_family": "decompose2d_family/1"}

#: how far a Gaussian atom is treated as reaching, in sigmas
ATOM_FOOTPRINT = 4.0

#: ``format`` tag of saved decompositions, and the version of the layout written (read: 1 and 2)
SAVE_FORMAT = "torch_ifd.Decomposition2d"
SAVE_VERSION = 2
_SAVE_FORMAT_V1 = "torch_ifd.Decomposition2d/1"  # version 1 carried its version in the tag
_SAVED_FIELDS = ("weights", "offsets", "levels", "level_sigmas", "kernel_error", "target", "is_family")

#: how lookups read the prefiltered stack between pixels and slices (see :mod:`torch_ifd.planar.filter`);
#: a fit is made for one of them
INTERPOLATIONS = ("linear", "quadratic")


def check_interpolation(interpolation) -> bool:
    """Validate ``interpolation``; True for ``"quadratic"``."""
    if interpolation not in INTERPOLATIONS:
        raise ValueError(f"interpolation must be one of {INTERPOLATIONS}, got {interpolation!r}")
    return interpolation == "quadratic"


def _gauss_grid(size, offsets, sigmas, weights, angle: float, scale: float) -> torch.Tensor:
    """Sample sum_i w_i G_{scale*sigma_i}(y - scale R o_i) on a (Hy, Hx) grid; weights (P, s)."""
    Hy, Hx = size
    y = torch.arange(Hy, dtype=torch.float64, device=weights.device) - Hy // 2
    x = torch.arange(Hx, dtype=torch.float64, device=weights.device) - Hx // 2
    c, s = math.cos(angle), math.sin(angle)
    ox = scale * (c * offsets[:, 0] - s * offsets[:, 1])
    oy = scale * (s * offsets[:, 0] + c * offsets[:, 1])
    sig = scale * sigmas
    gx = torch.exp(-0.5 * ((x[None, :] - ox[:, None]) / sig[:, None]) ** 2) / (math.sqrt(2 * math.pi) * sig[:, None])
    gy = torch.exp(-0.5 * ((y[None, :] - oy[:, None]) / sig[:, None]) ** 2) / (math.sqrt(2 * math.pi) * sig[:, None])
    # (P, s) x (s, Hy) x (s, Hx) -> (P, Hy, Hx)
    return torch.einsum("ps,sy,sx->pyx", weights.to(torch.float64), gy, gx)


class Decomposition2d:
    """A fitted IFD of one 2D filter or of a family of filters sharing one support.

    Attributes
    ----------
    weights : Tensor
        ``(s,)`` for a single filter, ``(P, s)`` for a family of ``P`` members.
    offsets : Tensor
        ``(s, 2)`` atom centres ``(x, y)`` in pixels, canonical frame.
    levels : Tensor
        ``(s,)`` int64 index of each atom's level into ``level_sigmas``.
    level_sigmas : Tensor
        ``(b,)`` sigma (pixels) of each level's unit-integral Gaussian, coarse to fine; only levels
        that some atom uses are kept.
    kernel_error : float or Tensor
        Relative L2 error ``||fit - g|| / ||g||`` on the fitting grid (``(P,)`` for families).
    target : Tensor or None
        The fitted kernel ``(K, K)`` or kernels ``(P, K, K)`` (zero padded to one size), float64.
    """

    def __init__(self, weights, offsets, levels, level_sigmas, kernel_error=None, target=None, is_family=None):
        self.weights = torch.as_tensor(weights)
        self.offsets = torch.as_tensor(offsets)
        self.levels = torch.as_tensor(levels, dtype=torch.int64)
        self.level_sigmas = torch.as_tensor(level_sigmas)
        if is_family is None:
            is_family = self.weights.dim() == 2
        self.is_family = bool(is_family)
        if self.is_family and self.weights.dim() != 2:
            raise ValueError(f"weights of a family must be (P, s), got shape {tuple(self.weights.shape)}")
        if not self.is_family and self.weights.dim() != 1:
            raise ValueError(f"weights of a single filter must be (s,), got shape {tuple(self.weights.shape)}")
        s = self.weights.shape[-1]
        if self.offsets.shape != (s, 2) or self.levels.shape != (s,):
            raise ValueError(
                f"offsets must be ({s}, 2) and levels ({s},), got {tuple(self.offsets.shape)} and {tuple(self.levels.shape)}"
            )
        self.kernel_error = kernel_error
        self.target = target

    # ------------------------------------------------------------------ properties
    @property
    def num_terms(self) -> int:
        """Number of atoms ``s`` (lookups per filtered value)."""
        return int(self.weights.shape[-1])

    @property
    def num_members(self) -> int:
        """``P`` for a family, 1 for a single filter."""
        return int(self.weights.shape[0]) if self.is_family else 1

    @property
    def term_sigmas(self) -> torch.Tensor:
        """``(s,)`` sigma of each atom."""
        return self.level_sigmas[self.levels]

    @property
    def reach(self) -> float:
        """``max_i |o_i| + 4 sigma_i`` in pixels at scale 1: how far the lookups and atoms reach."""
        if self.num_terms == 0:
            return 0.0
        return float((self.offsets.norm(dim=1) + ATOM_FOOTPRINT * self.term_sigmas).max())

    def __repr__(self) -> str:
        err = self.kernel_error
        if isinstance(err, torch.Tensor):
            err = f"max {float(err.max()):.3g}"
        elif err is not None:
            err = f"{err:.3g}"
        fam = f", members={self.num_members}" if self.is_family else ""
        sig = ", ".join(f"{float(s):.3g}" for s in self.level_sigmas)
        return f"Decomposition2d(terms={self.num_terms}{fam}, level_sigmas=[{sig}], kernel_error={err})"

    # ------------------------------------------------------------------ evaluation
    def member_weights(self, member=None) -> torch.Tensor:
        """Weights of one member: an int index, or a float ``p`` interpolating members ``floor(p)``, ``ceil(p)``."""
        if not self.is_family:
            if member not in (None, 0):
                raise ValueError(f"member must be None or 0 for a single filter, got {member!r}")
            return self.weights
        if member is None:
            raise ValueError("member must be given for a family")
        p = check_real(member, "member", minimum=0.0, maximum=self.num_members - 1)
        lo = min(int(math.floor(p)), self.num_members - 1)
        hi = min(lo + 1, self.num_members - 1)
        t = p - lo
        return (1.0 - t) * self.weights[lo] + t * self.weights[hi]

    def rasterize(self, size=None, angle: float = 0.0, scale: float = 1.0, member=None) -> torch.Tensor:
        """Sample the fitted filter, rotated by ``angle`` and scaled by ``scale``, at pixel centres.

        Returns ``sum_i w_i G_{k sigma_i}(y - k R(angle) o_i)`` (``k = scale``): the filter that IFD
        applies for that transform (it keeps its integral under scaling).

        Parameters
        ----------
        size : int or (int, int), optional
            Odd output size; default ``2 * ceil(scale * reach) + 1``.
        angle, scale : float
            Transform of the filter (radians; > 0).
        member : int or float, optional
            For a family: member index, or a fractional index interpolating the weights. ``None``
            rasterises every member, returning ``(P, K, K)``.

        Returns
        -------
        Tensor
            ``(K, K)`` float64 (``(P, K, K)`` for a whole family).
        """
        angle = check_real(angle, "angle")
        scale = check_real(scale, "scale", minimum=0.0, strict_minimum=True)
        if size is None:
            k = 2 * int(math.ceil(scale * self.reach)) + 1
            size = (k, k)
        elif isinstance(size, int):
            size = (check_int(size, "size", minimum=1),) * 2
        else:
            size = tuple(check_int(v, "size", minimum=1) for v in size)
        if size[0] % 2 == 0 or size[1] % 2 == 0:
            raise ValueError(f"size must be odd, got {size}")
        if self.is_family and member is None:
            w = self.weights
        else:
            w = self.member_weights(member)[None]
        out = _gauss_grid(size, self.offsets.to(torch.float64), self.term_sigmas.to(torch.float64), w, angle, scale)
        return out if (self.is_family and member is None) else out[0]

    def member(self, p) -> "Decomposition2d":
        """The single-filter decomposition of member ``p`` (int, or float to interpolate) of a family."""
        if not self.is_family:
            raise ValueError("member() needs a family decomposition (is_family=True)")
        w = self.member_weights(p)
        err = None
        tgt = None
        if isinstance(p, int) or float(p).is_integer():
            i = int(p)
            err = None if self.kernel_error is None else float(torch.as_tensor(self.kernel_error)[i])
            tgt = None if self.target is None else self.target[i]
        return Decomposition2d(w.clone(), self.offsets.clone(), self.levels.clone(), self.level_sigmas.clone(), err, tgt)

    def to(self, dtype: Optional[torch.dtype] = None, device=None) -> "Decomposition2d":
        """Copy with floating tensors cast to ``dtype`` and everything moved to ``device``."""
        def cast(t):
            if t is None or not isinstance(t, torch.Tensor):
                return t
            return t.to(device=device, dtype=dtype if (dtype is not None and t.is_floating_point()) else t.dtype)

        return Decomposition2d(
            cast(self.weights), cast(self.offsets), self.levels.to(device=device), cast(self.level_sigmas),
            cast(self.kernel_error), cast(self.target), self.is_family,
        )

    # ------------------------------------------------------------------ persistence
    def state_dict(self) -> dict:
        """The decomposition as plain tensors and numbers, tagged with :data:`SAVE_FORMAT` and
        :data:`SAVE_VERSION` (what :meth:`save` writes)."""
        from .._version import __version__

        err = self.kernel_error
        return {
            "format": SAVE_FORMAT,
            "version": SAVE_VERSION,
            "torch_ifd_version": __version__,
            "fitter_version": FITTER_VERSION,
            "weights": self.weights.cpu(),
            "offsets": self.offsets.cpu(),
            "levels": self.levels.cpu(),
            "level_sigmas": self.level_sigmas.cpu(),
            "kernel_error": err.cpu() if isinstance(err, torch.Tensor) else err,
            "target": None if self.target is None else self.target.cpu(),
            "is_family": self.is_family,
        }

    def save(self, path: Union[str, Path]) -> None:
        """Write the decomposition with ``torch.save`` (plain tensors and numbers only)."""
        torch.save(self.state_dict(), str(path))

    @classmethod
    def load(cls, path: Union[str, Path], map_location=None) -> "Decomposition2d":
        """Read a decomposition written by :meth:`save` of this or an earlier version.

        ``weights_only`` loading: no code runs. Versions: 1 (``format`` ``"torch_ifd.Decomposition2d/1"``,
        the tensors only) and 2 (``format`` :data:`SAVE_FORMAT` with ``version``, the library and
        fitter versions). A truncated or foreign file, or one written by a newer version, raises
        ``ValueError`` naming the file.
        """
        try:
            state = torch.load(str(path), map_location=map_location, weights_only=True)
        except (RuntimeError, EOFError, ValueError, OSError, pickle.UnpicklingError) as err:
            if isinstance(err, FileNotFoundError):
                raise
            raise ValueError(f"{path} is not a readable saved Decomposition2d (truncated or not a torch.save file): "
                             f"{type(err).__name__}: {str(err).splitlines()[0] if str(err) else ''}") from err
        return cls.from_state_dict(state, source=str(path))

    @classmethod
    def from_state_dict(cls, state, source: str = "the state") -> "Decomposition2d":
        """Rebuild a decomposition from :meth:`state_dict` output of this or an earlier version (see :meth:`load`)."""
        if not isinstance(state, dict):
            raise ValueError(f"{source} does not hold a saved Decomposition2d (got a {type(state).__name__})")
        fmt = state.get("format")
        if fmt == _SAVE_FORMAT_V1:
            version = 1
        elif fmt == SAVE_FORMAT:
            version = state.get("version")
            if not isinstance(version, int) or isinstance(version, bool):
                raise ValueError(f"{source} holds a Decomposition2d without a valid version (got {version!r})")
            if version > SAVE_VERSION:
                raise ValueError(f"{source} holds a Decomposition2d of format version {version}, newer than this "
                                 f"torch_ifd reads ({SAVE_VERSION}); upgrade torch_ifd")
        else:
            raise ValueError(f"{source} does not hold a saved Decomposition2d (format {fmt!r})")
        missing = [k for k in _SAVED_FIELDS if k not in state]
        if missing:
            raise ValueError(f"{source} holds a Decomposition2d of version {version} without the fields {missing}")
        return cls(state["weights"], state["offsets"], state["levels"], state["level_sigmas"],
                   state["kernel_error"], state["target"], state["is_family"])
