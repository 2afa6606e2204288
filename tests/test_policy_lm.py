"""LM backends: LoRA only on the language model, rotary state, and save/load round trips."""

import re

import pytest
import torch
from transformers import DINOv3ViTConfig, DINOv3ViTModel, Qwen2_5_VLForConditionalGeneration

from softnav.policy.config import LMConfig, LoRAConfig
from softnav.policy.lm import (
    apply_lora,
    build_lm,
    build_tiny_lm,
    build_tokenizer,
    decoder_prefix,
    lm_forward,
    load_lora,
    load_paper_lm,
    lora_target_regex,
    tiny_qwen2_5_vl_config,
)

TARGETS = ["q_proj", "v_proj", "up_proj", "down_proj"]


def tiny_vl() -> Qwen2_5_VLForConditionalGeneration:
    torch.manual_seed(0)
    return Qwen2_5_VLForConditionalGeneration(tiny_qwen2_5_vl_config(vocab_size=128)).eval()


def test_lora_touches_only_the_language_model_of_a_qwen2_5_vl():
    model = tiny_vl()
    vision_names = [
        n for n, _ in model.named_modules() if n.startswith("model.visual") and n.endswith(("up_proj", "down_proj"))
    ]
    assert vision_names, "the tiny vision tower should have same-named modules for this test to mean anything"
    peft_model = apply_lora(model, LoRAConfig())
    adapted = sorted(n.removesuffix(".lora_A") for n, _ in peft_model.named_modules() if n.endswith(".lora_A"))
    layers = model.config.text_config.num_hidden_layers
    assert len(adapted) == 4 * layers
    assert all(".language_model.layers." in n for n in adapted)
    assert not any(".visual." in n for n, _ in peft_model.named_modules() if "lora_" in n)
    trainable = [n for n, p in peft_model.named_parameters() if p.requires_grad]
    assert trainable and all("lora_" in n and ".language_model." in n for n in trainable)


def test_lora_regex_never_matches_a_dinov3_backbone():
    vl = tiny_vl()
    regex = re.compile(lora_target_regex(vl, TARGETS))
    config = DINOv3ViTConfig(
        hidden_size=32, num_hidden_layers=2, num_attention_heads=2, intermediate_size=64, patch_size=16
    )
    dino = DINOv3ViTModel(config)
    names = [n for n, _ in dino.named_modules()]
    assert any(n.endswith("q_proj") for n in names) and any(n.endswith("up_proj") for n in names)
    assert not any(regex.fullmatch(n) for n in names)
    assert not any(regex.fullmatch(f"model.{n}") for n in names)  # even nested one level like the LM


def test_decoder_prefix_of_both_presets():
    assert decoder_prefix(tiny_vl()) == "model.language_model"
    assert decoder_prefix(build_tiny_lm(LMConfig(hidden_size=32, intermediate_size=64, num_layers=1), 64)) == "model"
    with pytest.raises(ValueError, match="plain module names"):
        lora_target_regex(tiny_vl(), ["q_proj|.*"])


def test_stale_rope_deltas_do_not_leak_into_a_text_only_forward():
    model = tiny_vl()
    ids = torch.randint(0, 120, (2, 9))
    mask = torch.ones_like(ids)
    with torch.no_grad():
        reference = model(input_ids=ids).logits
        embeds = model.get_input_embeddings()(ids)
        model.model.rope_deltas = torch.full((2, 1), 7)  # as if left over from an earlier generate()
        ours = lm_forward(model, embeds, mask).logits
    assert model.model.rope_deltas is None
    assert torch.allclose(ours, reference, atol=1e-5)


def test_tiny_preset_is_a_few_million_parameters_and_seeded():
    tokenizer = build_tokenizer(["find the toilet 0.5, 3.2"] * 3, 512)
    a, b = build_lm(LMConfig(), len(tokenizer)), build_lm(LMConfig(), len(tokenizer))
    n = sum(p.numel() for p in a.parameters())
    assert 1_000_000 < n < 10_000_000
    assert all(torch.equal(p, q) for p, q in zip(a.parameters(), b.parameters(), strict=True))
    with pytest.raises(ValueError, match="vocab_size"):
        build_lm(LMConfig())
    with pytest.raises(ValueError, match="too small"):
        build_tokenizer(["x"], 100)


def test_lora_save_and_load_round_trip(tmp_path):
    cfg = LMConfig(hidden_size=32, intermediate_size=64, num_layers=2, seed=1)
    model = apply_lora(build_tiny_lm(cfg, 64), LoRAConfig(dropout=0.0))
    with torch.no_grad():
        for name, p in model.named_parameters():
            if "lora_B" in name:
                p.normal_()
    model.save_pretrained(tmp_path / "lora")
    loaded = load_lora(build_tiny_lm(cfg, 64), tmp_path / "lora").eval()
    ids = torch.randint(0, 64, (1, 6))
    with torch.no_grad():
        assert torch.allclose(model.eval()(input_ids=ids).logits, loaded(input_ids=ids).logits, atol=1e-6)


def test_paper_preset_needs_a_local_path(tmp_path):
    with pytest.raises(FileNotFoundError, match="local directory"):
        load_paper_lm(tmp_path / "nowhere")
    with pytest.raises(ValueError, match="preset"):
        build_lm(LMConfig(preset="gpt"), 10)
