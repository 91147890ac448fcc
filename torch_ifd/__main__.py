"""``python -m torch_ifd`` runs the ``torch-ifd`` command line; ``python -m torch_ifd warmup``
compiles the CPU kernels ahead (:func:`torch_ifd.warmup`), e.g. while building a container image."""
import sys


def _warmup_main(argv) -> int:
    import argparse

    ap = argparse.ArgumentParser(prog="python -m torch_ifd warmup",
                                 description="Compile every CPU kernel into numba's disk cache now, so that the "
                                             "first real call does not wait for the compiler.")
    ap.add_argument("--dtype", choices=("float32", "float64", "both"), default="both",
                    help="image dtypes to compile the planar and denoising kernels for (default: both)")
    args = ap.parse_args(argv)
    import torch

    from ._kernel_cache import cache_directories, compile_log, set_compile_notice
    from ._warmup import warmup

    set_compile_notice(False)  # this command prints its own progress
    dtypes = {"float32": (torch.float32,), "float64": (torch.float64,), "both": (torch.float32, torch.float64)}
    seconds = warmup(dtypes[args.dtype], progress=lambda i, n, name: print(f"[{i + 1}/{n}] {name} ...",
                                                                           file=sys.stderr, flush=True))
    compiled = compile_log()
    print(f"compiled {len(compiled)} kernels in {sum(s for _, s in compiled):.1f} s "
          f"(warmup {sum(seconds.values()):.1f} s); cache: {', '.join(cache_directories())}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    if sys.argv[1:2] == ["warmup"]:
        sys.exit(_warmup_main(sys.argv[2:]))
    from .cli import main

    sys.exit(main())
