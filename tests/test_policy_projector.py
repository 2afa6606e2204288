"""The projector: widths from the config string, the paper's size, and safetensors round trips."""

import pytest
import torch

from softnav.policy.config import ProjectorConfig
from softnav.policy.projector import Projector, build_projector, layer_widths, parse_kind


def test_paper_projector_widths_and_parameter_count():
    with torch.device("meta"):
        projector = build_projector(ProjectorConfig())
    assert layer_widths(768, 2048, 2) == [768, 1408, 2048]
    linears = [m for m in projector.modules() if isinstance(m, torch.nn.Linear)]
    assert [tuple(m.weight.shape) for m in linears] == [(1408, 768), (2048, 1408)]
    assert isinstance(projector.norm, torch.nn.LayerNorm)
    assert sum(p.numel() for p in projector.parameters()) == 768 * 1408 + 1408 + 1408 * 2048 + 2048 + 2 * 2048


def test_forward_is_layernormed_output_of_the_mlp():
    torch.manual_seed(0)
    projector = Projector(16, 32)
    x = torch.randn(5, 16)
    w1, w2 = projector.mlp[0], projector.mlp[2]
    expected = torch.nn.functional.layer_norm(w2(torch.nn.functional.gelu(w1(x))), (32,))
    assert torch.allclose(projector(x), expected, atol=1e-6)


@pytest.mark.parametrize("kind,n_linear,ln", [("linear", 1, False), ("linear_ln", 1, True), ("mlp3x_gelu", 3, False)])
def test_config_strings(kind, n_linear, ln):
    projector = Projector(8, 20, kind)
    assert parse_kind(kind) == (n_linear, ln)
    assert sum(isinstance(m, torch.nn.Linear) for m in projector.modules()) == n_linear
    assert projector(torch.randn(3, 8)).shape == (3, 20)


def test_bad_kind_and_width_raise_clear_errors():
    with pytest.raises(ValueError, match="projector kind"):
        Projector(8, 16, "mlp2x_relu")
    with pytest.raises(ValueError, match="width 8"):
        Projector(8, 16)(torch.randn(2, 9))


def test_save_and_load_round_trip(tmp_path):
    torch.manual_seed(1)
    projector = Projector(12, 24, "mlp2x_gelu_ln")
    projector.save_pretrained(tmp_path / "proj")
    assert sorted(p.name for p in (tmp_path / "proj").iterdir()) == ["projector.safetensors", "projector_config.json"]
    loaded = Projector.from_pretrained(tmp_path / "proj")
    x = torch.randn(4, 12)
    assert loaded.kind == "mlp2x_gelu_ln"
    assert torch.equal(loaded(x), projector(x))
    with pytest.raises(FileNotFoundError, match="holds no projector"):
        Projector.from_pretrained(tmp_path / "missing")
