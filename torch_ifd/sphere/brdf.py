"""Analytic BRDFs in the local shading frame (z = normal, x = tangent).

Every BRDF has ``eval(wi, wo, param=None)`` returning :math:`\\rho(\\omega_i, \\omega_o)` **without** the
cosine factor, shape ``(..., channels)``; it is 0 when either direction is below the surface
(``z <= 0``). ``wi`` and ``wo`` are unit vectors ``(..., 3)`` pointing away from the surface (``wo``
toward the eye). ``param`` optionally overrides the BRDF's spatially varying parameter
(``param_name``, e.g. GGX ``alpha``) with a tensor broadcastable to ``wi[..., 0]``; this is how
per-pixel roughness maps are shaded and how brute-force references are computed.

References
----------
B. Walter, S. Marschner, H. Li, K. Torrance, "Microfacet Models for Refraction through Rough
Surfaces", EGSR 2007 (GGX distribution).
E. Heitz, "Understanding the Masking-Shadowing Function in Microfacet-Based BRDFs", JCGT 3(2), 2014
(anisotropic GGX, Smith Λ, height-correlated masking-shadowing).
E. P. Lafortune, Y. D. Willems, "Using the Modified Phong Reflectance Model for Physically Based
Rendering", tech. rep. CW197, KU Leuven, 1994 (normalised Phong).
C. Schlick, "An Inexpensive BRDF Model for Physically-based Rendering", CGF 13(3), 1994.
"""
from __future__ import annotations

import copy
import hashlib
import math
from typing import Optional, Sequence, Tuple, Union

import torch

from .._checks import check_real

__all__ = ["BRDF", "Lambert", "Phong", "GGX", "AnisotropicGGX", "SumBRDF"]

ColorLike = Union[float, Sequence[float]]


def _color(value: ColorLike, name: str, maximum: Optional[float] = None) -> Tuple[float, ...]:
    if isinstance(value, torch.Tensor):
        value = value.tolist()
    if isinstance(value, (list, tuple)):
        if len(value) != 3:
            raise ValueError(f"{name} must be a float or an RGB triple, got a sequence of length {len(value)}")
        return tuple(check_real(v, f"{name}[{i}]", minimum=0.0, maximum=maximum) for i, v in enumerate(value))
    return (check_real(value, name, minimum=0.0, maximum=maximum),)


def rgb3(c: Tuple[float, ...]) -> Tuple[float, float, float]:
    return tuple(c) * 3 if len(c) == 1 else tuple(c)  # type: ignore[return-value]


class BRDF:
    """Base class. Subclasses implement ``_eval(wi, wo, param)`` returning ``(..., channels)``.

    Attributes
    ----------
    channels : int
        1 (grey, broadcast over RGB) or 3.
    isotropic : bool
        Invariant under rotations about the normal (tables over view elevation only; no tangent) and
        under the mirror ``y -> -y`` (ρ depends on ``|φi - φo|``; the tables integrate half the slice).
    param_name : str or None
        Name of the spatially varying parameter accepted in ``SphericalIFD.forward(params=...)``.
    param_range : (float, float)
        Range over which the parameter is tabulated; ``param_log`` says if sampled geometrically.
    smooth : bool
        ρ is smooth in ``wi`` away from its lobe (analytic models), so view slices are projected on
        grids graded toward the lobe; False for tabulated data with jumps between bins (MERL's
        nearest-bin lookups), projected on a uniform grid (see :func:`~torch_ifd.sphere.tables.brdf_sh_slices`).
    """

    channels: int = 1
    isotropic: bool = True
    param_name: Optional[str] = None
    param_range: Tuple[float, float] = (0.0, 0.0)
    param_log: bool = False
    smooth: bool = True

    def to_device(self, device) -> "BRDF":
        """A copy whose tensors (e.g. a measured table), and those of component BRDFs, live on ``device``.

        Dtypes are kept: tables are float64 and cast at use. :class:`~torch_ifd.sphere.SphericalIFD`
        calls it on ``.to()``, so a BRDF with data follows its module like the module's own tables.
        """
        def move(value):
            if isinstance(value, torch.Tensor):
                return value.to(device=device)
            if isinstance(value, BRDF):
                return value.to_device(device)
            if isinstance(value, (list, tuple)):
                return type(value)(move(v) for v in value)
            return value

        moved = copy.copy(self)
        for name, value in vars(self).items():
            setattr(moved, name, move(value))
        return moved

    def cache_key(self) -> Optional[tuple]:
        """Everything a tabulation of this BRDF depends on, for on-disk caches; None if unknown.

        The class name and every attribute (tensors by shape, dtype and SHA-1 of their bytes, component
        BRDFs recursively). Only BRDFs defined in ``torch_ifd`` have a key: the code of a user's class
        may change without its attributes changing, so its tables are never cached on disk.

        >>> GGX(0.3).cache_key() == GGX(0.3).cache_key() != GGX(0.31).cache_key()
        True
        """
        cls = type(self)
        if not cls.__module__.startswith("torch_ifd."):
            return None
        items = []
        for name, value in sorted(vars(self).items()):
            if isinstance(value, BRDF):
                key = value.cache_key()
                if key is None:
                    return None
            elif isinstance(value, torch.Tensor):
                data = value.detach().to("cpu").contiguous()
                key = ("tensor", tuple(data.shape), str(data.dtype), hashlib.sha1(data.reshape(-1).view(torch.uint8).numpy().tobytes()).hexdigest())
            else:
                key = repr(value)
            items.append((name, key))
        return (f"{cls.__module__}.{cls.__qualname__}", tuple(items))

    def eval(self, wi: torch.Tensor, wo: torch.Tensor, param: Optional[torch.Tensor] = None) -> torch.Tensor:
        """ρ(wi, wo) without the cosine, shape ``(..., channels)`` (broadcast of ``wi``/``wo`` batch shapes)."""
        if not isinstance(wi, torch.Tensor) or not isinstance(wo, torch.Tensor):
            raise TypeError(f"wi and wo must be torch.Tensors, got {type(wi).__name__} and {type(wo).__name__}")
        if wi.shape[-1] != 3 or wo.shape[-1] != 3:
            raise ValueError(f"wi and wo must have shape (..., 3), got {tuple(wi.shape)} and {tuple(wo.shape)}")
        if param is not None and self.param_name is None:
            raise ValueError(f"{type(self).__name__} has no spatially varying parameter, but param was given")
        out = self._eval(wi, wo, param)
        visible = ((wi[..., 2] > 0) & (wo[..., 2] > 0)).unsqueeze(-1)
        return torch.where(visible, out, torch.zeros((), dtype=out.dtype, device=out.device))

    def _eval(self, wi, wo, param):  # pragma: no cover - abstract
        raise NotImplementedError

    def _rgb(self, values: Tuple[float, ...], like: torch.Tensor) -> torch.Tensor:
        return torch.tensor(values, dtype=like.dtype, device=like.device)

    def lobe_width(self, param: Optional[float] = None) -> float:
        """Angular width (radians) of the narrowest feature of the cosine-weighted slice (quadrature hint)."""
        return 1.0

    def default_param(self) -> Optional[float]:
        return None

    def fused_lights(self) -> Optional[Tuple[str, Tuple[float, float, float], float, float]]:
        """How the fused CPU light kernel evaluates this BRDF, or None (the lights then go through :meth:`eval`).

        Returns ``(model, rgb, a1, a2)``: ``model`` one of the closed forms the kernel implements
        (``"lambert"``, ``"phong"``, ``"ggx"``, ``"aniso_ggx"``), its colour and two shape
        parameters. A new BRDF needs nothing here: the default evaluates its lights with ``eval``.
        """
        return None

    def __add__(self, other: "BRDF") -> "SumBRDF":
        return SumBRDF(self, other)

    def __repr__(self) -> str:
        fields = ", ".join(f"{k}={v!r}" for k, v in vars(self).items() if not k.startswith("_"))
        return f"{type(self).__name__}({fields})"


class Lambert(BRDF):
    """Lambertian reflector :math:`\\rho = a/\\pi` (``albedo`` ``a``: float or RGB, default 1)."""

    def __init__(self, albedo: ColorLike = 1.0):
        self.albedo = _color(albedo, "albedo")
        self.channels = len(self.albedo)

    def fused_lights(self):
        return "lambert", rgb3(self.albedo), 0.0, 0.0

    def _eval(self, wi, wo, param):
        shape = torch.broadcast_shapes(wi.shape[:-1], wo.shape[:-1])
        a = self._rgb(self.albedo, wi) / math.pi
        return a.expand(*shape, self.channels)


class Phong(BRDF):
    """Normalised (energy-conserving) Phong lobe, :math:`\\rho = k_s\\frac{n+2}{2\\pi}\\max(0, r\\cdot\\omega_i)^n`.

    ``r = (-wo_x, -wo_y, wo_z)`` is the mirror direction of ``wo``. ``exponent`` ``n >= 0``; ``albedo``
    ``k_s`` (float or RGB). Spatially varying parameter: ``exponent`` (tabulated geometrically over
    ``[1, 300]`` by default; see ``SphericalIFD(param_range=...)``).
    """

    param_name = "exponent"
    param_range = (1.0, 300.0)
    param_log = True

    def __init__(self, exponent: float = 32.0, albedo: ColorLike = 1.0):
        self.exponent = check_real(exponent, "exponent", minimum=0.0)
        self.albedo = _color(albedo, "albedo")
        self.channels = len(self.albedo)

    def default_param(self):
        return self.exponent

    def fused_lights(self):
        return "phong", rgb3(self.albedo), self.exponent, 0.0

    def lobe_width(self, param=None):
        n = self.exponent if param is None else param
        return min(1.0, 1.0 / math.sqrt(n + 1.0))

    def _eval(self, wi, wo, param):
        n = self.exponent if param is None else param
        r = wo * torch.tensor([-1.0, -1.0, 1.0], dtype=wo.dtype, device=wo.device)
        c = (wi * r).sum(-1).clamp_min(0.0)
        if isinstance(n, torch.Tensor):
            n = n.to(wi)
        val = (n + 2.0) / (2.0 * math.pi) * torch.pow(c, n)
        return val.unsqueeze(-1) * self._rgb(self.albedo, wi)


def _schlick(f0: torch.Tensor, cos_d: torch.Tensor) -> torch.Tensor:
    x = 1.0 - cos_d.clamp(0.0, 1.0)
    x2 = x * x
    return f0 + (1.0 - f0) * (x2 * x2 * x).unsqueeze(-1)  # products, not pow: this runs on every quadrature node


def _half_vector_cosines(wi: torch.Tensor, wo: torch.Tensor):
    """``(h_z, wi·h, 1/|wi + wo|)`` of the half vector ``h = (wi + wo)/|wi + wo|`` of unit directions.

    Component products instead of forming ``h``: ``|wi + wo|² = 2 + 2 wi·wo``, ``wi·h = (1 + wi·wo)/|wi + wo|``
    (no reductions over the last axis, which are slow on large batches).
    """
    ix, iy, iz = wi.unbind(-1)
    ox, oy, oz = wo.unbind(-1)
    dot = ix * ox + iy * oy + iz * oz
    inv = torch.rsqrt((2.0 + 2.0 * dot).clamp_min(1e-60))
    return (iz + oz) * inv, (1.0 + dot) * inv, inv


class GGX(BRDF):
    """Isotropic GGX microfacet BRDF (Walter et al. 2007) with height-correlated Smith masking.

    .. math:: \\rho = \\frac{F(\\omega_i\\cdot h)\\,D(h)\\,G_2(\\omega_i,\\omega_o)}{4\\cos\\theta_i\\cos\\theta_o},\\quad
              D = \\frac{\\alpha^2}{\\pi(\\cos^2\\theta_h(\\alpha^2-1)+1)^2},\\quad
              G_2 = \\frac{1}{1+\\Lambda(\\omega_i)+\\Lambda(\\omega_o)}

    with :math:`\\Lambda = (\\sqrt{1+\\alpha^2\\tan^2\\theta}-1)/2` and Schlick's Fresnel
    :math:`F = f_0 + (1-f_0)(1-\\omega_i\\cdot h)^5`. ``alpha`` is the usual GGX roughness (not squared);
    ``f0=1`` gives a perfect mirror-coloured conductor. Spatially varying parameter: ``alpha``
    (tabulated geometrically over ``[0.1, 1]`` by default; narrower lobes need finer slice
    quadrature, whose cost grows as ``alpha**-2``; see ``SphericalIFD(param_range=...)``).
    """

    param_name = "alpha"
    param_range = (0.1, 1.0)
    param_log = True

    def __init__(self, alpha: float = 0.3, f0: ColorLike = 0.04):
        self.alpha = check_real(alpha, "alpha", minimum=1e-3, maximum=1.0)
        self.f0 = _color(f0, "f0", maximum=1.0)
        self.channels = len(self.f0)

    def default_param(self):
        return self.alpha

    def fused_lights(self):
        return "ggx", rgb3(self.f0), self.alpha, 0.0

    def lobe_width(self, param=None):
        return self.alpha if param is None else float(param)

    def _eval(self, wi, wo, param):
        a = self.alpha if param is None else param
        a2 = a * a
        ch, cos_d, _ = _half_vector_cosines(wi, wo)
        ci, co = wi[..., 2].clamp_min(1e-12), wo[..., 2].clamp_min(1e-12)
        t = ch * ch * (a2 - 1.0) + 1.0
        d = a2 / (math.pi * (t * t))
        lam_i = 0.5 * (torch.sqrt(1.0 + a2 * (1.0 - ci * ci) / (ci * ci)) - 1.0)
        lam_o = 0.5 * (torch.sqrt(1.0 + a2 * (1.0 - co * co) / (co * co)) - 1.0)
        g2 = 1.0 / (1.0 + lam_i + lam_o)
        f = _schlick(self._rgb(self.f0, wi), cos_d)
        return f * (d * g2 / (4.0 * ci * co)).unsqueeze(-1)


class AnisotropicGGX(BRDF):
    """Anisotropic GGX (Heitz 2014): roughness ``alpha_u`` along the tangent (x), ``alpha_v`` along y.

    .. math:: D(h) = \\frac{1}{\\pi\\alpha_u\\alpha_v\\,(h_x^2/\\alpha_u^2 + h_y^2/\\alpha_v^2 + h_z^2)^2},\\quad
              \\Lambda(\\omega) = \\frac{\\sqrt{1 + (\\alpha_u^2\\omega_x^2 + \\alpha_v^2\\omega_y^2)/\\omega_z^2}-1}{2}

    with height-correlated Smith :math:`G_2` and Schlick Fresnel as in :class:`GGX`. Needs a
    ``tangent`` when shading. Spatially varying parameter: ``alpha_v`` (``alpha_u`` fixed; tabulated
    geometrically over ``[0.1, 1]`` by default), which sweeps the anisotropy.
    """

    isotropic = False
    param_name = "alpha_v"
    param_range = (0.1, 1.0)
    param_log = True

    def __init__(self, alpha_u: float = 0.2, alpha_v: float = 0.5, f0: ColorLike = 0.04):
        self.alpha_u = check_real(alpha_u, "alpha_u", minimum=1e-3, maximum=1.0)
        self.alpha_v = check_real(alpha_v, "alpha_v", minimum=1e-3, maximum=1.0)
        self.f0 = _color(f0, "f0", maximum=1.0)
        self.channels = len(self.f0)

    def default_param(self):
        return self.alpha_v

    def fused_lights(self):
        return "aniso_ggx", rgb3(self.f0), self.alpha_u, self.alpha_v

    def lobe_width(self, param=None):
        av = self.alpha_v if param is None else float(param)
        return math.sqrt(self.alpha_u * av)  # the slice is smooth enough along the wide axis

    def _eval(self, wi, wo, param):
        au = self.alpha_u
        av = self.alpha_v if param is None else param
        hz, cos_d, inv = _half_vector_cosines(wi, wo)
        hx, hy = (wi[..., 0] + wo[..., 0]) * inv, (wi[..., 1] + wo[..., 1]) * inv
        t = (hx / au) ** 2 + (hy / av) ** 2 + hz * hz
        d = 1.0 / (math.pi * au * av * (t * t))

        def lam(w):
            z2 = w[..., 2].clamp_min(1e-12) ** 2
            return 0.5 * (torch.sqrt(1.0 + (au * au * w[..., 0] ** 2 + av * av * w[..., 1] ** 2) / z2) - 1.0)

        g2 = 1.0 / (1.0 + lam(wi) + lam(wo))
        ci, co = wi[..., 2].clamp_min(1e-12), wo[..., 2].clamp_min(1e-12)
        f = _schlick(self._rgb(self.f0, wi), cos_d)
        return f * (d * g2 / (4.0 * ci * co)).unsqueeze(-1)


class SumBRDF(BRDF):
    """Sum of two BRDFs (e.g. ``Lambert(0.5) + AnisotropicGGX(...)``); its varying parameter is the
    first component's that has one."""

    def __init__(self, first: BRDF, second: BRDF):
        if not isinstance(first, BRDF) or not isinstance(second, BRDF):
            raise TypeError("SumBRDF components must be BRDF instances")
        self.first, self.second = first, second
        self.channels = max(first.channels, second.channels)
        self.isotropic = first.isotropic and second.isotropic
        self.smooth = first.smooth and second.smooth
        owner = first if first.param_name else (second if second.param_name else None)
        self._owner = owner
        if owner is not None:
            self.param_name, self.param_range, self.param_log = owner.param_name, owner.param_range, owner.param_log

    def default_param(self):
        return None if self._owner is None else self._owner.default_param()

    def lobe_width(self, param=None):
        w1 = self.first.lobe_width(param if self._owner is self.first else None)
        w2 = self.second.lobe_width(param if self._owner is self.second else None)
        return min(w1, w2)

    def _eval(self, wi, wo, param):
        a = self.first._eval(wi, wo, param if self._owner is self.first else None)
        b = self.second._eval(wi, wo, param if self._owner is self.second else None)
        return a + b
