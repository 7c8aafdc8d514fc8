"""The positional encoding gamma: its values, and fp32 under every autocast."""

import numpy as np
import pytest
import torch

import nerf_single as ns
from conftest import PRECISIONS


def test_positional_encoding_values():
    x = torch.tensor([[0.3, -1.2, 2.0], [1e-3, 0.0, -3.9]])
    L = 4
    enc = ns.positional_encoding(x, L)
    assert enc.shape == (2, 3 + 6 * L)
    assert torch.equal(enc[:, :3], x)
    for k in range(L):
        block = enc[:, 3 + 6 * k : 3 + 6 * (k + 1)]
        torch.testing.assert_close(block[:, :3], torch.sin(2.0**k * x))
        torch.testing.assert_close(block[:, 3:], torch.cos(2.0**k * x))


def test_positional_encoding_zero_frequencies_is_identity():
    x = torch.randn(5, 3)
    assert torch.equal(ns.positional_encoding(x, 0), x)


def encoding_float64(x, L):
    x = np.asarray(x, dtype=np.float64)
    xf = x[..., None, :] * (2.0 ** np.arange(L))[:, None]
    return np.concatenate([x, np.stack([np.sin(xf), np.cos(xf)], -2).reshape(*x.shape[:-1], -1)], -1)


@pytest.mark.parametrize("precision", PRECISIONS)
def test_far_points_encoding_under_autocast_matches_fp32(precision):
    """|x| ~ 1e3 at L = 10: 2^9 x ~ 5e5. Under autocast the encoding is the fp32 one, and
    that is within 1e-6 of float64; the same product in bf16 is off by O(1)."""
    device, dtype = precision
    x = (torch.rand(500, 3, generator=torch.Generator().manual_seed(0)) * 2 - 1) * 1e3
    ref = encoding_float64(x.numpy(), 10)
    fp32 = ns.positional_encoding(x.to(device), 10)
    assert np.abs(fp32.cpu().double().numpy() - ref).max() < 1e-6
    with ns.autocast(torch.device(device), dtype):
        enc = ns.positional_encoding(x.to(device), 10)
        # inputs already in low precision are encoded in fp32 too, not in their own dtype
        x_low = x.to(device, dtype or torch.float32)
        enc_low = ns.positional_encoding(x_low, 10)
    assert enc.dtype == enc_low.dtype == torch.float32
    assert torch.equal(enc, fp32)
    assert np.abs(enc_low.cpu().double().numpy() - encoding_float64(x_low.cpu().double().numpy(), 10)).max() < 1e-6
    bf16 = torch.sin(x.bfloat16() * 2.0**9).double().numpy()
    assert np.abs(bf16 - ref[:, 3 + 6 * 9 : 6 + 6 * 9]).max() > 0.5
