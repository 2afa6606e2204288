"""The one list of variants feeds every reader, and the task's splits come from its data."""

import json
from importlib import resources

import pytest
from typer.testing import CliRunner

from softnav.cli import app
from softnav.evaluate.variants import (
    AGENTS,
    SOFTNAV,
    VARIANTS,
    reproduced_agents,
    reproduced_trained,
    trained_variants,
    variant,
)
from softnav.sim.task import OBJECT_GOAL


def test_softnav_agents_lists_every_variant_once_with_what_it_needs():
    result = CliRunner().invoke(app, ["agents"])
    assert result.exit_code == 0
    lines = result.output.splitlines()
    assert [line.split()[0] for line in lines] == list(AGENTS) and len(set(AGENTS)) == len(VARIANTS)
    for line in lines:
        assert ("needs --checkpoint" in line) == variant(line.split()[0]).needs_checkpoint


def test_trained_and_reproduced_variants_are_read_from_the_list():
    trained = trained_variants()
    assert [v.name for v in trained] == ["softnav", "text-hint-lora", "softnav-select-32", "softnav-select-96",
                                         "rich-text-lora"]  # fmt: skip
    assert all(v.family == SOFTNAV and v.interface for v in trained)
    assert {v.selector_k for v in trained} == {None, 32, 96}
    # the paper's text rows are the base LM zero-shot; the trained Rich-Text is an extra row, not reproduced
    assert not variant("text-hint").trained and not variant("rich-text").trained
    assert [v.name for v in reproduced_trained()] == ["softnav", "text-hint-lora", "softnav-select-32",
                                                      "softnav-select-96"]  # fmt: skip
    assert set(reproduced_agents()) >= {v.name for v in reproduced_trained()} | {"text-hint", "rich-text", "3d-policy"}
    assert "rich-text-lora" not in reproduced_agents()
    with pytest.raises(KeyError, match="unknown agent 'nope'"):
        variant("nope")


def test_task_splits_come_from_its_data():
    data = json.loads(resources.files("softnav").joinpath("data/ovon_eval_categories.json").read_text())
    assert OBJECT_GOAL.split_names == ("train", *data["splits"])
    assert OBJECT_GOAL.eval_splits == tuple(data["splits"])
    assert OBJECT_GOAL.zero_shot_splits == ("val_seen_synonyms", "val_unseen")
    assert OBJECT_GOAL.split("val_unseen").label == "Val Unseen" and OBJECT_GOAL.split("train").trains
    with pytest.raises(ValueError, match="unknown split 'val'"):
        OBJECT_GOAL.split("val")
    assert OBJECT_GOAL.episode_over(stop_called=True, steps=3, max_steps=500)
    assert OBJECT_GOAL.episode_over(stop_called=False, steps=500, max_steps=500)
    assert not OBJECT_GOAL.episode_over(stop_called=False, steps=499, max_steps=500)
