"""Per-pixel language and DINO decoders (docs/method.md §3, §5)."""

from __future__ import annotations

import pytest
import torch

from ilov3splat_ns.fields.decoders import DecoderInputError, DinoDecoder, LanguageDecoder


def _num_params(module: torch.nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


def test_language_decoder_authors_layout():
    # Authors' settings: input 96 + 1 (scale), 3 hidden layers of 256, output 512.
    decoder = LanguageDecoder(code_dim=96)
    expected = (97 * 256 + 256) + 2 * (256 * 256 + 256) + (256 * 512 + 512)
    assert _num_params(decoder) == expected
    linears = [m for m in decoder.mlp if isinstance(m, torch.nn.Linear)]
    assert [(m.in_features, m.out_features) for m in linears] == [(97, 256), (256, 256), (256, 256), (256, 512)]


def test_language_decoder_scale_conditioned_unit_norm_and_shapes():
    torch.manual_seed(0)
    decoder = LanguageDecoder(code_dim=16, clip_dim=32, hidden_dim=64)
    code = torch.randn(50, 16)
    scale = torch.rand(50, 1) * 0.45 + 0.05
    out = decoder(code, scale)
    assert out.embedding.shape == (50, 32)
    assert out.scale is None
    torch.testing.assert_close(out.embedding.norm(dim=-1), torch.ones(50))


def test_language_decoder_scale_changes_output():
    torch.manual_seed(0)
    decoder = LanguageDecoder(code_dim=16, clip_dim=32, hidden_dim=64)
    code = torch.randn(20, 16)
    small = decoder(code, 0.05).embedding
    large = decoder(code, 0.5).embedding
    cosine = (small * large).sum(-1)
    assert (cosine < 1 - 1e-4).all()
    # a float scale is the same as a per-pixel tensor full of it
    torch.testing.assert_close(small, decoder(code, torch.full((20, 1), 0.05)).embedding)


def test_language_decoder_leading_dims_match_flat():
    torch.manual_seed(0)
    decoder = LanguageDecoder(code_dim=8, clip_dim=16, hidden_dim=32)
    code_image = torch.randn(4, 5, 8)
    scale_image = torch.rand(4, 5, 1)
    image = decoder(code_image, scale_image).embedding
    flat = decoder(code_image.reshape(20, 8), scale_image.reshape(20, 1)).embedding
    assert image.shape == (4, 5, 16)
    torch.testing.assert_close(image.reshape(20, 16), flat)


def test_language_decoder_predicts_scale_when_not_conditioned():
    torch.manual_seed(0)
    decoder = LanguageDecoder(code_dim=16, clip_dim=32, hidden_dim=64, num_hidden_layers=2, scale_conditioned=False)
    linears = [m for m in decoder.mlp if isinstance(m, torch.nn.Linear)]
    assert [(m.in_features, m.out_features) for m in linears] == [(16, 64), (64, 64), (64, 33)]
    code = torch.randn(30, 16, requires_grad=True)
    out = decoder(code)
    assert out.embedding.shape == (30, 32) and out.scale.shape == (30, 1)
    torch.testing.assert_close(out.embedding.norm(dim=-1), torch.ones(30))
    assert ((out.scale > 0) & (out.scale < 1)).all()
    # the scale head is the sigmoid of the last raw output channel
    torch.testing.assert_close(out.scale, torch.sigmoid(decoder.mlp(code)[:, 32:]))
    (out.embedding.sum() + out.scale.sum()).backward()
    assert code.grad is not None and code.grad.abs().sum() > 0


def test_language_decoder_bad_input():
    conditioned = LanguageDecoder(code_dim=8, clip_dim=16, hidden_dim=32)
    with pytest.raises(DecoderInputError, match="scale-conditioned"):
        conditioned(torch.randn(3, 8))
    with pytest.raises(DecoderInputError, match=r"LanguageDecoder input must be \[\.\.\., 8\], got \(3, 7\)"):
        conditioned(torch.randn(3, 7), 0.1)
    with pytest.raises(DecoderInputError, match="scale"):
        conditioned(torch.randn(3, 8), torch.rand(2, 1))
    free = LanguageDecoder(code_dim=8, clip_dim=16, hidden_dim=32, scale_conditioned=False)
    with pytest.raises(DecoderInputError, match="do not pass"):
        free(torch.randn(3, 8), 0.1)


def test_dino_decoder_shapes_and_fit():
    torch.manual_seed(0)
    decoder = DinoDecoder(in_dim=8, dino_dim=16, hidden_dim=64)
    assert _num_params(decoder) == (8 * 64 + 64) + (64 * 16 + 16)
    features = torch.randn(40, 8)
    assert decoder(features).shape == (40, 16)
    assert decoder(features.reshape(5, 8, 8)).shape == (5, 8, 16)
    with pytest.raises(DecoderInputError, match="DinoDecoder"):
        decoder(torch.randn(4, 9))
    # it can actually regress a fixed linear map of its input (loss drops by > 10x in 300 Adam steps)
    target = features @ torch.randn(8, 16)
    optimizer = torch.optim.Adam(decoder.parameters(), lr=1e-2)
    first = None
    for _ in range(300):
        loss = torch.nn.functional.mse_loss(decoder(features), target)
        first = loss.item() if first is None else first
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    assert loss.item() < first / 10
