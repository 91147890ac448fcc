"""torch_ifd: fast spatially varying, anisotropic filtering by Isotropic Filter Decomposition.

A complex filter is written as a weighted sum of displaced isotropic kernels; the signal is
prefiltered once with a few isotropic kernels, and every filtered value is then a handful of
lookups into that prefiltered stack, whatever the filter's size, orientation or shape.

Subpackages
-----------
planar   : 2D images (``decompose2d``, ``IFDFilter2d``, analytic kernels, filter families)
sphere   : spherical IFD with rotated zonal harmonics (``SphericalIFD``, BRDFs, environment maps)
"""
from ._version import __version__
from .planar import *  # noqa: F401,F403  (re-exported below through __all__)
from .planar import __all__ as _planar_all

from . import sphere
from .sphere import SphericalIFD, read_envmap, spherical_ifd, write_envmap
from . import derivatives
from .decomposition_cache import cached_decomposition
from .derivatives import eigen2x2, gaussian_kernels1d, hessian, ifd_hessian, structure_tensor
from .smoothing import AnisotropicSmoothing, anisotropic_smooth, estimate_noise_sigma

__all__ = ["__version__", *_planar_all, "sphere", "SphericalIFD", "spherical_ifd", "read_envmap", "write_envmap",
           "hessian", "ifd_hessian", "anisotropic_smooth", "AnisotropicSmoothing", "derivatives", "structure_tensor",
           "eigen2x2", "gaussian_kernels1d", "estimate_noise_sigma", "cached_decomposition"]
