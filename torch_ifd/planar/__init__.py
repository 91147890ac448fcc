"""2D isotropic filter decomposition: analytic kernels, decomposition, prefiltering and filtering."""
from .decompose import *  # noqa: F401,F403
from .decompose import __all__ as _decompose_all
from .filter import IFDFilter2d, PrefilteredStack, filter_prefiltered, ifd_filter2d, prefilter_stack, sample_prefiltered
from .kernels import *  # noqa: F401,F403
from .kernels import __all__ as _kernels_all
from .prefilter import gaussian_blur, gaussian_stack
from .reference import anisotropic_gaussian_fn, exact_filter2d, gaussian_derivative_fn, kernel_fn_from_tensor

__all__ = [
    *_kernels_all,
    *_decompose_all,
    "IFDFilter2d",
    "ifd_filter2d",
    "PrefilteredStack",
    "prefilter_stack",
    "filter_prefiltered",
    "sample_prefiltered",
    "gaussian_blur",
    "gaussian_stack",
    "exact_filter2d",
    "anisotropic_gaussian_fn",
    "gaussian_derivative_fn",
    "kernel_fn_from_tensor",
]
