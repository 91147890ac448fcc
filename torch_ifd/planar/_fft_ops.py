"""The Fourier-domain Gaussian blurs of the prefilter as ``torch.library`` custom ops.

Inductor generates no code for complex tensors (it falls back and warns, once per process), so
while dynamo traces the prefilter's FFT blurs run as an op of their own, ``torch_ifd::fft_blurs``,
whose inputs and outputs are real. A sampled Gaussian embedded circularly is real and even, so its
transfer function is real and even and the blur is a symmetric operator, its own adjoint: the
gradient is ``torch_ifd::fft_blurs_adjoint`` (the blurs again, summed), whose own gradient is the
blurs. :func:`fft_transfer` is also the eager prefilter's transfer function.
"""
from __future__ import annotations

from typing import List

import torch

from .._kernels1d import gaussian_kernel1d

__all__ = ["fft_transfer", "fft_blurs", "fft_blurs_adjoint"]


def fft_transfer(sigma: float, n: int, dtype, device) -> torch.Tensor:
    """DFT (length ``n``) of the circularly embedded sampled Gaussian: the same operator as a
    separable blur on a domain padded by at least the kernel radius."""
    k = gaussian_kernel1d(sigma, torch.float64)
    r = k.numel() // 2
    emb = torch.zeros(n, dtype=torch.float64)
    emb[: r + 1] = k[r:]
    emb[n - r:] = k[:r]
    return torch.fft.fft(emb).real.to(dtype=dtype, device=device)


def _transfer2d(sigma: float, like: torch.Tensor) -> torch.Tensor:
    Hp, Wp = like.shape[-2:]
    ty = fft_transfer(sigma, Hp, like.dtype, like.device)
    tx = fft_transfer(sigma, Wp, like.dtype, like.device)[: Wp // 2 + 1]
    return ty[:, None] * tx[None, :]


@torch.library.custom_op("torch_ifd::fft_blurs", mutates_args=())
def fft_blurs(x: torch.Tensor, sigmas: List[float]) -> torch.Tensor:
    """Circular Gaussian blurs of ``x`` ``(N, Hp, Wp)``, one per sigma -> ``(J, N, Hp, Wp)``, one forward FFT."""
    spec = torch.fft.rfft2(x)
    return torch.stack([torch.fft.irfft2(spec * _transfer2d(s, x), s=x.shape[-2:]) for s in sigmas])


@fft_blurs.register_fake
def _fft_blurs_fake(x, sigmas):
    return x.new_empty(len(sigmas), *x.shape)


@torch.library.custom_op("torch_ifd::fft_blurs_adjoint", mutates_args=())
def fft_blurs_adjoint(grad: torch.Tensor, sigmas: List[float]) -> torch.Tensor:
    """The adjoint of :func:`fft_blurs`: ``sum_j blur_j(grad[j])`` -> ``(N, Hp, Wp)``."""
    out = None
    for g, s in zip(grad.unbind(0), sigmas):
        y = torch.fft.irfft2(torch.fft.rfft2(g) * _transfer2d(s, g), s=g.shape[-2:])
        out = y if out is None else out + y
    return out


@fft_blurs_adjoint.register_fake
def _fft_blurs_adjoint_fake(grad, sigmas):
    return grad.new_empty(grad.shape[1:])


def _setup(ctx, inputs, output):
    ctx.sigmas = inputs[1]


def _blurs_backward(ctx, grad):
    return fft_blurs_adjoint(grad.contiguous(), ctx.sigmas), None


def _adjoint_backward(ctx, grad):
    return fft_blurs(grad.contiguous(), ctx.sigmas), None


fft_blurs.register_autograd(_blurs_backward, setup_context=_setup)
fft_blurs_adjoint.register_autograd(_adjoint_backward, setup_context=_setup)
