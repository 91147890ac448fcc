"""G-buffer helpers: sphere and height field."""
import math

import pytest
import torch

from torch_ifd.sphere import heightfield_gbuffer, sphere_gbuffer


def test_sphere_gbuffer_geometry():
    gb = sphere_gbuffer(64, eye=(0.0, -1.0, 0.0))
    n, v, t, m = gb["normal"], gb["view"], gb["tangent"], gb["mask"]
    assert n.shape == (1, 3, 64, 64) and m.shape == (1, 1, 64, 64)
    assert torch.allclose(n.norm(dim=1), torch.ones(1, 64, 64, dtype=torch.float64))
    assert float(m.float().mean()) == pytest.approx(math.pi / 4, abs=0.01)
    mm = m[0, 0]
    assert float((n * v).sum(1)[0][mm].min()) >= 0
    assert float((n * t).sum(1)[0][mm].abs().max()) < 1e-12
    # top row of the image sees the north pole side, the centre faces the eye
    assert float(n[0, 2, 1, 32]) > 0.7 and float(n[0, 1, 32, 32]) < -0.99


def test_heightfield_plane_and_errors():
    H, W = 6, 7
    x = torch.arange(W, dtype=torch.float64).reshape(1, 1, 1, W).expand(1, 1, H, W)
    y = torch.arange(H, dtype=torch.float64).reshape(1, 1, H, 1).expand(1, 1, H, W)
    h = 0.5 * x - 0.25 * y
    gb = heightfield_gbuffer(h, spacing=1.0)
    ref = torch.tensor([-0.5, 0.25, 1.0], dtype=torch.float64)
    ref = ref / ref.norm()
    inner = gb["normal"][0, :, 1:-1, 1:-1]
    assert torch.allclose(inner, ref.reshape(3, 1, 1).expand_as(inner))
    assert torch.allclose((gb["normal"] * gb["tangent"]).sum(1), torch.zeros(1, H, W, dtype=torch.float64), atol=1e-12)
    assert bool(gb["mask"].all())
    with pytest.raises(ValueError, match=r"\(B, 1, H, W\)"):
        heightfield_gbuffer(torch.zeros(1, 2, 4, 4))
    with pytest.raises(ValueError, match="spacing"):
        heightfield_gbuffer(torch.zeros(1, 1, 4, 4), spacing=0.0)
    with pytest.raises(ValueError, match="eye"):
        sphere_gbuffer(8, eye=(0.0, 0.0, 0.0))
