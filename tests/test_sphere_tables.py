"""IFD weight tables: BRDF slice projections against closed forms, scipy and the dense uniform rule;
the batched parameter table; the disk cache."""
import math

import numpy as np
import pytest
import torch
from scipy import integrate
from scipy.special import eval_legendre

from torch_ifd.sphere import GGX, AnisotropicGGX, Lambert, Phong, load_bundled_envmap, shade_reference, sphere_gbuffer
from torch_ifd.sphere import tables as tables_module
from torch_ifd.sphere.shading import build_shading_tables, prefilter_environment, shade_prefiltered
from torch_ifd.sphere.tables import brdf_sh_slices, build_weight_table, cached_weight_table, quadrature_size

ORDER = 8
NORMAL = torch.tensor([[0.0, 0.0, 1.0]], dtype=torch.float64)


def _zonal(coeffs):
    """The m = 0 coefficients (l < ORDER) and the largest |m != 0| coefficient of (1, C, N^2) slices."""
    idx = [l * l + l for l in range(ORDER)]
    rest = torch.ones(ORDER * ORDER, dtype=torch.bool)
    rest[idx] = False
    return coeffs[0, 0, idx], float(coeffs[0, 0, rest].abs().max())


def _views(*thetas):
    th = torch.tensor(thetas, dtype=torch.float64)
    return torch.stack([torch.sin(th), torch.zeros_like(th), torch.cos(th)], -1)


@pytest.mark.parametrize("rule", ["lobe", "uniform"])
def test_phong_at_normal_incidence_matches_closed_form(rule):
    """ρ cos = (n+2)/(2π) z^(n+1): c_l = 2π K_l (n+2)/(2π) ∫_0^1 z^(n+1) P_l(z) dz, integrated exactly."""
    n = 40
    zonal, rest = _zonal(brdf_sh_slices(Phong(n), ORDER, NORMAL, rule=rule))
    for l in range(ORDER):
        p = np.polynomial.legendre.leg2poly([0] * l + [1])  # P_l in powers of z
        integral = sum(a / (k + n + 2) for k, a in enumerate(p))
        expect = (n + 2) * math.sqrt((2 * l + 1) / (4 * math.pi)) * integral
        assert float(zonal[l]) == pytest.approx(expect, rel=1e-11, abs=1e-13)
    assert rest < 1e-13


def test_ggx_at_normal_incidence_matches_scipy():
    """Zonal slice of a sharp GGX lobe (α = 0.08): scipy's adaptive quadrature of ∫ g(θ) P_l(cos θ) sin θ dθ."""
    brdf = GGX(0.3)
    alpha = 0.08

    def g(t):
        wi = torch.tensor([[math.sin(t), 0.0, math.cos(t)]], dtype=torch.float64)
        return float(brdf.eval(wi, NORMAL, torch.tensor(alpha, dtype=torch.float64))[0, 0]) * math.cos(t)

    ls = np.arange(ORDER)
    ref, err = integrate.quad_vec(lambda t: g(t) * eval_legendre(ls, math.cos(t)) * math.sin(t), 0, math.pi / 2,
                                  points=[2 * alpha, 6 * alpha], epsabs=1e-13, epsrel=1e-12)
    ref = 2 * math.pi * np.sqrt((2 * ls + 1) / (4 * math.pi)) * ref
    zonal, rest = _zonal(brdf_sh_slices(brdf, ORDER, NORMAL, alpha))
    assert np.abs(zonal.numpy() - ref).max() < 1e-10 * np.abs(ref).max()
    assert rest < 1e-12


@pytest.mark.parametrize("alpha", [0.2, 0.5])
def test_lobe_rule_not_worse_than_uniform_rule_at_oblique_views(alpha):
    """Against the uniform rule with 3x its nodes (converged to the digits compared: 2x and 3x agree to
    below the differences tested), the graded rule is at least as close as the uniform rule at its
    default size, up to 80°."""
    brdf = GGX(0.3)
    views = _views(0.5, 1.1, 1.4)
    nt = quadrature_size(brdf, ORDER, alpha)
    ref3 = brdf_sh_slices(brdf, ORDER, views, alpha, n_theta=3 * nt)
    ref2 = brdf_sh_slices(brdf, ORDER, views, alpha, n_theta=2 * nt)
    scale = ref3.abs().amax(-1)
    err = lambda c: ((c - ref3).abs().amax(-1) / scale).flatten()  # noqa: E731
    oracle, uniform, lobe = err(ref2), err(brdf_sh_slices(brdf, ORDER, views, alpha, rule="uniform")), \
        err(brdf_sh_slices(brdf, ORDER, views, alpha))
    assert float(lobe.max()) < 1e-6
    assert bool((lobe <= torch.maximum(uniform, 10 * oracle) + 1e-13).all()), (lobe, uniform, oracle)


def test_isotropic_half_azimuth_rule_equals_full_rule():
    """GGX slices (mirror-symmetric, half the φ nodes) equal AnisotropicGGX(α, α) slices (full φ range)."""
    views = _views(0.0, 0.7, 1.3)
    iso = brdf_sh_slices(GGX(0.25), ORDER, views)
    full = brdf_sh_slices(AnisotropicGGX(0.25, 0.25), ORDER, views, 0.25)
    assert float((iso - full).abs().max() / full.abs().max()) < 1e-12


def test_batched_parameter_table_equals_one_table_per_value():
    vals = [0.15, 0.4, 0.9]
    for rule in ("lobe", "uniform"):
        batched = build_weight_table(GGX(0.3), 4, 6, param_values=vals, rule=rule)
        assert batched.table.shape == (16, 3, 1, 6)
        for j, a in enumerate(vals):
            single = build_weight_table(GGX(a), 4, 6, rule=rule)
            assert torch.allclose(batched.table[:, j], single.table[:, 0], rtol=0, atol=1e-13)


def test_shading_with_roughness_map_no_less_accurate_than_uniform_table():
    """Roughness map 0.2..1 on a sphere: the new parameter table shades at least as close to brute-force
    quadrature (shade_reference) as the table of the uniform rule."""
    env = load_bundled_envmap("city", 16, torch.float64)
    gb = sphere_gbuffer(10)
    n, v, m = gb["normal"], gb["view"], gb["mask"]
    alpha = (0.2 + 0.8 * torch.arange(10, dtype=torch.float64) / 9).reshape(1, 1, 1, 10).expand(1, 1, 10, 10)
    ref = shade_reference(env, n, v, GGX(0.3), params={"alpha": alpha}, mask=m)
    pre = prefilter_environment(env, 6, 8)
    t = build_shading_tables(GGX(0.3), 6, 16, param_range=(0.2, 1.0), cache=False)
    out = {}
    for rule in ("lobe", "uniform"):
        t.params = build_weight_table(GGX(0.3), 6, 16, param_values=(0.2 * 5 ** torch.linspace(0, 1, 5)).tolist(), rule=rule)
        out[rule] = shade_prefiltered(pre, t, n, v, params={"alpha": alpha}, mask=m)
    e = {k: float((o - ref)[m.expand_as(o)].norm() / ref[m.expand_as(ref)].norm()) for k, o in out.items()}
    assert e["lobe"] <= e["uniform"] * 1.001, e


def test_bad_slice_arguments():
    with pytest.raises(ValueError, match="rule"):
        brdf_sh_slices(GGX(), 4, NORMAL, rule="midpoint")
    with pytest.raises(ValueError, match="one value per view"):
        brdf_sh_slices(GGX(), 4, NORMAL.expand(3, 3), [0.1, 0.2])


# ---------------------------------------------------------------------------------------------- disk cache
def test_cache_round_trip_and_atomic_files(tmp_path, monkeypatch):
    monkeypatch.setenv("TORCH_IFD_CACHE", str(tmp_path))
    built = cached_weight_table(GGX(0.3), 4, 6, param_values=[0.2, 0.7])
    files = list(tmp_path.iterdir())
    assert len(files) == 1 and files[0].name.startswith("sphere_weights_") and files[0].suffix == ".pt"

    def no_build(*args, **kwargs):
        raise AssertionError("the cached table should have been loaded")

    monkeypatch.setattr(tables_module, "build_weight_table", no_build)
    loaded = cached_weight_table(GGX(0.3), 4, 6, param_values=[0.2, 0.7])
    assert torch.equal(loaded.table, built.table) and torch.equal(loaded.param_values, built.param_values)
    assert (loaded.channels, loaded.order, loaded.theta_max, loaded.param_log) == \
        (built.channels, built.order, built.theta_max, built.param_log)
    with pytest.raises(AssertionError, match="cached"):  # other settings, other file
        cached_weight_table(GGX(0.3), 4, 6, param_values=[0.2, 0.71])


def test_cache_rebuilds_corrupt_files_and_skips_user_brdfs(tmp_path, monkeypatch):
    monkeypatch.setenv("TORCH_IFD_CACHE", str(tmp_path))
    ref = build_weight_table(Lambert(), 3, 4)
    cached_weight_table(Lambert(), 3, 4)
    (path,) = tmp_path.iterdir()
    path.write_bytes(b"not a table")
    assert torch.equal(cached_weight_table(Lambert(), 3, 4).table, ref.table)
    assert torch.equal(cached_weight_table(Lambert(), 3, 4).table, ref.table)  # rewritten, now loads
    assert sorted(p.name for p in tmp_path.iterdir()) == [path.name]  # no temporary files left

    class MyLambert(Lambert):
        pass

    assert torch.equal(cached_weight_table(MyLambert(), 3, 4).table, ref.table)
    assert sorted(p.name for p in tmp_path.iterdir()) == [path.name]  # never cached: its code may change


def test_unwritable_cache_folder_still_builds(tmp_path, monkeypatch):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    monkeypatch.setenv("TORCH_IFD_CACHE", str(blocker / "sub"))  # a folder under a file cannot be made
    assert cached_weight_table(Lambert(), 3, 4).table.shape == (9, 1, 1, 4)


def test_measured_brdfs_keep_the_uniform_rule():
    """MERL's nearest-bin lookups jump between bins, which the graded grid resolves worse (measured on a
    GGX-made table at order 8: 2.4e-3 vs 3.4e-4 of the largest coefficient at 75°): uniform by default."""
    from torch_ifd.sphere import MERL

    merl = MERL(torch.rand(3, 6, 6, 12, generator=torch.Generator().manual_seed(0), dtype=torch.float64), lobe_width=0.5)
    assert not merl.smooth and not (Lambert() + merl).smooth and (Lambert() + GGX()).smooth
    views = _views(0.3, 1.0)
    assert torch.equal(brdf_sh_slices(merl, 3, views), brdf_sh_slices(merl, 3, views, rule="uniform"))
