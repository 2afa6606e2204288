"""Visual stream: exactly 15 tokens per frame, a K-frame rolling buffer, reproducible weights."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from softnav.encoders.config import VisualConfig
from softnav.encoders.visual import FrameMemory, VisualMemory, VisualStream, preprocess_frames


@pytest.fixture(scope="module")
def stream() -> VisualStream:
    return VisualStream(VisualConfig(lm_width=64))


def _frames(n: int, h: int = 640, w: int = 360, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (n, h, w, 3), dtype=np.uint8)


def test_fifteen_tokens_per_frame(stream: VisualStream) -> None:
    tokens = stream.encode_frames(_frames(3))
    assert tokens.shape == (3, 15, 64)
    assert stream.tokens_per_frame == 15
    single = stream.encode_frames(_frames(1)[0])
    assert single.shape == (1, 15, 64)


def test_other_sizes_still_fifteen() -> None:
    odd = VisualStream(VisualConfig(lm_width=32, image_height=120, image_width=72))  # 15x9 patch grid
    assert odd.encode_frames(_frames(1, 300, 200)).shape == (1, 15, 32)


def test_frames_differ_and_are_deterministic(stream: VisualStream) -> None:
    frames = _frames(2)
    a = stream.encode_frames(frames)
    assert not torch.allclose(a[0], a[1])
    again = VisualStream(VisualConfig(lm_width=64))
    assert torch.equal(again.encode_frames(frames), a)
    other_seed = VisualStream(VisualConfig(lm_width=64, seed=1))
    assert not torch.allclose(other_seed.encode_frames(frames), a)


def test_frozen(stream: VisualStream) -> None:
    assert not any(p.requires_grad for p in stream.parameters())


def test_preprocess_normalises() -> None:
    white = np.full((1, 64, 32, 3), 255, np.uint8)
    x = preprocess_frames(white, 32, 16)
    assert x.shape == (1, 3, 32, 16)
    assert torch.allclose(
        x[0, :, 0, 0], (1 - torch.tensor([0.485, 0.456, 0.406])) / torch.tensor([0.229, 0.224, 0.225])
    )
    with pytest.raises(ValueError, match="uint8"):
        preprocess_frames(white.astype(np.float32), 32, 16)
    with pytest.raises(ValueError, match="RGB"):
        preprocess_frames(np.zeros((4, 4), np.uint8), 32, 16)


def test_memory_caps_at_k(stream: VisualStream) -> None:
    memory = VisualMemory(16)
    tokens = stream.encode_frames(_frames(20, 64, 36))
    for i in range(20):
        memory.push(tokens[i])
        assert len(memory) == min(i + 1, 16)
    held = memory.tokens()
    assert held.shape == (240, 64)
    assert torch.equal(held[:15], tokens[4])  # oldest kept frame first
    assert torch.equal(held[-15:], tokens[19])
    memory.reset()
    assert len(memory) == 0
    with pytest.raises(ValueError, match="empty"):
        memory.tokens()
    with pytest.raises(ValueError, match="N_v, D"):
        memory.push(torch.zeros(15))


def test_save_load_round_trip(stream: VisualStream, tmp_path) -> None:
    stream.save_pretrained(tmp_path)
    loaded = VisualStream.from_pretrained(tmp_path)
    frames = _frames(1, seed=3)
    assert torch.equal(loaded.encode_frames(frames), stream.encode_frames(frames))
    with pytest.raises(FileNotFoundError, match="lacks"):
        VisualStream.from_pretrained(tmp_path / "nowhere")


def test_local_backbone_path(tmp_path) -> None:
    from transformers import DINOv3ViTConfig, DINOv3ViTModel

    torch.manual_seed(0)
    backbone = DINOv3ViTModel(
        DINOv3ViTConfig(hidden_size=32, num_hidden_layers=1, num_attention_heads=2, intermediate_size=64,
                        patch_size=8, num_register_tokens=4)
    )  # fmt: skip
    backbone.save_pretrained(tmp_path / "dino")
    cfg = VisualConfig(backbone_path=str(tmp_path / "dino"), lm_width=48)
    stream = VisualStream(cfg)
    assert stream.n_prefix == 5  # CLS + 4 registers dropped
    frames = _frames(1, seed=5)
    tokens = stream.encode_frames(frames)
    assert tokens.shape == (1, 15, 48)
    stream.save_pretrained(tmp_path / "stream")
    from safetensors.torch import load_file

    saved = load_file(str(tmp_path / "stream" / "visual.safetensors"))
    assert not any(k.startswith("backbone.") for k in saved)  # the local checkpoint is not copied
    assert torch.equal(VisualStream.from_pretrained(tmp_path / "stream").encode_frames(frames), tokens)
    with pytest.raises(FileNotFoundError, match="backbone_path"):
        VisualStream(VisualConfig(backbone_path=str(tmp_path / "none")))


def test_frame_memory_encodes_only_what_it_keeps_and_matches_eager_encoding() -> None:
    stream = VisualStream(VisualConfig(memory_frames=3))
    frames = np.random.default_rng(0).integers(0, 256, size=(5, 64, 48, 3), dtype=np.uint8)
    lazy = FrameMemory(stream, capacity=3)
    assert lazy.tokens() is None
    for frame in frames:
        lazy.add(frame)
    assert lazy.flush() == 3  # the two oldest frames left the memory unencoded
    assert lazy.flush() == 0
    eager = VisualMemory(3)
    for frame in frames:
        eager.push(stream.encode_frames(frame)[0])
    torch.testing.assert_close(lazy.tokens(), eager.tokens(), rtol=1e-4, atol=1e-5)
    with pytest.raises(ValueError, match="uint8"):
        lazy.add(frames[0].astype(np.float32))
    lazy.reset()
    assert lazy.tokens() is None
