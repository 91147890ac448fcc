"""Tests for the torch-ifd command line, through main([...]): outputs, safety rules, every error path."""
import subprocess
import sys

import pytest
import torch

from torch_ifd.cli import main
from torch_ifd.io import read_image, write_image


def _img(C=3, H=40, W=48, seed=0, noise=0.08):
    g = torch.Generator().manual_seed(seed)
    y, x = torch.meshgrid(torch.arange(H, dtype=torch.float32), torch.arange(W, dtype=torch.float32), indexing="ij")
    base = (0.3 + 0.4 * (x > W / 2)).expand(1, C, H, W)
    return (base + noise * torch.randn(1, C, H, W, generator=g)).clamp(0, 1)


def _run(capsys, *argv):
    code = main(list(map(str, argv)))
    out, err = capsys.readouterr()
    return code, out, err


def _one_line_error(err, *needles):
    lines = [l for l in err.splitlines() if l.strip()]
    assert len(lines) == 1, err
    assert lines[0].startswith("torch-ifd: error: "), err
    for n in needles:
        assert n in lines[0], (n, err)


def test_denoise_single_file_keeps_shape_depth_and_reduces_noise(tmp_path, capsys):
    noisy = _img()
    src = write_image(tmp_path / "in.png", noisy)
    code, out, err = _run(capsys, "denoise", src, "-o", tmp_path / "out.png", "-q")
    assert code == 0, err
    res, info = read_image(tmp_path / "out.png")
    assert info.bit_depth == 8 and info.channels == 3 and res.shape == noisy.shape
    clean = _img(noise=0.0)
    assert float(((res - clean) ** 2).mean()) < 0.5 * float(((noisy - clean) ** 2).mean())


def test_16bit_gray_tiff_and_rgba_png_alpha_kept(tmp_path, capsys):
    src16 = write_image(tmp_path / "g.tif", _img(C=1), bit_depth=16)
    code, _, err = _run(capsys, "denoise", src16, "-o", tmp_path / "g_out.tif", "-q", "--strength", "2")
    assert code == 0, err
    _, info = read_image(tmp_path / "g_out.tif")
    assert info.bit_depth == 16 and info.channels == 1
    rgba = _img(C=4)
    rgba[:, 3] = torch.linspace(0, 1, 48).expand(40, 48)
    src = write_image(tmp_path / "a.png", rgba)
    code, _, err = _run(capsys, "denoise", src, "-o", tmp_path / "a_out.png", "-q", "--strength", "0.5")
    assert code == 0, err
    res, info = read_image(tmp_path / "a_out.png")
    back, _ = read_image(src)
    assert info.channels == 4 and torch.equal(res[:, 3], back[:, 3])  # alpha untouched


def test_folder_and_many_files_with_progress(tmp_path, capsys):
    folder = tmp_path / "photos"
    folder.mkdir()
    write_image(folder / "a.png", _img(seed=1))
    write_image(folder / "b.jpg", _img(seed=2))
    (folder / "notes.txt").write_text("not an image")
    code, out, err = _run(capsys, "denoise", folder, "-o", tmp_path / "clean")
    assert code == 0, err
    assert sorted(p.name for p in (tmp_path / "clean").iterdir()) == ["a.png", "b.jpg"]
    assert "denoised 2 of 2" in out and "denoise" in err  # tqdm progress bar on stderr
    other = write_image(tmp_path / "c.png", _img(seed=3))
    code, _, err = _run(capsys, "denoise", other, folder / "a.png", "-o", tmp_path / "clean2", "-q")
    assert code == 0, err
    assert sorted(p.name for p in (tmp_path / "clean2").iterdir()) == ["a.png", "c.png"]


def test_mask_limits_the_filter(tmp_path, capsys):
    noisy = _img(C=1)
    src = write_image(tmp_path / "in.png", noisy)
    mask = torch.zeros(1, 1, 40, 48)
    mask[..., 24:] = 1.0
    m = write_image(tmp_path / "mask.png", mask)
    code, _, err = _run(capsys, "denoise", src, "--mask", m, "-o", tmp_path / "out.png", "-q")
    assert code == 0, err
    res, _ = read_image(tmp_path / "out.png")
    back, _ = read_image(src)
    assert torch.equal(res[..., :24], back[..., :24])
    assert not torch.equal(res[..., 30:], back[..., 30:])


def test_demo_writes_before_after_figure(tmp_path, capsys):
    code, out, err = _run(capsys, "denoise", "-o", tmp_path / "demo.png")
    assert code == 0, err
    fig, info = read_image(tmp_path / "demo.png")
    assert info.channels == 3 and fig.shape[-2] == 512 and fig.shape[-1] == 3 * 512 + 16
    psnrs = [float(t) for t in out.split("PSNR")[1].split("dB")[:2] for t in [t.replace("->", "").strip()]]
    assert psnrs[1] > psnrs[0] + 5
    code, _, err = _run(capsys, "denoise", "-o", tmp_path / "demo.png")
    assert code == 2
    _one_line_error(err, "exists", "--overwrite")
    code, _, err = _run(capsys, "denoise", "-o", tmp_path / "demo.jpg")
    assert code == 2
    _one_line_error(err, ".png")


def test_refuses_existing_output_unless_overwrite(tmp_path, capsys):
    src = write_image(tmp_path / "in.png", _img())
    dst = write_image(tmp_path / "out.png", _img(seed=5))
    before = dst.read_bytes()
    code, _, err = _run(capsys, "denoise", src, "-o", dst)
    assert code == 2 and dst.read_bytes() == before
    _one_line_error(err, "exists", "--overwrite")
    code, _, err = _run(capsys, "denoise", src, "-o", dst, "--overwrite", "-q")
    assert code == 0 and dst.read_bytes() != before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["in.png", "out.png"]  # no temp files left


def test_never_overwrites_an_input(tmp_path, capsys):
    src = write_image(tmp_path / "in.png", _img())
    before = src.read_bytes()
    for extra in ([], ["--overwrite"]):
        code, _, err = _run(capsys, "denoise", src, "-o", src, *extra)
        assert code == 2 and src.read_bytes() == before
        _one_line_error(err, "would overwrite the input")
    # writing a folder's results into the folder itself would overwrite every input
    code, _, err = _run(capsys, "denoise", tmp_path, "-o", tmp_path, "--overwrite")
    assert code == 2 and src.read_bytes() == before
    _one_line_error(err, "would overwrite the input")


def test_unreadable_image_fails_but_others_are_processed(tmp_path, capsys):
    folder = tmp_path / "in"
    folder.mkdir()
    write_image(folder / "good.png", _img())
    (folder / "bad.png").write_bytes(b"garbage, not a png")
    code, _, err = _run(capsys, "denoise", folder, "-o", tmp_path / "out", "-q")
    assert code == 1
    _one_line_error(err, "bad.png", "cannot read image")
    assert (tmp_path / "out" / "good.png").is_file() and not (tmp_path / "out" / "bad.png").exists()


@pytest.mark.parametrize(
    "argv, needles",
    [
        (["denoise", "{d}/missing.png", "-o", "{d}/o.png"], ["no such file or folder", "missing.png"]),
        (["denoise", "{d}/in.png"], ["an output is required"]),
        (["denoise", "{d}/in.png", "-o", "{d}/o.bmp"], ["must end in .png"]),
        (["denoise", "{d}/in.png", "-o", "{d}/nofolder/o.png"], ["output folder does not exist"]),
        (["denoise", "{d}/in.png", "{d}/in2.png", "-o", "{d}/mask.png"], ["must be a folder"]),
        (["denoise", "{d}/notes.txt", "-o", "{d}/o.png"], ["not a supported image"]),
        (["denoise", "{d}/empty", "-o", "{d}/o"], ["holds no images"]),
        (["denoise", "{d}/in.png", "-o", "{d}/o.png", "--strength", "5"], ["--strength", "[0, 4]"]),
        (["denoise", "{d}/in.png", "-o", "{d}/o.png", "--strength", "big"], ["--strength", "'big'"]),
        (["denoise", "{d}/in.png", "-o", "{d}/o.png", "--strength", "-0.5"], ["--strength", ">= 0"]),
        (["denoise", "{d}/in.png", "-o", "{d}/o.png", "--passes", "2"], ["unrecognized", "--passes"]),
        (["denoise", "{d}/in.png", "-o", "{d}/o.png", "--noise", "0"], ["--noise"]),
        (["denoise", "{d}/in.png", "-o", "{d}/o.png", "--device", "cuda:7" if not torch.cuda.is_available() else "nonsense"],
         ["--device"]),
        (["denoise", "{d}/in.png", "-o", "{d}/o.png", "--mask", "{d}/nomask.png"], ["no such mask file"]),
        (["denoise", "--mask", "{d}/mask.png"], ["--mask needs INPUT"]),
        (["denoise", "{d}/in.png", "-o", "{d}/o.png", "--bogus"], ["unrecognized arguments", "--bogus"]),
        (["frobnicate"], ["invalid choice", "frobnicate"]),
        (["shade", "{d}/nothere.exr", "-o", "{d}/s.png"], ["no such environment map", "courtyard"]),
        (["shade", "courtyard"], ["-o/--output"]),
        (["shade", "courtyard", "-o", "{d}/s.png", "--brdf", "velvet"], ["--brdf", "velvet"]),
        (["shade", "courtyard", "-o", "{d}/s.png", "--order", "0"], ["--order"]),
        (["shade", "courtyard", "-o", "{d}/s.gif"], ["must end in .png"]),
        (["shade", "courtyard", "-o", "{d}/in.png"], ["exists", "--overwrite"]),
    ],
)
def test_usage_errors_are_one_line_with_status_2(tmp_path, capsys, argv, needles):
    write_image(tmp_path / "in.png", _img())
    write_image(tmp_path / "in2.png", _img(seed=1))
    write_image(tmp_path / "mask.png", torch.ones(1, 1, 40, 48))
    (tmp_path / "notes.txt").write_text("x")
    (tmp_path / "empty").mkdir()
    before = sorted(p.name for p in tmp_path.iterdir())
    code, out, err = _run(capsys, *[a.format(d=tmp_path) for a in argv])
    assert code == 2, (code, err)
    _one_line_error(err, *needles)
    assert sorted(p.name for p in tmp_path.iterdir()) == before  # nothing written


def test_mask_size_mismatch_is_a_processing_error(tmp_path, capsys):
    src = write_image(tmp_path / "in.png", _img())
    m = write_image(tmp_path / "mask.png", torch.ones(1, 1, 10, 10))
    code, _, err = _run(capsys, "denoise", src, "--mask", m, "-o", tmp_path / "o.png", "-q")
    assert code == 1
    _one_line_error(err, "mask is 10x10", "48x40")
    assert not (tmp_path / "o.png").exists()


def test_shade_renders_a_sphere(tmp_path, capsys):
    from torch_ifd.sphere import write_envmap

    env = torch.ones(3, 8, 16)
    env[:, :4] = 2.0  # brighter sky
    write_envmap(tmp_path / "env.exr", env)
    code, out, err = _run(capsys, "shade", tmp_path / "env.exr", "-o", tmp_path / "s.png", "--brdf", "lambert",
                          "--order", "3", "--lights", "0", "--size", "16")
    assert code == 0, err
    img, info = read_image(tmp_path / "s.png")
    assert info.channels == 4 and img.shape[-2:] == (16, 16)
    alpha = img[0, 3]
    assert float(alpha[8, 8]) == 1.0 and float(alpha[0, 0]) == 0.0
    # a white Lambertian sphere under a constant-ish sky: radiance ~ irradiance / pi ~ 1.5 -> clipped
    # to 1 after tone mapping in the middle; the top (facing the brighter sky) is at least as bright
    assert float(img[0, :3, 2:4, 7:9].mean()) >= float(img[0, :3, 12:14, 7:9].mean()) - 1e-6
    code, _, err = _run(capsys, "shade", tmp_path / "env.exr", "-o", tmp_path / "s.tif", "--brdf", "lambert",
                        "--order", "3", "--lights", "0", "--size", "16")
    assert code == 0, err
    hdr, info = read_image(tmp_path / "s.tif")
    assert info.bit_depth == 32
    # Lambert, white albedo, environment ~1.5 on average: centre radiance ~ 1.5 (E/pi with E ~ 1.5 pi)
    assert 1.0 < float(hdr[0, :, 8, 8].mean()) < 2.0
    code, _, err = _run(capsys, "shade", tmp_path / "env.exr", "-o", tmp_path / "env.exr", "--overwrite")
    assert code == 2
    _one_line_error(err, "would overwrite the input")
    (tmp_path / "bad.exr").write_bytes(b"nope")
    code, _, err = _run(capsys, "shade", tmp_path / "bad.exr", "-o", tmp_path / "b.png")
    assert code == 1
    _one_line_error(err, "cannot read environment map")


def test_help_version_and_module_entry_point(capsys):
    assert main(["--help"]) == 0
    assert "denoise" in capsys.readouterr().out
    assert main([]) == 2
    assert main(["--version"]) == 0
    res = subprocess.run([sys.executable, "-m", "torch_ifd", "denoise", "--help"], capture_output=True, text=True)
    assert res.returncode == 0 and "--overwrite" in res.stdout
