"""Folder denoising on several processes: ``torchrun --nproc-per-node 2 -m torch_ifd denoise`` vs one process.

Protocol (one run, side by side)
--------------------------------
* Folder: the 8 photographs bundled with scikit-image (astronaut, coffee, chelsea, rocket, camera,
  moon, coins, brick; 0.09 to 0.26 megapixels, 2.0 in all) with white Gaussian noise sigma = 0.1
  (seeded), stored as float32 TIFF so that the outputs keep every bit of the result; ``--copies K``
  repeats the folder K times.
* Configurations, each a fresh command (start-up included), run in turn inside every repeat
  (interleaved) so that changes of the machine's load hit all of them alike:

  - ``1 process``: ``python -m torch_ifd denoise IN -o OUT`` (torch's default threads: all cores);
  - ``1 process, 1 thread``: the same with ``--threads 1`` (what one rank does on 2 cores);
  - ``torchrun 2 ranks``: ``python -m torch.distributed.run --standalone --nproc-per-node 2 -m torch_ifd
    denoise IN -o OUT`` (each rank ``cores / 2`` threads; images split by pixel count).

* Time: wall clock of the whole command, and the processing time it prints (from the first image to
  the summary; without interpreter start-up and torch import); minimum over ``--repeats``.
* Equality: the largest absolute difference between the outputs of the 2-rank and 1-process runs.
* The load average (``os.getloadavg``) is printed before and after: on a shared machine the
  numbers can be limited by the other processes, not by the code.

Run:  python benchmarks/bench_distributed.py [--repeats 3] [--copies 1]
"""
from __future__ import annotations

import argparse
import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from skimage import data

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
from torch_ifd.distributed import available_cores  # noqa: E402
from torch_ifd.io import read_image, write_image  # noqa: E402

PHOTOS = ("astronaut", "coffee", "chelsea", "rocket", "camera", "moon", "coins", "brick")
SIGMA = 0.1
CONFIGURATIONS = ("1 process", "1 process, 1 thread", "torchrun 2 ranks")


def make_folder(folder: Path, copies: int) -> float:
    """Write the noisy photos (float TIFF); returns the megapixels written."""
    folder.mkdir(parents=True)
    g = torch.Generator().manual_seed(0)
    mp = 0.0
    for k in range(copies):
        for name in PHOTOS:
            arr = getattr(data, name)().astype(np.float32) / 255.0
            img = torch.from_numpy(arr.transpose(2, 0, 1).copy() if arr.ndim == 3 else arr[None].copy())[None]
            noisy = img + SIGMA * torch.randn(img.shape, generator=g)
            write_image(folder / f"{name}_{k}.tif", noisy, bit_depth=32)
            mp += img.shape[-1] * img.shape[-2] / 1e6
    return mp


def commands(src: Path, out: Path):
    denoise = ["denoise", str(src), "-o", str(out), "--overwrite"]
    return {
        "1 process": [sys.executable, "-m", "torch_ifd", *denoise],
        "1 process, 1 thread": [sys.executable, "-m", "torch_ifd", *denoise, "--threads", "1"],
        "torchrun 2 ranks": [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", "2",
                             "-m", "torch_ifd", *denoise],
    }


def run(cmd) -> tuple:
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]))
    env.pop("OMP_NUM_THREADS", None)
    t0 = time.perf_counter()
    res = subprocess.run(cmd, capture_output=True, text=True, env=env)
    wall = time.perf_counter() - t0
    if res.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed ({res.returncode}):\n{res.stderr[-2000:]}")
    found = re.search(r"denoised \d+ of \d+ image\(s\) in ([0-9.]+) s", res.stdout)
    return wall, float(found.group(1)), res.stdout.strip().splitlines()[-1]


def max_difference(a: Path, b: Path) -> float:
    worst = 0.0
    for f in sorted(a.iterdir()):
        x, _ = read_image(f)
        y, _ = read_image(b / f.name)
        worst = max(worst, float((x - y).abs().max()))
    return worst


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--copies", type=int, default=1)
    args = ap.parse_args()
    print(f"torch {torch.__version__}, {available_cores()} cores, load average before: "
          f"{' '.join(f'{v:.2f}' for v in os.getloadavg())}")
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        mp = make_folder(tmp / "in", args.copies)
        print(f"folder: {len(PHOTOS) * args.copies} noisy photos, {mp:.2f} megapixels, float32 TIFF\n")
        outs = {}
        best = {}
        for r in range(args.repeats):
            for i, name in enumerate(CONFIGURATIONS):
                outs[name] = tmp / f"out_{i}"
                wall, proc, line = run(commands(tmp / "in", outs[name])[name])
                w, p = best.get(name, (float("inf"), float("inf")))
                best[name] = (min(w, wall), min(p, proc))
                print(f"  repeat {r + 1}, {name:<20s} wall {wall:6.2f} s, processing {proc:6.2f} s | {line}")
        base_w, base_p = best["1 process"]
        print(f"\n{'configuration':<22s} {'wall (s)':>9s} {'processing (s)':>15s} {'speed-up wall':>14s} "
              f"{'speed-up processing':>20s}   (min of {args.repeats} interleaved repeats)")
        for name, (w, p) in best.items():
            print(f"{name:<22s} {w:9.2f} {p:15.2f} {base_w / w:13.2f}x {base_p / p:19.2f}x")
        diff = max_difference(outs["1 process"], outs["torchrun 2 ranks"])
        print(f"\nlargest |2 ranks - 1 process| over all output pixels: {diff:.3g}")
    print(f"load average after: {' '.join(f'{v:.2f}' for v in os.getloadavg())}")


if __name__ == "__main__":
    main()
