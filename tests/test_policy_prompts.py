"""Prompts: tokenizer, truncation rule, the three interfaces, and labels that mask all but the target."""

import math

import numpy as np
import pytest
import torch

from softnav.geometry import EpisodeFrame, format_coordinate
from softnav.policy.config import PromptConfig
from softnav.policy.lm import build_tokenizer
from softnav.policy.prompts import (
    IGNORE_INDEX,
    build_inputs,
    direction_word,
    instruction_for,
    select_entities,
    special_ids,
)
from softnav.types import FRONTIER, OBJECT, Pose, SceneTokens

CFG = PromptConfig()
CORPUS = ["Instruction: Find the toilet. frontier 1: 0.5, 3.2 object 2: -1.0, 4.5 (2.3 m, ahead-left)"] * 4


@pytest.fixture(scope="module")
def tokenizer():
    return build_tokenizer(CORPUS, 320, [CFG.placeholder_token, CFG.delimiter_token])


def make_scene(n_frontiers: int, n_objects: int, seed: int = 0, dim: int = 8) -> SceneTokens:
    rng = np.random.default_rng(seed)
    n = n_frontiers + n_objects
    positions = np.stack([rng.uniform(-8, 8, n), np.zeros(n), rng.uniform(-8, 8, n)], axis=1)
    kinds = np.array([FRONTIER] * n_frontiers + [OBJECT] * n_objects)
    return SceneTokens(
        rng.normal(size=(n, dim)).astype(np.float32), kinds, positions, np.arange(n), rng.uniform(size=n)
    )


def test_tokenizer_splits_digits_and_keeps_specials_whole(tokenizer):
    pieces = [tokenizer.decode([i]) for i in tokenizer.encode("-10.5, 3.2", add_special_tokens=False)]
    assert pieces == ["-", "1", "0", ".", "5", ",", " ", "3", ".", "2"]
    ids = special_ids(tokenizer, CFG)
    assert tokenizer.encode(CFG.placeholder_token + CFG.delimiter_token, add_special_tokens=False) == [
        ids.placeholder,
        ids.delimiter,
    ]


def test_tokenizer_round_trips_through_save(tokenizer, tmp_path):
    from softnav.policy.lm import load_tokenizer

    tokenizer.save_pretrained(tmp_path / "tok")
    loaded = load_tokenizer(tmp_path / "tok")
    text = "frontier 12: 0.5, -3.2" + CFG.delimiter_token
    assert loaded.encode(text, add_special_tokens=False) == tokenizer.encode(text, add_special_tokens=False)


def test_truncation_keeps_frontiers_first_then_nearest_objects():
    scene = make_scene(4, 6)
    agent = np.zeros(3)
    kept = select_entities(scene, agent, 7)
    assert list(kept[:4]) == [0, 1, 2, 3]
    dist = np.hypot(scene.positions[4:, 0], scene.positions[4:, 2])
    assert set(kept[4:]) == set(4 + np.argsort(dist)[:3])
    assert list(kept) == sorted(kept)
    few = select_entities(scene, agent, 2)
    fdist = np.hypot(scene.positions[:4, 0], scene.positions[:4, 2])
    assert set(few) == set(np.argsort(fdist)[:2])


def test_direction_words_follow_the_agent_heading():
    agent = Pose((0.0, 0.0, 0.0), 0.0)  # looks along -z; +x is to its right
    assert direction_word(agent, np.array([0.0, 0.0, -2.0])) == "ahead"
    assert direction_word(agent, np.array([-2.0, 0.0, -2.0])) == "ahead-left"
    assert direction_word(agent, np.array([2.0, 0.0, 0.0])) == "right"
    assert direction_word(agent, np.array([0.0, 0.0, 3.0])) == "behind"
    turned = Pose((0.0, 0.0, 0.0), math.pi / 2)  # now looks along -x
    assert direction_word(turned, np.array([-2.0, 0.0, 0.0])) == "ahead"


def test_soft_interface_has_one_placeholder_per_vector_and_labels_only_the_target(tokenizer):
    scene = make_scene(3, 2)
    ids = special_ids(tokenizer, CFG)
    sample = build_inputs(
        tokenizer,
        CFG,
        scene,
        instruction=instruction_for("toilet", CFG),
        agent_pose=Pose((0.0, 0.0, 0.0), 0.0),
        frame=EpisodeFrame((0.0, 0.0, 0.0), 0.0),
        visual=torch.zeros(4, 16),
        target_xy=(0.54, -3.21),
    )
    placeholders = (sample.input_ids == ids.placeholder).nonzero().flatten().tolist()
    assert placeholders == list(range(9)) and sample.n_placeholders == 9
    assert sample.scene_embeddings.shape == (5, 8)
    assert "Find the toilet." in sample.prompt_text and "3 frontiers, then 2 objects" in sample.prompt_text
    supervised = sample.labels != IGNORE_INDEX
    target = [*tokenizer.encode("0.5, -3.2", add_special_tokens=False), ids.delimiter]
    assert sample.labels[supervised].tolist() == target
    assert supervised.nonzero().flatten().tolist() == list(
        range(len(sample.input_ids) - len(target), len(sample.input_ids))
    )
    assert torch.equal(sample.input_ids[supervised], sample.labels[supervised])


@pytest.mark.parametrize("interface", ["text-hint", "rich-text"])
def test_text_interfaces_write_episode_coordinates(tokenizer, interface):
    scene = make_scene(2, 1, seed=3)
    frame = EpisodeFrame((1.0, 0.0, 2.0), 0.4)
    agent = Pose((1.5, 0.0, 1.0), 0.9)
    cfg = PromptConfig(interface=interface)
    sample = build_inputs(tokenizer, cfg, scene, instruction="Find the sofa.", agent_pose=agent, frame=frame)
    assert sample.scene_embeddings.shape[0] == 0 and sample.n_placeholders == 0
    xy = frame.to_episode(scene.positions)
    for k, label in enumerate(["frontier 1", "frontier 2", "object 1"]):
        line = next(x for x in sample.prompt_text.splitlines() if x.startswith(label + ":"))
        assert line.startswith(f"{label}: {format_coordinate(*xy[k])}")
        assert ("confidence" in line) == (interface == "rich-text")
        if interface == "rich-text":
            assert direction_word(agent, scene.positions[k]) in line
    assert (sample.labels == IGNORE_INDEX).all()


def test_bad_inputs_raise_clear_errors(tokenizer):
    scene = make_scene(1, 0)
    kwargs = dict(
        instruction="Find x.", agent_pose=Pose((0.0, 0.0, 0.0), 0.0), frame=EpisodeFrame((0.0, 0.0, 0.0), 0.0)
    )
    with pytest.raises(ValueError, match="interface"):
        build_inputs(tokenizer, PromptConfig(interface="voice"), scene, **kwargs)
    with pytest.raises(ValueError, match="not a single token"):
        build_inputs(tokenizer, PromptConfig(delimiter_token="<|nope|>"), scene, **kwargs)
    with pytest.raises(ValueError, match="category is empty"):
        instruction_for("  ", CFG)


def test_instruction_for_a_description_or_a_sentence_reads_as_one_sentence():
    assert instruction_for("toilet", CFG) == "Find the toilet."
    assert instruction_for("the red basket next to the case", CFG) == "Find the red basket next to the case."
    steps = "Find the green sink in the bathroom. Then go to the red bed."
    assert instruction_for(f"  {steps} ", CFG) == steps
