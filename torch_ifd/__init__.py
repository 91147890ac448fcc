"""torch_ifd: fast spatially varying, anisotropic filtering by Isotropic Filter Decomposition.

A complex filter is written as a weighted sum of displaced isotropic kernels; the signal is
prefiltered once with a few isotropic kernels, and every filtered value is then a handful of
lookups into that prefiltered stack, whatever the filter's size, orientation or shape.

Subpackages
-----------
planar   : 2D images (``decompose2d``, ``IFDFilter2d``, analytic kernels, filter families)
sphere   : spherical IFD with rotated zonal harmonics (``SphericalIFD``, BRDFs, environment maps)

The public names are imported on first use (PEP 562 ``__getattr__``): ``import torch_ifd`` alone
does not import torch or numba, so the ``torch-ifd`` command starts in a fraction of a second.
"""
from ._version import __version__


def _public_names() -> dict:
    """Import the subpackages and return every public name of the package (the former eager imports)."""
    from . import derivatives, planar, sphere
    from .planar import __all__ as planar_all
    from .sphere import SphericalIFD, read_envmap, spherical_ifd, write_envmap
    from .decomposition_cache import cached_decomposition
    from .derivatives import eigen2x2, gaussian_kernels1d, hessian, ifd_hessian, structure_tensor
    from .smoothing import AnisotropicSmoothing, anisotropic_smooth
    from .noise import NoiseModel, estimate_noise, estimate_noise_sigma
    from . import noise
    from .denoising import Denoiser, denoise
    from . import distributed, transforms
    from .transforms import DenoiseTransform, IFDTransform, PrefilteredLookup
    from ._warmup import warmup

    names = {n: getattr(planar, n) for n in planar_all}
    names.update(sphere=sphere, SphericalIFD=SphericalIFD, spherical_ifd=spherical_ifd, read_envmap=read_envmap,
                 write_envmap=write_envmap, hessian=hessian, ifd_hessian=ifd_hessian,
                 anisotropic_smooth=anisotropic_smooth, AnisotropicSmoothing=AnisotropicSmoothing,
                 denoise=denoise, Denoiser=Denoiser, derivatives=derivatives, structure_tensor=structure_tensor,
                 eigen2x2=eigen2x2, gaussian_kernels1d=gaussian_kernels1d, estimate_noise_sigma=estimate_noise_sigma,
                 noise=noise, NoiseModel=NoiseModel, estimate_noise=estimate_noise,
                 cached_decomposition=cached_decomposition, transforms=transforms, distributed=distributed,
                 IFDTransform=IFDTransform, DenoiseTransform=DenoiseTransform, PrefilteredLookup=PrefilteredLookup,
                 warmup=warmup)
    names["__all__"] = ["__version__", *names]
    return names


def __getattr__(name: str):
    if name.startswith("__") and name != "__all__":
        raise AttributeError(name)
    namespace = globals()
    if not namespace.get("_loaded"):
        namespace["_loaded"] = True
        namespace.update(_public_names())
    if name in namespace:
        return namespace[name]
    raise AttributeError(f"module 'torch_ifd' has no attribute {name!r}")


def __dir__():
    return sorted(set(globals()) | set(__getattr__("__all__")))
