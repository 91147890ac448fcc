"""torch_ifd.sphere.inverse: the fixed-geometry shader equals SphericalIFD, its gradients are right,
the constrained lighting solve equals a general QP solver, and the fit recovers lighting and GGX
roughness from images rendered by brute-force quadrature."""
import math

import numpy as np
import pytest
import torch
from scipy.optimize import minimize

from torch_ifd.sphere import (
    GGX,
    FixedGeometryShader,
    Lambert,
    SphericalIFD,
    envmap_directions,
    envmap_peaks,
    eye_direction,
    fit_lighting,
    real_sh,
    shade_reference,
    sh_synthesize,
    sphere_gbuffer,
    splat_lights,
)
from torch_ifd.sphere.inverse import _LinearLighting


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
    """At a node: SphericalIFD with exact band lookups to rounding, its default table lookups to their interpolation error."""
    env, g = scene
    nodes = (0.25, 0.5)
    shader = FixedGeometryShader(GGX(0.4, 0.9), g["normal"], g["view"], mask=g["mask"], order=4,
                                 param_range=nodes, param_nodes=2, view_samples=12)
    for alpha in nodes:
        exact = SphericalIFD(GGX(alpha, 0.9), 4, lights=3, light_block=1, view_samples=12, lookup="sh").prefilter(env)
        e = exact.environment
        want = exact(g["normal"], g["view"], mask=g["mask"])
        got = shader(e.sh, e.light_dirs, e.light_power, alpha)
        assert torch.allclose(got, want, rtol=1e-9, atol=1e-9 * float(want.abs().max()))
        # the transfer is band-limited IFD: compared with SphericalIFD without the residual correction
        table = SphericalIFD(GGX(alpha, 0.9), 4, lights=3, light_block=1, view_samples=12,
                             residual_samples=0).prefilter(env)
        assert float((got - table(g["normal"], g["view"], mask=g["mask"])).norm() / want.norm()) < 1e-3


def test_between_nodes_close_to_spherical_ifd_and_to_quadrature(scene):
    env, g = scene
    shader = FixedGeometryShader(GGX(0.4, 0.9), g["normal"], g["view"], mask=g["mask"], order=6,
                                 param_range=(0.3, 0.5), param_nodes=3, view_samples=16)
    ifd = SphericalIFD(GGX(0.35, 0.9), 6, lights=1, light_block=1, view_samples=16, residual_samples=0).prefilter(env)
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
    ifd = SphericalIFD(Lambert(0.7), 3, lights=0, view_samples=8, lookup="sh").prefilter(env)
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
    images = torch.ones(2, 3, 6, 6, dtype=torch.float64)
    with pytest.raises(ValueError, match=r"mask must have shape \(2, 1, 6, 6\)"):
        fit_lighting(ggx, images, mask=torch.ones(2, 3, 6, 6, dtype=torch.bool))
    with pytest.raises(ValueError, match="param_init given, but the shader was built without param_range"):
        fit_lighting(shader, images, param_init=0.3)
    with pytest.raises(ValueError, match="images are zero on every fitted pixel"):
        fit_lighting(ggx, torch.zeros(2, 3, 6, 6, dtype=torch.float64))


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


def _random_problem(seed, pixels=60, order=3, lights=2, channels=1):
    gen = torch.Generator().manual_seed(seed)
    A = torch.rand(channels, pixels, order**2 + lights, generator=gen, dtype=torch.float64) - 0.3
    y = torch.rand(3, pixels, generator=gen, dtype=torch.float64) - 0.2
    w = (torch.rand(pixels, generator=gen, dtype=torch.float64) > 0.1).to(torch.float64)
    return A, y, w


@pytest.mark.parametrize("channels", [1, 3])
def test_constrained_lighting_solve_equals_a_qp_solver(channels):
    """The NNLS-based least-distance solve reaches the optimum of the constrained problem (SLSQP as the oracle)."""
    order, lights = 3, 2
    A, y, w = _random_problem(channels, order=order, lights=lights, channels=channels)
    ridge = 1e-3
    solver = _LinearLighting(y, w, order, 1.0, ridge, grid_height=6)
    x = solver.solve(A, positive=True)
    free = solver.solve(A, positive=False)
    grid = real_sh(envmap_directions(6).reshape(-1, 3), order).numpy()
    N2 = order**2
    for c in range(3):
        Ac, yc, wn = A[min(c, channels - 1)].numpy(), y[c].numpy(), w.numpy()

        def objective(v):
            r = Ac @ v - yc
            return float((wn * r * r).sum() + ridge * (v[:N2] ** 2).sum())

        cons = [{"type": "ineq", "fun": lambda v: grid @ v[:N2]}, {"type": "ineq", "fun": lambda v: v[N2:]}]
        ref = minimize(objective, np.zeros(N2 + lights), method="SLSQP", constraints=cons,
                       options={"ftol": 1e-14, "maxiter": 500})
        assert ref.success
        xc = x[c].numpy()
        assert (grid @ xc[:N2]).min() > -1e-9 and xc[N2:].min() > -1e-9  # feasible
        assert objective(xc) <= ref.fun * (1 + 1e-7) + 1e-12  # and optimal
        assert np.allclose(xc, ref.x, atol=1e-5)
        # the unconstrained solve: ridge-regularised normal equations, via numpy least squares
        Aaug = np.vstack([Ac * np.sqrt(wn)[:, None], np.sqrt(ridge) * np.eye(N2, N2 + lights)])
        want = np.linalg.lstsq(Aaug, np.concatenate([yc * np.sqrt(wn), np.zeros(N2)]), rcond=None)[0]
        assert np.allclose(free[c].numpy(), want, atol=1e-9)


def test_projected_gradient_equals_finite_differences(scene):
    """Variable projection: the gradient of the objective with the lighting held at its optimum is the
    derivative of the objective minimised over the lighting (the envelope theorem)."""
    env, g = scene
    shader = FixedGeometryShader(GGX(0.4, 0.9), g["normal"], g["view"], mask=g["mask"], order=3,
                                 param_range=(0.3, 0.5), param_nodes=2, view_samples=8)
    images = shade_reference(env, g["normal"], g["view"], GGX(0.37, 0.9), mask=g["mask"])
    y = shader.pixels(images)
    solver = _LinearLighting(y, torch.ones(y.shape[1], dtype=torch.float64), 3, 1.0, 1e-3, grid_height=8)
    direction = torch.nn.functional.normalize(torch.tensor([[0.3, -0.8, 0.5]], dtype=torch.float64), dim=1)

    def reduced(alpha, d):
        A = torch.cat([shader.sh_transfer(alpha), shader.light_transfer(d, alpha)], -1)
        return solver.objective(A, solver.solve(A.detach(), positive=False)), A

    alpha = torch.tensor(0.42, dtype=torch.float64, requires_grad=True)
    d = direction.clone().requires_grad_(True)
    loss, _ = reduced(alpha, d)
    loss.backward()
    h = 1e-6
    with torch.no_grad():
        fd_alpha = (reduced(alpha + h, d)[0] - reduced(alpha - h, d)[0]) / (2 * h)
        e = torch.tensor([[0.0, 0.0, 1.0]], dtype=torch.float64)
        fd_dir = (reduced(alpha, d + h * e)[0] - reduced(alpha, d - h * e)[0]) / (2 * h)
    assert math.isclose(float(alpha.grad), float(fd_alpha), rel_tol=1e-5)
    assert math.isclose(float(d.grad[0, 2]), float(fd_dir), rel_tol=1e-5)


def test_fit_recovers_lighting_and_roughness(one_thread):
    """Four views of a GGX sphere under a sky with a sun, from alpha 0.5; a fifth view held back."""
    alpha_true, f0 = 0.35, 0.9
    env = _sky_with_sun()
    eyes = [(0, 10), (90, -10), (180, 10), (270, -10), (45, 35)]
    train, held = _views(14, eyes[:4]), _views(14, eyes[4:])
    images = shade_reference(env, train["normal"], train["view"], GGX(alpha_true, f0), mask=train["mask"])
    truth = shade_reference(env, held["normal"], held["view"], GGX(alpha_true, f0), mask=held["mask"])
    options = dict(order=6, param_range=(0.2, 0.6), param_nodes=5, view_samples=24)
    shader = FixedGeometryShader(GGX(0.5, f0), train["normal"], train["view"], mask=train["mask"], **options)
    seen = []
    fit = fit_lighting(shader, images, lights=2, param_init=0.5, steps=20, callback=lambda i, loss, f: seen.append(loss))
    assert seen == fit.losses and len(fit.stages) == len(fit.losses) and fit.stages[-1] == "final"
    assert set(fit.stages) == {"lights", "search", "refine", "final"}
    assert fit.losses[-1] < 1e-3 * fit.losses[0]
    assert abs(fit.param - alpha_true) < 0.003, fit.param
    held_shader = FixedGeometryShader(GGX(0.5, f0), held["normal"], held["view"], mask=held["mask"], **options)
    error = float((fit.render(held_shader) - truth).norm() / truth.norm())
    assert error < 0.005, error
    # the map is non-negative (constrained on a 18 x 36 grid; a finer one shows how little it dips between)
    fine = sh_synthesize(fit.sh, 64)
    assert float(fine.min()) > -0.01 * float(fine.max())
    assert float(fit.light_power.min()) >= 0
    # the brightest fitted light points at the sun
    sun = envmap_directions(16)[16 // 3, 5]
    brightest = fit.light_dirs[fit.light_power.sum(1).argmax()]
    assert float(brightest @ sun) > math.cos(math.radians(8))
