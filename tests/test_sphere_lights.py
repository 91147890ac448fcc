"""Bright-source splitting: exact decomposition, clamp level, ordering, errors."""
import pytest
import torch

from torch_ifd.sphere import envmap_directions, envmap_solid_angles, extract_lights
from torch_ifd.sphere.lights import luminance


def test_residual_plus_lights_is_the_map():
    g = torch.Generator().manual_seed(0)
    env = torch.rand(3, 8, 16, generator=g, dtype=torch.float64)
    env[:, 2, 3] = torch.tensor([900.0, 800.0, 700.0], dtype=torch.float64)
    env[:, 5, 9] = 50.0
    res, dirs, power = extract_lights(env, 5)
    assert dirs.shape == (5, 3) and power.shape == (5, 3)
    sa = envmap_solid_angles(8)[:, None].expand(8, 16)
    total = (env * sa).sum((1, 2))
    assert torch.allclose((res * sa).sum((1, 2)) + power.sum(0), total, rtol=1e-14)
    # the residual is bounded by the clamp level, and the sun is the brightest light, at its texel centre
    tau = luminance(env.reshape(3, -1), 0).sort(descending=True).values[5]
    assert float(luminance(res.reshape(3, -1), 0).max()) <= float(tau) + 1e-12
    assert torch.allclose(dirs[0], envmap_directions(8)[2, 3])
    assert torch.all(power >= 0)
    # untouched texels stay as they were
    changed = (res != env).any(0)
    assert int(changed.sum()) <= 5


def test_zero_lights_is_identity_and_errors():
    env = torch.rand(3, 4, 8, dtype=torch.float64)
    res, dirs, power = extract_lights(env, 0)
    assert torch.equal(res, env) and dirs.shape == (0, 3) and power.shape == (0, 3)
    with pytest.raises(ValueError, match="lights"):
        extract_lights(env, 32)
    with pytest.raises(ValueError, match="lights"):
        extract_lights(env, -1)


def test_block_lights_conserve_power_and_cover_more_area():
    g = torch.Generator().manual_seed(3)
    env = torch.rand(3, 16, 32, generator=g, dtype=torch.float64)
    env[:, 4:8, 10:14] += 40.0  # a bright 4x4 window
    sa = envmap_solid_angles(16)[:, None].expand(16, 32)
    total = (env * sa).sum((1, 2))
    res1, _, p1 = extract_lights(env, 4, block=1)
    res2, d2, p2 = extract_lights(env, 4, block=2)
    for res, p in ((res1, p1), (res2, p2)):
        assert torch.allclose((res * sa).sum((1, 2)) + p.sum(0), total, rtol=1e-13)
    # with the same number of lights, 2x2 clusters take 4x the texels: more of the window's power
    assert float(p2.sum()) > 2 * float(p1.sum())
    assert torch.allclose(d2.norm(dim=-1), torch.ones(4, dtype=torch.float64))
    # each cluster light points into its window
    assert float((d2 @ envmap_directions(16)[4:8, 10:14].reshape(-1, 3).mean(0)).min()) > 0.9
    with pytest.raises(ValueError, match="block"):
        extract_lights(env, 4, block=3)
