"""Environment maps: I/O round trips and bad files, geometry, exact SH projection, downsampling."""
import math

import numpy as np
import pytest
import torch

from torch_ifd.sphere import real_sh
from torch_ifd.sphere.envmap import (
    bundled_envmap_names,
    check_envmap,
    downsample_envmap,
    envmap_directions,
    envmap_solid_angles,
    load_bundled_envmap,
    read_envmap,
    sh_project,
    sh_synthesize,
    write_envmap,
)


def _rand_env(h=8, seed=0):
    g = torch.Generator().manual_seed(seed)
    return torch.rand(3, h, 2 * h, generator=g) * 10


def test_exr_round_trip(tmp_path):
    env = _rand_env()
    env[0, 0, 0] = -0.002  # lossy-compression noise is kept by read/write
    write_envmap(tmp_path / "a.exr", env)
    back = read_envmap(tmp_path / "a.exr")
    assert back.shape == (3, 8, 16) and back.dtype == torch.float32
    assert torch.equal(back, env)


def test_hdr_round_trip(tmp_path):
    env = _rand_env()
    write_envmap(tmp_path / "a.hdr", env)
    back = read_envmap(tmp_path / "a.hdr", dtype=torch.float64)
    # RGBE: a shared exponent and 8-bit mantissas, so the error is relative to the pixel's largest channel
    assert ((back - env.double()).abs() / env.double().amax(0, keepdim=True)).max() < 1.0 / 128


def test_bundled_maps_read():
    names = bundled_envmap_names()
    assert set(names) == {"city", "courtyard", "forest", "interior", "studio"}
    env = load_bundled_envmap("studio", height=32)
    assert env.shape == (3, 32, 64)
    assert float(env.min()) > -0.01


def test_bad_files(tmp_path):
    with pytest.raises(FileNotFoundError):
        read_envmap(tmp_path / "missing.exr")
    p = tmp_path / "x.png"
    p.write_bytes(b"abc")
    with pytest.raises(ValueError, match=".exr or .hdr"):
        read_envmap(p)
    write_envmap(tmp_path / "t.exr", _rand_env(16))
    raw = (tmp_path / "t.exr").read_bytes()
    (tmp_path / "cut.exr").write_bytes(raw[: len(raw) // 2])
    with pytest.raises(ValueError, match="truncated or malformed"):
        read_envmap(tmp_path / "cut.exr")
    (tmp_path / "junk.exr").write_bytes(b"\x76\x2f\x31\x01" + b"\x00" * 40)
    with pytest.raises(ValueError):
        read_envmap(tmp_path / "junk.exr")
    (tmp_path / "bad.hdr").write_bytes(b"P6\n1 1\n255\n\x00\x00\x00")
    with pytest.raises(ValueError, match="Radiance"):
        read_envmap(tmp_path / "bad.hdr")
    write_envmap(tmp_path / "t.hdr", _rand_env(16))
    raw = (tmp_path / "t.hdr").read_bytes()
    (tmp_path / "cut.hdr").write_bytes(raw[: len(raw) // 3])
    with pytest.raises(ValueError, match="truncated or malformed"):
        read_envmap(tmp_path / "cut.hdr")


def test_wrong_aspect_file(tmp_path):
    import OpenEXR

    arr = np.ones((8, 8, 3), np.float32)
    with OpenEXR.File({"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}, {"RGB": arr}) as f:
        f.write(str(tmp_path / "sq.exr"))
    with pytest.raises(ValueError, match="W == 2H"):
        read_envmap(tmp_path / "sq.exr")


def test_check_envmap_errors():
    with pytest.raises(ValueError, match=r"\(3, H, W\)"):
        check_envmap(torch.zeros(4, 8, 16))
    with pytest.raises(ValueError, match="W == 2H"):
        check_envmap(torch.zeros(3, 8, 8))
    bad = torch.zeros(3, 8, 16)
    bad[1, 2, 3] = float("nan")
    with pytest.raises(ValueError, match="finite"):
        check_envmap(bad)
    bad[1, 2, 3] = float("inf")
    with pytest.raises(ValueError, match="finite"):
        check_envmap(bad)
    with pytest.raises(TypeError, match="floating"):
        check_envmap(torch.zeros(3, 8, 16, dtype=torch.int32))


def test_geometry_conventions():
    d = envmap_directions(4)
    assert d.shape == (4, 8, 3)
    t0 = math.pi * 0.5 / 4
    assert torch.allclose(d[0, 0], torch.tensor([math.sin(t0) * math.cos(math.pi / 8), math.sin(t0) * math.sin(math.pi / 8), math.cos(t0)], dtype=torch.float64))
    assert float(d[0, 0, 2]) > 0 and float(d[-1, 0, 2]) < 0  # row 0 is the zenith
    sa = envmap_solid_angles(16)
    assert float(sa.sum() * 32) == pytest.approx(4 * math.pi, rel=1e-14)


def test_projection_is_exact_for_piecewise_constant_maps():
    # independent: super-sampled midpoint quadrature of each pixel, with SH from real_sh
    env = _rand_env(4).double()
    order = 5
    c = sh_project(env, order)
    h, w, k = 4, 8, 64
    hs = h * k
    d = envmap_directions(hs).reshape(hs, 2 * hs, 3)
    sa = envmap_solid_angles(hs)[:, None].expand(hs, 2 * hs)
    up = env.repeat_interleave(k, 1).repeat_interleave(k, 2)
    ref = torch.einsum("chw,hwk->ck", up * sa, real_sh(d, order))
    assert (c - ref).abs().max() / ref.abs().max() < 2e-4  # midpoint error O(1/k^2)
    # constant map: only y_0^0
    c1 = sh_project(torch.ones(3, 8, 16, dtype=torch.float64), 4)
    assert float(c1[0, 0]) == pytest.approx(math.sqrt(4 * math.pi), rel=1e-13)
    assert c1[:, 1:].abs().max() < 1e-13


def test_projection_of_sampled_band_limited_map_converges():
    g = torch.Generator().manual_seed(0)
    c = torch.randn(3, 16, dtype=torch.float64, generator=g)
    errs = [float((sh_project(sh_synthesize(c, h), 4) - c).abs().max()) for h in (32, 64, 128)]
    assert errs[1] < errs[0] / 3.5 and errs[2] < errs[1] / 3.5 and errs[2] < 1e-3  # O(h^2) midpoint sampling


def test_projection_rotates_exactly_under_column_shift():
    env = _rand_env(8).double()
    c = sh_project(env, 4)
    c_shift = sh_project(torch.roll(env, 4, dims=2), 4)  # rotation by 2*pi*4/16 = pi/2 about z
    # band 1: (y, z, x) -> rotation by +pi/2 maps x->y, y->-x
    assert torch.allclose(c_shift[:, 3], -c[:, 1], atol=1e-12)
    assert torch.allclose(c_shift[:, 1], c[:, 3], atol=1e-12)
    assert torch.allclose(c_shift[:, 2], c[:, 2], atol=1e-12)


def test_downsample_preserves_integral():
    env = _rand_env(16).double()
    small = downsample_envmap(env, 4)
    assert small.shape == (3, 4, 8)
    i_big = (env * envmap_solid_angles(16)[None, :, None]).sum((1, 2))
    i_small = (small * envmap_solid_angles(4)[None, :, None]).sum((1, 2))
    assert torch.allclose(i_big, i_small, rtol=1e-13)
    with pytest.raises(ValueError, match="factor"):
        downsample_envmap(env, 3)


def test_read_envmap_accepts_bundled_names_and_rgba_exr(tmp_path):
    import warnings

    import numpy as np
    import OpenEXR

    from torch_ifd.io import ImageNotice
    from torch_ifd.sphere import bundled_envmap_path, read_envmap

    assert torch.equal(read_envmap("courtyard"), read_envmap(bundled_envmap_path("courtyard")))
    with pytest.raises(FileNotFoundError, match="bundled maps, by name: city, courtyard"):
        read_envmap("courtyardd")
    rgba = np.random.default_rng(0).random((4, 8, 4)).astype(np.float32)
    with OpenEXR.File({"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}, {"RGBA": rgba}) as f:
        f.write(str(tmp_path / "rgba.exr"))
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        env = read_envmap(tmp_path / "rgba.exr")
    assert [str(w.message) for w in caught if w.category is ImageNotice] == ["rgba.exr: RGBA environment map: RGB read, alpha ignored"]
    assert torch.equal(env, torch.from_numpy(rgba[..., :3]).permute(2, 0, 1))
