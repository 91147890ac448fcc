"""Input validation shared by every public entry point.

Each helper raises ``TypeError`` (wrong kind of object or dtype) or ``ValueError`` (wrong shape,
range or value) with a message that names the argument, what was expected and what was given.
Bare ``assert`` is never used for user input: it disappears under ``python -O``.
"""
from __future__ import annotations

import math
from numbers import Integral, Real
from typing import Optional, Sequence, Union

import torch

from ._backends import is_compiling, needs_autograd

__all__ = [
    "check_tensor",
    "check_image",
    "check_floating",
    "check_finite",
    "check_int",
    "check_real",
    "check_scalar_or_map",
    "check_dtype",
    "shares_memory",
    "check_writable_out",
    "check_filter_scale",
    "MAX_FILTER_SCALE",
]

#: the largest filter ``scale`` (a multiplier of the filter's lengths): a filter 1e15 times its
#: canonical size is far wider than any image, and beyond about 1e20 the scale space's sizes and
#: slice indices no longer fit integers
MAX_FILTER_SCALE = 1e15


def _describe(x: object) -> str:
    if isinstance(x, torch.Tensor):
        return f"tensor of shape {tuple(x.shape)}, dtype {x.dtype}, device {x.device}"
    if hasattr(x, "shape") and hasattr(x, "dtype"):  # numpy and other arrays: never their whole repr
        return f"{type(x).__module__.split('.')[0]}.{type(x).__name__} of shape {tuple(x.shape)}, dtype {x.dtype}"
    if isinstance(x, (list, tuple)):
        return f"{type(x).__name__} of length {len(x)}"
    text = repr(x)
    return f"{type(x).__name__} {text if len(text) <= 80 else text[:77] + '...'}"


def check_tensor(x: object, name: str) -> torch.Tensor:
    """Raise ``TypeError`` unless ``x`` is a ``torch.Tensor``."""
    if not isinstance(x, torch.Tensor):
        raise TypeError(f"{name} must be a torch.Tensor, got {_describe(x)}")
    return x


def check_floating(x: torch.Tensor, name: str) -> torch.Tensor:
    """Raise ``TypeError`` unless ``x`` has a floating dtype (float16/32/64, bfloat16)."""
    check_tensor(x, name)
    if not x.is_floating_point():
        raise TypeError(
            f"{name} must have a floating dtype (float32 or float64), got {x.dtype}; "
            f"convert it first, e.g. {name}.float() / 255"
        )
    return x


def check_finite(x: torch.Tensor, name: str) -> torch.Tensor:
    """Raise ``ValueError`` if ``x`` holds NaN or infinite values (skipped while ``torch.compile`` traces)."""
    if is_compiling():  # a host sync, and a graph break
        return x
    if x.device.type == "meta":
        raise ValueError(f"{name} is on the meta device: it holds no values to check or compute with")
    if x.is_floating_point() and x.numel():
        # min and max propagate NaN and reach +-Inf: one pass without temporaries, where
        # isfinite(x) materialises |x| and two masks (1.8 GB for a 16384^2 float32 map)
        lo, hi = torch.aminmax(x)
        finite = bool(torch.isfinite(lo) & torch.isfinite(hi))
    else:
        finite = bool(torch.isfinite(x).all())
    if not finite:
        bad = int((~torch.isfinite(x)).sum())
        raise ValueError(f"{name} must be finite, but {bad} of its {x.numel()} values are NaN or Inf")
    return x


def check_image(x: object, name: str = "input", finite: bool = False) -> torch.Tensor:
    """Validate a ``(B, C, H, W)`` floating image tensor."""
    check_floating(check_tensor(x, name), name)
    if x.dim() != 4:
        raise ValueError(f"{name} must have shape (B, C, H, W), got shape {tuple(x.shape)}")
    if min(x.shape) < 1:
        raise ValueError(f"{name} must not be empty, got shape {tuple(x.shape)}")
    if finite:
        check_finite(x, name)
    return x


def check_int(x: object, name: str, minimum: Optional[int] = None, maximum: Optional[int] = None) -> int:
    """Validate an integer within ``[minimum, maximum]``, returned as a Python ``int``.

    Python ints, numpy integers (``np.int64``...) and one-element integer tensors are accepted;
    bools (Python, numpy or tensor) are rejected.
    """
    if isinstance(x, torch.Tensor):
        if x.numel() == 1 and not (x.is_floating_point() or x.is_complex() or x.dtype == torch.bool):
            x = int(x)
        else:
            raise TypeError(f"{name} must be an int, got {_describe(x)}")
    elif isinstance(x, Integral) and not isinstance(x, bool) and type(x).__name__ != "bool_":
        x = int(x)  # numpy integers register as numbers.Integral
    else:
        raise TypeError(f"{name} must be an int, got {_describe(x)}")
    if minimum is not None and x < minimum:
        raise ValueError(f"{name} must be >= {minimum}, got {x}")
    if maximum is not None and x > maximum:
        raise ValueError(f"{name} must be <= {maximum}, got {x}")
    return x


def check_real(
    x: object,
    name: str,
    minimum: Optional[float] = None,
    maximum: Optional[float] = None,
    strict_minimum: bool = False,
) -> float:
    """Validate a finite real number within a range (``strict_minimum`` makes the bound exclusive)."""
    if isinstance(x, bool) or type(x).__name__ == "bool_" or not isinstance(x, Real):
        if isinstance(x, torch.Tensor) and x.numel() == 1 and not (x.is_complex() or x.dtype == torch.bool):
            x = float(x)
        else:
            raise TypeError(f"{name} must be a real number, got {_describe(x)}")
    x = float(x)
    if not math.isfinite(x):
        raise ValueError(f"{name} must be finite, got {x}")
    if minimum is not None:
        if strict_minimum and x <= minimum:
            raise ValueError(f"{name} must be > {minimum}, got {x}")
        if not strict_minimum and x < minimum:
            raise ValueError(f"{name} must be >= {minimum}, got {x}")
    if maximum is not None and x > maximum:
        raise ValueError(f"{name} must be <= {maximum}, got {x}")
    return x


def check_scalar_or_map(
    value: object,
    name: str,
    image: torch.Tensor,
    positive: bool = False,
    spatial: Optional[Sequence[int]] = None,
) -> Union[float, torch.Tensor]:
    """Validate a per-pixel parameter given as a float or a ``(B, 1, H, W)`` map.

    ``B`` may be 1 (broadcast over the batch). ``spatial`` overrides the expected ``(H, W)``
    (the image's by default). Returns a Python float or a tensor on the image's device and dtype.
    A 0-dim tensor becomes a float, unless it needs a derivative (an ``nn.Parameter``, a dual
    tensor) or dynamo traces: then it becomes a ``(1, 1, H, W)`` map, so the gradient flows.
    Data-dependent checks (finite, positive) are skipped while ``torch.compile`` traces.
    """
    B = image.shape[0]
    H, W = (image.shape[-2], image.shape[-1]) if spatial is None else tuple(spatial)
    if isinstance(value, torch.Tensor) and value.dim() == 0:
        if needs_autograd([value]) or is_compiling():
            check_floating(value, name)
            value = value.to(device=image.device).reshape(1, 1, 1, 1).expand(1, 1, H, W)
        else:
            value = float(value)
    if isinstance(value, torch.Tensor):
        check_floating(value, name)
        if value.dim() != 4 or value.shape[1] != 1 or value.shape[0] not in (1, B) or tuple(value.shape[-2:]) != (H, W):
            raise ValueError(
                f"{name} must be a float or a map of shape ({B}, 1, {H}, {W}) (batch 1 broadcasts), "
                f"got shape {tuple(value.shape)}"
            )
        if value.device != image.device:
            raise ValueError(f"{name} is on device {value.device} but the input is on {image.device}")
        check_finite(value, name)
        if positive and not is_compiling() and value.numel() and float(value.detach().min()) <= 0:  # no full-size mask
            raise ValueError(f"{name} must be > 0 everywhere, got minimum {float(value.min()):g}")
        return value.to(image.dtype)
    v = check_real(value, name, minimum=0.0 if positive else None, strict_minimum=positive)
    return v


#: floating dtypes a result may be asked for
_FLOATING_DTYPES = (torch.float16, torch.bfloat16, torch.float32, torch.float64)


def check_dtype(dtype: object, name: str = "dtype") -> torch.dtype:
    """Validate a floating ``torch.dtype`` (float16, bfloat16, float32, float64).

    Strings (``'float32'``) and integer dtypes are refused with a ``TypeError``: an integer
    result would round the values of a kernel or an image to 0 and 1.
    """
    if not isinstance(dtype, torch.dtype):
        hint = f" (did you mean torch.{dtype}?)" if isinstance(dtype, str) and isinstance(getattr(torch, dtype, None), torch.dtype) else ""
        raise TypeError(f"{name} must be a floating torch.dtype such as torch.float32, got {_describe(dtype)}{hint}")
    if dtype not in _FLOATING_DTYPES:
        raise TypeError(f"{name} must be a floating dtype (float16, bfloat16, float32 or float64), got {dtype}")
    return dtype


def shares_memory(a: object, b: object) -> bool:
    """Whether tensors ``a`` and ``b`` may read or write the same bytes (their address ranges
    intersect; views of one storage, and tensors over one numpy buffer, are both caught).

    ``torch`` has no public overlap test; this one is conservative for strided views that
    interleave without touching (e.g. the even and odd columns of one array count as shared).
    """
    if not (isinstance(a, torch.Tensor) and isinstance(b, torch.Tensor)) or a.numel() == 0 or b.numel() == 0:
        return False
    if a.device != b.device or a.device.type == "meta":
        return False

    def extent(t: torch.Tensor):
        start = t.data_ptr()
        last = sum((n - 1) * abs(st) for n, st in zip(t.shape, t.stride()))
        return start, start + (last + 1) * t.element_size()

    (a0, a1), (b0, b1) = extent(a), extent(b)
    return a0 < b1 and b0 < a1



def check_writable_out(out: object, name: str = "out") -> torch.Tensor:
    """Validate a tensor a result is written into: a tensor that needs no gradient and whose elements
    are distinct memory (not an ``expand``-ed view with stride 0), so the write cannot fail, or
    silently sum, after all the work."""
    check_tensor(out, name)
    if out.requires_grad:
        raise ValueError(f"{name} must not require grad (a result is written into it in place), got a tensor "
                         f"with requires_grad=True; pass {name}.detach() or leave {name} out to get a differentiable result")
    if any(stride == 0 and size > 1 for size, stride in zip(out.shape, out.stride())):
        raise ValueError(f"{name} must not be an expanded view (stride 0 along a dimension of size > 1: its elements "
                         f"share memory), got shape {tuple(out.shape)} with strides {tuple(out.stride())}; "
                         f"pass a tensor of its own, e.g. {name}.clone()")
    return out


def check_filter_scale(scale: object, name: str = "scale") -> object:
    """Raise ``ValueError`` when a filter scale (a float, a ``(min, max)`` pair or a map, already
    checked finite and positive) exceeds :data:`MAX_FILTER_SCALE`; returns ``scale``."""
    if is_compiling():
        return scale
    if isinstance(scale, torch.Tensor):
        top = float(scale.detach().max()) if scale.numel() else 0.0
    elif isinstance(scale, (tuple, list)):
        top = max(float(v) for v in scale) if scale else 0.0
    else:
        top = float(scale)
    if top > MAX_FILTER_SCALE:
        raise ValueError(f"{name} must be <= {MAX_FILTER_SCALE:g} (a filter that many times its own size is wider "
                         f"than any image; larger scales overflow the scale space), got {top:g}")
    return scale
