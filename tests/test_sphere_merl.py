"""MERL binary format: files written in the genuine layout from an analytic BRDF, round trips, lookups,
malformed files, and shading with a MERL BRDF."""
import math

import numpy as np
import pytest
import torch

from torch_ifd.sphere import GGX, MERL, SphericalIFD, read_merl, write_merl
from torch_ifd.sphere.merl import MERL_DIMS, MERL_SCALES, half_diff_angles, merl_table_from_brdf


def _write_genuine(path, values, missing=None):
    """Independent writer following the MERL layout literally (int32 dims, float64 R then G then B / scale)."""
    dims = np.array(values.shape[1:], dtype="<i4")
    data = values.numpy() / np.array(MERL_SCALES).reshape(3, 1, 1, 1)
    if missing is not None:
        data[:, missing.numpy()] = -1.0
    with open(path, "wb") as f:
        f.write(dims.tobytes())
        for c in range(3):
            f.write(data[c].astype("<f8").tobytes())


def test_round_trip_small_file(tmp_path):
    brdf = GGX(0.3, (0.9, 0.6, 0.3))
    table, missing = merl_table_from_brdf(brdf, (8, 8, 16))
    _write_genuine(tmp_path / "a.binary", table, missing)
    back = read_merl(tmp_path / "a.binary")
    assert back.shape == (3, 8, 8, 16)
    ok = ~missing
    assert torch.allclose(back[:, ok], table[:, ok], rtol=1e-15)
    assert torch.all(back[:, missing] == 0)  # negative = missing sample -> 0
    write_merl(tmp_path / "b.binary", back)
    assert torch.equal(read_merl(tmp_path / "b.binary"), back)
    raw = (tmp_path / "a.binary").read_bytes()
    assert np.frombuffer(raw[:12], "<i4").tolist() == [8, 8, 16]
    assert len(raw) == 12 + 3 * 8 * 8 * 16 * 8


def test_genuine_size_file_and_lookup(tmp_path):
    brdf = GGX(0.4, (0.8, 0.5, 0.2))
    table, missing = merl_table_from_brdf(brdf, MERL_DIMS)
    _write_genuine(tmp_path / "g.binary", table, missing)
    m = MERL(tmp_path / "g.binary")
    assert m.dims == (90, 90, 180)
    # eval at the bin centres returns the analytic values exactly (nearest-bin lookup)
    g = torch.Generator().manual_seed(0)
    i = torch.randint(0, 90, (200,), generator=g)
    j = torch.randint(0, 90, (200,), generator=g)
    k = torch.randint(0, 180, (200,), generator=g)
    i, j, k = i.double(), j.double(), k.double()
    th = ((i + 0.5) / 90) ** 2 * (math.pi / 2)
    td = (j + 0.5) / 90 * (math.pi / 2)
    pd = (k + 0.5) / 180 * math.pi
    from torch_ifd.sphere.merl import directions_from_half_diff

    wi, wo = directions_from_half_diff(th.double(), td.double(), pd.double())
    up = (wi[:, 2] > 0) & (wo[:, 2] > 0)
    assert torch.allclose(m.eval(wi[up], wo[up]), brdf.eval(wi[up], wo[up]).expand(-1, 3) if brdf.channels == 1 else brdf.eval(wi[up], wo[up]), rtol=1e-9)
    # random directions: nearest-bin values are close to the analytic BRDF for this smooth lobe
    a = torch.randn(500, 3, generator=g, dtype=torch.float64)
    b = torch.randn(500, 3, generator=g, dtype=torch.float64)
    a[:, 2], b[:, 2] = a[:, 2].abs() + 0.3, b[:, 2].abs() + 0.3
    a, b = a / a.norm(dim=-1, keepdim=True), b / b.norm(dim=-1, keepdim=True)
    rel = (m.eval(a, b) - brdf.eval(a, b)).abs() / brdf.eval(a, b)
    assert float(rel.median()) < 0.05


def test_half_diff_angles_reference_cases():
    # mirror configuration: half vector = normal, theta_d = incidence angle
    t = 0.4
    wi = torch.tensor([math.sin(t), 0.0, math.cos(t)], dtype=torch.float64)
    wo = torch.tensor([-math.sin(t), 0.0, math.cos(t)], dtype=torch.float64)
    th, td, pd = half_diff_angles(wi, wo)
    assert float(th) == pytest.approx(0.0, abs=1e-7) and float(td) == pytest.approx(t)
    # reciprocity folds phi_d into [0, pi): swapping wi and wo gives the same bin
    g = torch.Generator().manual_seed(1)
    a = torch.randn(50, 3, generator=g, dtype=torch.float64)
    b = torch.randn(50, 3, generator=g, dtype=torch.float64)
    a[:, 2], b[:, 2] = a[:, 2].abs(), b[:, 2].abs()
    a, b = a / a.norm(dim=-1, keepdim=True), b / b.norm(dim=-1, keepdim=True)
    m = MERL(merl_table_from_brdf(GGX(0.5), (16, 16, 32))[0])
    assert torch.allclose(m.eval(a, b), m.eval(b, a))


def test_malformed_files(tmp_path):
    table, _ = merl_table_from_brdf(GGX(0.3), (4, 4, 8))
    _write_genuine(tmp_path / "ok.binary", table)
    raw = (tmp_path / "ok.binary").read_bytes()
    (tmp_path / "cut.binary").write_bytes(raw[:-8])
    with pytest.raises(ValueError, match="truncated"):
        read_merl(tmp_path / "cut.binary")
    (tmp_path / "long.binary").write_bytes(raw + b"\x00" * 8)
    with pytest.raises(ValueError, match="trailing"):
        read_merl(tmp_path / "long.binary")
    (tmp_path / "hdr.binary").write_bytes(raw[:7])
    with pytest.raises(ValueError, match="header"):
        read_merl(tmp_path / "hdr.binary")
    (tmp_path / "dims.binary").write_bytes(np.array([90, -1, 180], "<i4").tobytes())
    with pytest.raises(ValueError, match="invalid dimensions"):
        read_merl(tmp_path / "dims.binary")
    bad = bytearray(raw)
    bad[12:20] = np.array([np.nan]).tobytes()
    (tmp_path / "nan.binary").write_bytes(bytes(bad))
    with pytest.raises(ValueError, match="NaN"):
        read_merl(tmp_path / "nan.binary")
    with pytest.raises(FileNotFoundError):
        read_merl(tmp_path / "none.binary")
    with pytest.raises(ValueError, match="shape"):
        MERL(torch.zeros(2, 4, 4, 8))


def test_shading_with_merl_matches_analytic(tmp_path):
    from torch_ifd.sphere import load_bundled_envmap, sphere_gbuffer

    brdf = GGX(0.4, (0.9, 0.6, 0.3))
    table, missing = merl_table_from_brdf(brdf, (45, 45, 90))
    _write_genuine(tmp_path / "m.binary", table, missing)
    merl = MERL(tmp_path / "m.binary", lobe_width=0.4)
    env = load_bundled_envmap("interior", 16, torch.float64)
    gb = sphere_gbuffer(8)
    a = SphericalIFD(merl, 6, lights=8, view_samples=16).prefilter(env)(gb["normal"], gb["view"], mask=gb["mask"])
    b = SphericalIFD(brdf, 6, lights=8, view_samples=16).prefilter(env)(gb["normal"], gb["view"], mask=gb["mask"])
    m = gb["mask"].expand_as(a)
    assert float(((a - b)[m] ** 2).mean().sqrt() / (b[m] ** 2).mean().sqrt()) < 0.05
