"""2D IFD lookups before and after a change, and how the layer's time grows with the filter's size.

Issue 20's measurement: an RGB image (1024^2 by default), a 64-term decomposition of an
anisotropic Gaussian ``sigma_u`` (``sigma_v``) = 4 (1.5), 32 (4), 64 (8), per-pixel angle and scale
(scale in [0.75, 1.25], as ``bench_filter2d.py``). For each size and for the package before
(``--before``, read from git by ``_package_before.py``) and now:

* prefilter: ``prefilter_stack`` plus the channels-last copy the lookups read;
* filter: ``filter_prefiltered`` with the angle and scale maps;
* term lookups per second of the filter step (pixels x terms / time);
* layer = prefilter + filter, and the size spread: layer time at the largest sigma over the smallest.

Wall time, min of ``--repeat`` interleaved rounds (before and now alternate), at ``--threads``.
The outputs of before and now are compared (max abs difference).

Run:  python benchmarks/bench_lookup_speed.py [--size 1024] [--repeat 3] [--threads 2] [--before a232a16]
"""
from __future__ import annotations

import argparse
import os
import sys
import time

import torch

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))  # this checkout first
import torch_ifd as ifd  # noqa: E402
from torch_ifd.planar.filter import filter_prefiltered, prefilter_stack  # noqa: E402

from _package_before import package_at  # noqa: E402
from bench_filter2d import make_image, make_maps  # noqa: E402

BEFORE = "a232a16"  # main at the start of the lookup work
SIZES = ((4.0, 1.5), (32.0, 4.0), (64.0, 8.0))
KMIN, KMAX = 0.75, 1.25


def runner(package, dec, img, angle, scale):
    """(prefilter, filter) callables of one package; the filter uses the last prefilter's stack."""
    planar = package.planar.filter
    state = {}

    def prefilter():
        pre = planar.prefilter_stack(img, dec, (KMIN, KMAX))
        pre.channels_last_numpy()
        state["pre"] = pre

    def filt():
        state["out"] = planar.filter_prefiltered(state["pre"], dec, angle, scale)

    return prefilter, filt, state


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--size", type=int, default=1024)
    ap.add_argument("--terms", type=int, default=64)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--before", default=BEFORE, help="git revision of the 'before' package ('' to skip it)")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    n = args.size
    img = make_image(n)
    angle, scale, _ = make_maps(n, KMIN, KMAX)
    packages = {"now": ifd}
    before = package_at(args.before) if args.before else None
    if before is not None:
        packages = {"before": before, "now": ifd}
    print(f"image {n}x{n} RGB float32, {args.terms} terms, per-pixel angle and scale in [{KMIN}, {KMAX}], "
          f"{args.threads} thread(s); wall time, min of {args.repeat} interleaved rounds; before = {args.before}; "
          f"load average {os.getloadavg()[0]:.1f}")
    layer = {}
    for su, sv in SIZES:
        dec = ifd.decompose2d(ifd.anisotropic_gaussian(su, sv), terms=args.terms)
        runs = {name: runner(p, dec, img, angle, scale) for name, p in packages.items()}
        best = {(name, step): float("inf") for name in runs for step in ("prefilter", "filter")}
        for name, (pre, filt, _) in runs.items():  # warm-up: kernels compiled or loaded
            pre()
            filt()
        for r in range(args.repeat):
            order = list(runs.items()) if r % 2 == 0 else list(runs.items())[::-1]
            for name, (pre, filt, _) in order:
                t = time.perf_counter()
                pre()
                best[name, "prefilter"] = min(best[name, "prefilter"], time.perf_counter() - t)
                t = time.perf_counter()
                filt()
                best[name, "filter"] = min(best[name, "filter"], time.perf_counter() - t)
        lookups = n * n * dec.num_terms
        line = [f"sigma_u {su:4g} (sigma_v {sv:g}), {dec.num_terms} terms:"]
        for name in runs:
            tp, tf = best[name, "prefilter"], best[name, "filter"]
            layer[name, su] = tp + tf
            line.append(f"{name}: prefilter {tp:.3f} s + filter {tf:.3f} s = {tp + tf:.3f} s, "
                        f"{lookups / tf / 1e6:.0f} M term lookups/s")
        if "before" in runs:
            diff = float((runs["now"][2]["out"] - runs["before"][2]["out"]).abs().max())
            line.append(f"filter speed-up {best['before', 'filter'] / best['now', 'filter']:.2f}x, "
                        f"layer {layer['before', su] / layer['now', su]:.2f}x, max |now - before| {diff:.1e}")
        print("\n    ".join(line), flush=True)
    lo, hi = SIZES[0][0], SIZES[-1][0]
    for name in packages:
        print(f"size spread ({name}): layer at sigma_u {hi:g} / at {lo:g} = {layer[name, hi] / layer[name, lo]:.2f}")


if __name__ == "__main__":
    main()
