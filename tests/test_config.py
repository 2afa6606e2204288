import dataclasses
import hashlib
import json

import pytest

from softnav._configbase import ConfigError, to_dict
from softnav.config import ADDED_LATER, available_presets, load_config


def test_presets_load_and_inherit():
    assert {"micro", "tiny", "paper"} <= set(available_presets())
    micro = load_config("micro")
    tiny = load_config("tiny")
    assert micro.sim.hfov_deg == tiny.sim.hfov_deg and micro.lm.hidden_size == tiny.lm.hidden_size  # inherited
    assert micro.sim.width < tiny.sim.width  # and overridden
    assert sum(micro.dataset.homes.values()) < sum(tiny.dataset.homes.values())
    paper = load_config("paper")
    assert paper.sim.width == 360
    # what tiny changes for the CPU must not leak into the paper's recipe through `extends`
    assert paper.visual.memory_frames == 16 and not paper.decision.constrained
    assert (paper.sft.epochs, paper.reproduce.sft_samples, paper.prompt.max_entities) == (6, 1200, 128)


def test_overrides_and_seed():
    cfg = load_config("tiny", ["sim.width=90", "protocol.look_around_turns=6"], seed=7)
    assert (cfg.sim.width, cfg.protocol.look_around_turns, cfg.seed) == (90, 6, 7)


@pytest.mark.parametrize(
    "override,message",
    [("sim.widht=3", "unknown key"), ("sim.width=wide", "expected an integer"), ("sim", "KEY=VALUE")],
)
def test_bad_overrides_name_the_key(override, message):
    with pytest.raises(ConfigError, match=message):
        load_config("tiny", [override])


def test_unknown_preset_lists_the_known_ones():
    with pytest.raises(ConfigError, match="expected one of"):
        load_config("huge")


def test_digest_tracks_the_sections_asked_for():
    a, b = load_config("tiny"), load_config("tiny", ["sim.width=90"])
    assert a.digest("dataset") == b.digest("dataset")
    assert a.digest("sim") != b.digest("sim")


def test_a_setting_added_later_keeps_old_digests_at_its_neutral_value():
    off = load_config("tiny", ["encoder_training.relabel_fraction=0"])
    before = to_dict(off.encoder_training)
    del before["relabel_fraction"], before["loss_position"]  # the section before these settings existed
    old = hashlib.sha256(json.dumps({"encoder_training": before}, sort_keys=True).encode()).hexdigest()[:16]
    assert off.digest("encoder_training") == old and ADDED_LATER["encoder_training.relabel_fraction"] == 0.0
    assert load_config("tiny").digest("encoder_training") != old  # the default (0.5) is another training
    assert dataclasses.asdict(off.encoder_training)["relabel_fraction"] == 0.0  # the config itself keeps it
    with pytest.raises(ConfigError, match=r"relabel_fraction = 2\.0; expected a share in \[0, 1\]"):
        load_config("tiny", ["encoder_training.relabel_fraction=2"])


def test_episode_position_keeps_egocentric_digests_and_is_checked():
    ego = load_config("tiny", ["scene_encoder.episode_position=none"])
    before = to_dict(ego.scene_encoder)
    del before["episode_position"]
    old = hashlib.sha256(json.dumps({"scene_encoder": before}, sort_keys=True).encode()).hexdigest()[:16]
    assert ego.digest("scene_encoder") == old
    episode = load_config("tiny", ["scene_encoder.episode_position=output"])
    assert episode.digest("scene_encoder") != old
    no_head = load_config("tiny", ["scene_encoder.episode_position=output", "encoder_training.loss_position=0"])
    assert no_head.digest("scene_encoder", "encoder_training") != episode.digest("scene_encoder", "encoder_training")
    with pytest.raises(ConfigError, match=r"episode_position = 'world'; expected one of none, output, input"):
        load_config("tiny", ["scene_encoder.episode_position=world"])
