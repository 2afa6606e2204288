"""Parameter counts of the paper preset, built on the meta device, against hand arithmetic."""

from softnav.policy.config import LMConfig, LoRAConfig
from softnav.policy.info import parameter_counts
from softnav.policy.lm import apply_lora, build_tiny_lm
from softnav.policy.projector import Projector


def test_paper_preset_counts_match_the_architecture():
    counts = parameter_counts()
    assert counts["projector"] == 768 * 1408 + 1408 + 1408 * 2048 + 2048 + 2 * 2048  # 3,972,480
    per_layer = 8 * ((2048 + 2048) + (2048 + 256) + (2048 + 11008) * 2)  # q, v (2 kv heads x 128), up, down
    assert counts["lora"] == 36 * per_layer  # 9,363,456
    assert counts["trainable"] == counts["projector"] + counts["lora"]
    assert 3.7e9 < counts["total"] < 3.8e9  # Qwen2.5-VL-3B with tied embeddings, plus the trainable parts
    vision_mlp = 32 * 8 * 2 * (1280 + 3420)
    assert counts["lora_suffix_match"] == counts["lora"] + vision_mlp
    assert counts["lora_suffix_match_with_dinov3"] - counts["lora_suffix_match"] == 12 * 8 * (2 * 1536 + 2 * 3840)


def test_a_peft_model_is_counted_as_it_is():
    lm = apply_lora(build_tiny_lm(LMConfig(hidden_size=32, intermediate_size=64, num_layers=2), 64), LoRAConfig(r=4))
    projector = Projector(8, 32)
    counts = parameter_counts(lm, projector, LoRAConfig(r=4))
    trainable = sum(p.numel() for p in lm.parameters() if p.requires_grad) + sum(
        p.numel() for p in projector.parameters()
    )
    assert counts["trainable"] == trainable and counts["vision_tower"] == 0
    assert counts["total"] == sum(p.numel() for p in lm.parameters()) + sum(p.numel() for p in projector.parameters())
