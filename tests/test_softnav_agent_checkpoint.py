"""Loading a SoftNav checkpoint (encoder/ + policy/ as SoftNavPolicy writes it), the registry, `softnav info`."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch
from _train_helpers import one_thread, write_random_checkpoint
from typer.testing import CliRunner

from softnav.cli import app
from softnav.config import load_config
from softnav.evaluate.agents import AgentError, build_agent
from softnav.evaluate.variants import SOFTNAV, VARIANTS
from softnav.geometry import EpisodeFrame, MapGrid
from softnav.mapping.occupancy import OccupancyMap
from softnav.policy.policy import ComponentError, SoftNavPolicy
from softnav.policy.protocol import AgentView
from softnav.policy.softnav_agent import SoftNavAgent
from softnav.types import Frontier

_threads = pytest.fixture(scope="module", autouse=True)(one_thread)  # tiny matmuls: one thread


def _view(cfg) -> AgentView:
    grid = MapGrid.centered(np.zeros(3), cfg.mapping.resolution, cfg.mapping.size_cells)
    explored = np.zeros(grid.shape, bool)
    explored[300:340, 300:340] = True
    occupancy = OccupancyMap.from_arrays(cfg.mapping, grid, 0.0, explored, np.zeros(grid.shape, bool))
    frontiers = [
        Frontier(i, np.array([2.0 * math.sin(a), 0.0, -2.0 * math.cos(a)]), np.zeros(3), 1.0, 1.0)
        for i, a in enumerate((0.0, 1.5, 3.0))
    ]
    return AgentView(0, 0, "sofa", np.zeros(3), 0.0, EpisodeFrame((0.0, 0.0, 0.0), 0.0), occupancy, frontiers, [], [])


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, object]:
    """A checkpoint with a random encoder, a random base LM and a policy saved by the SFT trainer's writer."""
    # the LM makes every decision (no encoder stop rule in front of it), so that decisions compare answers
    lm_decides = ["decision.encoder_stop=false", "decision.snap_to_objects=true"]
    cfg = load_config("micro", ["decision.constrained=true", *lm_decides])
    return write_random_checkpoint(tmp_path_factory.mktemp("ckpt"), cfg), cfg


def test_loaded_policy_decides_like_the_parts_it_was_saved_from(checkpoint) -> None:
    root, cfg = checkpoint
    loaded = SoftNavPolicy.from_checkpoint(root, cfg)
    assert loaded.trained_interface == "soft" and loaded.projector is not None
    assert not any(p.requires_grad for p in loaded.lm.parameters())
    fresh = SoftNavPolicy.random(cfg, "soft", lora=False)  # same seeds: same encoder, projector, base LM
    a = SoftNavAgent(loaded, cfg, "soft").decide(_view(cfg))
    b = SoftNavAgent(fresh, cfg, "soft").decide(_view(cfg))
    assert a.raw_output == b.raw_output and a.parse_ok  # LoRA starts at zero: the same answer
    np.testing.assert_allclose(a.target, b.target)


def test_zero_shot_loads_the_base_lm_without_lora(checkpoint) -> None:
    root, cfg = checkpoint
    components = SoftNavPolicy.from_checkpoint(root, cfg, zero_shot=True)
    assert components.trained_interface is None and components.projector is None
    assert not any("lora_" in name for name, _ in components.lm.named_parameters())
    decision = SoftNavAgent(components, cfg, "rich-text").decide(_view(cfg))
    assert decision.parse_ok


@pytest.mark.parametrize("agent", ["text-hint", "rich-text"])
def test_zero_shot_rows_load_no_trained_weights(checkpoint, tmp_path: Path, agent: str) -> None:
    """The paper's Text-Hint and Rich-Text are the base LM zero-shot: even from a checkpoint whose
    policy/ holds trained (non-zero) LoRA and projector weights, they run the base LM as saved."""
    import shutil

    from safetensors.torch import load_file, save_file

    from softnav.policy.policy import load_base_lm

    src, cfg = checkpoint
    root = tmp_path / "ckpt"
    shutil.copytree(src, root, symlinks=True)
    adapter = root / "policy" / "final" / "lora" / "adapter_model.safetensors"
    trained = {k: v + 0.5 for k, v in load_file(str(adapter)).items()}  # LoRA B starts at zero; now it is not
    save_file(trained, str(adapter))
    loaded = SoftNavPolicy.from_checkpoint(root, cfg)  # the trained path does read them
    lora = {n: p for n, p in loaded.lm.named_parameters() if "lora_B" in n}
    assert lora and all(float(p.abs().min()) > 0 for p in lora.values())

    agent_policy = build_agent(agent, None, cfg, 0, str(root)).agent.policy
    assert agent_policy.trained_interface is None and agent_policy.projector is None and agent_policy.selector is None
    assert not any("lora_" in name for name, _ in agent_policy.lm.named_parameters())
    base, _ = load_base_lm(cfg.lm, str(root / "base_lm"))
    expected = base.state_dict()
    got = agent_policy.lm.state_dict()
    assert set(got) == set(expected)
    for name, tensor in expected.items():
        assert torch.equal(got[name].float(), tensor.float()), name


def test_registry_builds_variants_and_refuses_mismatches(checkpoint, tmp_path: Path) -> None:
    root, cfg = checkpoint
    softnav_agents = tuple(v.name for v in VARIANTS if v.family == SOFTNAV)
    assert len(softnav_agents) == 7 and all(v.interface for v in VARIANTS if v.family == SOFTNAV)
    built = build_agent("softnav", None, cfg, 0, str(root))
    assert isinstance(built.agent, SoftNavAgent) and not built.steps_itself and built.agent.name == "softnav"
    with pytest.raises(AgentError, match="token selector"):
        build_agent("softnav-select-32", None, cfg, 0, str(root))
    with pytest.raises(AgentError, match="trained for the 'soft' interface"):
        build_agent("text-hint-lora", None, cfg, 0, str(root))
    with pytest.raises(AgentError, match="needs --checkpoint"):
        build_agent("text-hint", None, cfg, 0, None)
    with pytest.raises(ComponentError, match="no encoder/"):
        SoftNavPolicy.from_checkpoint(tmp_path, cfg)


def test_info_prints_parameter_counts() -> None:
    result = CliRunner().invoke(app, ["info", "--preset", "paper", "--json"])
    assert result.exit_code == 0, result.output
    counts = json.loads(result.output)
    assert counts["projector"] == 768 * 1408 + 1408 + 1408 * 2048 + 2048 + 2 * 2048  # the paper's ~4M
    assert 9e6 < counts["lora"] < 14e6  # LoRA r=8 on the LM's q/v/up/down (paper: ~13M with more targets)
    assert counts["trainable"] == counts["projector"] + counts["lora"]
    parts = ("lm", "visual", "scene_encoder", "text_encoder", "projector", "lora")
    assert counts["total"] == sum(counts[k] for k in parts)
    assert 80e6 < counts["visual_backbone"] < 90e6  # DINOv3 ViT-B/16
    tiny = CliRunner().invoke(app, ["info", "--preset", "tiny"])
    assert tiny.exit_code == 0 and "projector" in tiny.output and "total" in tiny.output


def _relative_recipe_copy(checkpoint, tmp_path: Path) -> Path:
    """The checkpoint copied under tmp_path/run/ckpt with its recipe's base LM written relative to
    tmp_path/run (as a recipe trained there with a relative path held it before paths were stored absolute)."""
    import shutil

    root, _ = checkpoint
    copy = tmp_path / "run" / "ckpt"
    shutil.copytree(root, copy)
    recipe_path = copy / "policy" / "final" / "policy_config.json"
    recipe = json.loads(recipe_path.read_text())
    recipe["base_lm"] = "ckpt/shared_base_lm"
    recipe_path.write_text(json.dumps(recipe))
    (copy / "base_lm").rename(copy / "shared_base_lm")
    return copy


def test_a_checkpoint_with_a_relative_base_lm_loads_and_evaluates_from_another_directory(
    checkpoint, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from softnav.evaluate.agents import check_agent

    _, cfg = checkpoint
    copy = _relative_recipe_copy(checkpoint, tmp_path)
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    monkeypatch.chdir(elsewhere)
    check_agent("softnav", str(copy), cfg)
    loaded = SoftNavPolicy.from_checkpoint(copy, cfg)
    assert loaded.recipe["base_lm"] == str(copy / "shared_base_lm")
    decision = SoftNavAgent(loaded, cfg, "soft").decide(_view(cfg))
    reference = SoftNavAgent(SoftNavPolicy.from_checkpoint(checkpoint[0], cfg), cfg, "soft").decide(_view(cfg))
    assert decision.raw_output == reference.raw_output
    # moved away: the checkpoint's own base_lm/ link is used
    (copy / "shared_base_lm").rename(copy / "base_lm")
    assert SoftNavPolicy.from_checkpoint(copy, cfg).recipe["base_lm"] == str(copy / "base_lm")


def test_a_checkpoint_whose_base_lm_is_gone_is_refused_in_one_line_from_the_command_line(
    checkpoint, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    copy = _relative_recipe_copy(checkpoint, tmp_path)
    (copy / "shared_base_lm").rename(tmp_path / "gone")
    monkeypatch.chdir(tmp_path)
    with pytest.raises(ComponentError, match=r"policy_config\.json: its base LM 'ckpt/shared_base_lm' is not found"):
        SoftNavPolicy.from_checkpoint(copy, checkpoint[1])
    result = CliRunner().invoke(app, ["eval", "--agent", "softnav", "--checkpoint", str(copy), "--preset", "micro",
                                      "--episodes", "1", "--out", str(tmp_path / "r.jsonl")])  # fmt: skip
    assert result.exit_code == 2 and result.output.count("\n") == 1, result.output
    assert "its base LM 'ckpt/shared_base_lm' is not found" in result.output and "base_lm/" in result.output


def test_a_softnav_agent_reads_image_goals_through_its_encoders_map(checkpoint, tmp_path: Path) -> None:
    """`eval.image_goals=visual`: the SoftNav agent's scene encoder reads an image goal from its
    image, with the map fitted for its checkpoint's encoder; a checkpoint without one is refused."""
    import dataclasses
    import shutil

    from softnav.encoders.config import ImageGoalConfig
    from softnav.encoders.image_goal import ImageGoalMap, image_goal_dir
    from softnav.encoders.visual import VisualStream
    from softnav.policy.scene_encoding import ImageGoalSceneEncoder

    root, cfg = checkpoint
    visual = dataclasses.replace(cfg, eval=dataclasses.replace(cfg.eval, image_goals="visual"))
    with pytest.raises(AgentError, match=r"eval\.image_goals=visual: .* has no image-goal map"):
        build_agent("softnav", None, visual, 0, str(root))
    copy = tmp_path / "ckpt"
    shutil.copytree(root, copy)
    ImageGoalMap(VisualStream(cfg.visual), ImageGoalConfig(), 384).save_pretrained(image_goal_dir(copy / "encoder"))
    built = build_agent("softnav", None, visual, 0, str(copy))
    assert isinstance(built.agent.scene_encoder, ImageGoalSceneEncoder) and built.extra["image_goals"] == "visual"
    image = np.zeros((cfg.sim.height, cfg.sim.width, 3), np.uint8)
    assert built.agent.decide(dataclasses.replace(_view(cfg), goal_image=image)).parse_ok


def test_a_task_encoder_replaces_the_checkpoints_under_its_projector_and_lm(checkpoint, tmp_path: Path) -> None:
    """`eval.scene_encoder`: a SoftNav agent reads another scene encoder (a task's own weights) with
    its checkpoint's projector, LoRA and LM unchanged; its lines, label and run digest say so;
    an encoder agent, a missing directory and an encoder of another width are refused in one line."""
    import dataclasses

    from softnav.encoders.scene import SceneEncoder
    from softnav.evaluate.identity import checkpoint_digest
    from softnav.evaluate.tables import agent_label

    root, cfg = checkpoint
    task_encoder = tmp_path / "encoder-task"
    SceneEncoder(dataclasses.replace(cfg.scene_encoder, seed=7)).save_pretrained(task_encoder / "encoder")

    def swapped(path: Path) -> object:
        return dataclasses.replace(cfg, eval=dataclasses.replace(cfg.eval, scene_encoder=str(path)))

    own = build_agent("softnav", None, cfg, 0, str(root)).agent.policy
    built = build_agent("softnav", None, swapped(task_encoder), 0, str(root))
    policy = built.agent.policy
    expected = SceneEncoder.from_pretrained(task_encoder / "encoder").state_dict()
    got = policy.scene_encoder.state_dict()
    # the task's weights, in the agent's precision (runtime.precision auto: bf16 on a CPU with AVX512-BF16)
    assert set(got) == set(expected) and all(torch.equal(got[k], expected[k].to(got[k].dtype)) for k in expected)
    assert not all(torch.equal(got[k], own.scene_encoder.state_dict()[k]) for k in expected)
    for name, tensor in own.projector.state_dict().items():
        assert torch.equal(policy.projector.state_dict()[name], tensor), name
    for name, tensor in own.lm.state_dict().items():
        assert torch.equal(policy.lm.state_dict()[name], tensor), name
    assert built.extra["scene_encoder"] == str(task_encoder)
    assert agent_label({"agent": "softnav", "extra": built.extra}) == "softnav [encoder=encoder-task]"
    assert built.agent.decide(_view(cfg)).parse_ok
    assert checkpoint_digest("softnav", str(root), str(task_encoder)) != checkpoint_digest("softnav", str(root))

    with pytest.raises(AgentError, match=r"eval.scene_encoder .*: agent '3d-policy' reads no SoftNav checkpoint"):
        build_agent("3d-policy", None, swapped(task_encoder), 0, str(root))
    with pytest.raises(AgentError, match=r"eval.scene_encoder .*missing.*: no scene encoder there"):
        build_agent("softnav", None, swapped(tmp_path / "missing"), 0, str(root))
    narrow = tmp_path / "encoder-narrow"
    SceneEncoder(dataclasses.replace(cfg.scene_encoder, embed_dim=64)).save_pretrained(narrow / "encoder")
    with pytest.raises(AgentError, match=r"projector.in_dim = \d+ but encoder embed_dim = 64"):
        build_agent("softnav", None, swapped(narrow), 0, str(root))
