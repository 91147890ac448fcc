"""Speed and accuracy of 2D IFD filtering against its alternatives, side by side in one run.

Compared on one RGB image with per-pixel angle and scale (and, for families, aspect ratio):

* exact per-pixel gather filtering (the oracle; timed on a subset of pixels, extrapolated),
* a filter bank: FFT-filter the image with K rotated x S scaled (x A aspect) copies of the filter
  and interpolate the responses per pixel (the strongest practical alternative),
* bare ``grid_sample`` calls on precomputed grids with the same number of lookups,
* IFD: prefilter once, then s lookups per pixel (per-pixel transforms: fused numba gather;
  constant transform: whole-image shifts).

Accuracy is PSNR (peak 1) against the exact float64 filter on random interior pixels.

The section "quadratic vs linear lookups" times ``interpolation="quadratic"`` against the default
bilinear lookups (wall time, min of interleaved repeats) and compares their PSNR, each with the fit
made for it; ``--interpolation-only`` runs just that section.

Run:  python benchmarks/bench_filter2d.py [--size 1024] [--quick] [--interpolation-only]
"""
from __future__ import annotations

import argparse
import math
import time

import numpy as np
import skimage.data
import skimage.transform
import torch

import torch_ifd as ifd
from torch_ifd.planar.filter import filter_prefiltered, prefilter_stack
from torch_ifd.planar.prefilter import reflect_pad
from torch_ifd.planar.reference import anisotropic_gaussian_fn, exact_filter2d


def peak_rss_mb() -> float:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmHWM"):
                return int(line.split()[1]) / 1024
    return float("nan")


THREADS = torch.get_num_threads()


def timeit(fn, repeat=2):
    """Best-of-``repeat`` time of ``fn`` after a warm-up.

    Returns the process CPU time divided by the thread count (what the run would take on
    otherwise idle cores; on a shared, loaded machine wall time mostly measures the neighbours),
    and the output. ``WALL`` collects wall times for the record.
    """
    fn()  # warm-up (numba compilation, allocator)
    best = float("inf")
    best_wall = float("inf")
    out = None
    for _ in range(repeat):
        t, w = time.process_time(), time.perf_counter()
        out = fn()
        best = min(best, (time.process_time() - t) / THREADS)
        best_wall = min(best_wall, time.perf_counter() - w)
    WALL.append(best_wall)
    return best, out


WALL = []


def make_image(size):
    img = skimage.transform.resize(skimage.data.astronaut(), (size, size), anti_aliasing=True)
    return torch.from_numpy(img.astype(np.float32)).permute(2, 0, 1).unsqueeze(0).contiguous()


def make_maps(size, kmin=0.75, kmax=1.25):
    yy, xx = torch.meshgrid(torch.arange(size, dtype=torch.float32), torch.arange(size, dtype=torch.float32), indexing="ij")
    angle = (0.8 * torch.sin(xx / size * 5.0) + 0.6 * torch.cos(yy / size * 4.0) + 1.0)[None, None]
    mid, amp = (kmin + kmax) / 2, (kmax - kmin) / 2
    scale = (mid + amp * torch.sin(xx / size * 7.0 + 1.0) * torch.cos(yy / size * 3.0))[None, None]
    aspect_param = (0.5 + 0.5 * torch.sin(xx / size * 6.0 - yy / size * 5.0))[None, None]  # in [0, 1]
    return angle, scale, aspect_param


def psnr(a, b):
    return 20 * math.log10(1.0 / float((a.double() - b.double()).pow(2).mean().sqrt()))


class FilterBank:
    """FFT-filter with K x S (x A) transformed kernels and interpolate the responses per pixel.

    Angles are spaced over [0, pi) (the Gaussians are symmetric), scales log-uniformly over
    [kmin, kmax], members linearly; per-pixel weights are (bi/tri)linear in (angle, log-scale,
    member). To make the bank as strong as it can be, the kernels' spectra are computed once in
    the constructor (not timed) at an FFT-friendly padded size, and responses are accumulated on the
    fly so memory stays O(image). Per image it costs one forward FFT, then one product and one
    inverse FFT per channel and filter, plus the per-pixel blend.
    """

    def __init__(self, kernel_fn_of_member, members, K, S, kmin, kmax, radius, shape):
        from torch_ifd.planar.prefilter import _smooth_size

        self.K, self.S, self.kmin, self.kmax, self.R = K, S, kmin, kmax, radius
        H, W = shape
        self.Hp, self.Wp = _smooth_size(H + 2 * radius), _smooth_size(W + 2 * radius)
        R = radius
        yy, xx = torch.meshgrid(torch.arange(-R, R + 1.0, dtype=torch.float64), torch.arange(-R, R + 1.0, dtype=torch.float64), indexing="ij")
        self.ks = [kmin * (kmax / kmin) ** (j / max(S - 1, 1)) for j in range(S)]
        idx_y = torch.arange(-R, R + 1) % self.Hp
        idx_x = torch.arange(-R, R + 1) % self.Wp
        self.spectra = {}
        for m, member in enumerate(members):
            fn = kernel_fn_of_member(member)
            for i in range(K):
                th = i * math.pi / K
                c, s = math.cos(th), math.sin(th)
                for j, k in enumerate(self.ks):
                    ker = (fn((c * xx + s * yy) / k, (-s * xx + c * yy) / k) / (k * k)).float()
                    full = torch.zeros(self.Hp, self.Wp)
                    # correlation out(x) = sum_r f(x + r) g(r) is convolution with g(-r)
                    full[idx_y[:, None], idx_x[None, :]] = ker.flip(0).flip(1)
                    self.spectra[m, i, j] = torch.fft.rfft2(full)
        self.num_members = len(members)

    @staticmethod
    def _hat(index0, frac, n, periodic=False):
        """Per-pixel linear-interpolation weight maps for entries 0..n-1."""
        def weight(e):
            w = torch.where(index0 == e, 1 - frac, torch.zeros_like(frac))
            nxt = (index0 + 1) % n if periodic else index0 + 1
            return w + torch.where(nxt == e, frac, torch.zeros_like(frac))
        return weight

    def __call__(self, img, angle, scale, param=None):
        B, C, H, W = img.shape
        R = self.R
        x = torch.nn.functional.pad(reflect_pad(img, R, R), (0, self.Wp - W - 2 * R, 0, self.Hp - H - 2 * R))
        spec = torch.fft.rfft2(x)
        ua = torch.remainder(angle[0, 0], math.pi) / (math.pi / self.K)
        a0 = torch.floor(ua)
        wa = self._hat(a0.long() % self.K, ua - a0, self.K, periodic=True)
        if self.S > 1:
            us = ((torch.log(scale[0, 0]) - math.log(self.kmin)) / (math.log(self.kmax / self.kmin) / (self.S - 1))).clamp(0, self.S - 1 - 1e-6)
        else:
            us = torch.zeros_like(angle[0, 0])
        s0 = torch.floor(us)
        ws = self._hat(s0.long(), us - s0, self.S)
        nm = self.num_members
        if param is not None and nm > 1:
            um = param[0, 0].clamp(0, nm - 1 - 1e-6)
            m0 = torch.floor(um)
            wm = self._hat(m0.long(), um - m0, nm)
        else:
            wm = lambda m: torch.ones_like(us)  # noqa: E731
        out = torch.zeros(B, C, H, W)
        for m in range(nm):
            wmm = wm(m)
            if not bool((wmm > 0).any()):
                continue
            for i in range(self.K):
                wai = wmm * wa(i)
                for j in range(self.S):
                    w = wai * ws(j)
                    resp = torch.fft.irfft2(spec * self.spectra[m, i, j], s=(self.Hp, self.Wp))[..., R:R + H, R:R + W]
                    out += resp * w
        return out


def section(title):
    print(f"\n== {title} " + "=" * max(0, 70 - len(title)))


def interleaved(fns, repeat=5):
    """Min wall time of each of ``fns`` over ``repeat`` interleaved rounds (after one warm-up each)."""
    for fn in fns:
        fn()
    best = [float("inf")] * len(fns)
    for _ in range(repeat):
        for i, fn in enumerate(fns):
            t = time.perf_counter()
            fn()
            best[i] = min(best[i], time.perf_counter() - t)
    return best


def interpolation_section(img, angle, scale, dec, kernel, kmin, kmax, at, ref, terms):
    """Quadratic vs linear lookups: time ratio (same decomposition) and PSNR (each with its own fit)."""
    import os

    section("quadratic vs linear lookups (interpolation=)")
    print(f"load average {os.getloadavg()[0]:.2f}; wall times, min of 5 interleaved repeats")
    dec_q = ifd.decompose2d(kernel, terms=terms, interpolation="quadratic")
    pre = prefilter_stack(img, dec, (kmin, kmax))
    pre.channels_last_numpy()
    t_planes = interleaved([lambda: pre.quadratic_volume(pre.stack)], repeat=3)[0]
    pre.channels_last_numpy(quadratic=True)
    t_lin, t_quad = interleaved([lambda: filter_prefiltered(pre, dec, angle, scale),
                                 lambda: filter_prefiltered(pre, dec, angle, scale, interpolation="quadratic")])
    print(f"per-pixel gather (numba): linear {t_lin:.3f} s, quadratic {t_quad:.3f} s -> RATIO quadratic/linear "
          f"{t_quad / t_lin:.2f}; curvature planes {t_planes:.3f} s once per stack (3x its {pre.nbytes / 2**20:.0f} MiB)")
    pre1 = prefilter_stack(img, dec, 1.0)
    c_lin, c_quad = interleaved([lambda: filter_prefiltered(pre1, dec, 0.7, 1.0),
                                 lambda: filter_prefiltered(pre1, dec, 0.7, 1.0, interpolation="quadratic")])
    print(f"constant transform (shift path): linear {c_lin:.3f} s, quadratic {c_quad:.3f} s -> RATIO {c_quad / c_lin:.2f}")
    small = img[..., :256, :256]
    a_s, k_s = angle[..., :256, :256], scale[..., :256, :256]
    pre_s = prefilter_stack(small, dec, (kmin, kmax))
    g_lin, g_quad = interleaved([lambda: filter_prefiltered(pre_s, dec, a_s, k_s, backend="torch"),
                                 lambda: filter_prefiltered(pre_s, dec, a_s, k_s, backend="torch", interpolation="quadratic")],
                                repeat=2)
    print(f"torch path (256 x 256 crop): linear {g_lin:.3f} s, quadratic {g_quad:.3f} s -> RATIO {g_quad / g_lin:.2f}")
    p_lin = psnr(at(filter_prefiltered(pre, dec, angle, scale)), ref[0])
    pre_q = prefilter_stack(img, dec_q, (kmin, kmax))
    p_quad = psnr(at(filter_prefiltered(pre_q, dec_q, angle, scale, interpolation="quadratic")), ref[0])
    print(f"PSNR vs exact: linear (fit for linear) {p_lin:.1f} dB, quadratic (fit for quadratic) {p_quad:.1f} dB; "
          f"kernel error {dec.kernel_error:.2e} vs {dec_q.kernel_error:.2e}")


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--size", type=int, default=1024)
    ap.add_argument("--terms", type=int, default=64)
    ap.add_argument("--quick", action="store_true", help="fewer bank configurations and sigma sweeps")
    ap.add_argument("--points", type=int, default=600, help="pixels where the exact filter is evaluated")
    ap.add_argument("--interpolation-only", action="store_true", help="run only the quadratic vs linear section")
    args = ap.parse_args()
    torch.manual_seed(0)
    n = args.size
    kmin, kmax = 0.75, 1.25
    img = make_image(n)
    angle, scale, aspect_param = make_maps(n, kmin, kmax)
    print(f"image {n}x{n} RGB float32, per-pixel angle and scale in [{kmin}, {kmax}], threads={THREADS}")
    print("times: process CPU time / threads (robust to other load on the machine), best of 2 after a warm-up")

    su, sv = 32.0, 4.0
    t = time.perf_counter()
    dec = ifd.decompose2d(ifd.anisotropic_gaussian(su, sv), terms=args.terms)
    t_fit = time.perf_counter() - t
    s = dec.num_terms
    print(f"filter: anisotropic Gaussian sigma_u={su}, sigma_v={sv}; decomposition {s} terms, "
          f"{dec.level_sigmas.numel()} levels, kernel error {dec.kernel_error:.2e}, fit {t_fit:.2f} s")

    # exact oracle on a subset of interior pixels
    R = int(math.ceil(4 * su * kmax)) + 2
    g = torch.Generator().manual_seed(1)
    pix = torch.randint(R, n - R, (args.points, 2), generator=g)
    img64 = img.double()
    t = time.process_time()
    ref = exact_filter2d(img64, anisotropic_gaussian_fn(su, sv), R, angle.double(), scale.double(), pixels=pix)
    t_exact_subset = (time.process_time() - t) / THREADS
    t_exact_full = t_exact_subset / args.points * n * n

    def at(out):
        return out[0][:, pix[:, 1], pix[:, 0]]

    if args.interpolation_only:
        interpolation_section(img, angle, scale, dec, ifd.anisotropic_gaussian(su, sv), kmin, kmax, at, ref, args.terms)
        return

    section("IFD, per-pixel angle and scale")
    t_pre, pre = timeit(lambda: prefilter_stack(img, dec, (kmin, kmax)), repeat=1)
    pre.channels_last_numpy()
    t_filt, out = timeit(lambda: filter_prefiltered(pre, dec, angle, scale))
    p_ifd = psnr(at(out), ref[0])
    lookups = n * n * s
    print(f"prefilter {t_pre:.3f} s ({pre.stack.shape[2]} scale-space slices, {pre.nbytes / 2**20:.0f} MiB)")
    print(f"filter    {t_filt:.3f} s  -> {n * n / t_filt / 1e6:.2f} Mpix/s, {lookups / t_filt / 1e6:.1f} M lookups/s")
    print(f"total     {t_pre + t_filt:.3f} s,  PSNR vs exact {p_ifd:.1f} dB")
    print(f"exact per-pixel gather: {t_exact_subset:.2f} s for {args.points} px -> {t_exact_full:.0f} s for the image")
    print(f"SPEED-UP IFD vs exact gather: {t_exact_full / (t_pre + t_filt):.0f}x (total), {t_exact_full / t_filt:.0f}x (filter step)")

    section("IFD, spatially constant transform (shift path)")
    pre1 = prefilter_stack(img, dec, 1.0)
    t_const, out_c = timeit(lambda: filter_prefiltered(pre1, dec, 0.7, 1.0))
    print(f"filter {t_const:.3f} s -> {lookups / t_const / 1e6:.1f} M lookups/s")

    section("bare grid_sample on precomputed grids, same lookups")
    # the grids are IFD's own lookup positions (per term x + k R(theta) d, normalised), so the
    # memory access pattern is the same; 16 distinct grids are cycled to bound memory
    slice0 = pre.stack[:, :, 0]
    yy, xx = torch.meshgrid(torch.arange(n, dtype=torch.float32), torch.arange(n, dtype=torch.float32), indexing="ij")
    ax_, ay_ = scale[0, 0] * torch.cos(angle[0, 0]), scale[0, 0] * torch.sin(angle[0, 0])
    grids = []
    for i in range(min(16, s)):
        ox, oy = float(dec.offsets[i, 0]), float(dec.offsets[i, 1])
        gx = (xx + ax_ * ox - ay_ * oy) * (2 / (n - 1)) - 1
        gy = (yy + ay_ * ox + ax_ * oy) * (2 / (n - 1)) - 1
        grids.append(torch.stack([gx, gy], -1)[None])

    def bare():
        acc = torch.zeros(1, 3, n, n)
        for i in range(s):
            acc += torch.nn.functional.grid_sample(slice0, grids[i % len(grids)], mode="bilinear", padding_mode="reflection", align_corners=True)
        return acc

    t_bare, _ = timeit(bare, repeat=1)
    grids = None  # free the grids
    print(f"bare grid_sample {t_bare:.3f} s -> {lookups / t_bare / 1e6:.1f} M lookups/s (4 texels each; IFD's per-pixel lookups read 8)")
    print(f"RATIO per-pixel IFD / bare grid_sample throughput: {t_bare / t_filt:.2f} (target >= 0.6)")
    print(f"RATIO constant-transform IFD / bare grid_sample throughput: {t_bare / t_const:.2f} (target >= 5)")

    section("torch (differentiable) path, per-pixel, for reference")
    t_torch, out_t = timeit(lambda: filter_prefiltered(pre, dec, angle, scale, backend="torch"), repeat=1)
    print(f"filter {t_torch:.3f} s -> {lookups / t_torch / 1e6:.1f} M lookups/s; max |numba - torch| = {float((out_t - out).abs().max()):.2e}")

    section("IFD with fewer terms (for equal-PSNR comparisons)")
    ifd_variants = [(t_pre + t_filt, p_ifd, s)]
    for terms_i in ([16, 32] if args.quick else [12, 16, 24, 32, 48]):
        d_i = ifd.decompose2d(ifd.anisotropic_gaussian(su, sv), terms=terms_i)
        tp_i, pre_i = timeit(lambda: prefilter_stack(img, d_i, (kmin, kmax)), repeat=1)
        pre_i.channels_last_numpy()
        tf_i, o_i = timeit(lambda: filter_prefiltered(pre_i, d_i, angle, scale))
        ifd_variants.append((tp_i + tf_i, psnr(at(o_i), ref[0]), d_i.num_terms))
        print(f"IFD {d_i.num_terms:3d} terms: prefilter {tp_i:.3f} s + filter {tf_i:.3f} s = {tp_i + tf_i:.3f} s, PSNR {ifd_variants[-1][1]:.1f} dB")

    section("filter bank (K angles x S scales FFT passes + per-pixel interpolation)")
    configs = [(8, 2), (16, 3), (32, 3)] if args.quick else [(8, 2), (16, 3), (32, 3), (32, 5), (64, 5)]
    for K, S in configs:
        bank = FilterBank(lambda m: anisotropic_gaussian_fn(su * m, sv), [1.0], K, S, kmin, kmax, R, (n, n))
        t = time.process_time()
        ob = bank(img, angle, scale)
        tb = (time.process_time() - t) / THREADS
        pb = psnr(at(ob), ref[0])
        match = min((v for v in ifd_variants if v[1] >= pb), default=None)
        if match:
            print(f"bank {K:3d} x {S}: {tb:7.2f} s, PSNR {pb:5.1f} dB | cheapest IFD at >= that PSNR: {match[2]} terms, "
                  f"{match[0]:.2f} s, {match[1]:.1f} dB -> RATIO IFD/bank time {match[0] / tb:.2f}")
        else:
            print(f"bank {K:3d} x {S}: {tb:7.2f} s, PSNR {pb:5.1f} dB | no IFD variant reached it")

    section("IFD time vs filter size (sigma_v = sigma_u / 8, >= 1.5)")
    sweep = [4.0, 16.0, 64.0] if args.quick else [4.0, 8.0, 16.0, 32.0, 64.0]
    times = {}
    for su_i in sweep:
        d_i = ifd.decompose2d(ifd.anisotropic_gaussian(su_i, max(su_i / 8, 1.5)), terms=args.terms)
        tp, pre_i = timeit(lambda: prefilter_stack(img, d_i, (kmin, kmax)), repeat=1)
        pre_i.channels_last_numpy()
        tf, _ = timeit(lambda: filter_prefiltered(pre_i, d_i, angle, scale))
        times[su_i] = (tp, tf)
        print(f"sigma_u {su_i:5.1f}: {d_i.num_terms} terms, prefilter {tp:.3f} s, filter {tf:.3f} s, total {tp + tf:.3f} s")
    lo, hi = times[sweep[0]], times[sweep[-1]]
    print(f"CHANGE sigma_u {sweep[0]} -> {sweep[-1]}: filter step {100 * (hi[1] / lo[1] - 1):+.0f}%, total {100 * ((hi[0] + hi[1]) / (lo[0] + lo[1]) - 1):+.0f}% (target |.| <= 30%)")

    section("family: angle, scale AND aspect (1..16) vary per pixel")
    aspects = [1.0, 2.0, 4.0, 8.0, 16.0]
    svf = 2.0
    t = time.perf_counter()
    fam = ifd.decompose2d_family([ifd.anisotropic_gaussian(svf * a, svf, size=2 * int(4 * svf * 16) + 1) for a in aspects], terms=args.terms * 2)
    t_famfit = time.perf_counter() - t
    param = aspect_param * (len(aspects) - 1)
    print(f"family of {len(aspects)} members, {fam.num_terms} shared terms, fit {t_famfit:.1f} s")
    Rf = int(math.ceil(4 * svf * 16 * kmax)) + 2
    pixf = torch.randint(Rf, n - Rf, (args.points, 2), generator=g)
    # exact: blend of the neighbouring members' exact outputs (the family's definition)
    p = param[0, 0][pixf[:, 1], pixf[:, 0]].double()
    p0 = p.floor().clamp(0, len(aspects) - 1).long()
    tt = p - p0
    t = time.perf_counter()
    refs = torch.stack([exact_filter2d(img64, anisotropic_gaussian_fn(svf * a, svf), Rf, angle.double(), scale.double(), pixels=pixf)[0] for a in aspects])
    t_exact_f = (time.perf_counter() - t) / len(aspects) * 2 / args.points * n * n  # 2 members per pixel
    ar = torch.arange(p.numel())
    reff = (1 - tt) * refs[p0, :, ar].t() + tt * refs[(p0 + 1).clamp(max=len(aspects) - 1), :, ar].t()

    def atf(out):
        return out[0][:, pixf[:, 1], pixf[:, 0]]

    fam_variants = []
    for terms_f in ([64, args.terms * 2] if args.quick else [32, 64, args.terms * 2]):
        fam_i = fam if terms_f == args.terms * 2 else ifd.decompose2d_family(
            [ifd.anisotropic_gaussian(svf * a, svf, size=2 * int(4 * svf * 16) + 1) for a in aspects], terms=terms_f)
        tpf, pref = timeit(lambda: prefilter_stack(img, fam_i, (kmin, kmax)), repeat=1)
        pref.channels_last_numpy()
        tff, outf = timeit(lambda: filter_prefiltered(pref, fam_i, angle, scale, param))
        pf = psnr(atf(outf), reff)
        fam_variants.append((tpf + tff, pf, fam_i.num_terms))
        print(f"IFD family {fam_i.num_terms} terms: prefilter {tpf:.3f} s + filter {tff:.3f} s = {tpf + tff:.3f} s, PSNR {pf:.1f} dB, "
              f"{n * n * fam_i.num_terms / tff / 1e6:.1f} M lookups/s")
    print(f"exact filtering of the image would take ~{t_exact_f:.0f} s")
    fconfigs = [(8, 2), (16, 3)] if args.quick else [(8, 2), (16, 2), (16, 3)]
    for K, S in fconfigs:
        bank = FilterBank(lambda a: anisotropic_gaussian_fn(svf * a, svf), aspects, K, S, kmin, kmax, Rf, (n, n))
        t = time.process_time()
        ob = bank(img, angle, scale, param)
        tb = (time.process_time() - t) / THREADS
        pb = psnr(atf(ob), reff)
        match = min((v for v in fam_variants if v[1] >= pb), default=None)
        if match:
            print(f"bank {K:3d} x {S} x {len(aspects)}: {tb:7.2f} s, PSNR {pb:5.1f} dB | cheapest IFD family at >= that PSNR: "
                  f"{match[2]} terms, {match[0]:.2f} s, {match[1]:.1f} dB -> RATIO IFD/bank time {match[0] / tb:.3f} (target <= 0.5)")
        else:
            print(f"bank {K:3d} x {S} x {len(aspects)}: {tb:7.2f} s, PSNR {pb:5.1f} dB | no IFD family variant reached it")

    interpolation_section(img, angle, scale, dec, ifd.anisotropic_gaussian(su, sv), kmin, kmax, at, ref, args.terms)

    section("memory")
    print(f"stack (per-pixel scale) {pre.nbytes / 2**20:.0f} MiB + channels-last copy {pre.nbytes / 2**20:.0f} MiB; "
          f"image {img.numel() * 4 / 2**20:.0f} MiB; peak RSS of this process {peak_rss_mb():.0f} MiB")


if __name__ == "__main__":
    main()
