"""Tests of torch_ifd.colour: the opponent space is orthonormal and keeps gray on the luminance axis."""
import torch

from torch_ifd import colour as dn


def test_opponent_matrix_is_orthonormal_and_keeps_gray_on_luminance():
    M = dn.opponent_matrix()
    assert torch.allclose(M @ M.T, torch.eye(3, dtype=M.dtype), atol=1e-15)
    gray = torch.full((1, 3, 4, 5), 0.4, dtype=torch.float64)
    opp = dn.to_opponent(gray)
    assert torch.allclose(opp[:, 1:], torch.zeros_like(opp[:, 1:]), atol=1e-15)
    assert torch.allclose(dn.from_opponent(opp), gray, atol=1e-15)
