"""What shading reads: a prefiltered environment (:class:`PrefilteredEnvironment`) and the tables
a BRDF contributes at an order (:class:`ShadingTables`), and how they are built."""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import List, Optional, Tuple

import numpy as np
import torch

from .._backends import to_numpy
from .._state import DropsCachesOnPickle, cache_field
from .brdf import BRDF
from .directions import zh_directions
from .envmap import check_envmap, clean_envmap, sh_project
from .lights import extract_lights
from .residual import ResidualDetail, residual_detail
from .tables import WeightTable, build_band_atlas, build_weight_table, cached_weight_table

__all__ = ["PrefilteredEnvironment", "prefilter_environment", "environment_from_sh", "ShadingTables",
           "build_shading_tables", "build_param_table"]


@dataclass
class PrefilteredEnvironment(DropsCachesOnPickle):
    """An environment map ready for shading (all float64; moves with ``SphericalIFD.to``).

    Attributes
    ----------
    sh : Tensor, shape (3, N**2), SH coefficients of the residual map (lights removed)
    light_dirs, light_power : Tensor, shape (K, 3), the extracted lights (unit directions, RGB power)
    atlas : Tensor, shape (3, Ha, Wa), or None; the band tables of :func:`~.tables.build_band_atlas`
    heights, row0 : list of int, rows of each band's table and its first atlas row
    interpolation : str, how lookups interpolate the band tables (:func:`~.tables.build_band_atlas`)
    derivatives : Tensor, shape (D, 3, Ha, Wa), or None; the derivatives of the band tables that
        ``interpolation`` uses (:class:`~.tables.BandAtlas`)
    detail : ResidualDetail or None; what the SH bands of the residual miss, for ``residual_samples``
        (:func:`~.residual.residual_detail`)
    """

    sh: torch.Tensor
    light_dirs: torch.Tensor
    light_power: torch.Tensor
    atlas: Optional[torch.Tensor] = None
    heights: Optional[List[int]] = None
    row0: Optional[List[int]] = None
    interpolation: str = "linear"
    derivatives: Optional[torch.Tensor] = None
    _numpy: Optional[dict] = cache_field()  # channels-last copies of atlas and derivatives for the kernel, by dtype
    detail: Optional[ResidualDetail] = None

    def texel_geometry(self, band_of: torch.Tensor) -> torch.Tensor:
        """Per lookup ``(4, s)`` float64: atlas row = ``θ a_y + b_y``, column = ``φ a_x + b_x`` (texel units)."""
        h = torch.tensor(self.heights, dtype=torch.float64, device=band_of.device)[band_of]
        r0 = torch.tensor(self.row0, dtype=torch.float64, device=band_of.device)[band_of]
        # texel row a <-> theta = pi (a - 0.5) / H_l, column b <-> phi = 2 pi (b - 0.5) / (2 H_l)
        return torch.stack([h / math.pi, r0 + 0.5, h / math.pi, torch.full_like(h, 0.5)])

    def grid_geometry(self, band_of: torch.Tensor) -> torch.Tensor:
        """:meth:`texel_geometry` in ``grid_sample`` coordinates (``align_corners=True``)."""
        ay, by, ax, bx = self.texel_geometry(band_of)
        ha, wa = self.atlas.shape[1:]
        return torch.stack([ay * 2 / (ha - 1), by * 2 / (ha - 1) - 1, ax * 2 / (wa - 1), bx * 2 / (wa - 1) - 1])

    def atlas_numpy(self, dtype=np.float64) -> np.ndarray:
        """``(Ha, Wa, 3 + 3D)`` in ``dtype``: the values, then the ``D`` derivatives (the kernel's
        layout; cached per dtype)."""
        key = np.dtype(dtype).str
        if self._numpy is None:
            self._numpy = {}
        if key not in self._numpy:
            d = self.derivatives
            planes = self.atlas if d is None else torch.cat([self.atlas, d.flatten(0, 1)])
            self._numpy[key] = to_numpy(planes.permute(1, 2, 0), dtype)
        return self._numpy[key]


def prefilter_environment(env: torch.Tensor, order: int, lights: int = 0, light_block: int = 1,
                          lookup: str = "table", table_scale: Optional[float] = None,
                          interpolation: str = "quadratic", detail: bool = False) -> PrefilteredEnvironment:
    """Split ``lights`` bright lights off ``env`` ``(3, H, 2H)``, project the rest on ``order`` SH bands
    and (``lookup="table"``) tabulate its prefiltered bands. Differentiable in ``env``.

    ``table_scale`` None: the default of the ``interpolation`` (``tables.DEFAULT_TABLE_SCALE``).
    ``detail``: also keep what the bands miss of the residual (:func:`~.residual.residual_detail`)."""
    check_envmap(env)
    e = clean_envmap(env.to(torch.float64))
    h = e.shape[1]
    k = min(lights, (h // light_block) * (e.shape[2] // light_block) - 1)
    if light_block == 1:
        residual, ldirs, lpow = extract_lights(e, k, 1)
    else:
        # half the lights on single texels (compact, intense sources stay exact), half on clusters
        # of the residual (large bright areas)
        k1 = k // 2
        r1, d1, p1 = extract_lights(e, k1, 1)
        residual, d2, p2 = extract_lights(r1, k - k1, light_block)
        ldirs, lpow = torch.cat([d1, d2]), torch.cat([p1, p2])
    pre = environment_from_sh(sh_project(residual, order), order, lookup, table_scale, ldirs, lpow, interpolation)
    if detail:
        pre.detail = residual_detail(residual, pre.sh)
    return pre


def environment_from_sh(sh: torch.Tensor, order: int, lookup: str = "table", table_scale: Optional[float] = None,
                        light_dirs: Optional[torch.Tensor] = None, light_power: Optional[torch.Tensor] = None,
                        interpolation: str = "quadratic") -> PrefilteredEnvironment:
    """A :class:`PrefilteredEnvironment` of SH coefficients ``(3, >= order**2)`` (and optional lights)."""
    sh = sh[:, : order**2].to(torch.float64)
    ldirs = sh.new_zeros(0, 3) if light_dirs is None else light_dirs
    lpow = sh.new_zeros(0, 3) if light_power is None else light_power
    if lookup != "table":
        return PrefilteredEnvironment(sh, ldirs, lpow)
    atlas = build_band_atlas(sh, order, table_scale, interpolation)
    return PrefilteredEnvironment(sh, ldirs, lpow, atlas.atlas, list(atlas.heights), list(atlas.row0),
                                  atlas.interpolation, atlas.derivatives)


@dataclass
class ShadingTables:
    """What a BRDF at an order contributes to shading: the lookup directions and the IFD weight tables.

    ``views``: weights over the view (:class:`~.tables.WeightTable`); ``params``: over view and the
    BRDF's parameter (None until a parameter map is shaded), tabulated over ``param_range``.
    """

    brdf: BRDF
    order: int
    directions: torch.Tensor  # (2N-1, 3) shared rotated-ZH directions
    dir_index: torch.Tensor  # (N**2,) direction of each lookup
    band_of: torch.Tensor  # (N**2,) band of each lookup
    views: WeightTable
    param_range: Tuple[float, float]
    params: Optional[WeightTable] = None

    def detail_nodes(self, param: Optional[torch.Tensor]) -> dict:
        """The roughness nodes the residual correction's sample table shares with the IFD weight table
        (keywords of :func:`~.residual.detail_correction_fused` / ``detail_chunks``): the parameter
        range, and with a parameter map the weight table's node count, so that a pixel at a node
        shades as the constant BRDF there."""
        return dict(param_range=self.param_range, param_count=None if param is None else self.params.table.shape[1])


def build_shading_tables(brdf: BRDF, order: int, view_samples: int = 64, azimuth_samples: int = 16,
                         param_samples: Optional[int] = None, param_range: Optional[tuple] = None,
                         slice_nodes: Optional[int] = None, cache: bool = True) -> ShadingTables:
    """Tabulate :class:`ShadingTables` (``param_samples``: also the parameter table).

    ``cache``: read the weight tables from / write them to the disk cache
    (:func:`~.tables.cached_weight_table`) instead of always building them.
    """
    N = order
    make = cached_weight_table if cache else build_weight_table
    wt = make(brdf, N, view_samples, azimuth_samples, n_theta=slice_nodes)
    tables = ShadingTables(
        brdf, N, zh_directions(N), torch.tensor([j for l in range(N) for j in range(2 * l + 1)]),
        torch.tensor([l for l in range(N) for _ in range(2 * l + 1)]), wt,
        tuple(brdf.param_range if param_range is None else param_range),
    )
    if param_samples is not None:
        tables.params = build_param_table(tables, param_samples, view_samples, azimuth_samples, slice_nodes, cache)
    return tables


def build_param_table(tables: ShadingTables, param_samples: int, view_samples: int, azimuth_samples: int,
                      slice_nodes: Optional[int] = None, cache: bool = True) -> WeightTable:
    """The weight table over view and parameter, ``param_samples`` nodes over ``tables.param_range``.

    All ``param_samples x views`` slices are projected in one batch (:func:`~.tables.build_weight_table`);
    ``cache`` as in :func:`build_shading_tables`.
    """
    b, (lo, hi) = tables.brdf, tables.param_range
    u = torch.linspace(0, 1, param_samples, dtype=torch.float64)
    vals = lo * (hi / lo) ** u if b.param_log else lo + (hi - lo) * u
    make = cached_weight_table if cache else build_weight_table
    return make(b, tables.order, view_samples, azimuth_samples, vals.tolist(), n_theta=slice_nodes)
