"""2D isotropic filter decomposition: analytic kernels, decomposition, prefiltering and filtering."""
from .filter import IFDFilter2d, PrefilteredStack, filter_prefiltered, ifd_filter2d, prefilter_stack, sample_prefiltered
from .prefilter import gaussian_blur, gaussian_stack

__all__ = [
    "IFDFilter2d",
    "ifd_filter2d",
    "PrefilteredStack",
    "prefilter_stack",
    "filter_prefiltered",
    "sample_prefiltered",
    "gaussian_blur",
    "gaussian_stack",
]

try:  # TEMPORARY while the decomposition modules are being written (removed before landing)
    from .kernels import *  # noqa: F401,F403
    from .kernels import __all__ as _k_all
    from .decompose import *  # noqa: F401,F403
    from .decompose import __all__ as _d_all

    __all__ += [*_k_all, *_d_all]
except ImportError:
    pass
