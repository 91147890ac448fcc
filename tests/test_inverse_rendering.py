"""torch_ifd.sphere.inverse: the fixed-geometry shader equals SphericalIFD, its gradients are right,
and gradient descent recovers lighting and GGX roughness from images rendered by brute-force quadrature."""
import math

import pytest
import torch

from torch_ifd.sphere import (
    GGX,
    FixedGeometryShader,
    Lambert,
    SphericalIFD,
    envmap_directions,
    envmap_peaks,
    eye_direction,
    fit_lighting,
    shade_reference,
    sphere_gbuffer,
    splat_lights,
)


def _eye(azimuth, elevation):
    a, e = math.radians(azimuth), math.radians(elevation)  # an independent spelling of eye_direction
    return (math.cos(e) * math.cos(a), math.cos(e) * math.sin(a), math.sin(e))


def test_eye_direction():
    for a, e in ((0, 10), (135, -40), (300, 90)):
        assert torch.allclose(torch.tensor(eye_direction(a, e)), torch.tensor(_eye(a, e)), atol=1e-15)


def _views(size, eyes):
    gbs = [sphere_gbuffer(size, eye_direction(*e)) for e in eyes]
    return {k: torch.cat([g[k] for g in gbs]) for k in ("normal", "view", "mask")}


def _sky_with_sun(height=16):
    """A smooth sky (brighter at the zenith, a warm horizon) and one bright texel off the poles."""
    d = envmap_directions(height)
    z = d[..., 2]
    sky = torch.stack([0.6 + 0.3 * z, 0.7 + 0.4 * z, 0.9 + 0.6 * z]).clamp_min(0.05) + 0.2 * torch.exp(-8 * z * z)
    sky[:, height // 3, 5] = torch.tensor([400.0, 360.0, 300.0])
    return sky


@pytest.fixture(scope="module")
def scene():
    env = _sky_with_sun()
    g = _views(6, [(20, 15), (200, -10)])
    return env, g


def test_equals_spherical_ifd_at_the_nodes(scene):
    env, g = scene
    nodes = (0.25, 0.5)
    shader = FixedGeometryShader(GGX(0.4, 0.9), g["normal"], g["view"], mask=g["mask"], order=4,
                                 param_range=nodes, param_nodes=2, view_samples=12)
    for alpha in nodes:
        ifd = SphericalIFD(GGX(alpha, 0.9), 4, lights=3, light_block=1, view_samples=12).prefilter(env)
        e = ifd.environment
        want = ifd(g["normal"], g["view"], mask=g["mask"])
        got = shader(e.sh, e.light_dirs, e.light_power, alpha)
        assert torch.allclose(got, want, rtol=1e-9, atol=1e-9 * float(want.abs().max()))


def test_between_nodes_close_to_spherical_ifd_and_to_quadrature(scene):
    env, g = scene
    shader = FixedGeometryShader(GGX(0.4, 0.9), g["normal"], g["view"], mask=g["mask"], order=6,
                                 param_range=(0.3, 0.5), param_nodes=3, view_samples=16)
    ifd = SphericalIFD(GGX(0.35, 0.9), 6, lights=1, light_block=1, view_samples=16).prefilter(env)
    e = ifd.environment
    got = shader(e.sh, e.light_dirs, e.light_power, 0.35)
    exact = shade_reference(env, g["normal"], g["view"], GGX(0.35, 0.9), mask=g["mask"])
    assert float((got - ifd(g["normal"], g["view"], mask=g["mask"])).norm() / exact.norm()) < 0.01
    assert float((got - exact).norm() / exact.norm()) < 0.03


def test_gradcheck_lighting_and_parameter(scene):
    _, g = scene
    small = {k: v[:1, :, 1:4, 1:4] for k, v in g.items()}
    shader = FixedGeometryShader(GGX(0.4, 0.9), small["normal"], small["view"], mask=small["mask"], order=2,
                                 param_range=(0.3, 0.5), param_nodes=2, view_samples=8)
    gen = torch.Generator().manual_seed(0)
    sh = torch.rand(3, 4, generator=gen, dtype=torch.float64, requires_grad=True)
    dirs = torch.nn.functional.normalize(torch.randn(2, 3, generator=gen, dtype=torch.float64) + torch.tensor([0.0, -1.5, 0.0], dtype=torch.float64), dim=1)
    dirs.requires_grad_(True)
    power = torch.rand(2, 3, generator=gen, dtype=torch.float64, requires_grad=True)
    alpha = torch.tensor(0.37, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda *a: shader(*a), (sh, dirs, power, alpha))


def test_lambert_without_parameter_and_bad_inputs(scene):
    env, g = scene
    shader = FixedGeometryShader(Lambert(0.7), g["normal"], g["view"], mask=g["mask"], order=3, view_samples=8)
    ifd = SphericalIFD(Lambert(0.7), 3, lights=0, view_samples=8).prefilter(env)
    got = shader(ifd.environment.sh)
    assert torch.allclose(got, ifd(g["normal"], g["view"], mask=g["mask"]), rtol=1e-9, atol=1e-12)
    with pytest.raises(ValueError, match="param given"):
        shader(ifd.environment.sh, param=0.3)
    with pytest.raises(ValueError, match=r"sh must have shape \(3, 9\)"):
        shader(torch.zeros(3, 4, dtype=torch.float64))
    with pytest.raises(ValueError, match="has no varying parameter"):
        FixedGeometryShader(Lambert(), g["normal"], g["view"], order=2, param_range=(0.1, 0.5))
    ggx = FixedGeometryShader(GGX(0.4), g["normal"], g["view"], mask=g["mask"], order=2, param_range=(0.3, 0.5),
                              param_nodes=2, view_samples=8)
    with pytest.raises(ValueError, match=r"param must lie in param_range \[0.3, 0.5\]"):
        ggx(torch.zeros(3, 4, dtype=torch.float64), param=0.6)
    with pytest.raises(ValueError, match="param .* is required"):
        ggx(torch.zeros(3, 4, dtype=torch.float64))
    with pytest.raises(ValueError, match="images must have the shader's shape"):
        fit_lighting(ggx, torch.zeros(1, 3, 6, 6, dtype=torch.float64), steps=1)


def test_peaks_and_splatted_lights():
    env = torch.full((3, 8, 16), 0.1, dtype=torch.float64)
    env[:, 2, 3] = 5.0
    env[:, 6, 12] = 2.0
    env[:, 6, 13] = 1.5  # a neighbour of a brighter texel: not a peak
    peaks = envmap_peaks(env, 2)
    d = envmap_directions(8)
    assert torch.allclose(peaks, torch.stack([d[2, 3], d[6, 12]]))
    sh = torch.zeros(3, 1, dtype=torch.float64)
    power = torch.tensor([[1.0, 2.0, 3.0]], dtype=torch.float64)
    splat = splat_lights(sh, d[5, 7][None], power, 8)
    from torch_ifd.sphere import envmap_solid_angles

    assert torch.allclose((splat * envmap_solid_angles(8)[None, :, None]).sum((1, 2)), power[0])
    assert splat[0, 5, 7] > 0 and int((splat[0] != 0).sum()) == 1


def test_gradient_descent_recovers_lighting_and_roughness():
    """Four views of a GGX sphere under a sky with a sun, from a grey map and alpha 0.5; a fifth view held back."""
    alpha_true, f0 = 0.35, 0.9
    env = _sky_with_sun()
    eyes = [(0, 10), (90, -10), (180, 10), (270, -10), (45, 35)]
    train, held = _views(14, eyes[:4]), _views(14, eyes[4:])
    images = shade_reference(env, train["normal"], train["view"], GGX(alpha_true, f0), mask=train["mask"])
    truth = shade_reference(env, held["normal"], held["view"], GGX(alpha_true, f0), mask=held["mask"])
    options = dict(order=6, param_range=(0.2, 0.6), param_nodes=4, view_samples=24)
    shader = FixedGeometryShader(GGX(0.5, f0), train["normal"], train["view"], mask=train["mask"], **options)
    fit = fit_lighting(shader, images, lights=2, param_init=0.5, steps=320, lr=0.05)
    assert fit.losses[-1] < 0.03 * fit.losses[0]
    assert abs(fit.param - alpha_true) < 0.02, fit.param
    held_shader = FixedGeometryShader(GGX(0.5, f0), held["normal"], held["view"], mask=held["mask"], **options)
    error = float((fit.render(held_shader) - truth).norm() / truth.norm())
    assert error < 0.05, error
    # the brightest fitted light points at the sun
    sun = envmap_directions(16)[16 // 3, 5]
    brightest = fit.light_dirs[fit.light_power.sum(1).argmax()]
    assert float(brightest @ sun) > math.cos(math.radians(8))
