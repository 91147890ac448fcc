"""Hashes of the outputs of the planar filter, spherical shading, smoothing and derivatives on fixed inputs.

A refactoring that must not change behaviour is checked by recording the hashes before it and
comparing after: every output is hashed bit for bit (dtype, shape and raw bytes), so "identical"
means bit-identical, not close. The inputs are small (the whole run takes tens of seconds on one
thread) but reach every path: the shift, numba (block and point) and torch lookups, linear and
quadratic interpolation, scale spaces, families, tiling, in-place filtering, half-precision
inputs, point sampling, decomposition fitting; spherical shading with the numba kernel and the
torch path, lights, per-pixel parameters, anisotropic lobes, residual samples and brute-force
quadrature; inverse rendering (fit_lighting); anisotropic smoothing (structure and Hessian
guidance, tiled); the IFD Hessian.

One thread (``torch.set_num_threads(1)``, numba likewise) so reductions run in one order.

Run::

    python benchmarks/hash_outputs.py --save benchmarks/hashes_before.json   # before the change
    python benchmarks/hash_outputs.py --compare benchmarks/hashes_before.json  # after: exit 1 on any difference
"""
from __future__ import annotations

import argparse
import hashlib
import json
import math
import os
import sys
import time

os.environ.setdefault("NUMBA_NUM_THREADS", "1")

import torch  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import torch_ifd as ifd  # noqa: E402
from torch_ifd import sphere  # noqa: E402
from torch_ifd.planar import filter_prefiltered, prefilter_stack, sample_prefiltered  # noqa: E402


def digest(value) -> str:
    """sha256 of a tensor (dtype, shape, bytes) or of a tuple/list/dict of them."""
    h = hashlib.sha256()

    def feed(v):
        if isinstance(v, torch.Tensor):
            t = v.detach().cpu().contiguous()
            h.update(f"{t.dtype}{tuple(t.shape)}".encode())
            h.update(t.view(torch.uint8).numpy().tobytes() if t.numel() else b"")
        elif isinstance(v, dict):
            for k in sorted(v):
                h.update(str(k).encode())
                feed(v[k])
        elif isinstance(v, (list, tuple)):
            for x in v:
                feed(x)
        else:
            h.update(repr(v).encode())

    feed(value)
    return h.hexdigest()


def planar_cases(out: dict) -> None:
    g = torch.Generator().manual_seed(0)
    img = torch.rand(1, 3, 48, 56, generator=g, dtype=torch.float64).float()
    gray = img[:, :1].contiguous()
    angle = (torch.rand(1, 1, 48, 56, generator=g) * 2 * math.pi - math.pi)
    scale = 0.6 + torch.rand(1, 1, 48, 56, generator=g)
    dec = ifd.decompose2d(ifd.anisotropic_gaussian(5.0, 1.5), terms=24)
    decq = ifd.decompose2d(ifd.anisotropic_gaussian(5.0, 1.5), terms=24, interpolation="quadratic")
    fam = ifd.decompose2d_family([ifd.anisotropic_gaussian(4.0, a) for a in (4.0, 2.0, 1.0)], terms=24)
    out["decompose/linear"] = digest([dec.weights, dec.offsets, dec.levels, dec.level_sigmas])
    out["decompose/quadratic"] = digest([decq.weights, decq.offsets, decq.levels, decq.level_sigmas])
    out["decompose/family"] = digest([fam.weights, fam.offsets, fam.levels, fam.level_sigmas])
    param = torch.rand(1, 1, 48, 56, generator=g) * 2
    for backend in ("numba", "torch"):
        for interp, d in (("linear", dec), ("quadratic", decq)):
            key = f"filter/{backend}/{interp}"
            out[key + "/shift"] = digest(ifd.ifd_filter2d(img, d, 0.7, 1.3, backend=backend, interpolation=interp))
            out[key + "/maps"] = digest(ifd.ifd_filter2d(img, d, angle, scale, backend=backend, interpolation=interp))
            out[key + "/gray_maps"] = digest(ifd.ifd_filter2d(gray, d, angle, scale, backend=backend,
                                                              interpolation=interp))
            out[key + "/angle_only"] = digest(ifd.ifd_filter2d(img, d, angle, 1.0, backend=backend,
                                                               interpolation=interp))
        out[f"filter/{backend}/family"] = digest(ifd.ifd_filter2d(img, fam, angle, scale, param, backend=backend))
        out[f"filter/{backend}/family_const"] = digest(ifd.ifd_filter2d(img, fam, 0.3, 1.0, 1.4, backend=backend))
        out[f"filter/{backend}/gray_family"] = digest(ifd.ifd_filter2d(gray, fam, angle, scale, param,
                                                                       backend=backend))
    out["filter/float64"] = digest(ifd.ifd_filter2d(img.double(), dec, angle.double(), scale.double()))
    out["filter/half"] = digest(ifd.ifd_filter2d(img.half(), dec, angle, scale))
    out["filter/tiled"] = digest(ifd.ifd_filter2d(img, dec, angle, scale, max_memory=2**18))
    out["filter/tiled_quadratic"] = digest(ifd.ifd_filter2d(img, decq, angle, scale, max_memory=2**19,
                                                            interpolation="quadratic"))
    inplace = img.clone()
    ifd.ifd_filter2d(inplace, dec, angle, scale, max_memory=2**18, out=inplace)
    out["filter/tiled_in_place"] = digest(inplace)
    batch = torch.cat([img, img.flip(-1)])
    out["filter/batch_ranges"] = digest(ifd.ifd_filter2d(batch, dec, angle, torch.cat([scale, scale * 1.5])))
    pre = prefilter_stack(img, dec, (0.5, 1.8))
    pts = torch.rand(1, 40, 2, generator=g) * torch.tensor([55.0, 47.0])
    for backend in ("numba", "torch"):
        out[f"sample/{backend}"] = digest(sample_prefiltered(pre, dec, pts, torch.rand(1, 40, generator=g),
                                                             0.5 + torch.rand(1, 40, generator=g), backend=backend))
    out["prefiltered/map"] = digest(filter_prefiltered(pre, dec, angle, scale))
    layer = ifd.IFDFilter2d(fam, learnable_weights=True)
    y = layer(img, angle, scale, param)
    y.square().mean().backward()
    out["module/family_grad"] = digest([y, layer.weights.grad])
    layer.prefilter(img, (0.5, 1.8))
    out["module/filter"] = digest(layer.filter(angle, scale, param))


def sphere_cases(out: dict) -> None:
    env = sphere.load_bundled_envmap("city", height=32, dtype=torch.float32)
    gb = sphere.sphere_gbuffer(24, dtype=torch.float32)
    n, v, t, mask = gb["normal"], gb["view"], gb.get("tangent"), gb.get("mask")
    cases = {
        "lambert": (sphere.Lambert(), dict(order=4, lights=0)),
        "ggx": (sphere.GGX(0.3), dict(order=8, lights=16)),
        "ggx_linear": (sphere.GGX(0.3), dict(order=6, lights=8, interpolation="linear")),
        "ggx_cubic": (sphere.GGX(0.3), dict(order=6, lights=8, interpolation="cubic")),
        "aniso": (sphere.AnisotropicGGX(0.2, 0.5), dict(order=6, lights=8, view_samples=16, azimuth_samples=8)),
    }
    for name, (brdf, opts) in cases.items():
        for backend in ("numba", "torch"):
            shader = ifd.SphericalIFD(brdf, backend=backend, **opts).prefilter(env)
            out[f"shade/{name}/{backend}"] = digest(shader(n, v, t, mask=mask))
    shader = ifd.SphericalIFD(sphere.GGX(0.3), order=6, lights=8, param_samples=4, residual_samples=0)
    shader.prefilter(env)
    alpha = 0.2 + 0.3 * (n[:, 2:3] + 1) / 2
    out["shade/param_map"] = digest(shader(n, v, t, params={"alpha": alpha, "albedo": 0.8}, mask=mask))
    sh = ifd.SphericalIFD(sphere.Lambert(), order=3, lights=0, lookup="sh").prefilter(env)
    out["shade/sh_lookup"] = digest(sh(n, v, mask=mask))
    out["shade/functional"] = digest(ifd.spherical_ifd(env, n, v, sphere.GGX(0.4), order=5, lights=4, tangent=t,
                                                       mask=mask))
    small = sphere.sphere_gbuffer(8, dtype=torch.float64)
    out["shade/reference"] = digest(sphere.shade_reference(env.double()[:, ::2, ::2].contiguous(), small["normal"],
                                                           small["view"], sphere.GGX(0.3), mask=small.get("mask")))
    grad_env = env.clone().requires_grad_(True)
    y = ifd.SphericalIFD(sphere.GGX(0.3), order=4, lights=4, backend="torch").prefilter(grad_env)(n, v, t, mask=mask)
    y.sum().backward()
    out["shade/env_grad"] = digest([y, grad_env.grad])


def inverse_cases(out: dict) -> None:
    env = sphere.load_bundled_envmap("city", height=16, dtype=torch.float64)
    gb = sphere.sphere_gbuffer(12, dtype=torch.float64)
    shader = sphere.FixedGeometryShader(sphere.GGX(0.3, 0.9), gb["normal"], gb["view"], mask=gb["mask"], order=3,
                                        param_range=(0.2, 0.5), param_nodes=2, view_samples=8)
    target = ifd.SphericalIFD(sphere.GGX(0.3, 0.9), 3, lights=2, view_samples=8, residual_samples=0).prefilter(env)
    images = target(gb["normal"], gb["view"], mask=gb["mask"])
    fit = sphere.fit_lighting(shader, images, lights=2, steps=3, candidates=4)
    out["inverse/fit_lighting"] = digest([fit.sh, fit.light_dirs, fit.light_power, fit.param, fit.losses, fit.stages])
    out["inverse/unconstrained"] = digest(sphere.fit_lighting(shader, images, lights=1, steps=0, candidates=4,
                                                              positive=False).sh)


def smoothing_cases(out: dict) -> None:
    g = torch.Generator().manual_seed(1)
    clean = torch.linspace(0, 1, 64).view(1, 1, 1, 64).expand(1, 3, 64, 64).contiguous()
    noisy = (clean + 0.05 * torch.randn(1, 3, 64, 64, generator=g)).float()
    out["smooth/structure"] = digest(ifd.anisotropic_smooth(noisy, noise_sigma=0.05))
    out["smooth/estimated"] = digest(ifd.anisotropic_smooth(noisy))
    out["smooth/hessian"] = digest(ifd.anisotropic_smooth(noisy, noise_sigma=0.05, guidance="hessian"))
    out["smooth/tiled"] = digest(ifd.anisotropic_smooth(noisy, noise_sigma=0.05, tile_size=32))
    out["smooth/passes_map"] = digest(ifd.anisotropic_smooth(noisy, scale=torch.full((1, 1, 64, 64), 1.2), passes=2,
                                                             noise_sigma=0.05))
    out["smooth/module"] = digest(ifd.AnisotropicSmoothing()(noisy))
    out["hessian/ifd"] = digest(ifd.ifd_hessian(noisy[:, :1], 2.0))
    out["hessian/ifd_map"] = digest(ifd.ifd_hessian(noisy[:, :1], torch.full((1, 1, 64, 64), 1.5)))
    out["hessian/exact"] = digest(ifd.hessian(noisy[:, :1], 2.0))
    out["structure_tensor"] = digest(ifd.structure_tensor(noisy[:, :1], 1.0, 2.0))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    group = ap.add_mutually_exclusive_group(required=True)
    group.add_argument("--save", help="write the hashes to this JSON file")
    group.add_argument("--compare", help="compare with the hashes in this JSON file; exit 1 on any difference")
    args = ap.parse_args()
    torch.set_num_threads(1)
    out: dict = {}
    t0 = time.perf_counter()
    for cases in (planar_cases, sphere_cases, inverse_cases, smoothing_cases):
        cases(out)
    print(f"{len(out)} outputs hashed in {time.perf_counter() - t0:.1f} s")
    if args.save:
        with open(args.save, "w") as f:
            json.dump(out, f, indent=1, sort_keys=True)
        return 0
    with open(args.compare) as f:
        ref = json.load(f)
    differ = sorted(k for k in ref if k in out and ref[k] != out[k])
    missing = sorted(set(ref) ^ set(out))
    for k in differ:
        print(f"DIFFERENT {k}")
    for k in missing:
        print(f"ONLY IN ONE {k}")
    print("identical" if not differ and not missing else f"{len(differ)} different, {len(missing)} not in both")
    return 1 if differ or missing else 0


if __name__ == "__main__":
    sys.exit(main())
