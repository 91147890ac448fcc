"""Residual detail correction (torch_ifd.sphere.residual) against brute-force quadrature."""
import math

import pytest
import torch

from torch_ifd.sphere import (GGX, AnisotropicGGX, Lambert, Phong, SphericalIFD, envmap_directions, envmap_solid_angles,
                              shade_reference, spherical_ifd, sphere_gbuffer)
from torch_ifd.sphere.quadrature import hemisphere_quadrature
from torch_ifd.sphere.residual import (AUTO_RESIDUAL_SAMPLES, exact_samples, fibonacci_lattice, level_offset, detail_correction,
                                       octahedral_coords, octahedral_directions, octahedral_lookup, residual_detail,
                                       supports_detail)
from torch_ifd.sphere.shading import local_frames


def _detailed_map(h=32, seed=0):
    """A sky gradient plus sharp-edged bright patches: much detail beyond a few SH bands."""
    g = torch.Generator().manual_seed(seed)
    d = envmap_directions(h, dtype=torch.float64)
    base = 0.6 + 0.4 * d[..., 2]
    patches = (torch.sin(7 * d[..., 0] + 3) * torch.sin(9 * d[..., 1] + 1) * torch.sin(5 * d[..., 2]) > 0.2).double()
    noise = torch.rand(h, 2 * h, generator=g, dtype=torch.float64)
    return torch.stack([base + 3 * patches + 0.3 * noise, base + 2.5 * patches, base + 2 * patches + 0.3 * noise])


SMALL = dict(view_samples=16, azimuth_samples=4)  # coarse weight tables: fast to build, enough for these checks


def _rel_rmse(a, ref, m):
    mm = m.expand_as(ref)
    return float(((a[mm] - ref[mm]) ** 2).mean().sqrt() / (ref[mm] ** 2).mean().sqrt())


def _views(count, seed):
    """Local views ``(P, 3)`` with elevations up to 89 degrees and any azimuth."""
    g = torch.Generator().manual_seed(seed)
    th = torch.rand(count, generator=g, dtype=torch.float64) * math.radians(89)
    ph = torch.rand(count, generator=g, dtype=torch.float64) * 2 * math.pi
    return torch.stack([th.sin() * ph.cos(), th.sin() * ph.sin(), th.cos()], -1)


@pytest.mark.parametrize("brdf", [GGX(0.3), GGX(0.5, (0.9, 0.6, 0.3)), AnisotropicGGX(0.2, 0.5)], ids=repr)
def test_constant_detail_gives_the_directional_albedo(brdf):
    # H = 1 everywhere: the estimate is then ∫ ρ cos dω, computed independently by hemisphere quadrature
    h = 16
    detail = residual_detail(torch.ones(3, h, 2 * h, dtype=torch.float64), torch.zeros(3, 1, dtype=torch.float64))
    wo = _views(6, 1)
    eye = torch.eye(3, dtype=torch.float64)
    n, x, y = (eye[2].expand(6, 3), eye[0].expand(6, 3), eye[1].expand(6, 3))
    est = detail_correction(detail, brdf, 2048, n, x, y, wo)
    dirs, wq = hemisphere_quadrature(200)
    ref = torch.stack([((brdf.eval(dirs, w.expand_as(dirs)) * (dirs[..., 2] * wq)[..., None]).sum((0, 1))) for w in wo])
    assert torch.allclose(est, ref.expand_as(est), rtol=3e-3, atol=1e-4)


def _unit(count, seed):
    g = torch.Generator().manual_seed(seed)
    d = torch.randn(count, 3, generator=g, dtype=torch.float64)
    return d / d.norm(dim=-1, keepdim=True)


def test_octahedral_map_round_trips():
    d = torch.cat([_unit(2000, 3), torch.eye(3, dtype=torch.float64), -torch.eye(3, dtype=torch.float64)])
    u, v = octahedral_coords(d)
    assert float(u.abs().max()) <= 1 and float(v.abs().max()) <= 1
    assert torch.allclose(octahedral_directions(u, v), d, atol=1e-12)
    # and the square back: texel centres of a 32 x 32 level
    c = (torch.arange(32, dtype=torch.float64) + 0.5) / 16 - 1
    uu, vv = torch.meshgrid(c, c, indexing="xy")
    u2, v2 = octahedral_coords(octahedral_directions(uu, vv) * 3.0)  # any length
    assert torch.allclose(u2, uu, atol=1e-12) and torch.allclose(v2, vv, atol=1e-12)


def _smooth_map(h):
    """A smooth map in closed form: ``H(d) = 1 + d_x + 2 d_y - d_z + 3 d_x d_z`` (RGB scaled)."""
    d = envmap_directions(h, dtype=torch.float64)
    f = 1 + d[..., 0] + 2 * d[..., 1] - d[..., 2] + 3 * d[..., 0] * d[..., 2]
    return torch.stack([f, 0.5 * f, 2 * f]), lambda x: 1 + x[..., 0] + 2 * x[..., 1] - x[..., 2] + 3 * x[..., 0] * x[..., 2]


def test_pyramid_levels_keep_the_integral_and_lookups_are_seamless():
    env, exact = _smooth_map(64)
    det = residual_detail(env, torch.zeros(3, 1, dtype=torch.float64))
    assert det.sizes == [64, 32, 16, 8, 4]
    # the integral of every level, texels weighted by brute-force subdivided solid angles,
    # against the map's own quadrature: ∫ H = 4π (the odd terms vanish)
    for k, (rk, r0) in enumerate(zip(det.sizes, det.row0)):
        lev = det.atlas[:, r0 + 1:r0 + 1 + rk, 1:1 + rk]
        sub = 8 * rk
        c = (torch.arange(sub, dtype=torch.float64) + 0.5) * (2 / sub) - 1
        uu, vv = torch.meshgrid(c, c, indexing="xy")
        jac = octahedral_directions(uu, vv).abs().sum(-1) ** 3 * (2 / sub) ** 2
        omega = jac.reshape(rk, 8, rk, 8).sum((1, 3))
        assert abs(float(omega.sum()) - 4 * math.pi) < 1e-3
        total = (lev * omega).sum((1, 2))
        assert torch.allclose(total, 4 * math.pi * torch.tensor([1.0, 0.5, 2.0], dtype=torch.float64), rtol=2e-3), k
    # level-0 lookups follow the closed form everywhere, also across the folded edges of the square
    d = torch.cat([_unit(3000, 4), torch.tensor([[0.0, 0.0, -1.0], [1e-3, 1e-3, -1.0], [1.0, 1e-9, -1e-3]],
                                                dtype=torch.float64)])
    d = d / d.norm(dim=-1, keepdim=True)
    got = octahedral_lookup(det, d, torch.zeros(d.shape[0], dtype=torch.float64))
    assert float((got[0] - exact(d)).abs().max()) < 0.06  # texel size x gradient, no seam of O(1)
    assert torch.allclose(got[1], 0.5 * got[0]) and torch.allclose(got[2], 2 * got[0])


def test_correction_matches_quadrature_of_the_detail():
    # a smooth detail map: the estimate from the pyramid against ∫ H ρ cos by brute-force quadrature
    env, exact = _smooth_map(64)
    det = residual_detail(env, torch.zeros(3, 1, dtype=torch.float64))
    dirs, wq = hemisphere_quadrature(200)
    eye = torch.eye(3, dtype=torch.float64)
    n = torch.nn.functional.normalize(torch.tensor([[0.3, -0.5, 0.8], [0.0, 0.0, 1.0], [-0.7, 0.2, -0.3]],
                                                   dtype=torch.float64), dim=-1)
    v = torch.nn.functional.normalize(n + torch.tensor([[0.5, 0.2, 0.0], [0.0, 1.5, 0.0], [1.0, 2.0, 0.5]],
                                                       dtype=torch.float64), dim=-1)
    for brdf, t in ((GGX(0.3, (0.9, 0.6, 0.3)), None), (AnisotropicGGX(0.2, 0.5), eye[0].expand(3, 3))):
        x, y, wo = local_frames(n, v, t)
        est = detail_correction(det, brdf, 1024, n, x, y, wo)
        ref = []
        for i in range(3):
            world = dirs[..., :1] * x[i] + dirs[..., 1:2] * y[i] + dirs[..., 2:3] * n[i]
            rho = brdf.eval(dirs, wo[i].expand_as(dirs)) * (dirs[..., 2] * wq)[..., None]
            ref.append((rho * exact(world)[..., None] * torch.tensor([1.0, 0.5, 2.0], dtype=torch.float64)).sum((0, 1)))
        ref = torch.stack(ref)
        assert torch.allclose(est, ref, rtol=2e-2, atol=1e-3), (brdf, est, ref)


@pytest.mark.parametrize("brdf", [GGX(0.3), AnisotropicGGX(0.2, 0.5)], ids=["ggx", "aniso"])
def test_sample_table_interpolates_the_exact_samples(brdf):
    # views between the table's nodes: the interpolated samples against samples drawn at the exact view
    det = residual_detail(_detailed_map(32), torch.zeros(3, 1, dtype=torch.float64))
    wo = _views(40, 5)
    wo = torch.cat([wo[:, :2].abs(), wo[:, 2:]], 1)
    eye = torch.eye(3, dtype=torch.float64)
    n, x, y = (eye[2].expand(40, 3), eye[0].expand(40, 3), eye[1].expand(40, 3))
    if brdf.isotropic:
        s = torch.hypot(wo[:, 0], wo[:, 1])
        wo = torch.stack([s, torch.zeros_like(s), wo[:, 2]], -1)
    est = detail_correction(det, brdf, 96, n, x, y, wo)
    lobe_a = (brdf.alpha, brdf.alpha) if isinstance(brdf, GGX) else (brdf.alpha_u, brdf.alpha_v)
    ax = torch.full((40, 1), lobe_a[0], dtype=torch.float64)
    ay = torch.full((40, 1), lobe_a[1], dtype=torch.float64)
    u1, u2 = fibonacci_lattice(96, torch.float64, "cpu")
    wi, lod, weight = exact_samples(brdf, wo[:, None], ax, ay, u1[None], u2[None], 96)
    lod = lod + math.log2(det.sizes[0]) - level_offset(wi)
    ref = (octahedral_lookup(det, wi, lod) * weight.expand(-1, -1, 3).permute(2, 0, 1)).sum(-1).T
    scale = float(ref.abs().max())
    assert float((est - ref).abs().max()) < 0.02 * scale


@pytest.mark.parametrize("brdf,order", [(GGX(0.3), 6), (AnisotropicGGX(0.2, 0.5), 6)], ids=["ggx", "aniso"])
def test_correction_brings_ifd_to_quadrature(brdf, order):
    env = _detailed_map(32)
    gb = sphere_gbuffer(12)
    n, v, t, m = gb["normal"], gb["view"], gb["tangent"], gb["mask"]
    ref = shade_reference(env, n, v, brdf, t, mask=m)
    plain = SphericalIFD(brdf, order, lights=16, residual_samples=0, **SMALL).prefilter(env)(n, v, t, mask=m)
    fixed = SphericalIFD(brdf, order, lights=16, residual_samples=64, **SMALL).prefilter(env)(n, v, t, mask=m)
    default = SphericalIFD(brdf, order, lights=16, **SMALL).prefilter(env)(n, v, t, mask=m)  # "auto"
    e0, e1, e2 = _rel_rmse(plain, ref, m), _rel_rmse(fixed, ref, m), _rel_rmse(default, ref, m)
    assert e0 > 0.02  # the map has detail that order 6 misses
    assert e1 < 0.4 * e0, (e0, e1)
    assert e2 < 0.4 * e0, (e0, e2)


def test_alpha_map_matches_scalar_alpha_and_sums_sample_their_glossy_lobe():
    env = _detailed_map(16)
    gb = sphere_gbuffer(8)
    n, v, m = gb["normal"], gb["view"], gb["mask"]
    # α = 0.3 is a node of the parameter table, so both tables hold the same weights
    s = SphericalIFD(GGX(0.3), 4, lights=8, residual_samples=16, param_range=(0.3, 0.6), param_samples=2,
                     **SMALL).prefilter(env)
    scalar = s(n, v, mask=m)
    amap = s(n, v, params={"alpha": torch.full((1, 1, 8, 8), 0.3, dtype=torch.float64)}, mask=m)
    assert torch.allclose(scalar, amap, rtol=1e-9, atol=1e-12)
    # Lambert + GGX: the correction is the GGX lobe's (Lambert is smooth, resolved by the bands)
    both = SphericalIFD(Lambert(0.5) + GGX(0.3), 4, lights=8, residual_samples=16, **SMALL).prefilter(env)
    lam = SphericalIFD(Lambert(0.5), 4, lights=8, **SMALL).prefilter(env)
    plain = SphericalIFD(GGX(0.3), 4, lights=8, residual_samples=0, **SMALL).prefilter(env)
    assert torch.allclose(both(n, v, mask=m), lam(n, v, mask=m) + scalar, rtol=1e-6, atol=1e-8)
    assert not torch.allclose(scalar, plain(n, v, mask=m), rtol=1e-4)


def test_frames_and_grazing_views_stay_finite():
    det = residual_detail(_detailed_map(16), torch.zeros(3, 1, dtype=torch.float64))
    wo = torch.tensor([[0.0, 0.0, 1.0], [1.0, 0.0, 1e-9], [0.0, 1.0, 1e-6]], dtype=torch.float64)
    wo = wo / wo.norm(dim=-1, keepdim=True)
    n = torch.tensor([[0.0, 0.0, 1.0]], dtype=torch.float64).expand(3, 3)
    x, y, _ = local_frames(n, torch.tensor([[1.0, 0.0, 0.0]], dtype=torch.float64).expand(3, 3), None)
    for b in (GGX(0.1), AnisotropicGGX(0.1, 0.9)):
        assert torch.isfinite(detail_correction(det, b, 8, n, x, y, wo)).all()


def test_differentiable_in_the_map():
    env = (_detailed_map(4) + 0.5).requires_grad_(True)
    gb = sphere_gbuffer(3)
    n, v, m = gb["normal"], gb["view"], gb["mask"]

    s = SphericalIFD(GGX(0.4), 2, lights=0, residual_samples=4, lookup="sh", **SMALL)

    def f(e):
        return s.prefilter(e)(n, v, mask=m)

    assert torch.autograd.gradcheck(f, (env,), eps=1e-6, atol=1e-5)


def test_bad_options():
    assert supports_detail(GGX()) and supports_detail(Lambert() + AnisotropicGGX())
    assert not supports_detail(Lambert()) and not supports_detail(GGX() + GGX(0.5))
    with pytest.raises(ValueError, match="residual_samples"):
        SphericalIFD(Lambert(), 3, residual_samples=8)
    with pytest.raises(ValueError, match="residual_samples"):
        SphericalIFD(GGX(), 3, residual_samples=-1)
    with pytest.raises(ValueError, match="residual_samples must be 'auto' or an int"):
        SphericalIFD(GGX(), 3, residual_samples="foo")
    with pytest.raises(TypeError, match="residual_samples"):
        SphericalIFD(GGX(), 3, residual_samples=2.5)
    with pytest.raises(ValueError, match="residual_samples"):
        spherical_ifd(torch.ones(3, 4, 8), *(torch.ones(1, 3, 1, 1) / 3**0.5,) * 2, GGX(), 2, residual_samples=-3)


def test_auto_samples_where_the_correction_applies():
    def samples(brdf, **kw):
        return SphericalIFD(brdf, 3, **{"lights": 4, **SMALL, **kw}).residual_samples

    count, wide = AUTO_RESIDUAL_SAMPLES["GGX"]
    assert count > 0 and samples(GGX(wide)) == samples(GGX(2 * wide)) == count
    assert samples(GGX(wide / 2)) == samples(GGX(wide / 4)) == 2 * count  # sharper: more, up to twice
    assert samples(GGX(wide / 1.5)) == 16 * round(count * 1.5 / 16)
    count, wide = AUTO_RESIDUAL_SAMPLES["AnisotropicGGX"]
    assert samples(AnisotropicGGX(wide, 2 * wide)) == samples(AnisotropicGGX(3 * wide, wide)) == count > 0
    assert samples(Lambert(0.5) + GGX(0.6)) == samples(GGX(0.6))  # the GGX lobe is sampled
    # no GGX-type lobe (or two: none to sample), no lights, or the exact lookups: off
    for brdf in (Lambert(), Phong(20), GGX(0.3) + GGX(0.5)):
        assert samples(brdf) == 0
    assert samples(GGX(0.3), lights=0) == 0 and samples(GGX(0.3), lookup="sh") == 0
    # explicit counts are kept as given, 0 included
    assert samples(GGX(0.3), residual_samples=0) == 0 and samples(GGX(0.3), lights=0, residual_samples=8) == 8


def test_auto_samples_shrink_the_auto_light_clusters():
    # a 128-row map: GGX 0.3 clusters 4 texels without samples and 2 with them (see the test below),
    # so the default shader's lights are those of light_block=2
    env = _detailed_map(128)
    lights = {k: SphericalIFD(GGX(0.3), 2, lights=32, **SMALL, **kw).prefilter(env).environment.light_dirs
              for k, kw in (("auto", {}), ("2", {"light_block": 2, "residual_samples": 96}),
                            ("4", {"light_block": 4, "residual_samples": 96}))}
    assert torch.equal(lights["auto"], lights["2"])
    assert not torch.equal(lights["auto"], lights["4"])


@pytest.mark.parametrize("brdf", [GGX(0.2, (0.9, 0.6, 0.3)), AnisotropicGGX(0.2, 0.5)], ids=["ggx", "aniso"])
def test_fused_kernel_matches_torch_path(brdf):
    env = _detailed_map(16)
    gb = sphere_gbuffer(10, eye=(0.3, -1.0, 0.4))
    n, v, t, m = gb["normal"], gb["view"], gb["tangent"], gb["mask"]
    s = SphericalIFD(brdf, 3, lights=4, residual_samples=24, param_samples=3, param_range=(0.2, 0.6),
                     **SMALL).prefilter(env)
    s.backend = "torch"
    slow = s(n, v, t, mask=m)
    s.backend = "numba"
    fast = s(n, v, t, mask=m)
    assert torch.allclose(fast, slow, rtol=1e-9, atol=1e-12)
    pm = {brdf.param_name: torch.linspace(0.2, 0.6, 100, dtype=torch.float64).reshape(1, 1, 10, 10)}
    s.backend = "torch"
    slow = s(n, v, t, params=pm, mask=m)
    s.backend = "numba"
    assert torch.allclose(s(n, v, t, params=pm, mask=m), slow, rtol=1e-9, atol=1e-12)


def test_auto_light_clusters_are_smaller_with_residual_samples():
    from torch_ifd.sphere.shading import _light_block_for

    # GGX 0.3 on a 128-row map: clusters up to a third of the lobe (4 texels = 0.098 rad) without
    # samples, up to a sixth (2 texels) with them, where the clusters' point-light error dominates
    assert _light_block_for("auto", GGX(0.3), 128) == 4
    assert _light_block_for("auto", GGX(0.3), 128, residual_samples=96) == 2


def test_empty_mask_and_float32():
    env = _detailed_map(16)
    gb = sphere_gbuffer(6, dtype=torch.float32)
    s = SphericalIFD(GGX(0.3), 3, lights=4, residual_samples=8, **SMALL).prefilter(env)
    none = torch.zeros_like(gb["mask"])
    for backend in ("torch", "numba"):
        s.backend = backend
        assert torch.equal(s(gb["normal"], gb["view"], mask=none), torch.zeros(1, 3, 6, 6))
        out = s(gb["normal"], gb["view"], mask=gb["mask"])
        assert out.dtype == torch.float32 and torch.isfinite(out).all()
