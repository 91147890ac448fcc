"""Accuracy and speed of decompose2d / decompose2d_family.

For a spatially constant transform the IFD output equals the image correlated with the rasterised
fit, so the image-domain accuracy of a decomposition is ``PSNR(f * fit, f * g)``, measured here on
``skimage.data.camera()`` (float64 in [0, 1], reflect padded so wide kernels keep the full 512 x 512
output). PSNR is relative to peak 1 for blurs and to the exact output's range for derivative filters.
Also reports fit time (wall and process CPU time: the fit runs single-threaded, so on a shared,
loaded machine the CPU time is what it takes on one idle core), relative kernel L2 error, max |w|
and |sum(w) - sum(g)|.

Run:  python benchmarks/bench_decompose.py [--quick]
"""
from __future__ import annotations

import argparse
import time

import numpy as np
import torch
from scipy.signal import fftconvolve

import torch_ifd.planar.decompose as dm
from torch_ifd.planar.kernels import anisotropic_gaussian, disk, gaussian_derivative


def camera() -> np.ndarray:
    import skimage.data

    return skimage.data.camera().astype(np.float64) / 255.0


def _pad_kernel(a: np.ndarray, K: int) -> np.ndarray:
    py, px = (K - a.shape[0]) // 2, (K - a.shape[1]) // 2
    return np.pad(a, ((py, py), (px, px)))


def image_psnr(fit: np.ndarray, g: np.ndarray, img: np.ndarray, derivative: bool) -> float:
    K = max(fit.shape[0], g.shape[0], fit.shape[1], g.shape[1])
    fit, g = _pad_kernel(fit, K), _pad_kernel(g, K)
    padded = np.pad(img, K // 2, mode="reflect")
    a = fftconvolve(padded, fit[::-1, ::-1], mode="valid")
    b = fftconvolve(padded, g[::-1, ::-1], mode="valid")
    peak = (b.max() - b.min()) if derivative else 1.0
    return float(10 * np.log10(peak**2 / np.mean((a - b) ** 2)))


def run_single(name, g, terms, img, derivative=False):
    t0, c0 = time.perf_counter(), time.process_time()
    dec = dm.decompose2d(g, terms=terms)
    dt, cpu = time.perf_counter() - t0, time.process_time() - c0
    fit = dec.rasterize().numpy()
    p = image_psnr(fit, g.numpy(), img, derivative)
    wsum = float(dec.weights.sum())
    print(
        f"{name:<24} s={terms:>3} -> {dec.num_terms:>3}  t={dt:6.2f}s cpu={cpu:6.2f}s  kerr={dec.kernel_error:8.2e}  "
        f"PSNR={p:6.1f} dB  max|w|={float(dec.weights.abs().max()):.3g}  |sum w - sum g|={abs(wsum - float(g.sum())):.1e}  "
        f"levels={[round(float(s), 2) for s in dec.level_sigmas]}",
        flush=True,
    )
    return dec, p, dt


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true", help="only a few cases")
    args = ap.parse_args()
    print(f"torch {torch.__version__}, threads {torch.get_num_threads()}")
    img = camera()
    if args.quick:
        gaussians = [(16.0, 2.0), (32.0, 2.0)]
        term_list = [64]
    else:
        gaussians = [(2.0, 2.0), (4.0, 2.0), (8.0, 2.0), (16.0, 2.0), (32.0, 2.0),
                     (1.5, 1.5), (6.0, 1.5), (12.0, 1.5), (24.0, 1.5),
                     (8.0, 4.0), (32.0, 4.0), (64.0, 4.0), (64.0, 8.0), (48.0, 6.0)]
        term_list = [32, 64, 128]
    print("== anisotropic Gaussians (aspect = sigma_u / sigma_v)")
    for su, sv in gaussians:
        g = anisotropic_gaussian(su, sv)
        for T in term_list:
            run_single(f"gauss {su:g}x{sv:g} (a={su / sv:g})", g, T, img)
    print("== Gaussian derivatives (PSNR relative to output range)")
    ders = [(2.0, 2.0), (4.0, 4.0), (8.0, 2.0), (16.0, 4.0)] if not args.quick else [(4.0, 4.0)]
    for su, sv in ders:
        for order in ("x", "y", "xx", "xy", "yy"):
            g = gaussian_derivative(su, sv, order=order)
            for T in ([64, 128] if not args.quick else [64]):
                run_single(f"d{order} {su:g}x{sv:g}", g, T, img, derivative=True)
    if not args.quick:
        print("== other kernels")
        run_single("disk r=6", disk(6.0), 64, img)
        run_single("disk r=6", disk(6.0), 128, img)
    print("== family: anisotropic Gaussian, area fixed (sigma_u*sigma_v = 36), aspect 1..16")
    aspects = [1, 2, 4, 8, 16] if not args.quick else [1, 4, 16]
    kern = [anisotropic_gaussian(6.0 * a**0.5, 6.0 / a**0.5, size=193) for a in aspects]
    for T in ([64, 128] if not args.quick else [128]):
        t0, c0 = time.perf_counter(), time.process_time()
        fam = dm.decompose2d_family(kern, terms=T)
        dt, cpu = time.perf_counter() - t0, time.process_time() - c0
        ps = [image_psnr(fam.rasterize(member=p).numpy(), kern[p].numpy(), img, False) for p in range(len(aspects))]
        print(f"family s={T}: t={dt:.2f}s cpu={cpu:.2f}s kerr={[f'{float(e):.1e}' for e in fam.kernel_error]} "
              f"PSNR={[round(v, 1) for v in ps]} max|w|={float(fam.weights.abs().max()):.3g}")
        # intermediate parameters: interpolate weights halfway in the index, compare with the exact
        # Gaussian at the geometric-mean aspect (the member list is geometric in aspect)
        mids = []
        for p in range(len(aspects) - 1):
            a = (aspects[p] * aspects[p + 1]) ** 0.5
            g = anisotropic_gaussian(6.0 * a**0.5, 6.0 / a**0.5, size=193)
            mids.append(round(image_psnr(fam.rasterize(member=p + 0.5).numpy(), g.numpy(), img, False), 1))
        print(f"  interpolated at p+0.5 vs exact geometric-mean aspect: PSNR={mids}")


if __name__ == "__main__":
    main()
