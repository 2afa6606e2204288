"""Injection: vectors land exactly on placeholders, padding is harmless, gradients go where they should."""

import numpy as np
import pytest
import torch

from softnav.geometry import EpisodeFrame
from softnav.policy.config import LMConfig, LoRAConfig, PromptConfig
from softnav.policy.injection import InjectionError, collate, embed_with_injection
from softnav.policy.lm import apply_lora, build_tiny_lm, build_tokenizer, lm_forward
from softnav.policy.projector import Projector
from softnav.policy.prompts import build_inputs, special_ids
from softnav.types import FRONTIER, OBJECT, Pose, SceneTokens

CFG = PromptConfig()
LM_CFG = LMConfig(hidden_size=32, intermediate_size=64, num_layers=2, num_heads=4, num_kv_heads=2, seed=3)
FRAME = EpisodeFrame((0.0, 0.0, 0.0), 0.0)


@pytest.fixture(scope="module")
def tokenizer():
    corpus = ["Instruction: Find the toilet. Scene tokens: frontiers, then objects. Answer: 0.5, 3.2"] * 4
    return build_tokenizer(corpus, 300, [CFG.placeholder_token, CFG.delimiter_token])


def scene(n_frontiers: int, n_objects: int, seed: int) -> SceneTokens:
    rng = np.random.default_rng(seed)
    n = n_frontiers + n_objects
    kinds = np.array([FRONTIER] * n_frontiers + [OBJECT] * n_objects)
    return SceneTokens(rng.normal(size=(n, 8)).astype(np.float32), kinds, rng.normal(size=(n, 3)), np.arange(n))


def samples(tokenizer, target: bool = True, cfg: PromptConfig = CFG):
    out = []
    for i, (nf, no, nv) in enumerate([(2, 1, 3), (4, 2, 0), (1, 0, 2)]):
        visual = torch.randn(nv, LM_CFG.hidden_size) if nv else None
        out.append(
            build_inputs(
                tokenizer,
                cfg,
                scene(nf, no, i),
                instruction="Find the toilet.",
                agent_pose=Pose((0.0, 0.0, 0.0), 0.0),
                frame=FRAME,
                visual=visual,
                target_xy=(0.5, 1.5 * i) if target else None,
            )
        )
    return out


@pytest.mark.parametrize("side", ["left", "right"])
def test_vectors_sit_exactly_at_placeholders_and_nowhere_else(tokenizer, side):
    torch.manual_seed(0)
    lm = build_tiny_lm(LM_CFG, len(tokenizer))
    ids = special_ids(tokenizer, CFG)
    batch_list = samples(tokenizer)
    batch = collate(batch_list, ids.pad, side)
    projector = Projector(8, LM_CFG.hidden_size)
    vectors = batch.vectors(projector)
    embeds = embed_with_injection(lm, batch.input_ids, vectors, placeholder_id=ids.placeholder)
    mask = batch.input_ids == ids.placeholder
    plain = lm.get_input_embeddings()(batch.input_ids)
    assert torch.equal(embeds[~mask], plain[~mask])
    assert torch.equal(embeds[mask], vectors)
    # Per sample: its own visual memory first, then its own projected scene tokens.
    for row, sample in enumerate(batch_list):
        got = embeds[row][mask[row]]
        n_v = 0 if sample.visual is None else sample.visual.shape[0]
        assert got.shape[0] == sample.n_placeholders
        if n_v:
            assert torch.equal(got[:n_v], sample.visual)
        assert torch.allclose(got[n_v:], projector(sample.scene_embeddings), atol=1e-6)


def test_count_mismatch_is_a_clear_error(tokenizer):
    ids = special_ids(tokenizer, CFG)
    lm = build_tiny_lm(LM_CFG, len(tokenizer))
    batch = collate(samples(tokenizer), ids.pad)
    vectors = batch.vectors(Projector(8, LM_CFG.hidden_size))
    with pytest.raises(InjectionError, match="placeholder tokens"):
        embed_with_injection(lm, batch.input_ids, vectors[:-1], placeholder_id=ids.placeholder)
    with pytest.raises(InjectionError, match="hidden width"):
        embed_with_injection(lm, batch.input_ids, torch.zeros(vectors.shape[0], 7), placeholder_id=ids.placeholder)
    with pytest.raises(InjectionError, match="no projector"):
        batch.vectors(None)


def test_without_soft_tokens_logits_equal_the_plain_lm(tokenizer):
    ids = special_ids(tokenizer, CFG)
    lm = build_tiny_lm(LM_CFG, len(tokenizer)).eval()
    sample = build_inputs(
        tokenizer,
        CFG,
        scene(0, 0, 0),
        instruction="Find the toilet.",
        agent_pose=Pose((0.0, 0.0, 0.0), 0.0),
        frame=FRAME,
    )
    batch = collate([sample], ids.pad)
    embeds = embed_with_injection(lm, batch.input_ids, batch.vectors(None), placeholder_id=ids.placeholder)
    with torch.no_grad():
        ours = lm_forward(lm, embeds, batch.attention_mask).logits
        plain = lm(input_ids=batch.input_ids).logits
    assert torch.allclose(ours, plain, atol=1e-5)


def test_left_and_right_padding_give_the_same_logits(tokenizer):
    ids = special_ids(tokenizer, CFG)
    lm = build_tiny_lm(LM_CFG, len(tokenizer)).eval()
    projector = Projector(8, LM_CFG.hidden_size)
    torch.manual_seed(5)
    batch_samples_ = samples(tokenizer)
    out = {}
    for side in ("left", "right"):
        batch = collate(batch_samples_, ids.pad, side)
        embeds = embed_with_injection(lm, batch.input_ids, batch.vectors(projector), placeholder_id=ids.placeholder)
        with torch.no_grad():
            logits = lm_forward(lm, embeds, batch.attention_mask).logits
        out[side] = [logits[r][batch.attention_mask[r].bool()] for r in range(len(batch_samples_))]
    for left, right in zip(out["left"], out["right"], strict=True):
        assert torch.allclose(left, right, atol=1e-4)


def test_gradients_reach_projector_and_lora_and_nothing_else(tokenizer):
    ids = special_ids(tokenizer, CFG)
    lm = apply_lora(build_tiny_lm(LM_CFG, len(tokenizer)), LoRAConfig(dropout=0.0))
    with torch.no_grad():  # move lora_B off zero so lora_A gets a gradient too
        for name, p in lm.named_parameters():
            if "lora_B" in name:
                p.normal_(0, 0.02)
    projector = Projector(8, LM_CFG.hidden_size)
    batch = collate(samples(tokenizer), ids.pad, "right")
    embeds = embed_with_injection(lm, batch.input_ids, batch.vectors(projector), placeholder_id=ids.placeholder)
    loss = lm_forward(lm, embeds, batch.attention_mask, labels=batch.labels).loss
    loss.backward()
    for name, p in projector.named_parameters():
        assert p.grad is not None and p.grad.abs().sum() > 0, name
    lora = {n: p for n, p in lm.named_parameters() if "lora_" in n}
    assert lora and all(p.requires_grad for p in lora.values())
    for name, p in lora.items():
        assert p.grad is not None and p.grad.abs().sum() > 0, name
    for name, p in lm.named_parameters():
        if "lora_" not in name:
            assert not p.requires_grad and p.grad is None, name
