"""Denoising benchmark: IFD anisotropic smoothing vs Gaussian blur, bilateral, TV-Chambolle, NL-means.

Protocol (one run, side by side)
--------------------------------
* Images: scikit-image's astronaut, coffee, chelsea (colour) and camera, moon (gray), as floats in
  [0, 1]; additive white Gaussian noise sigma = 0.05 and 0.1 (seeded), clipped to [0, 1].
* Every method gets only the noisy image; the noise level each one uses is the same estimate
  (``torch_ifd.smoothing.estimate_noise_sigma``, Donoho's MAD of Haar HH coefficients).
* Tuning: the baselines' parameters (Gaussian sigma, TV weight factor, bilateral colour/spatial
  sigmas) are chosen here by grid search on the TUNING images (camera, astronaut) at both noise
  levels and then used on all images. Ours (``anisotropic_smooth`` defaults) was tuned on the
  same two images (prototype and ``torch_ifd.smoothing`` constants). NL-means uses the settings
  of scikit-image's gallery: ``h = 0.8 sigma``, ``fast_mode=True``, ``patch_size=5``,
  ``patch_distance=6``. Means are reported over all images and over the held-out ones.
* Time: best of 3 wall-clock calls per method and image, after one warm-up call of ours (numba
  JIT) — ours with torch's and numba's default threads (``--threads`` to change), the skimage
  methods as they run (single-threaded C/Cython).
* ``--4k``: peak resident memory of ``torch-ifd denoise`` on a 3840x2160 RGB PNG, in a child process.

Run:  python benchmarks/bench_denoise.py            (about 3-5 minutes on 2 cores)
      python benchmarks/bench_denoise.py --quick    (tuning and NL-means on fewer settings)
      python benchmarks/bench_denoise.py --4k       (adds the 4K memory measurement)
"""
from __future__ import annotations

import argparse
import itertools
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from scipy.ndimage import gaussian_filter
from skimage import data
from skimage.metrics import peak_signal_noise_ratio, structural_similarity
from skimage.restoration import denoise_bilateral, denoise_nl_means, denoise_tv_chambolle

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from torch_ifd.smoothing import anisotropic_smooth, estimate_noise_sigma  # noqa: E402

IMAGES = ("astronaut", "coffee", "chelsea", "camera", "moon")
TUNING = ("camera", "astronaut")
NOISE = (0.05, 0.1)
METHODS = ("ours (IFD)", "gaussian", "bilateral", "tv_chambolle", "nl_means")


def load(name):
    img = getattr(data, name)().astype(np.float64) / 255.0
    return img  # (H, W) or (H, W, 3)


def add_noise(img, sigma, seed):
    rng = np.random.default_rng(seed)
    return np.clip(img + sigma * rng.standard_normal(img.shape), 0.0, 1.0)


def to_torch(img):
    arr = img[..., None] if img.ndim == 2 else img
    return torch.from_numpy(np.ascontiguousarray(arr.transpose(2, 0, 1)))[None].float()


def to_numpy(t, like):
    arr = t[0].double().numpy().transpose(1, 2, 0)
    return arr[..., 0] if like.ndim == 2 else arr


def noise_estimate(noisy):
    return float(estimate_noise_sigma(to_torch(noisy))[0])


def channel_axis(img):
    return -1 if img.ndim == 3 else None


# ------------------------------------------------------------------------------------ methods
def ours(noisy, p):
    with torch.no_grad():
        return to_numpy(anisotropic_smooth(to_torch(noisy)), noisy)


def gaussian(noisy, p):
    s = p["gaussian_sigma"][p["level"]]
    if noisy.ndim == 2:
        return gaussian_filter(noisy, s, mode="mirror")
    return np.stack([gaussian_filter(noisy[..., c], s, mode="mirror") for c in range(3)], -1)


def bilateral(noisy, p):
    sc, ss = p["bilateral"]
    return denoise_bilateral(noisy, sigma_color=sc * p["sigma_hat"], sigma_spatial=ss, channel_axis=channel_axis(noisy))


def tv(noisy, p):
    return denoise_tv_chambolle(noisy, weight=p["tv_factor"] * p["sigma_hat"], channel_axis=channel_axis(noisy))


def nlm(noisy, p):
    s = p["sigma_hat"]
    return denoise_nl_means(noisy, h=0.8 * s, sigma=s, fast_mode=True, patch_size=5, patch_distance=6,
                            channel_axis=channel_axis(noisy))


RUN = {"ours (IFD)": ours, "gaussian": gaussian, "bilateral": bilateral, "tv_chambolle": tv, "nl_means": nlm}


def psnr(clean, x):
    return peak_signal_noise_ratio(clean, np.clip(x, 0, 1), data_range=1.0)


def ssim(clean, x):
    return structural_similarity(clean, np.clip(x, 0, 1), data_range=1.0, channel_axis=channel_axis(clean))


# ------------------------------------------------------------------------------------ tuning
def tune(cases, quick):
    """Grid-search the baselines on the tuning cases; returns the chosen parameters."""
    p = {}
    gs = {}
    for level in NOISE:
        sub = [c for c in cases if c["sigma"] == level]
        grid = (0.5, 0.7, 1.0, 1.4, 2.0)
        gs[level] = max(grid, key=lambda s: np.mean([psnr(c["clean"], gaussian(c["noisy"], {"gaussian_sigma": {level: s}, "level": level})) for c in sub]))
    p["gaussian_sigma"] = gs
    tv_grid = (0.5, 0.75, 1.0, 1.5) if quick else (0.4, 0.6, 0.8, 1.0, 1.3, 1.7)
    p["tv_factor"] = max(tv_grid, key=lambda f: np.mean([psnr(c["clean"], tv(c["noisy"], {"tv_factor": f, "sigma_hat": c["sigma_hat"]})) for c in cases]))
    bl_grid = list(itertools.product((1.0, 2.0) if quick else (0.5, 1.0, 2.0, 3.0), (1.0, 2.0) if quick else (1.0, 1.5, 2.5)))
    p["bilateral"] = max(bl_grid, key=lambda g: np.mean([psnr(c["clean"], bilateral(c["noisy"], {"bilateral": g, "sigma_hat": c["sigma_hat"]})) for c in cases]))
    return p


def timed(fn, *args, repeats=3):
    """Result, best of ``repeats`` wall-clock times and best process CPU time (all threads)."""
    best, cpu = float("inf"), float("inf")
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        out = fn(*args)
        best = min(best, time.perf_counter() - t0)
        cpu = min(cpu, time.process_time() - c0)
    return out, best, cpu


# peak RSS of the child itself: VmHWM of its own address space (ru_maxrss would include the RSS this
# parent process had when it forked the child, which Linux carries across exec)
_HWM = "[int(l.split()[1]) for l in open('/proc/self/status') if l.startswith('VmHWM')][0]"


def peak_rss_4k(tmp: Path):
    """Peak RSS (MiB) of `python -m torch_ifd denoise` on a 3840x2160 RGB PNG, in a child process."""
    from torch_ifd.io import write_image

    base = load("astronaut")
    reps = (int(np.ceil(2160 / 512)), int(np.ceil(3840 / 512)), 1)
    big = np.tile(base, reps)[:2160, :3840]
    big = add_noise(big, 0.08, seed=7)
    src = tmp / "uhd.png"
    write_image(src, to_torch(big))
    code = (
        "import sys, time; from torch_ifd.cli import main; t=time.perf_counter(); "
        f"rc = main(['denoise', {str(src)!r}, '-o', {str(tmp / 'uhd_out.png')!r}, '-q', '--overwrite']); "
        "print(time.perf_counter()-t, " + _HWM + "); sys.exit(rc)"
    )
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         cwd=str(Path(__file__).resolve().parents[1]))
    if res.returncode != 0:
        raise RuntimeError(res.stderr)
    seconds, kib = res.stdout.split()[-2:]
    base_code = "import torch, torch_ifd; print(" + _HWM + ")"
    base = subprocess.run([sys.executable, "-c", base_code], capture_output=True, text=True,
                          cwd=str(Path(__file__).resolve().parents[1]))
    return float(seconds), int(kib) / 1024, int(base.stdout.split()[-1]) / 1024


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="smaller tuning grids")
    ap.add_argument("--4k", dest="uhd", action="store_true", help="also measure peak memory on a 4K image")
    ap.add_argument("--threads", type=int, default=None, help="torch/numba threads for ours (default: library default)")
    ap.add_argument("--images", default=",".join(IMAGES), help="comma-separated skimage image names")
    ap.add_argument("--fixed", action="store_true", help="skip tuning, use the previously tuned baseline values")
    ap.add_argument("--repeats", type=int, default=3, help="timing: best of this many calls per method (default 3)")
    args = ap.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
        try:
            import numba

            numba.set_num_threads(args.threads)
        except Exception:
            pass

    names = args.images.split(",")
    cases = []
    for i, name in enumerate(names):
        clean = load(name)
        for j, level in enumerate(NOISE):
            noisy = add_noise(clean, level, seed=100 * i + j)
            cases.append(dict(name=name, sigma=level, clean=clean, noisy=noisy, sigma_hat=noise_estimate(noisy)))

    print(f"torch {torch.__version__}, {torch.get_num_threads()} torch threads, {os.cpu_count()} CPUs")
    t0 = time.perf_counter()
    if args.fixed:  # the values the full tuning picked (see docs/_static/bench_denoise.txt)
        params = {"gaussian_sigma": {0.05: 0.7, 0.1: 1.0}, "tv_factor": 0.8, "bilateral": (1.0, 1.5)}
    else:
        params = tune([c for c in cases if c["name"] in TUNING], args.quick)
    how = "fixed (tuned earlier)" if args.fixed else f"tuned on {', '.join(TUNING)} in {time.perf_counter() - t0:.0f} s"
    print(f"baselines {how}: "
          f"gaussian sigma {params['gaussian_sigma']}, TV weight = {params['tv_factor']} * sigma_hat, "
          f"bilateral sigma_color = {params['bilateral'][0]} * sigma_hat, sigma_spatial = {params['bilateral'][1]}")
    ours(cases[0]["noisy"], params)  # warm-up: numba JIT and decomposition loading

    rows = []
    for c in cases:
        p = dict(params, sigma_hat=c["sigma_hat"], level=c["sigma"])
        row = dict(name=c["name"], sigma=c["sigma"], noisy=psnr(c["clean"], c["noisy"]))
        for m in METHODS:
            out, dt, cpu = timed(RUN[m], c["noisy"], p, repeats=args.repeats)
            row[m] = (psnr(c["clean"], out), ssim(c["clean"], out), dt, cpu)
        rows.append(row)
        print(f"{c['name']:>9} s={c['sigma']:.2f} noisy {row['noisy']:5.2f} | " + " | ".join(
            f"{m.split()[0]} {row[m][0]:5.2f} {row[m][1]:.3f} {row[m][2]:6.2f}s" for m in METHODS), flush=True)

    def table(sel, title):
        print(f"\n{title} ({len(sel)} cases)")
        print(f"{'method':>14} | {'PSNR dB':>8} | {'SSIM':>6} | {'time s':>7} | {'CPU s':>6}")
        for m in METHODS:
            ps = np.mean([r[m][0] for r in sel])
            ss = np.mean([r[m][1] for r in sel])
            ts = np.mean([r[m][2] for r in sel])
            cs = np.mean([r[m][3] for r in sel])
            print(f"{m:>14} | {ps:8.2f} | {ss:6.3f} | {ts:7.2f} | {cs:6.2f}")

    print("\nper case: PSNR dB / SSIM / seconds")
    print("| image | noise | noisy | " + " | ".join(METHODS) + " |")
    print("|---|---|---|" + "---|" * len(METHODS))
    for r in rows:
        print(f"| {r['name']} | {r['sigma']} | {r['noisy']:.2f} | " + " | ".join(
            f"{r[m][0]:.2f} / {r[m][1]:.3f} / {r[m][2]:.2f}" for m in METHODS) + " |")
    table(rows, "ALL images")
    held = [r for r in rows if r["name"] not in TUNING]
    if held:
        table(held, f"HELD-OUT images ({', '.join(sorted({r['name'] for r in held}))})")

    mean = {m: np.mean([r[m][0] for r in rows]) for m in METHODS}
    speed = np.mean([r["nl_means"][2] for r in rows]) / np.mean([r["ours (IFD)"][2] for r in rows])
    print("\nTargets")
    for m in ("gaussian", "bilateral", "tv_chambolle"):
        verdict = "MET" if mean["ours (IFD)"] > mean[m] else "MISSED"
        print(f"  mean PSNR ours {mean['ours (IFD)']:.2f} dB vs {m} {mean[m]:.2f} dB: {verdict} ({mean['ours (IFD)'] - mean[m]:+.2f} dB)")
    cpu_speed = np.mean([r["nl_means"][3] for r in rows]) / np.mean([r["ours (IFD)"][3] for r in rows])
    print(f"  speed vs NL-means (mean wall-time ratio): {speed:.1f}x: {'MET' if speed >= 10 else 'MISSED'} (target >= 10x);"
          f" CPU-time ratio {cpu_speed:.1f}x")

    if args.uhd:
        with tempfile.TemporaryDirectory() as tmp:
            seconds, peak, baseline = peak_rss_4k(Path(tmp))
        print(f"\n4K (3840x2160 RGB, 8-bit PNG) via `torch-ifd denoise`: {seconds:.1f} s, peak RSS {peak:.0f} MiB "
              f"(import torch + torch_ifd alone: {baseline:.0f} MiB)")


if __name__ == "__main__":
    main()
