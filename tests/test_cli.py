"""Tests for the torch-ifd command line, through main([...]): outputs, safety rules, every error path."""
import subprocess
import sys

import pytest
import torch

from torch_ifd.cli import main
from torch_ifd.io import read_image, write_image

#: the test images (48 x 40) are below the noise model's minimum size, and each would get a note
#: saying so (test_noise_model_options): batch tests that count stderr lines use the white model
WHITE = ("--noise", "white")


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


def _one_line_note(err, *needles):
    lines = [l for l in err.splitlines() if "note:" in l]
    assert len(lines) == 1, err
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
    code, out, err = _run(capsys, "denoise", *WHITE, folder, "-o", tmp_path / "clean")
    assert code == 0, err
    assert sorted(p.name for p in (tmp_path / "clean").iterdir()) == ["a.png", "b.jpg"]
    assert "denoised 2 of 2" in out
    assert "\r" not in err and "it/s" not in err and "image/s" not in err  # stderr is no terminal here: no bar
    _one_line_note(err, "skipped 1 entry", "1 not a PNG/JPEG/TIFF")
    other = write_image(tmp_path / "c.png", _img(seed=3))
    code, _, err = _run(capsys, "denoise", *WHITE, other, folder / "a.png", "-o", tmp_path / "clean2", "-q")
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
    assert info.channels == 3 and fig.shape[-2] > 512 and fig.shape[-1] == 3 * 512 + 16  # captions on top
    from skimage import data

    clean = torch.from_numpy(data.astronaut()).permute(2, 0, 1).float() / 255
    assert torch.allclose(fig[0, :, -512:, -512:], clean, atol=0.5 / 255)  # right panel: the clean image
    assert float(fig[0, :, 2:20, 520:1000].min()) < 0.3  # a dark caption is drawn above the denoised panel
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
    code, _, err = _run(capsys, "denoise", *WHITE, folder, "-o", tmp_path / "out", "-q")
    assert code == 1
    _one_line_error(err, "bad.png", "cannot read image", "nothing written for it")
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
        (["denoise", "{d}/in.png", "-o", "{d}/o.png", "--strength", "5"], ["--strength", "in [0, 4]", "'5'"]),
        (["denoise", "{d}/in.png", "-o", "{d}/o.png", "--strength", "big"], ["--strength", "'big'"]),
        (["denoise", "{d}/in.png", "-o", "{d}/o.png", "--strength", "-0.5"], ["--strength", "in [0, 4]"]),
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
        (["shade", "courtyard", "-o", "{d}/s.png", "--residual-samples", "many"], ["--residual-samples", "'many'", "auto"]),
        (["shade", "courtyard", "-o", "{d}/s.png", "--residual-samples", "-1"], ["--residual-samples", "[0, 4096]"]),
        (["shade", "courtyard", "-o", "{d}/s.png", "--brdf", "lambert", "--residual-samples", "8"],
         ["--residual-samples 8", "--brdf lambert"]),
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
    _one_line_error(err, "--mask is 10x10", "48x40")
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


def test_shade_residual_samples_reach_the_shader(tmp_path, capsys):
    from torch_ifd.sphere import GGX, SphericalIFD, load_bundled_envmap, sphere_gbuffer

    # a GGX sphere by default ("auto") and with the correction off: each as SphericalIFD renders it
    args = ("shade", "forest", "--brdf", "ggx", "--alpha", "0.3", "--order", "4", "--lights", "8", "--size", "12")
    env = load_bundled_envmap("forest").to(torch.float32)
    g = sphere_gbuffer(12, eye=(0.0, -1.0, 0.0), dtype=torch.float32)
    got = {}
    for flag in ("auto", "0"):
        out = tmp_path / f"s{flag}.tif"
        code, _, err = _run(capsys, *args, "-o", out, *(("--residual-samples", flag) if flag != "auto" else ()))
        assert code == 0, err
        got[flag] = read_image(out)[0][:, :3]
        want = SphericalIFD(GGX(0.3, 0.04), 4, 8, residual_samples=0 if flag == "0" else "auto").prefilter(env)
        want = want(g["normal"], g["view"], g["tangent"], mask=g["mask"]).clamp_min(0)
        assert torch.allclose(got[flag], want, rtol=1e-4, atol=1e-5), flag
    assert not torch.allclose(got["auto"], got["0"], rtol=1e-3)


def test_help_version_and_module_entry_point(capsys):
    assert main(["--help"]) == 0
    assert "denoise" in capsys.readouterr().out
    assert main([]) == 2
    assert main(["--version"]) == 0
    res = subprocess.run([sys.executable, "-m", "torch_ifd", "denoise", "--help"], capture_output=True, text=True)
    assert res.returncode == 0 and "--overwrite" in res.stdout


# ------------------------------------------------------------------------------------------------
# issue 9: odd photos through the command line, and every trap a new user walked into
# ------------------------------------------------------------------------------------------------
import os  # noqa: E402
import warnings  # noqa: E402

from photo_corpus import make_corpus  # noqa: E402


def test_odd_photo_corpus_round_trips_through_denoise(tmp_path, capsys):
    src = tmp_path / "corpus"
    expect = make_corpus(src)
    code, out, err = _run(capsys, "denoise", *WHITE, src, "-o", tmp_path / "out", "-q")
    assert code == 1  # the broken files failed, all others were written
    errors = [l for l in err.splitlines() if l.startswith("torch-ifd: error: ")]
    notes = [l for l in err.splitlines() if l.startswith("torch-ifd: note: ")]
    assert len(errors) + len(notes) == len(err.splitlines()), err  # nothing but one-line messages
    broken = sorted(n for n, e in expect.items() if e.error)
    assert len(errors) == len(broken)
    for name in broken:
        line = [l for l in errors if name in l]
        assert len(line) == 1 and expect[name].error in line[0] and "nothing written" in line[0], (name, err)
        assert not (tmp_path / "out" / name).exists()
    written = sorted(p.name for p in (tmp_path / "out").iterdir())
    assert written == sorted(n for n, e in expect.items() if not e.error)  # no temp files, long name fits
    for name in written:
        e = expect[name]
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            orig, info_in = read_image(src / name)
        res, info = read_image(tmp_path / "out" / name)
        assert (info.channels, info.bit_depth, info.orientation) == (e.channels, e.bit_depth, 1), name
        assert res.shape == orig.shape, name  # upright (the rotated phone photo is 28 x 20 now)
        assert info.icc_profile == e.icc and info.text == e.text, name
        assert info.dpi == (pytest.approx(e.dpi, abs=0.03) if e.dpi else None), name
        if info.has_alpha:
            assert torch.equal(res[:, -1], orig[:, -1]), name  # alpha untouched
        if e.notice:
            assert sum(name in n and e.notice in n for n in notes) == 1, (name, notes)
    noted = {line.split(": ")[2] for line in notes}  # "torch-ifd: note: NAME: message"
    assert noted == {n for n, e in expect.items() if e.notice}, notes  # no other file was changed


def test_several_inputs_need_a_folder_not_a_file_name(tmp_path, capsys):
    a = write_image(tmp_path / "a.png", _img())
    b = write_image(tmp_path / "b.png", _img(seed=1))
    code, _, err = _run(capsys, "denoise", a, b, "-o", tmp_path / "two.png")
    assert code == 2 and not (tmp_path / "two.png").exists()
    _one_line_error(err, "-o", "two.png", "output folder")
    code, _, err = _run(capsys, "denoise", a, b, "-o", tmp_path / "two", "-q")  # a new folder is fine
    assert code == 0, err
    assert sorted(p.name for p in (tmp_path / "two").iterdir()) == ["a.png", "b.png"]


def test_trailing_slash_makes_a_folder_for_one_input(tmp_path, capsys):
    a = write_image(tmp_path / "a.png", _img())
    code, _, err = _run(capsys, "denoise", a, "-o", f"{tmp_path / 'new' / 'dir'}/", "-q")
    assert code == 0, err
    assert [p.name for p in (tmp_path / "new" / "dir").iterdir()] == ["a.png"]


@pytest.mark.skipif(not os.path.isdir("/proc/self"), reason="needs a /proc file system (Linux)")
def test_unwritable_output_is_refused_before_any_work(tmp_path, capsys, monkeypatch):
    import torch_ifd.cli.denoise as cli

    def never(*a, **k):
        raise AssertionError("an image was processed")

    monkeypatch.setattr(cli, "_smooth", never)
    a = write_image(tmp_path / "a.png", _img())
    code, _, err = _run(capsys, "denoise", a, "-o", "/proc/x.png")
    assert code == 2
    _one_line_error(err, "cannot write '/proc/x.png'", "not writable")
    assert ".torch-ifd" not in err and "tmp" not in err.split("cannot write")[1]  # names the output, no temp file
    code, _, err = _run(capsys, "shade", "courtyard", "-o", "/proc/s.png")
    assert code == 2
    _one_line_error(err, "cannot write '/proc/s.png'")


def test_failed_read_says_nothing_was_written(tmp_path, capsys):
    (tmp_path / "text.png").write_text("not an image")
    code, out, err = _run(capsys, "denoise", tmp_path / "text.png", "-o", tmp_path / "o_text.png")
    assert code == 1 and not (tmp_path / "o_text.png").exists()
    _one_line_error(err, "text.png", "cannot read image", "nothing written")
    assert "nothing was written" in out and "->" not in out


def test_recursive_keeps_the_tree_and_skips_are_summarised(tmp_path, capsys):
    src = tmp_path / "src"
    (src / "sub" / "deeper").mkdir(parents=True)
    write_image(src / "top.png", _img())
    write_image(src / "sub" / "mid.png", _img(seed=1))
    write_image(src / "sub" / "deeper" / "low.tif", _img(C=1, seed=2), bit_depth=16)
    (src / "sub" / "readme.md").write_text("x")
    (src / ".hidden.png").write_bytes(b"")
    code, _, err = _run(capsys, "denoise", *WHITE, src, "-o", tmp_path / "flat", "-q")
    assert code == 0, err
    assert [p.name for p in (tmp_path / "flat").iterdir()] == ["top.png"]
    _one_line_note(err, "skipped 2 entries", "1 hidden", "1 sub-folder (use --recursive)")
    code, _, err = _run(capsys, "denoise", *WHITE, src, "-o", tmp_path / "tree", "-q", "--recursive")
    assert code == 0, err
    got = sorted(str(p.relative_to(tmp_path / "tree")) for p in (tmp_path / "tree").rglob("*") if p.is_file())
    assert got == ["sub/deeper/low.tif", "sub/mid.png", "top.png"]
    assert read_image(tmp_path / "tree" / "sub" / "deeper" / "low.tif")[1].bit_depth == 16
    _one_line_note(err, "skipped 2 entries", "1 hidden", "1 not a PNG/JPEG/TIFF")


def test_mask_is_protected_as_an_input(tmp_path, capsys):
    src = write_image(tmp_path / "photo.png", _img(C=1))
    mask = write_image(tmp_path / "brush.png", torch.ones(1, 1, 40, 48))
    before = mask.read_bytes()
    code, _, err = _run(capsys, "denoise", src, "--mask", mask, "-o", mask, "--overwrite")
    assert code == 2 and mask.read_bytes() == before
    _one_line_error(err, "would overwrite the input", "brush.png")


@pytest.mark.parametrize(
    "argv, needles",
    [
        (["shade", "courtyard", "-o", "{d}/s.png", "--exposure", "nan"], ["--exposure", "'nan'", "finite"]),
        (["shade", "courtyard", "-o", "{d}/s.png", "--alpha", "5"], ["--alpha", "a number in [0.1, 1]", "'5'"]),
        (["shade", "courtyard", "-o", "{d}/s.png", "--alpha", "-1"], ["--alpha", "a number in [0.1, 1]", "'-1'"]),
        (["shade", "courtyard", "-o", "{d}/s.png", "--alpha", "0.01"], ["--alpha", "a number in [0.1, 1]"]),
        (["shade", "courtyard", "-o", "{d}/s.png", "--f0", "2"], ["--f0", "[0, 1]"]),
        (["shade", "courtyard", "-o", "{d}/s.png", "--albedo", "-0.1"], ["--albedo", "[0, 1]"]),
        (["shade", "courtyard", "-o", "{d}/s.png", "--exponent", "0.5"], ["--exponent", "[1, 300]"]),
        (["shade", "courtyard", "-o", "{d}/s.png", "--order", "33"], ["--order", "[1, 32]"]),
        (["shade", "courtyard", "-o", "{d}/s.png", "--size", "100000"], ["--size", "[1, 8192]"]),
        (["shade", "courtyard", "-o", "{d}/s.png", "--lights", "-1"], ["--lights", "[0, 65536]"]),
        (["denoise", "{d}/in.png", "-o", "{d}/o.png", "--noise", "5"], ["--noise", "(0, 0.5]", "'5'"]),
        (["denoise", "{d}/in.png", "-o", "{d}/o.png", "--noise", "nan"], ["--noise", "(0, 0.5]"]),
        (["denoise", "{d}/in.png", "-o", "{d}/o.png", "--strength", "inf"], ["--strength", "[0, 4]"]),
        (["denoise", "{d}/in.png", "-o", "{d}/o.png", "--max-megapixels", "0"], ["--max-megapixels", "> 0"]),
        (["denoise", "-o", "{d}/demo.png", "--demo-noise", "2"], ["--demo-noise", "(0, 0.5]"]),
        (["denoise", "{d}/in.png", "-o", "{d}/sub"], ["-o", "sub", "must end in .png", "'/' to write into a folder"]),
        (["denoise", "{d}", "-o", "{d}/out"], ["holds no images", "--recursive"]),
    ],
)
def test_out_of_range_values_are_status_2_before_any_work(tmp_path, capsys, monkeypatch, argv, needles):
    import torch_ifd.cli.denoise as cli

    def never(*a, **k):
        raise AssertionError("work started")

    monkeypatch.setattr(cli, "_smooth", never)
    if argv[1] == "{d}":
        (tmp_path / "notes.txt").write_text("x")
    else:
        write_image(tmp_path / "in.png", _img())
    before = sorted(p.name for p in tmp_path.iterdir())
    code, _, err = _run(capsys, *[a.format(d=tmp_path) for a in argv])
    assert code == 2, (code, err)
    _one_line_error(err, *needles)
    assert sorted(p.name for p in tmp_path.iterdir()) == before  # nothing written


def test_forged_header_is_one_error_and_the_batch_goes_on(tmp_path, capsys):
    from photo_corpus import forged_png, forged_tiff

    src = tmp_path / "in"
    src.mkdir()
    (src / "a_bomb.png").write_bytes(forged_png(20000, 20000))
    (src / "b_bomb.tif").write_bytes(forged_tiff(100000, 100000))
    write_image(src / "c_good.png", _img())
    code, _, err = _run(capsys, "denoise", *WHITE, src, "-o", tmp_path / "out", "-q")
    assert code == 1
    lines = err.splitlines()
    assert len(lines) == 2 and all("over the limit" in l and "--max-megapixels" in l for l in lines), err
    assert [p.name for p in (tmp_path / "out").iterdir()] == ["c_good.png"]
    # the limit is a flag: a small limit refuses the good file too
    code, _, err = _run(capsys, "denoise", src / "c_good.png", "-o", tmp_path / "small.png", "--max-megapixels", "0.001")
    assert code == 1 and "48x40 = 1,920 pixels, over the limit of 1,000" in err


def test_rgba_exr_map_is_read_as_rgb_with_a_note(tmp_path, capsys):
    import numpy as np
    import OpenEXR

    rgba = np.ones((8, 16, 4), np.float32)
    rgba[..., 3] = 0.0  # a transparent alpha must not darken or hide anything
    with OpenEXR.File({"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}, {"RGBA": rgba}) as f:
        f.write(str(tmp_path / "rgba.exr"))
    code, _, err = _run(capsys, "shade", tmp_path / "rgba.exr", "-o", tmp_path / "s.tif", "--brdf", "lambert",
                        "--order", "3", "--lights", "0", "--size", "16")
    assert code == 0, err
    _one_line_note(err, "rgba.exr", "alpha ignored")
    hdr, _ = read_image(tmp_path / "s.tif")
    assert abs(float(hdr[0, :, 8, 8].mean()) - 1.0) < 0.05  # white Lambert in a uniform unit sky: radiance 1


def test_shade_default_plastic_with_auto_exposure_is_neither_black_nor_white(tmp_path, capsys):
    for name in ("courtyard", "studio"):
        code, out, err = _run(capsys, "shade", name, "-o", tmp_path / f"{name}.png", "--size", "32", "--order", "6",
                              "--lights", "16")
        assert code == 0, err
        assert "plastic" in out and "exposure" in out
        img, _ = read_image(tmp_path / f"{name}.png")
        inside = img[0, 3] > 0.5
        lum = (0.2126 * img[0, 0] + 0.7152 * img[0, 1] + 0.0722 * img[0, 2])[inside]
        # auto exposure puts the median at mid-grey: 0.18 linear = 0.18 ** (1 / 2.2) = 0.46 after gamma
        assert abs(float(lum.median()) - 0.18 ** (1 / 2.2)) < 0.06, name
        assert float((lum > 0.99).float().mean()) < 0.2 and float((lum < 0.02).float().mean()) < 0.2, name
    code, out, _ = _run(capsys, "shade", "courtyard", "-o", tmp_path / "fixed.png", "--size", "16", "--order", "4",
                        "--lights", "0", "--exposure", "-1.5")
    assert code == 0 and "exposure -1.50 stops" in out


def test_help_and_version_do_not_import_torch():
    code = ("import sys, contextlib, io; from torch_ifd.cli import main\n"
            "with contextlib.redirect_stdout(io.StringIO()) as f: r = main(['--help']); v = main(['--version'])\n"
            "assert r == 0 and v == 0 and 'denoise' in f.getvalue(), f.getvalue()\n"
            "heavy = [m for m in ('torch', 'numba', 'PIL', 'numpy') if m in sys.modules]\n"
            "assert not heavy, heavy\n")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert res.returncode == 0, res.stderr


def test_package_names_still_resolve_after_lazy_import():
    res = subprocess.run([sys.executable, "-c", (
        "import torch_ifd.derivatives, torch_ifd as ifd\n"
        "assert callable(ifd.hessian) and ifd.IFDFilter2d and ifd.SphericalIFD and ifd.sphere.GGX\n"
        "assert callable(ifd.denoise) and ifd.derivatives.structure_tensor is ifd.structure_tensor\n"
        "ns = {}; exec('from torch_ifd import *', ns); assert {'anisotropic_smooth', 'hessian', 'denoise'} <= set(ns)\n")],
        capture_output=True, text=True)
    assert res.returncode == 0, res.stderr


@pytest.mark.parametrize("preset", [None, "ACTIVE"])
def test_openmp_threads_sleep_unless_the_user_chose(preset):
    # the command sets OMP_WAIT_POLICY before torch loads (spinning threads starve each other on a
    # shared machine); a value the user set is kept
    env = {k: v for k, v in os.environ.items() if k != "OMP_WAIT_POLICY"}
    if preset:
        env["OMP_WAIT_POLICY"] = preset
    code = ("import os, sys; from torch_ifd.cli.app import _sleeping_threads; _sleeping_threads(); "
            "print(os.environ.get('OMP_WAIT_POLICY'), 'torch' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True).stdout.split()
    assert out == [preset or "PASSIVE", "False"]


def test_batch_overlapping_reads_and_writes_gives_each_image_its_own_result(tmp_path, capsys, monkeypatch):
    # oracle: the Python function on each image alone, rounded as write_image rounds; the batch reads
    # ahead and writes behind in threads, and a write that fails (a full disk, say) stops nothing
    import torch_ifd
    from torch_ifd import io
    from torch_ifd.cli import denoise as cli

    real_write = io.write_image_array

    def failing_write(path, *a, **k):
        if path.name == "2.png":
            raise OSError(f"cannot write '{path}': No space left on device")
        return real_write(path, *a, **k)

    monkeypatch.setattr(io, "write_image_array", failing_write)

    folder = tmp_path / "in"
    folder.mkdir()
    images = {f"{k}.png": _img(C=c, seed=k, H=36 + 4 * k, W=44) for k, c in enumerate((3, 1, 3, 3))}
    for name, im in images.items():
        write_image(folder / name, im)
    for read_ahead in (cli.READ_AHEAD_SAMPLES, 0):  # threads overlapping, and one image at a time
        monkeypatch.setattr(cli, "READ_AHEAD_SAMPLES", read_ahead)
        code, _, err = _run(capsys, "denoise", *WHITE, folder, "-o", tmp_path / "out", "-q", "--overwrite")
        assert code == 1
        errors = err.strip().splitlines()
        assert len(errors) == 1 and "2.png" in errors[0] and "nothing written" in errors[0], err
        assert not (tmp_path / "out" / "2.png").exists()
        for name in ("0.png", "1.png", "3.png"):
            x, _ = read_image(folder / name)
            ref = (torch_ifd.denoise(x, noise="white").double().clamp(0, 1) * 255).round() / 255
            got, _ = read_image(tmp_path / "out" / name, dtype=torch.float64)
            assert torch.equal(got, ref), (name, read_ahead)


# ------------------------------------------------------------------------------------------------ noise model
def _camera_like(H=144, W=160, seed=0):
    # large enough for a noise model (>= 1024 blocks); noise that grows with brightness
    clean = _img(H=H, W=W, noise=0.0)
    g = torch.Generator().manual_seed(seed)
    return (clean + (0.01 + 0.05 * clean) * torch.randn(clean.shape, generator=g)).clamp(0, 1)


def test_noise_model_options(tmp_path, capsys):
    import json

    from torch_ifd import denoise
    from torch_ifd.noise import NoiseModel, estimate_noise

    src = write_image(tmp_path / "cam.png", _camera_like())
    image, _ = read_image(src)
    # --print-noise: one line per opponent channel, the estimate's own description
    code, out, err = _run(capsys, "denoise", src, "-o", tmp_path / "a.png", "-q", "--print-noise",
                          "--save-noise", tmp_path / "cam.json")
    assert code == 0, err
    lines = [l for l in out.splitlines() if "noise" in l]
    model = estimate_noise(image)
    assert lines == [f"{src}: noise {l}" for l in model.describe()] and len(lines) == 3
    # --save-noise writes the model (read back equal), and refuses to replace it
    saved = NoiseModel.load(tmp_path / "cam.json")
    assert torch.allclose(saved.variance, model.variance) and torch.allclose(saved.psd, model.psd)
    code, _, err = _run(capsys, "denoise", src, "-o", tmp_path / "b.png", "--save-noise", tmp_path / "cam.json")
    assert code == 2
    _one_line_error(err, "--save-noise", "exists", "--overwrite")
    # --noise-profile gives the result of denoise(noise=model); auto (default) that of denoise()
    code, _, err = _run(capsys, "denoise", src, "-o", tmp_path / "p.png", "-q", "--noise-profile", tmp_path / "cam.json")
    assert code == 0, err
    expected = write_image(tmp_path / "ref.png", denoise(image, noise=saved))
    assert torch.equal(read_image(tmp_path / "p.png")[0], read_image(expected)[0])
    for mode, kwargs in (("auto", {}), ("white", {"noise": "white"}), ("0.03", {"sigma": 0.03})):
        code, _, err = _run(capsys, "denoise", src, "-o", tmp_path / f"{mode}.png", "-q", "--noise", mode)
        assert code == 0, err
        expected = write_image(tmp_path / f"ref_{mode}.png", denoise(image, **kwargs))
        assert torch.equal(read_image(tmp_path / f"{mode}.png")[0], read_image(expected)[0]), mode
    # a small image: one note naming the file, and the white estimate
    small = write_image(tmp_path / "small.png", _img())
    code, _, err = _run(capsys, "denoise", small, "-o", tmp_path / "s.png", "-q")
    assert code == 0, err
    _one_line_note(err, "small.png", "too small", "white noise")
    # an 8 x 8 image: no level can be told from texture, so it is left unchanged (the note says how to force it)
    tiny = write_image(tmp_path / "tiny.png", _img(H=8, W=8))
    code, _, err = _run(capsys, "denoise", tiny, "-o", tmp_path / "t.png", "-q")
    assert code == 0, err
    _one_line_note(err, "tiny.png", "too small", "left unchanged", "--noise SIGMA")
    assert torch.equal(read_image(tmp_path / "t.png")[0], read_image(tiny)[0])
    code, _, err = _run(capsys, "denoise", tiny, "-o", tmp_path / "t2.png", "-q", "--noise", "0.05")
    assert code == 0, err
    assert not torch.equal(read_image(tmp_path / "t2.png")[0], read_image(tiny)[0])
    # bad profiles: one line naming the file, exit 2, before any image is read
    bad = {"missing.json": None, "broken.json": "{not json", "negative.json": "neg", "list.json": "[1, 2]"}
    data = json.loads((tmp_path / "cam.json").read_text())
    data["variance"][0][0] = -1.0
    for name, text in bad.items():
        if text == "neg":
            text = json.dumps(data)
        if text is not None:
            (tmp_path / name).write_text(text)
        code, _, err = _run(capsys, "denoise", src, "-o", tmp_path / "x.png", "--noise-profile", tmp_path / name)
        assert code == 2, (name, err)
        _one_line_error(err, "noise profile", name)
    assert not (tmp_path / "x.png").exists()
    # the wrong channel count: that file fails, naming the profile
    gray = write_image(tmp_path / "gray.png", _img(C=1))
    code, _, err = _run(capsys, "denoise", gray, "-o", tmp_path / "g.png", "--noise-profile", tmp_path / "cam.json")
    assert code == 1
    _one_line_error(err, "cam.json", "3 channel(s)", "gray.png")
    # usage errors
    for argv in (("--noise", "loud"), ("--noise", "0.7"), ("--save-noise", tmp_path / "two.json", small)):
        code, _, err = _run(capsys, "denoise", src, "-o", tmp_path / "u", *argv)
        assert code == 2, (argv, err)
        assert err.count("error:") == 1


def test_warmup_command_compiles_ahead_and_reports_each_step(capsys):
    # torch-ifd warmup (and python -m torch_ifd warmup) runs torch_ifd.warmup with one line per step;
    # afterwards the kernels it names hold a compiled signature (the registry, not the code under test's report)
    from torch_ifd import _kernel_cache as kc

    code, out, err = _run(capsys, "warmup", "--dtype", "float64")
    assert code == 0 and out == ""
    lines = err.strip().splitlines()
    assert lines[0].startswith("[1/") and "filtering float64" in err and "shading" in err, err
    assert lines[-1].startswith("compiled ") and "cache:" in lines[-1], err
    signatures = kc.compiled_signatures()
    assert all(signatures[f"torch_ifd.planar._lookup_numba.{k}"] for k in ("_gather_kernel", "_shift_kernel")), signatures
    code, _, err = _run(capsys, "warmup", "--dtype", "float16")
    assert code == 2
    _one_line_error(err, "--dtype", "float16")


def test_a_cold_kernel_cache_is_said_once_before_the_work(tmp_path, capsys, monkeypatch):
    # where numba's disk cache lacks the command's kernels (kernels_cached is False: its own test
    # compiles into an empty cache), the command says so on one line before it imports torch's work,
    # and the library's own notice for that group is not printed again; a warm cache says nothing
    from torch_ifd import _kernel_cache as kc

    src = write_image(tmp_path / "a.png", _img())
    code, _, err = _run(capsys, "denoise", src, "-o", tmp_path / "warm.png", "-q", *WHITE)
    assert code == 0 and "compiling" not in err, err
    monkeypatch.setattr(kc, "kernels_cached", lambda group: False)
    code, _, err = _run(capsys, "denoise", src, "-o", tmp_path / "cold.png", "-q", *WHITE)
    assert code == 0
    _one_line_note(err, "compiling CPU kernels", "first run only", "warmup")
    assert "denoising" in kc._STATE["noticed"]
    code, _, err = _run(capsys, "shade", "studio", "--size", "8", "--order", "2", "--lights", "0", "-o",
                        tmp_path / "s.png")
    assert code == 0
    _one_line_note(err, "compiling CPU kernels", "about 30 s")
