"""Token selector: hard top-K in original order, and gradients to the scores through the gate."""

import numpy as np
import pytest
import torch

from softnav.policy.config import SelectorConfig
from softnav.policy.selector import TokenSelector, select_scene_tokens
from softnav.types import FRONTIER, OBJECT, SceneTokens


def test_straight_through_keeps_values_and_passes_gradient():
    torch.manual_seed(0)
    selector = TokenSelector(6, 5, SelectorConfig(k=3, hidden_dim=8, num_heads=2))
    entities, instruction = torch.randn(7, 6), torch.randn(5)
    selection = selector(entities, instruction)
    assert selection.indices.tolist() == sorted(torch.topk(selection.scores, 3).indices.tolist())
    assert torch.allclose(selection.gated, entities[selection.indices])
    selection.gated.sum().backward()
    assert selector.query.weight.grad is not None and selector.query.weight.grad.abs().sum() > 0
    assert selector.key.weight.grad.abs().sum() > 0


def test_weight_mode_scales_by_the_score():
    torch.manual_seed(1)
    selector = TokenSelector(4, 4, SelectorConfig(k=2, hidden_dim=8, num_heads=2, gradient="weight"))
    entities = torch.randn(5, 4)
    selection = selector(entities, torch.randn(4))
    gate = torch.sigmoid(selection.scores[selection.indices]).unsqueeze(-1)
    assert torch.allclose(selection.gated, entities[selection.indices] * gate)


def test_scene_tokens_subset_keeps_frontiers_first_and_all_when_k_is_large():
    rng = np.random.default_rng(0)
    scene = SceneTokens(
        rng.normal(size=(6, 4)).astype(np.float32),
        np.array([FRONTIER] * 3 + [OBJECT] * 3),
        rng.normal(size=(6, 3)),
        np.array([10, 11, 12, 20, 21, 22]),
        rng.uniform(size=6),
    )
    small = select_scene_tokens(
        scene, TokenSelector(4, 3, SelectorConfig(k=4, hidden_dim=4, num_heads=1)), torch.ones(3)
    )
    assert len(small.kinds) == 4 and np.all(np.diff(small.kinds) >= 0)
    assert isinstance(small.embeddings, torch.Tensor) and small.embeddings.requires_grad
    everything = select_scene_tokens(
        scene, TokenSelector(4, 3, SelectorConfig(k=64, hidden_dim=4, num_heads=1)), torch.ones(3)
    )
    assert everything.entity_ids.tolist() == scene.entity_ids.tolist()


def test_bad_selector_config_and_inputs():
    with pytest.raises(ValueError, match="gradient"):
        TokenSelector(4, 4, SelectorConfig(gradient="gumbel"))
    with pytest.raises(ValueError, match="divisible"):
        TokenSelector(4, 4, SelectorConfig(hidden_dim=10, num_heads=4))
    with pytest.raises(ValueError, match="entities must be"):
        TokenSelector(4, 4, SelectorConfig(hidden_dim=8, num_heads=2))(torch.randn(3, 5), torch.randn(4))
