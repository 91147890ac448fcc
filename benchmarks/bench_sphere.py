"""Spherical IFD benchmark: speed, accuracy against brute-force quadrature, exactness, split-sum.

Run from the repository root::

    python benchmarks/bench_sphere.py            # everything (~10-20 min on 2 cores)
    python benchmarks/bench_sphere.py --quick    # smaller accuracy sweep

Sections (all printed side by side in one run):

* ``speed``: 512x512 sphere G-buffer, 1024x512 map (city), float32: prefilter time, shading time,
  pixels/s and lookups/s for orders 4-16 (fused numba kernel and differentiable torch path), the
  cost of ``lights=256``, and brute-force quadrature over the full map (timed on a pixel subset and
  extrapolated) for the speed-up.
* ``tables``: weight-table build time per BRDF at order 12.
* ``accuracy``: float64, the five shipped maps at 64x128 and 128x256, 24x24 sphere G-buffer, relative
  RMSE against brute force, ``lights`` 0 and 256; float32 vs float64.
* ``exactness``: band-limited environment, IFD vs the exact band-limited integral, as tables refine.
* ``lookups``: the band-table interpolations (``linear`` = the bilinear lookups of earlier versions,
  ``quadratic`` = the default, ``cubic``) on a synthetic map with a compact bright disc (a sun):
  Lambert vs Ramamoorthi–Hanrahan's closed form, GGX vs exact band lookups (``lookup="sh"``), and
  the throughput of each at order 8 (lights=0) and order 12 (lights=256), interleaved min-of-5 in
  one run, beside ``before``: the linear lookups through the kernels of the version before the
  curvature-corrected lookups came in (read from git, ``_sphere_before.py``).
* ``table``: per shipped map (128x256) and per option, relative RMSE vs quadrature on a 24x24 sphere,
  over all pixels and separately on the rims (n.v < 0.2) and the rest, and the shading time
  (256x256 float32 G-buffer): Lambert order 8, GGX 0.3 order 12 and 16, anisotropic GGX (0.2, 0.5)
  order 12, all with lights=256.
* ``rims``: the residual detail correction (``residual_samples``, :mod:`torch_ifd.sphere.residual`)
  per shipped map (128x256): GGX 0.3 and 0.15 and anisotropic GGX (0.2, 0.5) at order 12,
  lights=256, for 0-192 samples and the default ``"auto"`` (the count it resolves to is printed);
  relative RMSE vs quadrature on a 24x24 sphere (all / rims n.v<0.2 / rest), and the shading time
  of each option on a 256x256 float32 sphere (city map, interleaved min of 3, ratio to no samples).
* ``splitsum``: equal-time comparison with a prefiltered radiance map looked up once along the
  reflection direction times a directional-albedo LUT (Karis 2013, "split sum").
"""
from __future__ import annotations

import argparse
import math
import time

import torch
import os as _os
import sys as _sys

try:  # run from a source checkout without installing
    import torch_ifd  # noqa: F401
except ImportError:  # pragma: no cover
    _sys.path.insert(0, _os.path.dirname(_os.path.dirname(_os.path.abspath(__file__))))
import torch.nn.functional as F

from torch_ifd.sphere import (
    GGX,
    MERL,
    AnisotropicGGX,
    Lambert,
    Phong,
    SphericalIFD,
    bundled_envmap_names,
    bundled_envmap_path,
    envmap_directions,
    envmap_solid_angles,
    load_bundled_envmap,
    read_envmap,
    real_sh,
    shade_reference,
    sphere_gbuffer,
)
from torch_ifd.sphere.merl import merl_table_from_brdf

_sys.path.insert(0, _os.path.dirname(_os.path.abspath(__file__)))
from _sphere_before import BEFORE, kernels_of, using  # noqa: E402
from torch_ifd.sphere.quadrature import hemisphere_quadrature


def rel_rmse(a, ref, mask):
    m = mask.expand_as(ref)
    return float(((a[m] - ref[m]) ** 2).mean().sqrt() / (ref[m] ** 2).mean().sqrt())


def timed(f, repeat=1):
    f()  # warm-up (numba compilation, caches)
    t = time.perf_counter()
    for _ in range(repeat):
        r = f()
    return (time.perf_counter() - t) / repeat, r


def section_speed(size=512):
    print(f"\n== speed: {size}x{size} sphere G-buffer, 1024x512 map (city), float32, torch threads={torch.get_num_threads()} ==")
    env = read_envmap(bundled_envmap_path("city"))
    gb = sphere_gbuffer(size, dtype=torch.float32)
    n, v, m = gb["normal"], gb["view"], gb["mask"]
    npx = int(m.sum())
    print(f"shaded pixels (inside the sphere): {npx}")
    print(f"{'order':>5} {'lookups':>7} {'prefilter s':>11} {'shade s':>8} {'Mpx/s':>7} {'Mlookups/s':>10} {'torch-path s':>12}")
    results = {}
    brdf = GGX(0.3)
    for order in (4, 8, 12, 16):
        s = SphericalIFD(brdf, order, lights=0)
        tp, _ = timed(lambda: s.prefilter(env))
        ts, _ = timed(lambda: s(n, v, mask=m))
        s.backend = "torch"
        tt, _ = timed(lambda: s(n, v, mask=m)) if order <= 8 else (float("nan"), None)
        results[order] = ts
        print(f"{order:5d} {order * order:7d} {tp:11.3f} {ts:8.3f} {npx / ts / 1e6:7.3f} {npx * order * order / ts / 1e6:10.1f} {tt:12.3f}")
    s = SphericalIFD(brdf, 12, lights=256).prefilter(env)
    tl, out = timed(lambda: s(n, v, mask=m))
    print(f"order 12 + lights=256: {tl:.3f} s ({npx / tl / 1e6:.3f} Mpx/s); light evaluations alone: {tl - results[12]:.3f} s")
    # brute force over all 524288 texels, on a subset of pixels, extrapolated
    idx = torch.nonzero(m[0, 0].flatten())[:: max(1, npx // 48), 0][:48]
    sub = lambda x: x.flatten(2)[:, :, idx].reshape(1, 3, -1, 1)  # noqa: E731
    tb, _ = timed(lambda: shade_reference(env, sub(n), sub(v), brdf), repeat=1)
    per_px = tb / idx.numel()
    print(f"brute force: {per_px * 1e3:.2f} ms/pixel -> {per_px * npx:.1f} s for the image; "
          f"IFD order 12 + 256 lights is {per_px * npx / tl:.0f}x faster; order 8 lights=0 {per_px * npx / results[8]:.0f}x")
    return results


def section_tables(order=12):
    print(f"\n== tables: weight-table build time at order {order} (float64, 64 view elevations, 16 azimuths) ==")
    merl = MERL(merl_table_from_brdf(GGX(0.3, (0.9, 0.6, 0.3)))[0], lobe_width=0.3)
    for brdf in (Lambert(), Phong(50), GGX(0.3), GGX(0.1), AnisotropicGGX(0.2, 0.5), merl):
        t = time.perf_counter()
        s = SphericalIFD(brdf, order, lights=0)
        print(f"{repr(brdf)[:60]:60s} {time.perf_counter() - t:7.2f} s   table {tuple(s.weights.shape)}")
    t = time.perf_counter()
    s = SphericalIFD(GGX(0.3), order, lights=0)
    s.tables(with_param=True)
    print(f"GGX alpha-parameter table (16 alphas in [0.1, 1]): {time.perf_counter() - t:.2f} s")


def section_accuracy(heights=(64, 128), size=24, names=None):
    print(f"\n== accuracy: float64, {size}x{size} sphere G-buffer, relative RMSE vs brute-force quadrature ==")
    gb = sphere_gbuffer(size)
    n, v, t, m = gb["normal"], gb["view"], gb["tangent"], gb["mask"]
    names = names or bundled_envmap_names()
    cases = [("Lambert", Lambert(), 8), ("GGX a=0.3", GGX(0.3), 12), ("aniso GGX (0.2,0.5)", AnisotropicGGX(0.2, 0.5), 12)]
    shaders = {(c, L): SphericalIFD(b, o, L) for c, b, o in cases for L in (0, 64, 256)}
    print(f"{'map':>10} {'res':>8} {'BRDF':>20} {'lights=0':>9} {'lights=64':>9} {'lights=256':>10}")
    worst = {}
    for h in heights:
        for name in names:
            env = load_bundled_envmap(name, h, torch.float64)
            for c, b, o in cases:
                ref = shade_reference(env, n, v, b, t, mask=m)
                errs = [rel_rmse(shaders[(c, L)].prefilter(env)(n, v, t, mask=m), ref, m) for L in (0, 64, 256)]
                worst[(c, h)] = max(worst.get((c, h), 0), errs[2])
                print(f"{name:>10} {h:4d}x{2 * h:<4d} {c:>20} {errs[0] * 100:8.2f}% {errs[1] * 100:8.2f}% {errs[2] * 100:9.2f}%", flush=True)
    for (c, h), e in worst.items():
        print(f"worst over maps, lights=256, {c} at {h}x{2 * h}: {e * 100:.2f}%")
    env = load_bundled_envmap("city", 64, torch.float64)
    for c, b, o in cases:
        s = shaders[(c, 256)].prefilter(env)
        a64 = s(n, v, t, mask=m)
        a32 = s(n.float(), v.float(), t.float(), mask=m)
        print(f"float32 vs float64 ({c}): max rel {float((a32.double() - a64).abs().max() / a64.abs().max()):.2e}")


def _band_limited_oracle(coeffs, order, n, v, brdf, nq=160):
    loc, wq = hemisphere_quadrature(nq)
    out = []
    for p in range(n.shape[0]):
        nn, vv = n[p], v[p]
        tx = vv - (vv @ nn) * nn
        tx = tx / tx.norm()
        ty = torch.linalg.cross(nn, tx)
        world = loc @ torch.stack([tx, ty, nn], 1).T
        E = real_sh(world, order) @ coeffs.T
        wo = torch.stack([vv @ tx, vv @ ty, vv @ nn])
        out.append(((E * brdf.eval(loc, wo.expand_as(loc))) * (loc[..., 2] * wq)[..., None]).sum((0, 1)))
    return torch.stack(out)


def section_exactness():
    print("\n== exactness: band-limited env (order 8), GGX 0.4, IFD vs exact band-limited integral, max rel error ==")
    order = 8
    g = torch.Generator().manual_seed(2)
    decay = torch.tensor([1.0 / (1 + l) for l in range(order) for _ in range(2 * l + 1)], dtype=torch.float64)
    coeffs = torch.randn(3, order * order, generator=g, dtype=torch.float64) * decay
    coeffs[:, 0] += 6.0
    gn = torch.randn(16, 3, generator=g, dtype=torch.float64)
    gn = gn / gn.norm(dim=-1, keepdim=True)
    gv = torch.randn(16, 3, generator=g, dtype=torch.float64)
    gv = torch.where((gv * gn).sum(-1, keepdim=True) < 0, -gv, gv) + 0.1 * gn
    gv = gv / gv.norm(dim=-1, keepdim=True)
    img = lambda x: x.T.reshape(1, 3, -1, 1).contiguous()  # noqa: E731
    brdf = GGX(0.4)
    ref = _band_limited_oracle(coeffs, order, gn, gv, brdf)
    for kw in (dict(), dict(table_scale=32), dict(table_scale=64, view_samples=256), dict(lookup="sh"),
               dict(lookup="sh", view_samples=256), dict(lookup="sh", view_samples=1024),
               dict(lookup="sh", view_samples=2048), dict(lookup="sh", view_samples=1024, slice_nodes=200)):
        s = SphericalIFD(brdf, order, lights=0, **kw).prefilter_sh(coeffs)
        out = s(img(gn), img(gv))[0, :, :, 0].T
        print(f"{str(kw) or 'defaults':50s} {float((out - ref).abs().max() / ref.abs().max()):.2e}")
    env = torch.rand(3, 16, 32, dtype=torch.float64)
    from torch_ifd.sphere import sh_project

    s = SphericalIFD(Lambert(), 3, lights=0, lookup="sh").prefilter(env)
    s2 = SphericalIFD(Lambert(), 3, lights=0).prefilter(env)
    L = sh_project(env, 3)
    x, y, z = gn.unbind(-1)
    c1, c2 = (math.pi / 4) * 0.25 * math.sqrt(15 / math.pi), (math.pi / 3) * math.sqrt(3 / (4 * math.pi))
    c3, c4, c5 = (math.pi / 4) * 0.75 * math.sqrt(5 / math.pi), math.sqrt(math.pi) / 2, (math.pi / 4) * 0.25 * math.sqrt(5 / math.pi)
    Lc = [L[:, i : i + 1] for i in range(9)]
    E = (c1 * Lc[8] * (x * x - y * y) + c3 * Lc[6] * z * z + c4 * Lc[0] - c5 * Lc[6]
         + 2 * c1 * (Lc[4] * x * y + Lc[7] * x * z + Lc[5] * y * z) + 2 * c2 * (Lc[3] * x + Lc[1] * y + Lc[2] * z)) / math.pi
    for name, sh in (("sh lookups", s), ("table lookups", s2)):
        o = sh(img(gn), img(gv))[0, :, :, 0]
        print(f"Lambert order 3 vs Ramamoorthi-Hanrahan ({name}): max rel {float((o - E).abs().max() / E.abs().max()):.2e}")


INTERPOLATIONS = ("linear", "quadratic", "cubic")


def _disc_source_env(h=64, radius=0.02, power=3e4, theta0=0.7, phi0=1.3, seed=0):
    """Smooth noisy sky plus a small bright disc (a compact sun): the hard case for the band tables."""
    g = torch.Generator().manual_seed(seed)
    d = envmap_directions(h, dtype=torch.float64)
    sky = 0.5 + 0.3 * d[..., 2] + 0.1 * torch.rand(h, 2 * h, generator=g, dtype=torch.float64)
    c = torch.tensor([math.sin(theta0) * math.cos(phi0), math.sin(theta0) * math.sin(phi0), math.cos(theta0)], dtype=torch.float64)
    disc = ((d @ c) > math.cos(radius)).to(torch.float64)
    return torch.stack([sky, 0.9 * sky, 1.2 * sky]) + power * disc * torch.tensor([1.0, 0.9, 0.7], dtype=torch.float64)[:, None, None]


def _lambert_band_factors(order):
    """Ramamoorthi–Hanrahan: Lambert irradiance = Σ_l A_l Σ_m L_lm Y_lm(n), A_l in closed form."""
    a = []
    for l in range(order):
        if l < 2:
            al = (math.pi, 2 * math.pi / 3)[l]
        elif l % 2:
            al = 0.0
        else:
            al = 2 * math.pi * (-1) ** (l // 2 - 1) / ((l + 2) * (l - 1)) * math.factorial(l) / (2**l * math.factorial(l // 2) ** 2)
        a += [al] * (2 * l + 1)
    return torch.tensor(a, dtype=torch.float64)


def interleaved_min(funcs, repeat=5, clock=time.perf_counter):
    """Min time of each callable over ``repeat`` interleaved rounds (after one warm-up each); ``clock``:
    wall time, or ``time.process_time`` for the CPU time of this process (which other processes on
    the machine change much less, with one thread)."""
    for f in funcs.values():
        f()
    best = {k: float("inf") for k in funcs}
    for _ in range(repeat):
        for k, f in funcs.items():
            t = clock()
            f()
            best[k] = min(best[k], clock() - t)
    return best


def section_lookups(size=512):
    from torch_ifd.sphere import sh_project

    print("\n== lookups: band-table interpolation on a map with a compact sun (128x256, disc radius 0.02 rad), "
          "max rel error over 400 random pixels ==")
    env = _disc_source_env(128)
    g = torch.Generator().manual_seed(1)
    n = torch.nn.functional.normalize(torch.randn(400, 3, generator=g, dtype=torch.float64), dim=-1)
    v = torch.nn.functional.normalize(torch.randn(400, 3, generator=g, dtype=torch.float64), dim=-1)
    v = torch.nn.functional.normalize(torch.where((v * n).sum(-1, keepdim=True) < 0, -v, v) + 0.05 * n, dim=-1)
    img = lambda x: x.T.reshape(1, 3, -1, 1).contiguous()  # noqa: E731
    ni, vi = img(n), img(v)
    rel = lambda a, b: float((a - b).abs().max() / b.abs().max())  # noqa: E731
    print(f"{'interpolation':>13} {'Lambert o3 vs RH':>16} {'Lambert o8 vs RH':>16} {'GGX o6 vs sh':>12} {'GGX o10 vs sh':>13}")
    ggx = {o: SphericalIFD(GGX(0.3), o, lights=0) for o in (6, 10)}
    exact = {}
    for o, s in ggx.items():
        s.lookup = "sh"
        exact[o] = s.prefilter(env)(ni, vi)
        s.lookup = "table"
    for interp in INTERPOLATIONS:
        errs = []
        for o in (3, 8):
            sh = sh_project(env, o)
            E = (real_sh(n, o) @ (sh * _lambert_band_factors(o)).T).T / math.pi
            errs.append(rel(SphericalIFD(Lambert(), o, lights=0, interpolation=interp).prefilter(env)(ni, vi)[0, :, :, 0], E))
        for o, s in ggx.items():
            s.interpolation, s.table_scale = interp, {"cubic": 8.0}.get(interp, 16.0)
            errs.append(rel(s.prefilter(env)(ni, vi), exact[o]))
        print(f"{interp:>13} {errs[0]:16.2e} {errs[1]:16.2e} {errs[2]:12.2e} {errs[3]:13.2e}", flush=True)
    before = kernels_of(BEFORE)
    print(f"\n== lookups: shading time, {size}x{size} sphere, city map (1024x512), float32, "
          f"interleaved min of 5 (wall) / 3 (CPU), torch threads={torch.get_num_threads()}, load average {_load()} ==")
    print(f"'before': interpolation='linear' through the kernels of {BEFORE} (git), the kernels of this version "
          f"otherwise; ratios to 'before'" + ("" if before else " (no git history here: 'before' left out)"))
    city = read_envmap(bundled_envmap_path("city"))
    gb = sphere_gbuffer(size, dtype=torch.float32)
    gn, gv, m = gb["normal"], gb["view"], gb["mask"]
    npx = int(m.sum())
    for order, lights in ((8, 0), (12, 256)):
        # the band lookups only: without the residual detail correction that lights > 0 turns on by default
        shaders = {i: SphericalIFD(GGX(0.3), order, lights, interpolation=i, residual_samples=0).prefilter(city)
                   for i in INTERPOLATIONS}
        funcs = {i: (lambda s=s: s(gn, gv, mask=m)) for i, s in shaders.items()}
        if before is not None:
            funcs = {"before": lambda: _with_kernels(before, funcs["linear"]), **funcs}
        for label, clock, threads, repeat in (("wall", time.perf_counter, None, 5), ("1-thread CPU", time.process_time, 1, 3)):
            saved = torch.get_num_threads()
            torch.set_num_threads(threads or saved)  # also numba's pool (torch_ifd._backends)
            try:
                best = interleaved_min(funcs, repeat, clock)
            finally:
                torch.set_num_threads(saved)
            ref = best.get("before", best["linear"])
            row = ", ".join(f"{i} {best[i]:.3f} s ({npx / best[i] / 1e6:.2f} Mpx/s, {best[i] / ref:.2f}x)" for i in funcs)
            print(f"order {order:2d} lights {lights:3d} {label:>12}: {row}", flush=True)
    print(f"load average after: {_load()}")


def _load():
    return ", ".join(f"{x:.1f}" for x in _os.getloadavg())


def _with_kernels(module, f):
    with using(module):
        return f()


def section_table(height=128, size=24, time_size=256, names=None):
    print(f"\n== table: per map ({height}x{2 * height}) and option, rel RMSE vs quadrature on a {size}x{size} sphere "
          f"(all / rims n.v<0.2 / rest), shading time on {time_size}x{time_size} float32 (min of 3) ==")
    gb = sphere_gbuffer(size)
    n, v, t, m = gb["normal"], gb["view"], gb["tangent"], gb["mask"]
    nv = (n * v).sum(1, keepdim=True)
    rim, rest = m & (nv < 0.2), m & (nv >= 0.2)
    tg = sphere_gbuffer(time_size, dtype=torch.float32)
    names = names or bundled_envmap_names()
    cases = [("Lambert", Lambert(), 8), ("GGX 0.3", GGX(0.3), 12), ("GGX 0.3", GGX(0.3), 16),
             ("aniso GGX (0.2,0.5)", AnisotropicGGX(0.2, 0.5), 12)]
    shaders = [(c, b, o, SphericalIFD(b, o, 256)) for c, b, o in cases]
    print(f"rims: {int(rim.sum())} of {int(m.sum())} pixels")
    print(f"{'map':>10} {'BRDF':>20} {'order':>5} {'lookups':>9} {'all':>7} {'rims':>7} {'rest':>7} {'time s':>7}")
    for name in names:
        env = load_bundled_envmap(name, height, torch.float64)
        for c, b, o, s in shaders:
            ref = shade_reference(env, n, v, b, t, mask=m)
            envs = {}
            for interp in ("linear", "quadratic"):
                s.interpolation = interp
                envs[interp] = s.prefilter(env).environment

            def shade_with(interp, gbuf):
                s._env = envs[interp]
                return s(gbuf["normal"], gbuf["view"], gbuf["tangent"], mask=gbuf["mask"])

            # both options timed in interleaved rounds, so that their ratio survives a changing load
            times = interleaved_min({i: (lambda i=i: shade_with(i, tg)) for i in envs}, 3)
            for interp in envs:
                e = [rel_rmse(shade_with(interp, gb), ref, k) * 100 for k in (m, rim, rest)]
                print(f"{name:>10} {c:>20} {o:5d} {interp:>9} {e[0]:6.2f}% {e[1]:6.2f}% {e[2]:6.2f}% {times[interp]:7.3f}", flush=True)


# (BRDF, order, residual_samples) rows; "auto" is the default, resolved per BRDF (printed beside it).
# Earlier runs (git history of docs/_static/bench_sphere_rims.txt) also covered order 16 and 4-texel
# light clusters.
RIM_OPTIONS = [("GGX 0.3", 12, (0, 64, "auto", 128, 192)), ("GGX 0.15", 12, (0, 96, "auto")),
               ("aniso GGX (0.2,0.5)", 12, (0, 96, "auto", 160, 192))]


def section_rims(height=128, size=24, time_size=256, names=None):
    print(f"\n== rims: residual_samples per map ({height}x{2 * height}) and option, lights=256, light_block auto, "
          f"rel RMSE vs quadrature on a {size}x{size} sphere (all / rims n.v<0.2 / rest); shading time on "
          f"{time_size}x{time_size} float32, city, interleaved min of 3 per BRDF, ratio to residual_samples=0, "
          f"torch threads={torch.get_num_threads()}, load average {_load()} ==")
    brdfs = {"GGX 0.3": GGX(0.3), "GGX 0.15": GGX(0.15), "aniso GGX (0.2,0.5)": AnisotropicGGX(0.2, 0.5)}
    opts = [(c, o, S) for c, o, samples in RIM_OPTIONS for S in samples]
    shaders = {k: SphericalIFD(brdfs[k[0]], k[1], 256, residual_samples=k[2]) for k in opts}
    tg = sphere_gbuffer(time_size, dtype=torch.float32)
    city = load_bundled_envmap("city", height, torch.float32)
    times = {}
    for c, o, _ in RIM_OPTIONS:  # each BRDF's options timed in interleaved rounds, against no samples
        pre = {k: SphericalIFD(brdfs[c], o, 256, residual_samples=k[2]).prefilter(city) for k in opts if k[:2] == (c, o)}
        times.update(interleaved_min({k: (lambda s=s: s(tg["normal"], tg["view"], tg["tangent"], mask=tg["mask"]))
                                       for k, s in pre.items()}, 3))
    gb = sphere_gbuffer(size)
    n, v, t, m = gb["normal"], gb["view"], gb["tangent"], gb["mask"]
    nv = (n * v).sum(1, keepdim=True)
    rim, rest = m & (nv < 0.2), m & (nv >= 0.2)
    label = {k: (f"auto={shaders[k].residual_samples}" if k[2] == "auto" else str(k[2])) for k in opts}
    print(f"{'map':>10} {'BRDF':>20} {'order':>5} {'samples':>8} {'all':>7} {'rims':>7} {'rest':>7} {'time s':>7} {'x time':>6}")
    worst = {}
    for name in names or bundled_envmap_names():
        env = load_bundled_envmap(name, height, torch.float64)
        refs = {c: shade_reference(env, n, v, b, t, mask=m) for c, b in brdfs.items()}
        for k in opts:
            c, o, S = k
            e = [rel_rmse(shaders[k].prefilter(env)(n, v, t, mask=m), refs[c], r) * 100 for r in (m, rim, rest)]
            w = worst.setdefault(k, [0.0, 0.0])
            w[0], w[1] = max(w[0], e[0]), max(w[1], e[1])
            print(f"{name:>10} {c:>20} {o:5d} {label[k]:>8} {e[0]:6.2f}% {e[1]:6.2f}% {e[2]:6.2f}% "
                  f"{times[k]:7.3f} {times[k] / times[(c, o, 0)]:6.2f}", flush=True)
    print("worst over maps (all pixels / rims):")
    for k, (e, er) in worst.items():
        print(f"  {k[0]:>20} order {k[1]:2d} samples {label[k]:>8}: {e:.2f}% / {er:.2f}%  "
              f"({times[k] / times[k[:2] + (0,)]:.2f}x time)")
    print(f"load average after: {_load()}")


def section_splitsum(size=512, acc_size=32, height=128):
    print(f"\n== split-sum vs IFD at equal time: GGX 0.3, f0 0.04; time on {size}^2, error on {acc_size}^2 ({height}x{2 * height} map, float64 ref) ==")
    brdf = GGX(0.3)
    alpha = 0.3
    env_full = read_envmap(bundled_envmap_path("courtyard"))
    env = load_bundled_envmap("courtyard", height, torch.float64)

    def prefiltered_radiance(e, out_h=64):
        # Karis: n = v = r; weight D(h) (r.l) over the map, normalised
        src = e.shape[1]
        d = envmap_directions(src, dtype=e.dtype).reshape(-1, 3)
        sa = envmap_solid_angles(src, dtype=e.dtype)[:, None].expand(src, 2 * src).reshape(-1)
        r = envmap_directions(out_h, dtype=e.dtype).reshape(-1, 3)
        a2 = alpha * alpha
        outs = []
        for r0 in range(0, r.shape[0], 256):
            rr = r[r0 : r0 + 256]
            h = rr[:, None, :] + d[None]
            h = h / h.norm(dim=-1, keepdim=True).clamp_min(1e-12)
            ch = (h * rr[:, None, :]).sum(-1)
            D = a2 / (math.pi * (ch * ch * (a2 - 1) + 1) ** 2)
            wgt = D * (rr @ d.T).clamp_min(0) * sa
            outs.append((wgt @ e.reshape(3, -1).T) / wgt.sum(-1, keepdim=True))
        return torch.cat(outs).T.reshape(3, out_h, 2 * out_h)

    # directional albedo LUT over view elevation
    th = torch.linspace(0, math.pi / 2 * 0.999, 64, dtype=torch.float64)
    views = torch.stack([torch.sin(th), 0 * th, torch.cos(th)], -1)
    di, wq = hemisphere_quadrature(200)
    lut = torch.stack([((brdf.eval(di, vv.expand_as(di))[..., 0] * di[..., 2]) * wq).sum() for vv in views])

    t0 = time.perf_counter()
    pre = prefiltered_radiance(env_full.double()[:, ::4, ::4].contiguous()).float()  # 128x256 source for speed
    t_pre = time.perf_counter() - t0

    def split_sum(pre_map, n, v, mask):
        vn = (n * v).sum(1, keepdim=True)
        r = 2 * vn * n - v
        theta = torch.atan2(torch.hypot(r[:, 0], r[:, 1]), r[:, 2])
        ph = torch.atan2(r[:, 1], r[:, 0]) % (2 * math.pi)
        hh = pre_map.shape[1]
        pad = torch.cat([pre_map[:, :, -1:], pre_map, pre_map[:, :, :1]], 2)  # circular longitude padding
        gx = (ph / (2 * math.pi) * (2 * hh) + 0.5) / (2 * hh + 1) * 2 - 1
        gy = (theta / math.pi * hh - 0.5) / (hh - 1) * 2 - 1
        col = F.grid_sample(pad[None].to(n.dtype), torch.stack([gx, gy], -1), mode="bilinear", padding_mode="border", align_corners=True)
        tv = torch.acos(vn.clamp(0, 1))[:, 0]
        gl = torch.stack([tv / (math.pi / 2 * 0.999) * 2 - 1, torch.zeros_like(tv)], -1)
        alb = F.grid_sample(lut.to(n.dtype).reshape(1, 1, 1, -1), gl, mode="bilinear", padding_mode="border", align_corners=True)
        return col * alb * mask * (vn > 0)

    gb = sphere_gbuffer(size, dtype=torch.float32)
    n, v, m = gb["normal"], gb["view"], gb["mask"]
    t_ss, _ = timed(lambda: split_sum(pre, n, v, m))
    ga = sphere_gbuffer(acc_size)
    ref = shade_reference(env, ga["normal"], ga["view"], brdf, mask=ga["mask"])
    pre_acc = prefiltered_radiance(env)
    e_ss = rel_rmse(split_sum(pre_acc, ga["normal"], ga["view"], ga["mask"]), ref, ga["mask"])
    print(f"split-sum: prefilter {t_pre:.2f} s, shade {t_ss:.3f} s, rel RMSE {e_ss * 100:.2f}%")
    for order, lights in ((2, 0), (3, 0), (4, 0), (4, 16), (8, 0), (8, 64), (12, 256)):
        s = SphericalIFD(brdf, order, lights).prefilter(env_full)
        t_ifd, _ = timed(lambda: s(n, v, mask=m))
        e = rel_rmse(SphericalIFD(brdf, order, lights).prefilter(env)(ga["normal"], ga["view"], mask=ga["mask"]), ref, ga["mask"])
        print(f"IFD order {order:2d} lights {lights:3d}: shade {t_ifd:.3f} s ({t_ifd / t_ss:5.1f}x split-sum time), rel RMSE {e * 100:.2f}%")


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="64x128 maps only in the accuracy sweep")
    ap.add_argument("--sections", default="speed,tables,accuracy,exactness,lookups,table,rims,splitsum")
    args = ap.parse_args()
    secs = args.sections.split(",")
    if "speed" in secs:
        section_speed()
    if "tables" in secs:
        section_tables()
    if "accuracy" in secs:
        section_accuracy(heights=(64,) if args.quick else (64, 128))
    if "exactness" in secs:
        section_exactness()
    if "lookups" in secs:
        section_lookups()
    if "table" in secs:
        section_table()
    if "rims" in secs:
        section_rims()
    if "splitsum" in secs:
        section_splitsum()


if __name__ == "__main__":
    main()
