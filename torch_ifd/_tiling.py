"""Tiling with halos: one tiler for the planar filter, the smoother and the denoiser.

An operation whose output at a pixel depends on the input within a reach ``halo`` gives the same
result when it is run on overlapping windows (each tile's core plus ``halo`` pixels on every side,
cut at the image border) and the cores are assembled: only the inputs, the output and one
window's working memory are held at once. :func:`map_tiles` does that, optionally in place (the
output is the input: the original values that later windows read are kept aside);
:func:`largest_tile` picks the tile size for a memory bound; :func:`chunks` cuts a loop over ``n``
items into pieces of bounded size.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, List, Optional, Tuple

import torch

__all__ = ["Tile", "tile_spans", "tile_grid", "map_tiles", "cut_to_window", "largest_tile", "chunks"]


@dataclass(frozen=True)
class Tile:
    """A tile's core ``[y0, y1) x [x0, x1)`` and its haloed read window ``[wy0, wy1) x [wx0, wx1)``."""

    y0: int
    y1: int
    x0: int
    x1: int
    wy0: int
    wy1: int
    wx0: int
    wx1: int

    @property
    def h(self) -> int:
        return self.y1 - self.y0

    @property
    def w(self) -> int:
        return self.x1 - self.x0

    @property
    def window(self) -> tuple:
        """Index of the window in a ``(..., H, W)`` tensor."""
        return (..., slice(self.wy0, self.wy1), slice(self.wx0, self.wx1))

    @property
    def core_in_window(self) -> tuple:
        """Index of the core in a ``(..., window rows, window columns)`` tensor."""
        return (..., slice(self.y0 - self.wy0, self.y1 - self.wy0), slice(self.x0 - self.wx0, self.x1 - self.wx0))


def tile_spans(n: int, tile: int, halo: int) -> List[Tuple[int, int, int, int]]:
    """(start, stop) of the core of each tile and of its haloed read window along one axis."""
    out = []
    for a in range(0, n, tile):
        b = min(a + tile, n)
        out.append((a, b, max(0, a - halo), min(n, b + halo)))
    return out


def tile_grid(shape: Tuple[int, int], tile: int, halo: int) -> List[List[Tile]]:
    """The tiles of an ``(H, W)`` image, row by row (a list of rows of :class:`Tile`)."""
    H, W = shape
    return [[Tile(r0, r1, c0, c1, rr0, rr1, cc0, cc1) for c0, c1, cc0, cc1 in tile_spans(W, tile, halo)]
            for r0, r1, rr0, rr1 in tile_spans(H, tile, halo)]


def cut_to_window(value, tile: Tile, shape: Tuple[int, int]):
    """The window of ``value`` when it is a tensor with the image's ``(H, W)`` last (a map), else ``value``."""
    if isinstance(value, torch.Tensor) and value.dim() >= 2 and tuple(value.shape[-2:]) == tuple(shape):
        return value[tile.window]
    return value


def map_tiles(fn: Callable[[torch.Tensor, Tile], torch.Tensor], image: torch.Tensor, tile: int, halo: int, *,
              out: Optional[torch.Tensor] = None, in_place: bool = False) -> torch.Tensor:
    """``fn(window, tile)`` over the tiles of ``image`` ``(..., H, W)``; ``fn`` returns the tile's core
    ``(..., h, w)``. The cores are written to ``out`` (allocated from the first core when None).

    ``in_place`` (``out`` is ``image``): tiles are written as they are done, so a window's margin
    above and to the left of its core may already hold results. The original values there are kept
    aside: ``above``, the rows just above the band, over the whole width, and ``left``, the columns
    just left of the tile, over the band's rows; both are taken from each window (original values)
    before its core is written. With ``halo`` at least the reach of ``fn`` the result equals one
    pass up to rounding.
    """
    H, W = image.shape[-2:]
    lead = tuple(image.shape[:-2])
    above = None  # in place: the original rows [y0 - len, y0), all columns
    for row in tile_grid((H, W), tile, halo):
        y0, y1 = row[0].y0, row[0].y1
        keep = min(halo, y1) if in_place and y1 < H else 0  # rows above the next band its margins read
        next_above = image.new_empty(*lead, keep, W) if keep else None
        left = None  # in place: the original columns [x0 - len, x0) of rows [y0, y1)
        for t in row:
            crop = image[t.window]
            if in_place and (above is not None or left is not None):
                band = image[..., y0:y1, t.x0:t.wx1]
                if left is not None:
                    band = torch.cat([left, band], -1)
                rows = [band, image[..., y1:t.wy1, t.wx0:t.wx1]]
                crop = torch.cat(([above[..., t.wx0:t.wx1]] if above is not None else []) + rows, -2)
            if in_place:  # the originals the next tile and the next band need, before this tile is written
                kl = min(halo, t.x1)
                left = crop[..., y0 - t.wy0:y1 - t.wy0, t.x1 - kl - t.wx0:t.x1 - t.wx0].clone()
                if keep:
                    next_above[..., t.x0:t.x1] = crop[..., y1 - keep - t.wy0:y1 - t.wy0, t.x0 - t.wx0:t.x1 - t.wx0]
            part = fn(crop, t)
            del crop
            if out is None:
                out = part.new_empty(*lead, H, W)
            out[..., t.y0:t.y1, t.x0:t.x1] = part
        above = next_above
    return out


def largest_tile(fits: Callable[[int], bool], halo: int, align: int, extent: int, floor: int = 64) -> Optional[int]:
    """The tile size (a multiple of ``align``) for tiling an image whose longer side is ``extent``,
    or None when the floor tile already covers it.

    ``fits(n)``: whether a pass over an ``n x n`` window fits the memory bound. Tiles narrower than
    the halo would process most pixels many times over, so ``max(floor, halo)`` is the floor; the
    size then grows while its window fits (doubling, then by growing steps), and is finally evened
    out over as many tiles as it needs (no thin last row or column of tiles).
    """
    tile = -(-max(floor, halo) // align) * align
    if tile >= extent:
        return None
    while fits(2 * tile + 2 * halo):
        tile *= 2
    step = align
    while fits(tile + step + 2 * halo):
        tile += step
        step *= 2
    n = -(-extent // tile)
    return max(-(-extent // n // align) * align, align)


def chunks(n: int, size: int) -> List[slice]:
    """``slice``s cutting ``range(n)`` into pieces of at most ``size`` items."""
    size = max(1, int(size))
    return [slice(s0, min(n, s0 + size)) for s0 in range(0, n, size)]
