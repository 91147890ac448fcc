"""``torch-ifd shade --normals``: relighting a normal map, checked against closed forms and quadrature."""
import math

import pytest
import torch

from test_cli import _one_line_error, _run  # the helpers of the main CLI tests
from torch_ifd.io import read_image, write_image
from torch_ifd.sphere import GGX, Lambert, decode_normal_map, envmap_directions, shade_reference, sphere_gbuffer, write_envmap
from torch_ifd.sphere.gbuffer import camera_basis




def _sphere_normal_map(size, convention="opengl"):
    """Tangent-space normals (x right, y up, z toward the eye) of the sphere of ``sphere_gbuffer``, encoded."""
    g = sphere_gbuffer(size, dtype=torch.float64)
    e, right, up = camera_basis((0.0, -1.0, 0.0))
    t = torch.einsum("ij,bjhw->bihw", torch.stack([right, up, e]), g["normal"])
    if convention == "directx":
        t[:, 1] = -t[:, 1]
    return (t + 1) / 2, g


def _smooth_env(height=16):
    d = envmap_directions(height)
    return torch.stack([1.0 + 0.5 * d[..., 2], 0.8 + 0.3 * d[..., 0], 0.6 + 0.2 * d[..., 1]]).clamp_min(0)


@pytest.fixture()
def files(tmp_path):
    write_envmap(tmp_path / "const.exr", torch.full((3, 8, 16), 0.75))
    write_envmap(tmp_path / "smooth.exr", _smooth_env())
    flat = torch.tensor([0.5, 0.5, 1.0]).reshape(1, 3, 1, 1).expand(1, 3, 6, 8)
    write_image(tmp_path / "flat.png", flat, bit_depth=16)
    encoded, _ = _sphere_normal_map(24)
    write_image(tmp_path / "sphere16.png", encoded, bit_depth=16)
    write_image(tmp_path / "sphere8.png", encoded, bit_depth=8)
    write_image(tmp_path / "sphere_dx.png", _sphere_normal_map(24, "directx")[0], bit_depth=16)
    return tmp_path


def test_flat_normal_map_under_constant_light_is_albedo_times_radiance(files, capsys):
    """Closed form: a Lambert surface under constant radiance E reflects a E, whatever its normal."""
    albedo = torch.zeros(1, 3, 6, 8)
    albedo[:, 0], albedo[:, 1], albedo[:, 2] = 0.2, 0.5, torch.linspace(0, 1, 8)
    write_image(files / "albedo.tif", albedo, bit_depth=32)  # float TIFF: linear values
    code, out, err = _run(capsys, "shade", files / "const.exr", "--normals", files / "flat.png", "--albedo-map",
                          files / "albedo.tif", "--brdf", "lambert", "--order", "3", "--lights", "0", "-o", files / "o.tif")
    assert code == 0, err
    assert "relit a 8x6 normal map" in out
    res, info = read_image(files / "o.tif")
    assert info.bit_depth == 32 and res.shape == (1, 3, 6, 8)
    assert torch.allclose(res, 0.75 * albedo, atol=2e-5)


def test_srgb_albedo_is_decoded(files, capsys):
    write_image(files / "grey.png", torch.full((1, 1, 6, 8), 0.5))
    code, _, err = _run(capsys, "shade", files / "const.exr", "--normals", files / "flat.png", "--albedo-map",
                        files / "grey.png", "--brdf", "lambert", "--order", "2", "--lights", "0", "-o", files / "g.tif")
    assert code == 0, err
    v = round(0.5 * 255) / 255
    linear = ((v + 0.055) / 1.055) ** 2.4  # the sRGB transfer function
    assert torch.allclose(read_image(files / "g.tif")[0], torch.full((1, 3, 6, 8), 0.75 * linear), atol=2e-5)


@pytest.mark.parametrize("brdf, flags", [(Lambert(0.6), ["--brdf", "lambert", "--albedo", "0.6"]),
                                         (GGX(0.4, 0.9), ["--brdf", "ggx", "--alpha", "0.4", "--f0", "0.9"])])
def test_sphere_normal_map_matches_quadrature_of_the_sphere(files, capsys, brdf, flags):
    _, g = _sphere_normal_map(24)
    code, _, err = _run(capsys, "shade", files / "smooth.exr", "--normals", files / "sphere16.png", *flags,
                        "--order", "8", "--lights", "0", "-o", files / "s.tif")
    assert code == 0, err
    res = read_image(files / "s.tif")[0].double()
    truth = shade_reference(_smooth_env(), g["normal"], g["view"], brdf, mask=g["mask"])
    inner = g["mask"] & ((g["normal"] * g["view"]).sum(1, keepdim=True) > 0.3)  # rims: 8-bit-ish normals are steep
    rel = float(((res - truth) * inner).norm() / (truth * inner).norm())
    assert rel < 0.01, rel


def test_directx_convention_flips_green_and_8bit_decodes_close_to_16bit(files, capsys):
    common = ["--brdf", "ggx", "--alpha", "0.3", "--order", "6", "--lights", "0"]
    for name, extra in (("gl.tif", ["--normals", files / "sphere16.png"]),
                        ("dx.tif", ["--normals", files / "sphere_dx.png", "--normal-convention", "directx"]),
                        ("wrong.tif", ["--normals", files / "sphere_dx.png"]),
                        ("8bit.tif", ["--normals", files / "sphere8.png"])):
        code, _, err = _run(capsys, "shade", files / "smooth.exr", *extra, *common, "-o", files / name)
        assert code == 0, err
    gl, dx, wrong, b8 = (read_image(files / n)[0] for n in ("gl.tif", "dx.tif", "wrong.tif", "8bit.tif"))
    assert torch.allclose(gl, dx, rtol=1e-3, atol=1e-5)  # 16-bit rounding of y and -y differs by a step
    assert float((wrong - gl).abs().max()) > 0.05 * float(gl.max())  # the convention matters
    inner = gl > 0
    assert float(((b8 - gl) * inner).norm() / gl.norm()) < 0.02


def test_roughness_map_equals_per_alpha_renders(files, capsys):
    """Left half r = 0.5 (alpha 0.25), right half r = 0.6 (alpha 0.36): each half as --alpha renders it."""
    rough = torch.full((1, 1, 24, 24), 0.5)
    rough[..., 12:] = 0.6
    write_image(files / "rough.png", rough, bit_depth=16)
    common = ["--brdf", "plastic", "--albedo", "0.3", "--order", "5", "--lights", "4", "--exposure", "0"]
    code, _, err = _run(capsys, "shade", files / "smooth.exr", "--normals", files / "sphere16.png", "--roughness-map",
                        files / "rough.png", *common, "-o", files / "r.tif")
    assert code == 0, err
    res = read_image(files / "r.tif")[0]
    for alpha, cols in ((0.25, slice(0, 12)), (0.36, slice(12, 24))):
        a = round(0.5 * 65535 if alpha == 0.25 else 0.6 * 65535) / 65535
        code, _, err = _run(capsys, "shade", files / "smooth.exr", "--normals", files / "sphere16.png", "--alpha", f"{a * a!r}",
                            *common, "-o", files / f"a{alpha}.tif")
        assert code == 0, err
        want = read_image(files / f"a{alpha}.tif")[0]
        assert torch.allclose(res[..., cols], want[..., cols], rtol=1e-4, atol=1e-6)


def test_png_output_keeps_dpi_and_says_how_it_was_made(files, capsys):
    img, info = read_image(files / "sphere16.png")
    from torch_ifd.io import ImageInfo

    write_image(files / "dpi.png", img, bit_depth=16, info=ImageInfo(bit_depth=16, channels=3, format="png", dpi=(300.0, 300.0)))
    code, _, err = _run(capsys, "shade", files / "smooth.exr", "--normals", files / "dpi.png", "--order", "4",
                        "-o", files / "p.png")
    assert code == 0, err
    res, info = read_image(files / "p.png")
    assert info.channels == 3 and info.bit_depth == 8 and res.shape[-2:] == (24, 24)
    assert info.dpi is not None and all(abs(d - 300) < 1 for d in info.dpi)
    text = dict(info.text)
    assert text["Software"].startswith("torch-ifd") and "--normals" in text["Description"]


def test_decode_normal_map_validates():
    n = decode_normal_map(torch.tensor([0.5, 0.5, 1.0]).reshape(1, 3, 1, 1).expand(1, 3, 2, 2))
    assert torch.allclose(n.norm(dim=1), torch.ones(1, 2, 2))
    stored = torch.tensor([0.6, -0.8, 0.0]).reshape(1, 3, 1, 1)  # float map already in [-1, 1]
    assert torch.allclose(decode_normal_map(stored), stored)
    assert torch.allclose(decode_normal_map(stored, "directx"), torch.tensor([0.6, 0.8, 0.0]).reshape(1, 3, 1, 1))
    with pytest.raises(ValueError, match="RGB channels"):
        decode_normal_map(torch.zeros(1, 1, 2, 2))
    with pytest.raises(ValueError, match="do not decode to unit vectors"):
        decode_normal_map(torch.full((1, 3, 2, 2), 0.5))  # a grey photo: zero vectors
    with pytest.raises(ValueError, match="convention"):
        decode_normal_map(torch.ones(1, 3, 1, 1), "vulkan")


def test_bad_inputs_are_refused_before_any_work(files, capsys):
    write_image(files / "small.png", torch.full((1, 3, 5, 8), 0.5))
    write_image(files / "grey.png", torch.full((1, 1, 6, 8), 0.5))
    write_image(files / "height.png", torch.full((1, 3, 6, 8), 0.5))
    write_image(files / "tinted.png", torch.tensor([0.2, 0.4, 0.6]).reshape(1, 3, 1, 1).expand(1, 3, 6, 8))
    env, flat = files / "const.exr", files / "flat.png"
    cases = [
        (["--normals", flat, "--albedo-map", files / "small.png"], ["--albedo-map", "8x5", "8x6", "same size"]),
        (["--normals", flat, "--roughness-map", files / "small.png"], ["--roughness-map", "8x5"]),
        (["--normals", flat, "--roughness-map", files / "tinted.png"], ["--roughness-map", "must be gray"]),
        (["--normals", flat, "--roughness-map", files / "grey.png", "--brdf", "lambert"], ["--roughness-map", "GGX"]),
        (["--albedo-map", files / "grey.png"], ["--albedo-map needs --normals"]),
        (["--normals", flat, "--size", "32"], ["--size", "normal map's size"]),
        (["--normals", files / "nothere.png"], ["--normals", "no such image file"]),
        (["--normals", files / "grey.png"], ["--normals", "RGB channels"]),
        (["--normals", files / "height.png"], ["--normals", "unit vectors", "normal map"]),
        (["--normals", flat, "--normal-convention", "vulkan"], ["--normal-convention", "vulkan"]),
    ]
    for extra, needles in cases:
        code, _, err = _run(capsys, "shade", env, *extra, "-o", files / "never.png")
        assert code == 2, (extra, err)
        _one_line_error(err, *needles)
        assert not (files / "never.png").exists()
    code, _, err = _run(capsys, "shade", env, "--normals", flat, "-o", flat, "--overwrite")
    assert code == 2
    _one_line_error(err, "would overwrite the input --normals")
    before = (files / "flat.png").read_bytes()
    (files / "exists.png").write_bytes(b"keep")
    code, _, err = _run(capsys, "shade", env, "--normals", flat, "-o", files / "exists.png")
    assert code == 2 and (files / "exists.png").read_bytes() == b"keep" and flat.read_bytes() == before
    _one_line_error(err, "exists", "--overwrite")


def test_sphere_default_size_unchanged(files, capsys):
    code, out, err = _run(capsys, "shade", files / "const.exr", "--brdf", "lambert", "--order", "2", "--lights", "0",
                          "-o", files / "sphere.tif")
    assert code == 0, err
    assert read_image(files / "sphere.tif")[0].shape[-2:] == (256, 256)
    assert math.isfinite(float(read_image(files / "sphere.tif")[0].sum()))


@pytest.mark.parametrize("name", ["city", "courtyard", "forest", "interior", "studio"])
def test_default_material_shows_a_highlight_of_the_map(name, tmp_path, capsys):
    """No material options: a glossy plastic whose brightest pixel (the map's sun, window or lamp) is far above the
    median (the former GGX 0.3 + Lambert 0.5 stayed at 1.9-3.5 on four of the five maps; the new default is >= 5.3)."""
    code, _, err = _run(capsys, "shade", name, "--size", "64", "-o", tmp_path / "s.tif")
    assert code == 0, err
    radiance = read_image(tmp_path / "s.tif")[0]
    inside = sphere_gbuffer(64, eye=(0.0, -1.0, 0.0))["mask"][:, 0]
    lum = (0.2126 * radiance[:, 0] + 0.7152 * radiance[:, 1] + 0.0722 * radiance[:, 2])[inside]
    assert float(lum.max() / lum.median()) > 4.5


def test_default_material_is_the_documented_plastic(tmp_path, capsys):
    common = ["shade", "courtyard", "--size", "32"]
    assert _run(capsys, *common, "-o", tmp_path / "d.tif")[0] == 0
    assert _run(capsys, *common, "--brdf", "plastic", "--alpha", "0.1", "--f0", "0.04", "--albedo", "0.1",
                "-o", tmp_path / "e.tif")[0] == 0
    assert torch.equal(read_image(tmp_path / "d.tif")[0], read_image(tmp_path / "e.tif")[0])
