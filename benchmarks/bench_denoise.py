"""Denoising benchmark: ``torch_ifd.denoise`` vs NL-means (best h), TV-Chambolle, bilateral, Gaussian, BM3D.

Protocol (one run, side by side)
--------------------------------
* Images: 8 photographs bundled with scikit-image, colour (astronaut, coffee, chelsea, rocket) and
  gray (camera, moon, coins, brick), in [0, 1]; white Gaussian noise sigma = 0.05, 0.1, 0.2 (seeded),
  clipped, and stored as 8-bit PNG as a user would have them. Every method reads the same PNG.
* Tuning: ours was tuned on TUNING = (camera, astronaut) only; the other six images are held out and
  reported separately. The baselines' parameters (Gaussian sigma per noise level, TV weight, bilateral
  sigmas) are grid-searched on the tuning images here, in this run.
* NL-means: scikit-image's ``denoise_nl_means`` with ``fast_mode=True``, ``patch_size=5``,
  ``patch_distance=6``, sigma from ``skimage.restoration.estimate_sigma``; it gets its best
  ``h in {0.6, 0.8, 1.0} * sigma_hat`` per image, chosen with the clean image (an oracle in its favour).
* BM3D: the optional ``bm3d`` package (non-commercial licence: benchmarks only, never a dependency),
  ``bm3d_rgb``/``bm3d`` with ``sigma_hat``. Without it the column is left out.
* ``ours``: ``torch_ifd.denoise(image)`` with defaults (noise estimated); ``ours(σ)``: given the true sigma.
* Time: wall clock, the minimum of ``--repeats`` interleaved calls per method and image. ``--folder``
  also times the whole command line on the folder of noisy PNGs, start-up included:
  ``torch-ifd denoise DIR -o OUT`` vs a Python script running NL-means (h = 0.8 sigma_hat) on the
  same files.
* ``--threads``: wall time of ours with 1 and 2 threads (child processes, interleaved), on a quiet
  machine and beside one busy process.
* ``--clean``: a clean 8-bit PNG and its JPEG q95 through ours (defaults).

Run:  python benchmarks/bench_denoise.py --folder --threads --clean     (full; BM3D adds ~1-2 min per image)
      python benchmarks/bench_denoise.py --quick                        (3 images, sigma 0.1, no BM3D)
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
from PIL import Image
from scipy.ndimage import gaussian_filter
from skimage import data
from skimage.metrics import peak_signal_noise_ratio, structural_similarity
from skimage.restoration import denoise_bilateral, denoise_nl_means, denoise_tv_chambolle, estimate_sigma

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
import torch_ifd  # noqa: E402

COLOUR = ("astronaut", "coffee", "chelsea", "rocket")
GRAY = ("camera", "moon", "coins", "brick")
TUNING = ("camera", "astronaut")
NOISE = (0.05, 0.1, 0.2)
NLM_H = (0.6, 0.8, 1.0)

try:
    import bm3d as _bm3d
except ImportError:  # optional, benchmark only
    _bm3d = None


# ------------------------------------------------------------------------------------ data
def load(name):
    return getattr(data, name)().astype(np.float64) / 255.0  # (H, W) or (H, W, 3)


def write_png(path, img):
    arr = np.round(np.clip(img, 0, 1) * 255).astype(np.uint8)
    Image.fromarray(arr).save(path)


def read_png(path):
    return np.asarray(Image.open(path), dtype=np.float64) / 255.0


def make_cases(names, levels, folder: Path):
    cases = []
    for i, name in enumerate(names):
        clean = load(name)
        for j, level in enumerate(levels):
            rng = np.random.default_rng(1000 * i + j)
            path = folder / f"{name}_s{int(round(level * 100)):02d}.png"
            write_png(path, clean + level * rng.standard_normal(clean.shape))
            noisy = read_png(path)
            cases.append(dict(name=name, sigma=level, clean=clean, noisy=noisy, path=path,
                              sigma_hat=float(np.mean(estimate_sigma(noisy, channel_axis=axis(noisy))))))
    return cases


def axis(img):
    return -1 if img.ndim == 3 else None


def to_torch(img):
    arr = img[..., None] if img.ndim == 2 else img
    return torch.from_numpy(np.ascontiguousarray(arr.transpose(2, 0, 1)))[None].float()


def to_numpy(t, like):
    arr = t[0].double().numpy().transpose(1, 2, 0)
    return arr[..., 0] if like.ndim == 2 else arr


def psnr(clean, x):
    return peak_signal_noise_ratio(clean, np.clip(x, 0, 1), data_range=1.0)


def ssim(clean, x):
    return structural_similarity(clean, np.clip(x, 0, 1), data_range=1.0, channel_axis=axis(clean))


# ------------------------------------------------------------------------------------ methods
def ours(c, p):
    with torch.no_grad():
        return to_numpy(torch_ifd.denoise(to_torch(c["noisy"])), c["noisy"])


def ours_sigma(c, p):
    with torch.no_grad():
        return to_numpy(torch_ifd.denoise(to_torch(c["noisy"]), sigma=c["sigma"]), c["noisy"])


def nlm(c, p, factor=0.8):
    s = c["sigma_hat"]
    return denoise_nl_means(c["noisy"], h=factor * s, sigma=s, fast_mode=True, patch_size=5, patch_distance=6,
                            channel_axis=axis(c["noisy"]))


def gaussian(c, p):
    s = p["gaussian_sigma"][c["sigma"]]
    x = c["noisy"]
    if x.ndim == 2:
        return gaussian_filter(x, s, mode="mirror")
    return np.stack([gaussian_filter(x[..., k], s, mode="mirror") for k in range(3)], -1)


def bilateral(c, p):
    sc, ss = p["bilateral"]
    return denoise_bilateral(c["noisy"], sigma_color=sc * c["sigma_hat"], sigma_spatial=ss, channel_axis=axis(c["noisy"]))


def tv(c, p):
    return denoise_tv_chambolle(c["noisy"], weight=p["tv_factor"] * c["sigma_hat"], channel_axis=axis(c["noisy"]))


def bm3d(c, p):
    x = c["noisy"]
    return _bm3d.bm3d_rgb(x, c["sigma_hat"]) if x.ndim == 3 else _bm3d.bm3d(x, c["sigma_hat"])


def tune(cases):
    """Grid-search the simple baselines on the tuning cases."""
    mean = lambda fn, p, sub: np.mean([psnr(c["clean"], fn(c, p)) for c in sub])  # noqa: E731
    gs = {}
    for level in sorted({c["sigma"] for c in cases}):
        sub = [c for c in cases if c["sigma"] == level]
        gs[level] = max((0.5, 0.7, 1.0, 1.4, 2.0), key=lambda s: mean(gaussian, {"gaussian_sigma": {level: s}}, sub))
    tv_f = max((0.4, 0.6, 0.8, 1.0, 1.3, 1.7), key=lambda f: mean(tv, {"tv_factor": f}, cases))
    grid = list(itertools.product((0.5, 1.0, 2.0, 3.0), (1.0, 1.5, 2.5)))
    bl = max(grid, key=lambda g: mean(bilateral, {"bilateral": g}, cases))
    return {"gaussian_sigma": gs, "tv_factor": tv_f, "bilateral": bl}


def run_case(c, p, methods, repeats):
    """PSNR, SSIM and min wall time of every method (repeats interleaved across methods)."""
    times = {m: float("inf") for m in methods}
    outs = {}
    for _ in range(repeats):
        for m, fn in methods.items():
            t0 = time.perf_counter()
            outs[m] = fn(c, p)
            times[m] = min(times[m], time.perf_counter() - t0)
    row = {m: (psnr(c["clean"], outs[m]), ssim(c["clean"], outs[m]), times[m]) for m in methods}
    # NL-means at its best h (oracle), timed at h = 0.8 (its time barely depends on h)
    best = max(NLM_H, key=lambda f: psnr(c["clean"], nlm(c, p, f)))
    out = nlm(c, p, best)
    row["nl_means(best h)"] = (psnr(c["clean"], out), ssim(c["clean"], out), times["nl_means(h=0.8)"])
    row["nlm_h"] = best
    return row


# ------------------------------------------------------------------------------------ command line timing
NLM_SCRIPT = r"""
import sys, pathlib, numpy as np
from PIL import Image
from skimage.restoration import denoise_nl_means, estimate_sigma
src, dst = pathlib.Path(sys.argv[1]), pathlib.Path(sys.argv[2]); dst.mkdir(exist_ok=True)
for f in sorted(src.glob('*.png')):
    x = np.asarray(Image.open(f), dtype=np.float64) / 255
    ax = -1 if x.ndim == 3 else None
    s = float(np.mean(estimate_sigma(x, channel_axis=ax)))
    y = denoise_nl_means(x, h=0.8 * s, sigma=s, fast_mode=True, patch_size=5, patch_distance=6, channel_axis=ax)
    Image.fromarray(np.round(np.clip(y, 0, 1) * 255).astype(np.uint8)).save(dst / f.name)
"""


def time_command(cmd, env=None):
    t0 = time.perf_counter()
    subprocess.run(cmd, check=True, capture_output=True, env=env, cwd=str(ROOT))
    return time.perf_counter() - t0


def folder_timing(folder: Path, repeats: int):
    out = Path(tempfile.mkdtemp())
    ours_cmd = [sys.executable, "-m", "torch_ifd", "denoise", str(folder), "-o", str(out / "ours"), "-q", "--overwrite"]
    nlm_cmd = [sys.executable, "-c", NLM_SCRIPT, str(folder), str(out / "nlm")]
    best = {"ours": float("inf"), "nlm": float("inf")}
    for _ in range(repeats):
        best["ours"] = min(best["ours"], time_command(ours_cmd))
        best["nlm"] = min(best["nlm"], time_command(nlm_cmd))
    return best


THREAD_SCRIPT = r"""
import sys, time, torch, numpy as np, torch_ifd
n = int(sys.argv[1]); torch.set_num_threads(n)
try:
    import numba; numba.set_num_threads(n)
except Exception:
    pass
from skimage import data
x = torch.from_numpy(data.rocket().astype(np.float32) / 255).permute(2, 0, 1)[None]
x = (x + 0.1 * torch.randn(x.shape, generator=torch.Generator().manual_seed(0))).clamp(0, 1)
torch_ifd.denoise(x[..., :64, :64])
best = 1e9
for _ in range(3):
    t = time.perf_counter(); torch_ifd.denoise(x); best = min(best, time.perf_counter() - t)
print(best)
"""


def thread_timing(repeats: int, busy: bool, wait_policy=None):
    """Best wall time with 1 and 2 threads; ``wait_policy``: OMP_WAIT_POLICY of the children (None:
    OpenMP's default, what a library user gets; the command line sets PASSIVE)."""
    hog = subprocess.Popen([sys.executable, "-c", "while True: pass"]) if busy else None
    env = dict(os.environ)
    env.pop("OMP_WAIT_POLICY", None)
    if wait_policy:
        env["OMP_WAIT_POLICY"] = wait_policy
    try:
        best = {1: float("inf"), 2: float("inf")}
        for _ in range(repeats):
            for n in (1, 2):
                res = subprocess.run([sys.executable, "-c", THREAD_SCRIPT, str(n)], capture_output=True, text=True,
                                     check=True, cwd=str(ROOT), env=env)
                best[n] = min(best[n], float(res.stdout.split()[-1]))
        return best
    finally:
        if hog is not None:
            hog.kill()


def clean_check(tmp: Path):
    """PSNR of ours vs its input for a clean PNG, and the change it makes to a JPEG q95."""
    clean = load("astronaut")
    png = tmp / "clean.png"
    write_png(png, clean)
    x = read_png(png)
    y = to_numpy(torch_ifd.denoise(to_torch(x)), x)
    jpg = tmp / "clean_q95.jpg"
    Image.fromarray(np.round(clean * 255).astype(np.uint8)).save(jpg, quality=95)
    j = read_png(jpg)
    jy = to_numpy(torch_ifd.denoise(to_torch(j)), j)
    return psnr(x, y), psnr(clean, j), psnr(clean, jy)


# ------------------------------------------------------------------------------------ report
def table(rows, methods, title):
    print(f"\n{title} ({len(rows)} cases)")
    print(f"| {'method':>18} | PSNR dB | SSIM  | time s |")
    print("|---|---|---|---|")
    for m in methods:
        ps, ss, ts = (np.mean([r[m][k] for r in rows]) for k in range(3))
        print(f"| {m:>18} | {ps:7.2f} | {ss:.3f} | {ts:6.2f} |")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="3 images at sigma 0.1, no BM3D")
    ap.add_argument("--images", default=None, help="comma-separated skimage names (default: the 8 photos)")
    ap.add_argument("--no-bm3d", action="store_true", help="leave BM3D out even if installed")
    ap.add_argument("--repeats", type=int, default=2, help="interleaved timing repeats (default 2)")
    ap.add_argument("--folder", action="store_true", help="also time the command line on the folder of PNGs")
    ap.add_argument("--threads", action="store_true", help="also measure 1 vs 2 threads (quiet and busy)")
    ap.add_argument("--clean", action="store_true", help="also check clean and JPEG q95 inputs")
    ap.add_argument("--bm3d-cache", metavar="JSON", default=None,
                    help="reuse BM3D results (PSNR, SSIM, seconds) stored in this file by an earlier run on the same "
                         "seeded PNGs, and store new ones there (BM3D takes 1-2 min per image)")
    ap.add_argument("--bm3d-only", action="store_true", help="only compute BM3D into --bm3d-cache")
    ap.add_argument("--bm3d-live", metavar="CASES", default=None,
                    help="comma-separated cases (e.g. camera_0.1,astronaut_0.1) on which BM3D and ours are timed "
                         "again side by side in this run, for the speed ratio when --bm3d-cache holds older times")
    ap.add_argument("--timing-only", action="store_true",
                    help="skip the per-image comparison; only the --folder / --threads / --clean measurements")
    ap.add_argument("--bm3d-wait", action="store_true",
                    help="take BM3D from --bm3d-cache after the other methods, waiting for a concurrent --bm3d-only run")
    args = ap.parse_args(argv)

    names = args.images.split(",") if args.images else COLOUR + GRAY
    levels = NOISE
    if args.quick:
        names, levels = names[:3] if args.images else ("astronaut", "camera", "coffee"), (0.1,)
    tmp = Path(tempfile.mkdtemp())
    cases = make_cases(names, levels, tmp)
    print(f"torch {torch.__version__}, {torch.get_num_threads()} torch threads, {os.cpu_count()} CPUs; "
          f"{len(cases)} cases; noisy PNGs in {tmp}")
    if args.timing_only:
        return extra_measurements(tmp, cases, args)
    params = tune([c for c in cases if c["name"] in TUNING] or cases)
    print(f"baselines tuned on {', '.join(TUNING)}: gaussian sigma {params['gaussian_sigma']}, "
          f"TV weight {params['tv_factor']} * sigma_hat, bilateral (sigma_color/sigma_hat, sigma_spatial) {params['bilateral']}")
    if args.bm3d_only:
        for c in cases:
            row_bm3d(c, params, args.bm3d_cache)
        return
    compare(cases, params, levels, args)
    extra_measurements(tmp, cases, args)


def compare(cases, params, levels, args):
    """The per-image table: every method on every case, side by side."""
    methods = {"ours": ours, "ours(σ)": ours_sigma, "nl_means(h=0.8)": nlm, "tv_chambolle": tv,
               "bilateral": bilateral, "gaussian": gaussian}
    if _bm3d is not None and not args.no_bm3d and not args.quick:
        methods["bm3d"] = bm3d
    ours(cases[0], params)  # warm-up (numba JIT, decompositions)

    rows = []
    for c in cases:
        timed = {m: f for m, f in methods.items() if m != "bm3d"}
        row = run_case(c, params, timed, args.repeats)
        if "bm3d" in methods and not args.bm3d_wait:
            row["bm3d"] = row_bm3d(c, params, args.bm3d_cache)
        row.update(name=c["name"], sigma=c["sigma"], noisy=psnr(c["clean"], c["noisy"]))
        rows.append(row)
        shown = ["ours", "ours(σ)", "nl_means(best h)", "bm3d"]
        print(f"{c['name']:>9} s={c['sigma']:.2f} noisy {row['noisy']:5.2f} | " + " | ".join(
            f"{m} {row[m][0]:5.2f} {row[m][2]:5.2f}s" for m in shown if m in row) + f" | nlm h={row['nlm_h']}", flush=True)
    if "bm3d" in methods and args.bm3d_wait:
        wait_for_bm3d(rows, cases, args.bm3d_cache)

    cols = ["ours", "ours(σ)", "nl_means(best h)", "nl_means(h=0.8)", "tv_chambolle", "bilateral", "gaussian"]
    cols += ["bm3d"] if "bm3d" in methods else []
    print("\nper case: PSNR dB / SSIM / seconds")
    print("| image | noise | noisy | " + " | ".join(cols) + " |")
    print("|---|---|---|" + "---|" * len(cols))
    for r in rows:
        print(f"| {r['name']} | {r['sigma']} | {r['noisy']:.2f} | "
              + " | ".join(f"{r[m][0]:.2f} / {r[m][1]:.3f} / {r[m][2]:.2f}" for m in cols) + " |")
    table(rows, cols, "ALL images")
    for level in levels:
        table([r for r in rows if r["sigma"] == level], cols, f"noise sigma = {level}")
    held = [r for r in rows if r["name"] not in TUNING]
    if held and len(held) < len(rows):
        table(held, cols, f"HELD-OUT images ({', '.join(sorted({r['name'] for r in held}))})")
        table([r for r in rows if r["name"] in TUNING], cols, "TUNING images")

    summary(rows, levels, "bm3d" in methods)


def extra_measurements(tmp, cases, args):
    """Command line on the folder, thread scaling, clean inputs."""
    if args.folder:
        t = folder_timing(tmp, max(1, args.repeats))
        print(f"\ncommand line on the folder of {len(cases)} PNGs (start-up included, min of {args.repeats}): "
              f"torch-ifd denoise {t['ours']:.1f} s, NL-means script {t['nlm']:.1f} s, ratio {t['ours'] / t['nlm']:.2f}x")
    if args.threads:
        for busy in (False, True):
            for policy in (None, "PASSIVE"):
                t = thread_timing(3, busy, policy)
                print(f"threads ({'beside one busy process' if busy else 'quiet'}, OMP_WAIT_POLICY "
                      f"{policy or 'unset'}): 1 thread {t[1]:.2f} s, 2 threads {t[2]:.2f} s, speed-up {t[1] / t[2]:.2f}x")
    if args.bm3d_live and _bm3d is not None:
        live = [c for c in cases if f"{c['name']}_{c['sigma']}" in args.bm3d_live.split(",")]
        ours(live[0], None)  # warm
        for c in live:
            t = {}
            for name, fn in (("ours", ours), ("bm3d", bm3d)):
                t0 = time.perf_counter()
                fn(c, None)
                t[name] = time.perf_counter() - t0
            print(f"BM3D timed in this run, {c['name']} sigma {c['sigma']}: ours {t['ours']:.2f} s, BM3D {t['bm3d']:.1f} s "
                  f"(BM3D/ours {t['bm3d'] / t['ours']:.0f}x)")
    if args.clean:
        p_clean, p_jpeg, p_jpeg_ours = clean_check(tmp)
        print(f"\nclean 8-bit PNG: ours vs input {p_clean:.2f} dB; JPEG q95 vs original {p_jpeg:.2f} dB, "
              f"after ours {p_jpeg_ours:.2f} dB ({p_jpeg_ours - p_jpeg:+.2f} dB)")


def wait_for_bm3d(rows, cases, cache_path, timeout=5400):
    """Fill the BM3D column from the cache written by a concurrent ``--bm3d-only`` run."""
    import json

    keys = [f"{c['name']}_{c['sigma']}" for c in cases]
    t0 = time.perf_counter()
    while True:
        cache = json.loads(Path(cache_path).read_text()) if Path(cache_path).is_file() else {}
        if all(k in cache for k in keys) or time.perf_counter() - t0 > timeout:
            break
        time.sleep(20)
    for r, k in zip(rows, keys):
        r["bm3d"] = tuple(cache[k])  # KeyError here: the BM3D run did not finish in time
    print(f"BM3D (PSNR, SSIM, seconds) read from {cache_path}, computed by a concurrent run on the same PNGs")


def row_bm3d(c, params, cache_path):
    """BM3D's (PSNR, SSIM, seconds) for a case, from the cache file when it holds it."""
    import json

    key = f"{c['name']}_{c['sigma']}"
    cache = json.loads(Path(cache_path).read_text()) if cache_path and Path(cache_path).is_file() else {}
    if key not in cache:
        t0 = time.perf_counter()
        out = bm3d(c, params)
        cache[key] = (psnr(c["clean"], out), ssim(c["clean"], out), time.perf_counter() - t0)
        if cache_path:
            Path(cache_path).write_text(json.dumps(cache, indent=1))
        print(f"  bm3d {key}: {cache[key][0]:.2f} dB in {cache[key][2]:.0f} s", flush=True)
    return tuple(cache[key])


def summary(rows, levels, with_bm3d):
    mean = lambda m, sel: float(np.mean([r[m][0] for r in sel]))  # noqa: E731
    print("\nsummary (mean PSNR, dB)")
    for title, sel in [("all", rows)] + [(f"sigma {lv}", [r for r in rows if r["sigma"] == lv]) for lv in levels]:
        line = f"  {title:>10}: ours {mean('ours', sel):.2f}, NL-means(best h) {mean('nl_means(best h)', sel):.2f} " \
               f"({mean('ours', sel) - mean('nl_means(best h)', sel):+.2f})"
        if with_bm3d:
            line += f", BM3D {mean('bm3d', sel):.2f} ({mean('ours', sel) - mean('bm3d', sel):+.2f})"
        print(line)
    t_ours = np.mean([r["ours"][2] for r in rows])
    t_nlm = np.mean([r["nl_means(h=0.8)"][2] for r in rows])
    line = f"  mean wall time per image: ours {t_ours:.2f} s, NL-means(h=0.8) {t_nlm:.2f} s (ours/NLM {t_ours / t_nlm:.2f}x)"
    if with_bm3d:
        line += f", BM3D {np.mean([r['bm3d'][2] for r in rows]):.1f} s (BM3D/ours {np.mean([r['bm3d'][2] for r in rows]) / t_ours:.0f}x)"
    print(line)


# ==================================================================================== camera pipeline
# ``--camera``: photos as a camera delivers them (torch_ifd.camera), not white noise. See docs/camera.rst.
CAMERA_TUNING = ("astronaut", "chelsea")
CAMERA_HELD_OUT = ("coffee", "rocket", "motorcycle", "immunohistochemistry")  # never tuned on
CAMERA_ISO = ("low", "mid", "high")
CAMERA_VARIANTS = {
    "malvar-q92": dict(noise="camera", demosaic="malvar", jpeg_quality=92),   # the main one
    "bilinear": dict(noise="camera", demosaic="bilinear", jpeg_quality=92),
    "q80": dict(noise="camera", demosaic="malvar", jpeg_quality=80),
    "no-jpeg": dict(noise="camera", demosaic="malvar", jpeg_quality=None),
    "white": dict(noise="white", jpeg_quality=None),                           # control: white noise, 8-bit PNG
}
CACHE = Path(__file__).resolve().parent / ".cache"
#: coarse grids, then a finer one around the best coarse value (coarse-to-fine)
NLM_FACTORS = (0.5, 1.0, 1.5, 2.0, 2.5, 3.0, 3.5)     # h / estimate_sigma
NLM_FINE = 0.25
CV_H = (3, 6, 9, 12, 15, 18, 21, 24)                   # h = hColor
CV_FINE = (1, 2)
CV_START = {"low": 6, "mid": 9, "high": 15}            # where the climb on CV_H starts
BM3D_ROUNDS = ((1.5,), (2.0,), (1.0,))                 # sigma / true residual std; then outwards by 0.5 while it gains


def camera_image(name):
    """A clean sRGB skimage photograph as ``(H, W, 3)`` uint8."""
    return data.stereo_motorcycle()[0] if name == "motorcycle" else getattr(data, name)()


def camera_cases(variant, names):
    """The simulated pairs: every image at every ISO level, seeded by image and level."""
    from torch_ifd.camera import residual_noise_stats, simulate_camera
    import hashlib

    cases = []
    for name in names:
        i = (CAMERA_TUNING + CAMERA_HELD_OUT).index(name)
        for j, iso in enumerate(CAMERA_ISO):
            ref, noisy = simulate_camera(camera_image(name), iso=iso, seed=100 * i + j, **CAMERA_VARIANTS[variant])
            noisy8 = (noisy[0] * 255).round().byte().permute(1, 2, 0).numpy()
            clean = ref[0].double().permute(1, 2, 0).numpy()
            x = noisy8.astype(np.float64) / 255
            digest = hashlib.sha1(noisy8.tobytes() + (ref[0] * 255).round().byte().numpy().tobytes()).hexdigest()[:12]
            cases.append(dict(name=name, iso=iso, clean=clean, noisy=x, noisy8=noisy8, tensor=noisy,
                              key=f"{variant}/{name}_{iso}_{digest}", held_out=name in CAMERA_HELD_OUT,
                              true_std=residual_noise_stats(noisy, ref).numpy(),
                              rgb_std=float(np.sqrt(((x - clean) ** 2).mean())),
                              sigma_hat=float(np.mean(estimate_sigma(x, channel_axis=-1)))))
    return cases


class PeerCache:
    """PSNR of a peer at one parameter on one case, on disk: ``.cache/<variant>/<case>_<hash>/<peer>_<param>.json``.

    The hash is that of the noisy and reference 8-bit images, so a changed simulator never reads
    stale results. ``compute=False`` (``--cached-peers``) never runs a peer: missing entries are None.
    """

    def __init__(self, compute=True):
        self.compute = compute
        self.computed = 0

    def get(self, case, peer, param, fn, compute=True):
        import json

        path = CACHE / case["key"] / f"{peer}_{param:g}.json"
        if path.is_file():
            return json.loads(path.read_text())["psnr"]
        if not (self.compute and compute):
            return None
        t0 = time.perf_counter()
        value = psnr(case["clean"], fn(case, param))
        seconds = time.perf_counter() - t0
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(f".{os.getpid()}.tmp")
        tmp.write_text(json.dumps({"psnr": value, "seconds": seconds, "param": param}))
        tmp.replace(path)  # atomic: a concurrent run never reads half a file
        self.computed += 1
        return value


def peer_nlm(c, factor):
    s = c["sigma_hat"]
    return denoise_nl_means(c["noisy"], h=factor * s, sigma=s, fast_mode=True, patch_size=5, patch_distance=6,
                            channel_axis=-1)


def peer_opencv(c, h):
    import cv2

    bgr = np.ascontiguousarray(c["noisy8"][..., ::-1])
    out = cv2.fastNlMeansDenoisingColored(bgr, None, float(h), float(h), 7, 21)
    return out[..., ::-1].astype(np.float64) / 255


def peer_bm3d(c, factor):
    return _bm3d.bm3d_rgb(c["noisy"], factor * c["rgb_std"])


def search(cache, c, peer, fn, coarse, fine, lo, hi, start):
    """Best (psnr, param) of a peer: its best on the coarse grid, then ``best +- fine`` steps within [lo, hi].

    The coarse grid is climbed from ``start`` (a grid value) to a local maximum, so a unimodal PSNR
    curve needs only a few runs; values already cached anywhere on the grid count too (a grid run
    in full gives its true maximum).
    """
    known = {p: v for p in coarse if (v := cache.get(c, peer, p, fn, compute=False)) is not None}
    if cache.compute:
        i = coarse.index(start) if not known else coarse.index(max(known, key=known.get))
        while True:
            for j in (i - 1, i, i + 1):
                if 0 <= j < len(coarse) and coarse[j] not in known:
                    known[coarse[j]] = cache.get(c, peer, coarse[j], fn)
            j = max((j for j in (i - 1, i, i + 1) if 0 <= j < len(coarse)), key=lambda j: known[coarse[j]])
            if j == i:
                break
            i = j
    if not known:
        return None
    best = max(known, key=known.get)
    for step in fine:
        for p in (best - step, best + step):
            if lo <= p <= hi and p not in known:
                v = cache.get(c, peer, p, fn)
                if v is not None:
                    known[p] = v
    best = max(known, key=known.get)
    return known[best], best


def search_bm3d(cache, c, rounds=None):
    """BM3D's best multiple of the true residual std: 1.5, then 2.0, then 1.0, then outwards while it gains."""
    known = {}
    rounds = BM3D_ROUNDS if rounds is None else rounds
    for r in rounds:
        for f in r:
            v = cache.get(c, "bm3d", f, peer_bm3d)
            if v is not None:
                known[f] = v
    if not known:
        return None
    if len(rounds) == len(BM3D_ROUNDS):
        while True:  # extend outwards while an end is the best
            best = max(known, key=known.get)
            nxt = best - 0.5 if best == min(known) else best + 0.5 if best == max(known) else None
            if nxt is None or nxt <= 0 or nxt > 4 or len(known) < 3:
                break
            v = cache.get(c, "bm3d", nxt, peer_bm3d)
            if v is None:
                break
            known[nxt] = v
    best = max(known, key=known.get)
    return known[best], best, len(known)


def run_ours(c, kwargs, threads):
    with torch.no_grad():
        t0 = time.perf_counter()
        out = torch_ifd.denoise(c["tensor"] if not kwargs.get("_uint8") else
                                torch.from_numpy(c["noisy8"]).permute(2, 0, 1)[None],
                                **{k: v for k, v in kwargs.items() if not k.startswith("_")})
        seconds = time.perf_counter() - t0
    out = out.float() / 255 if out.dtype == torch.uint8 else out
    return psnr(c["clean"], out[0].double().permute(1, 2, 0).numpy()), seconds


class Tee:
    """Print to stdout and keep every line, for ``--record``."""

    def __init__(self):
        self.lines = []

    def __call__(self, text=""):
        print(text, flush=True)
        self.lines.append(text)


def camera_main(args):
    import json

    out = Tee()
    names = args.images.split(",") if args.images else CAMERA_TUNING + CAMERA_HELD_OUT
    peers = [p for p in ("nlm", "opencv") if p not in (args.no_peers or "").split(",")]
    if args.bm3d:
        if _bm3d is None:
            raise SystemExit("--bm3d: the bm3d package is not installed")
        peers.append("bm3d")
    kwargs = json.loads(args.ours_kwargs) if args.ours_kwargs else {}
    torch.set_num_threads(args.threads)
    cache = PeerCache(compute=not args.cached_peers)
    from torch_ifd.noise import estimate_noise

    for variant in args.variant.split(","):
        cases = camera_cases(variant, names)
        if args.peers_only:  # fill the cache (BM3D by rounds: every case's 1.5 first)
            for r in (range(len(BM3D_ROUNDS)) if "bm3d" in peers else []):
                for c in cases:
                    search_bm3d(cache, c, BM3D_ROUNDS[:r + 1])
                    print(f"bm3d round {r} {c['key']} done", flush=True)
            for c in cases:
                camera_peers(cache, c, peers)
                print(f"peers {', '.join(peers)} {c['key']} done", flush=True)
            continue
        out(f"camera pipeline, variant {variant} ({CAMERA_VARIANTS[variant]}); torch {torch.__version__}, "
            f"{args.threads} torch threads, {os.cpu_count()} CPUs, load {os.getloadavg()[0]:.1f}; "
            f"ours = torch_ifd.denoise(noisy{', ' + json.dumps(kwargs) if kwargs else ''}) blind")
        out(f"tuning images: {', '.join(CAMERA_TUNING)}; held out (never tuned on): {', '.join(CAMERA_HELD_OUT)}")
        run_ours(cases[0], kwargs, args.threads)  # warm-up (numba JIT)
        torch.set_num_threads(args.threads)  # again: the first call (numba's thread pool starting) resets it
        rows = []
        for c in cases:
            row = dict(name=c["name"], iso=c["iso"], held_out=c["held_out"], noisy=psnr(c["clean"], c["noisy"]))
            row["ours"], row["ours_s"] = run_ours(c, kwargs, args.threads)
            row.update(camera_peers(cache, c, peers))
            est = estimate_noise(c["tensor"]).std.numpy()
            row["ratio"] = est / c["true_std"]
            rows.append(row)
            print(f"  {c['key']}: noisy {row['noisy']:.2f}, ours {row['ours']:.2f}, "
                  + ", ".join(f"{p} {row[p][0]:.2f}" for p in peers if row.get(p)), file=sys.stderr, flush=True)
        shown = [p for p in peers if p != "bm3d" or any(r.get("bm3d") for r in rows)]  # no BM3D run: no column
        camera_report(out, rows, shown)
        if args.record:
            Path(args.record).write_text("\n".join(out.lines) + "\n")
    if args.folder_timing:
        camera_folder_timing(out, names, args)
        if args.record:
            Path(args.record).write_text("\n".join(out.lines) + "\n")


def camera_peers(cache, c, peers):
    row = {}
    if "nlm" in peers:
        row["nlm"] = search(cache, c, "nlm", peer_nlm, NLM_FACTORS, (NLM_FINE,), NLM_FINE, 3.5, start=1.0)
    if "opencv" in peers:
        row["opencv"] = search(cache, c, "opencv", peer_opencv, CV_H, CV_FINE, 3, 24, start=CV_START[c["iso"]])
    if "bm3d" in peers:
        row["bm3d"] = search_bm3d(cache, c)
    return row


def signed(x):
    return f"{x:+.2f}" if np.isfinite(x) else "-"


def camera_report(out, rows, peers):
    def peer(r, p):
        return r.get(p)[0] if r.get(p) else float("nan")

    def best_nl(r):  # NaN unless every NL-means peer asked for has a result
        vals = [peer(r, p) for p in ("nlm", "opencv") if p in peers]
        return max(vals) if vals and all(np.isfinite(vals)) else float("nan")

    out("\nper case: PSNR dB against the reference (the pipeline without noise); peers at their best setting "
        "(NLM: h / estimate_sigma; OpenCV: h = hColor; BM3D: sigma / true RGB residual std, [settings tried])")
    head = "| image | set | ISO | noisy | ours | " + " | ".join(
        {"nlm": "NLM-best (h/σ̂)", "opencv": "OpenCV-best (h)", "bm3d": "BM3D-best (σ/σ_true)"}[p] for p in peers)
    head += " | ours − max(NLM, CV) |" + (" ours − BM3D |" if "bm3d" in peers else "")
    out(head + " est/true std (luma, rb, gm) | ours s |")
    out("|" + "---|" * (head.count("|") + 1))
    for r in rows:
        cells = [r["name"], "held-out" if r["held_out"] else "tuning", r["iso"], f"{r['noisy']:.2f}", f"{r['ours']:.2f}"]
        for p in peers:
            v = r.get(p)
            cells.append("-" if not v else f"{v[0]:.2f} ({v[1]:g}{f', [{v[2]}]' if p == 'bm3d' else ''})")
        cells.append(signed(r['ours'] - best_nl(r)))
        if "bm3d" in peers:
            cells.append(signed(r['ours'] - peer(r, 'bm3d')))
        cells.append(" ".join(f"{x:.2f}" for x in r["ratio"]))
        cells.append(f"{r['ours_s']:.2f}")
        out("| " + " | ".join(cells) + " |")

    out("\nmeans (PSNR dB)")
    cols = ["noisy", "ours"] + peers
    out("| cases | n | " + " | ".join(cols) + " | ours − max(NLM, CV) mean / worst |"
        + (" ours − BM3D mean / worst |" if "bm3d" in peers else ""))
    out("|" + "---|" * (len(cols) + 3 + ("bm3d" in peers)))
    groups = []
    for held, label in ((True, "held-out"), (False, "tuning"), (None, "all")):
        for iso in CAMERA_ISO + (None,):
            sel = [r for r in rows if (held is None or r["held_out"] == held) and (iso is None or r["iso"] == iso)]
            if sel:
                groups.append((f"{label}, {iso or 'all ISO'}", sel))
    partial = []

    def mean(values, signed=False):
        """Mean (and worst) over the cases with a value; '*' where some case's peer result is missing."""
        v = np.array(values, dtype=np.float64)
        ok = v[np.isfinite(v)]
        if not ok.size:
            return "-"
        star = "*" if ok.size < v.size else ""
        partial.append(bool(star))
        return (f"{ok.mean():+.2f} / {ok.min():+.2f}" if signed else f"{ok.mean():.2f}") + star

    for label, sel in groups:
        vals = [mean([peer(r, c) if c in peers else r[c] for r in sel]) for c in cols]
        line = f"| {label} | {len(sel)} | " + " | ".join(vals) + f" | {mean([r['ours'] - best_nl(r) for r in sel], True)} |"
        if "bm3d" in peers:
            line += f" {mean([r['ours'] - peer(r, 'bm3d') for r in sel], True)} |"
        out(line)
    if any(partial):
        out("  * over the cases whose peer results are in the cache only (the others show '-' above)")

    ratios = np.array([r["ratio"] for r in rows])  # (cases, 3)
    within = np.abs(ratios - 1) <= 0.15
    out("\nnoise estimate: torch_ifd.noise.estimate_noise(noisy).std (the variance averaged over its "
        "equal-count intensity bins) / the true residual std, per opponent channel")
    for k, ch in enumerate(("luma", "red-blue", "green-magenta")):
        out(f"  {ch:>13}: ratio {ratios[:, k].min():.2f}–{ratios[:, k].max():.2f} (median {np.median(ratios[:, k]):.2f}), "
            f"within 15%: {int(within[:, k].sum())}/{len(rows)}")
    out(f"  all channels: within 15% in {int(within.sum())}/{within.size}; "
        f"held-out {int(within[[r['held_out'] for r in rows]].sum())}/{3 * sum(r['held_out'] for r in rows)}")


OPENCV_SCRIPT = r"""
import sys, pathlib, cv2
src, dst = pathlib.Path(sys.argv[1]), pathlib.Path(sys.argv[2]); dst.mkdir(exist_ok=True)
for f in sorted(src.glob('*.png')):
    img = cv2.imread(str(f), cv2.IMREAD_COLOR)
    cv2.imwrite(str(dst / f.name), cv2.fastNlMeansDenoisingColored(img, None, 10, 10, 7, 21))
"""


def camera_folder_timing(out, names, args, repeats=2):
    """Wall time from process start (start-up, reading, writing included) on the folder of noisy PNGs."""
    folder = Path(tempfile.mkdtemp(prefix="camera_pngs_"))
    for c in camera_cases(args.variant.split(",")[0], names):
        Image.fromarray(c["noisy8"]).save(folder / f"{c['name']}_{c['iso']}.png")
    work = Path(tempfile.mkdtemp(prefix="camera_timing_"))
    script = work / "opencv_denoise_folder.py"
    script.write_text(OPENCV_SCRIPT)
    cli = Path(sys.executable).parent / "torch-ifd"
    env = dict(os.environ, PYTHONPATH=str(ROOT))  # this checkout's torch_ifd, not the installed one
    best = {"torch-ifd": float("inf"), "opencv": float("inf")}
    for k in range(repeats):  # interleaved
        best["torch-ifd"] = min(best["torch-ifd"], time_command(
            [str(cli), "denoise", str(folder), "-o", str(work / f"ours{k}"), "-q"], env=env))
        best["opencv"] = min(best["opencv"], time_command(
            [sys.executable, str(script), str(folder), str(work / f"cv{k}")], env=env))
    n = len(list(folder.glob("*.png")))
    out(f"\nfolder of {n} noisy PNGs ({args.variant.split(',')[0]}), wall time from process start incl. reading and "
        f"writing, min of {repeats} interleaved, load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs "
        f"(shared machine): `torch-ifd denoise FOLDER -o OUT` {best['torch-ifd']:.2f} s, OpenCV script "
        f"(fastNlMeansDenoisingColored h = hColor = 10) {best['opencv']:.2f} s, "
        f"ratio torch-ifd / OpenCV {best['torch-ifd'] / best['opencv']:.2f}")


if __name__ == "__main__":
    if "--camera" in sys.argv[1:]:
        ap = argparse.ArgumentParser(description="camera-pipeline denoising benchmark (torch_ifd.camera)")
        ap.add_argument("--camera", action="store_true", help="this mode")
        ap.add_argument("--variant", default="malvar-q92",
                        help=f"comma-separated, of {', '.join(CAMERA_VARIANTS)} (default malvar-q92)")
        ap.add_argument("--images", default=None, help="comma-separated names (default: the 6 photos)")
        ap.add_argument("--bm3d", action="store_true", help="also BM3D (slow: minutes per case and setting)")
        ap.add_argument("--no-peers", default=None, help="comma-separated peers to leave out: nlm,opencv")
        ap.add_argument("--cached-peers", action="store_true",
                        help="never run a peer: take its results from benchmarks/.cache only ('-' where missing)")
        ap.add_argument("--peers-only", action="store_true", help="only fill the peer cache (no ours, no table)")
        ap.add_argument("--ours-kwargs", default=None, help='JSON keyword arguments of torch_ifd.denoise, e.g. '
                        '\'{"strength": 1.5}\'; {"_uint8": true} passes the uint8 image')
        ap.add_argument("--threads", type=int, default=torch.get_num_threads(), help="torch threads for ours")
        ap.add_argument("--record", metavar="FILE", default=None, help="also write the printed tables to FILE")
        ap.add_argument("--folder-timing", action="store_true",
                        help="time `torch-ifd denoise FOLDER` against an OpenCV script on the noisy PNGs")
        camera_main(ap.parse_args())
    else:
        main()
