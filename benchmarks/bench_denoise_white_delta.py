"""White-noise regression check: ``torch_ifd.denoise`` now against the ``ours`` column recorded in
``docs/_static/bench_denoise.txt`` (the denoiser before the noise-model change), on the same inputs.

The inputs are ``bench_denoise.py``'s white-noise cases (8 scikit-image photos x sigma 0.05, 0.1,
0.2, seeded, stored as 8-bit PNG), rebuilt here bit for bit; only PSNR is compared (no timing), so
the check runs on a busy machine. The target (issue 17): mean PSNR within 0.05 dB of the record, or
better.

Run:  python benchmarks/bench_denoise_white_delta.py [--record docs/_static/bench_denoise_white_delta.txt]
"""
import argparse
import json
import re
import sys
import tempfile
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
import bench_denoise as bench  # noqa: E402

RECORD = bench.ROOT / "docs" / "_static" / "bench_denoise.txt"


def recorded_ours():
    text = RECORD.read_text()
    rows = re.finditer(r"^\s*(\w+) s=([\d.]+) noisy [\d.]+ \| ours ([\d.]+)", text, re.M)
    return {(m.group(1), float(m.group(2))): float(m.group(3)) for m in rows}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--ours-kwargs", default="{}", help="JSON keyword arguments of torch_ifd.denoise")
    ap.add_argument("--record", default=None, help="also write the table to this file")
    args = ap.parse_args(argv)
    kwargs = json.loads(args.ours_kwargs)
    old = recorded_ours()
    lines = [f"torch {torch.__version__}; denoise(**{kwargs}) now vs the 'ours' column of {RECORD.name}"]
    pairs = []
    with tempfile.TemporaryDirectory() as tmp:
        for c in bench.make_cases(bench.COLOUR + bench.GRAY, bench.NOISE, Path(tmp)):
            with torch.no_grad():
                out = bench.to_numpy(bench.torch_ifd.denoise(bench.to_torch(c["noisy"]), **kwargs), c["noisy"])
            now, before = bench.psnr(c["clean"], out), old[(c["name"], c["sigma"])]
            pairs.append((now, before, c["name"] in bench.TUNING))
            lines.append(f"{c['name']:>10} sigma {c['sigma']:.2f}  now {now:6.2f}  recorded {before:6.2f}  {now - before:+.2f}")
            print(lines[-1], flush=True)
    a = np.array(pairs)
    for label, sel in (("all 24 cases", slice(None)), ("tuning (camera, astronaut)", a[:, 2] == 1),
                       ("held out (6 images)", a[:, 2] == 0)):
        now, before = a[sel, 0].mean(), a[sel, 1].mean()
        lines.append(f"mean PSNR, {label}: now {now:.3f} dB, recorded {before:.3f} dB, difference {now - before:+.3f} dB")
        print(lines[-1])
    if args.record:
        Path(args.record).write_text("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
