"""The first-run compile notice, the kernel registry and ``torch_ifd.warmup`` (torch_ifd._kernel_cache, _warmup)."""
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
import torch

import torch_ifd as ifd
from torch_ifd import _kernel_cache as kc

ROOT = Path(__file__).resolve().parents[1]

# a library call whose kernels (the separable filter's two) are among the quickest to compile
_FIRST_CALL = textwrap.dedent("""
    import sys
    from torch_ifd._kernel_cache import compile_log, kernel_cached
    before = kernel_cached("torch_ifd._separable", "_rows")
    assert "torch" not in sys.modules  # the check needs neither torch nor the kernel
    import torch
    from torch_ifd._separable import separable_filter
    x, k = torch.rand(1, 1, 8, 8), torch.tensor([0.25, 0.5, 0.25])
    separable_filter(x, k, k)
    separable_filter(x, k, k)
    print(before, kernel_cached("torch_ifd._separable", "_rows"), len(compile_log()))
""")


def _run_first_call(cache_dir: Path) -> subprocess.CompletedProcess:
    env = dict(os.environ, NUMBA_CACHE_DIR=str(cache_dir), PYTHONPATH=str(ROOT))
    env.pop(kc.NOTICE_ENV, None)
    return subprocess.run([sys.executable, "-c", _FIRST_CALL], cwd=ROOT, env=env, capture_output=True, text=True,
                          timeout=600, check=True)


def test_notice_once_when_compiling_into_an_empty_cache_and_never_when_warm(tmp_path):
    cold = _run_first_call(tmp_path)  # the one cold process of the suite: an empty NUMBA_CACHE_DIR
    notices = [line for line in cold.stderr.splitlines() if "compiling CPU kernels" in line]
    assert notices == ["torch_ifd: compiling CPU kernels (first run only, about "
                       f"{kc.COMPILE_SECONDS['filtering']} s) for filtering"], cold.stderr
    assert cold.stdout.split() == ["False", "True", "2"]  # rows and columns were compiled, each once
    warm = _run_first_call(tmp_path)  # the same cache, now filled
    assert "compiling" not in warm.stderr, warm.stderr
    assert warm.stdout.split() == ["True", "True", "0"]


def test_kernels_cached_names_the_groups():
    assert {kernel for group in kc.FIRST_CALL_KERNELS.values() for kernel in group} <= {
        tuple(name.rsplit(".", 1)) for name in kc.kernel_dispatchers()}
    assert kc.kernels_cached("filtering") in (True, False)
    with pytest.raises(ValueError, match="group must be one of"):
        kc.kernels_cached("sharpening")


@pytest.mark.parametrize("value, enabled", [("0", False), ("off", False), ("No", False), ("1", True), ("", True)])
def test_notice_environment_switch(monkeypatch, value, enabled):
    monkeypatch.setenv(kc.NOTICE_ENV, value)
    kc.set_compile_notice(None)
    assert kc.notice_enabled() is enabled


def test_set_compile_notice_overrides_the_environment(monkeypatch):
    monkeypatch.setenv(kc.NOTICE_ENV, "0")
    try:
        kc.set_compile_notice(True)
        assert kc.notice_enabled()
        kc.set_compile_notice(False)
        monkeypatch.setenv(kc.NOTICE_ENV, "1")
        assert not kc.notice_enabled()
    finally:
        kc.set_compile_notice(None)
    with pytest.raises(TypeError, match="enabled"):
        kc.set_compile_notice("yes")


def test_registry_lists_the_kernels_and_not_their_inlined_helpers():
    names = set(kc.kernel_dispatchers())
    for kernel in ("torch_ifd._dct_shrink._shrink_rows", "torch_ifd._dct_shrink._shrink_rows_serial",
                   "torch_ifd._separable._rows", "torch_ifd._separable._columns",
                   "torch_ifd.planar._lookup_numba._gather_kernel", "torch_ifd.planar._lookup_numba._gather_image_kernel",
                   "torch_ifd.planar._lookup_numba._shift_kernel", "torch_ifd.sphere._shade_numba.shade_kernel",
                   "torch_ifd.sphere._shade_numba.lights_kernel", "torch_ifd.sphere._residual_numba.detail_kernel"):
        assert kernel in names
    assert "torch_ifd.planar._lookup_numba._bilinear" not in names  # inline="always": never compiled alone
    assert {m.rsplit(".", 1)[0] for m in names} <= set(kc.KERNEL_MODULES)
    assert kc.cache_directories() and all(Path(d).is_absolute() for d in kc.cache_directories())


def _first_user_calls():
    """What a new user runs first (README blocks, the CLI's defaults), on small inputs."""
    gen = torch.Generator().manual_seed(1)
    for dtype in (torch.float32, torch.float64):
        img = torch.rand(1, 3, 24, 32, generator=gen, dtype=dtype)
        angle = torch.rand(1, 1, 24, 32, generator=gen, dtype=dtype)
        dec = ifd.decompose2d(ifd.anisotropic_gaussian(sigma_u=3.0, sigma_v=1.0, size=13), terms=6)
        layer = ifd.IFDFilter2d(dec)
        layer(img, angle=angle, scale=1.5)
        layer(img[:, :2], angle=angle, scale=1.0)
        ifd.IFDFilter2d(dec, interpolation="quadratic")(img, angle=angle, scale=1.2)
        layer.prefilter(img, scale_range=(0.5, 2.0))
        layer.sample(torch.tensor([[[3.0, 4.0], [10.5, 7.0]]], dtype=dtype), angle=0.7, scale=1.0)
        noisy = (img + 0.1 * torch.randn(img.shape, generator=gen, dtype=dtype)).clamp(0, 1)
        ifd.denoise(torch.nn.functional.interpolate(noisy, size=(64, 64)))
    env = 0.2 + torch.rand(3, 16, 32, generator=gen)
    env[:, 4, 9] = 100.0
    shader = ifd.SphericalIFD(ifd.sphere.Lambert(0.4) + ifd.sphere.GGX(alpha=0.2), order=3, lights=8).prefilter(env)
    g = ifd.sphere.sphere_gbuffer(12, dtype=torch.float32)
    shader(g["normal"], g["view"], tangent=g["tangent"], mask=g["mask"])


@pytest.mark.filterwarnings("ignore::UserWarning")  # notes of the denoiser on tiny images
def test_warmup_leaves_nothing_for_the_first_calls_to_compile():
    seconds = ifd.warmup()
    assert set(seconds) == {"filtering float32", "filtering float64", "denoising float32", "denoising float64",
                            "shading"}
    after_warmup = kc.compiled_signatures()
    compiled = len(kc.compile_log())
    with torch.no_grad():
        _first_user_calls()
    assert kc.compiled_signatures() == after_warmup  # not even a load from the disk cache was needed
    assert len(kc.compile_log()) == compiled
    for kernel in ("torch_ifd._dct_shrink._shrink_rows", "torch_ifd._dct_shrink._shrink_rows_serial",
                   "torch_ifd.planar._lookup_numba._gather_image_kernel", "torch_ifd.sphere._residual_numba.detail_kernel"):
        assert after_warmup[kernel], kernel


def test_warmup_reports_progress_and_rejects_other_dtypes():
    seen = []
    ifd.warmup([torch.float32], progress=lambda i, n, name: seen.append((i, n, name)))
    assert seen == [(0, 3, "filtering float32"), (1, 3, "denoising float32"), (2, 3, "shading")]
    for bad in ((), (torch.float16,), ("float32",)):
        with pytest.raises(ValueError, match="dtypes"):
            ifd.warmup(bad)


def test_warmup_report_prints_each_step_and_the_cache(capsys):
    previous = kc.set_compile_notice(True)
    try:
        from torch_ifd._warmup import warmup_report

        assert warmup_report([torch.float64]) == 0
        assert kc.set_compile_notice(previous) is True  # restored after the report silenced it
    finally:
        kc.set_compile_notice(previous)
    lines = capsys.readouterr().err.splitlines()
    assert lines[:3] == ["[1/3] filtering float64 ...", "[2/3] denoising float64 ...", "[3/3] shading ..."]
    assert lines[3].startswith("compiled ") and "cache: " in lines[3] and len(lines) == 4


def test_compiling_since_is_none_between_compiles():
    assert kc.compiling_since() is None


def test_python_m_warmup_help():
    out = subprocess.run([sys.executable, "-m", "torch_ifd", "warmup", "--help"], cwd=ROOT, capture_output=True,
                         text=True, check=True, env=dict(os.environ, PYTHONPATH=str(ROOT)))
    assert "numba's disk cache" in out.stdout and "--dtype" in out.stdout
