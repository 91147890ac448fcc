"""Fit the decompositions shipped with the package and store them in ``torch_ifd/data/decompositions``.

The smoothing family (:func:`torch_ifd.smoothing.smoothing_family`) and the Hessian filters
(:func:`torch_ifd.derivatives.ifd_hessian`) take seconds to fit, so their default sizes ship with the
package. Their file names hash their definitions and the fitter's version
(:func:`torch_ifd.decomposition_cache.decomposition_file_name`), so a changed definition simply
misses the stale files: run this after changing one (or the fitter) and commit the new files.

Run::

    python tools/build_decompositions.py [--terms 24] [--hessian-terms 64]
"""
from __future__ import annotations

import argparse
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from torch_ifd.decomposition_cache import PACKAGED_DECOMPOSITIONS, decomposition_file_name  # noqa: E402
from torch_ifd.derivatives import hessian_decomposition_specs  # noqa: E402
from torch_ifd.smoothing import family_spec, fit_family  # noqa: E402


def build_packaged_decompositions(terms: int = 24, hessian_terms: int = 64) -> list:
    """Fit the default smoothing family and Hessian filters where their files are missing; their paths."""
    jobs = [(family_spec(terms), lambda: fit_family(terms), "smoothing_family")]
    jobs += [(spec, fit, "hessian") for spec, fit in hessian_decomposition_specs(hessian_terms)]
    PACKAGED_DECOMPOSITIONS.mkdir(parents=True, exist_ok=True)
    written = []
    for spec, fit, prefix in jobs:
        path = PACKAGED_DECOMPOSITIONS / decomposition_file_name(prefix, spec)
        if not path.is_file():
            fit().save(path)
        written.append(path)
    return written


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--terms", type=int, default=24, help="terms of the smoothing family")
    ap.add_argument("--hessian-terms", type=int, default=64, help="terms of the Hessian filters")
    args = ap.parse_args()
    for path in build_packaged_decompositions(args.terms, args.hessian_terms):
        print(path)


if __name__ == "__main__":
    main()
