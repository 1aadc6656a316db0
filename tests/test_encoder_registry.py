"""The text-encoder registry: specs know no kind, the registry maps kinds to classes, and a new kind is one class
plus one entry."""

from __future__ import annotations

import subprocess
import sys

import pytest
import torch

from ilov3splat_ns.encoders import registry
from ilov3splat_ns.encoders.base import TextEncoderError, TextEncoderSpec
from ilov3splat_ns.encoders.clip import clip_text_encoder_spec
from ilov3splat_ns.encoders.oracle import OracleTextEncoder, oracle_text_encoder_spec
from ilov3splat_ns.encoders.registry import build_text_encoder


def test_manifest_json_of_both_kinds_is_unchanged() -> None:
    # The keys and values caches written before the registry hold; they must read back to equal specs.
    clip = {
        "kind": "clip",
        "dim": 512,
        "model": "ViT-B-16",
        "pretrained": "laion2b_s34b_b88k",
        "random_weights_seed": None,
    }
    oracle = {"kind": "oracle", "dim": 48, "model": "oracle-category-hash-v1", "seed": 7, "categories": ["mug", "cup"]}
    for data in (clip, oracle):
        spec = TextEncoderSpec.from_json(data, "manifest.json")
        assert spec.to_json() == data
        assert TextEncoderSpec.from_json(spec.to_json(), "x") == spec
    assert clip_text_encoder_spec("ViT-B-16", "laion2b_s34b_b88k", False, 0).to_json() == clip
    assert oracle_text_encoder_spec(("mug", "cup"), 48, 7).to_json() == oracle


def test_oracle_spec_builds_its_encoder_and_checks_its_settings() -> None:
    spec = oracle_text_encoder_spec(("red ball", "table"), 16, 3)
    encoder = build_text_encoder(spec)
    assert isinstance(encoder, OracleTextEncoder) and encoder.embedding_dim == 16 and encoder.seed == 3
    assert torch.allclose(
        encoder.encode_text(["table"])[0], OracleTextEncoder(("red ball", "table"), 16, 3).encode_text(["table"])[0]
    )
    bad = TextEncoderSpec.make("oracle", 16, "oracle-category-hash-v1", seed=0, categories=(1, 2))
    with pytest.raises(TextEncoderError, match="'categories' must be a list of strings"):
        build_text_encoder(bad)


def test_unknown_kind_is_one_line_naming_the_known_ones() -> None:
    spec = TextEncoderSpec.from_json({"kind": "siglip", "dim": 8, "model": "x"}, "manifest.json")
    with pytest.raises(TextEncoderError, match=r"unknown text encoder kind 'siglip' \(known: clip, oracle\)"):
        build_text_encoder(spec)
    with pytest.raises(TextEncoderError, match="manifest.json: 'text_encoder' must be an object with a 'kind'"):
        TextEncoderSpec.from_json({"dim": 8}, "manifest.json")


class ConstantEncoder:
    """A new kind, defined outside the package: every text embeds to the first axis."""

    def __init__(self, dim: int) -> None:
        self.embedding_dim = dim

    @classmethod
    def from_spec(cls, spec, device=None, weights=None) -> "ConstantEncoder":
        return cls(spec.dim + spec.setting("extra_dims", 0))

    def encode_text(self, texts):
        out = torch.zeros(len(texts), self.embedding_dim)
        out[:, 0] = 1
        return out


def test_a_new_kind_is_one_class_and_one_entry(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(registry.TEXT_ENCODERS, "constant", f"{__name__}:ConstantEncoder")
    spec = TextEncoderSpec.make("constant", 4, "c")
    assert build_text_encoder(spec).encode_text(["a", "b"]).tolist() == [[1, 0, 0, 0]] * 2
    assert "constant text encoder c (4-d)" == spec.describe()
    # The record is checked against the built encoder: a width that disagrees is refused in one line.
    with pytest.raises(TextEncoderError, match="embeds in 6 dimensions, the record says 4; rebuild the cache"):
        build_text_encoder(TextEncoderSpec.make("constant", 4, "c", extra_dims=2))


@pytest.mark.slow
def test_reading_a_spec_imports_no_encoder_module() -> None:
    code = (
        "import sys; from ilov3splat_ns.encoders.base import TextEncoderSpec; import ilov3splat_ns.encoders.registry;"
        "TextEncoderSpec.from_json({'kind': 'clip', 'dim': 4}, 'x');"
        "print(sorted(m for m in sys.modules if m.startswith('ilov3splat_ns.encoders.')))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "['ilov3splat_ns.encoders.base', 'ilov3splat_ns.encoders.registry']"
