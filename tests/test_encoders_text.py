"""MiniLM text encoder: normalised, cached, deterministic, and meaning-preserving."""

from __future__ import annotations

import pytest
import torch

from softnav.encoders.config import TextEncoderConfig
from softnav.encoders.text import TextEncoder, shared_text_encoder


@pytest.fixture(scope="module")
def encoder() -> TextEncoder:
    return TextEncoder()


def test_shape_and_norm(encoder: TextEncoder) -> None:
    emb = encoder.encode(["find the chair", "sink"])
    assert emb.shape == (2, 384)
    assert torch.allclose(emb.norm(dim=-1), torch.ones(2), atol=1e-5)


def test_cache_and_determinism(encoder: TextEncoder) -> None:
    encoder.clear_cache()
    a = encoder.encode(["chair", "bed", "chair"])
    assert encoder.cache_size() == 2
    assert torch.equal(a[0], a[2])
    # A string's embedding does not depend on what it was encoded with.
    fresh = TextEncoder()
    assert torch.equal(fresh.encode(["chair"])[0], a[0])


def test_similar_names_are_close(encoder: TextEncoder) -> None:
    chair, armchair, sink = encoder.encode(["chair", "armchair", "sink"])
    assert float(chair @ armchair) > float(chair @ sink) + 0.2


def test_token_features(encoder: TextEncoder) -> None:
    feats = encoder.encode_features(["bed", "find the toilet in the bathroom"])
    assert feats.states.shape[0] == 2 and feats.states.shape[2] == 384
    assert feats.mask[0].sum() < feats.mask[1].sum()
    assert torch.all(feats.states[0][~feats.mask[0]] == 0)
    assert torch.allclose(feats.pooled, encoder.encode(["bed", "find the toilet in the bathroom"]))


def test_bad_inputs(encoder: TextEncoder, tmp_path) -> None:
    with pytest.raises(TypeError, match="list of strings"):
        encoder.encode("chair")  # type: ignore[arg-type]
    with pytest.raises(FileNotFoundError, match="model_path"):
        TextEncoder(TextEncoderConfig(model_path=str(tmp_path)))


def test_one_shared_encoder_per_configuration() -> None:
    first = shared_text_encoder(TextEncoderConfig())
    assert shared_text_encoder(TextEncoderConfig()) is first
    assert shared_text_encoder(TextEncoderConfig(max_length=32)) is not first
