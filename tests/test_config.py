import dataclasses
import hashlib
import json

import pytest
import yaml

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
    # the paper's LoRA (r 8, alpha 32, four projections, lr 2e-5); tiny's is full-rank on all seven
    assert (paper.lora.r, paper.lora.alpha, paper.sft.lora_lr) == (8, 32, 2e-5)
    assert paper.lora.target_modules == ["q_proj", "v_proj", "up_proj", "down_proj"]
    assert (tiny.lora.r, tiny.lora.alpha, len(tiny.lora.target_modules)) == (tiny.lm.hidden_size, 256, 7)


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
    for later in (
        "relabel_fraction",
        "loss_position",
        "threads",
        "name_exemplars",
        "name_looks",
        "rival_names",
        "train_seed",
    ):
        del before[later]  # the section before these existed
    old = hashlib.sha256(json.dumps({"encoder_training": before}, sort_keys=True).encode()).hexdigest()[:16]
    assert off.digest("encoder_training") == old and ADDED_LATER["encoder_training.relabel_fraction"] == 0.0
    assert load_config("tiny").digest("encoder_training") != old  # the default (0.5) is another training
    assert dataclasses.asdict(off.encoder_training)["relabel_fraction"] == 0.0  # the config itself keeps it
    with pytest.raises(ConfigError, match=r"relabel_fraction = 2\.0; expected a share in \[0, 1\]"):
        load_config("tiny", ["encoder_training.relabel_fraction=2"])


def test_thread_count_and_frontier_guardrail_keep_old_digests_at_their_defaults():
    cfg = load_config("tiny")
    changes = (("encoder_training.threads", "1"), ("eval.frontier_guardrail", "true"), ("eval.image_goals", "visual"))
    for key, changed in changes:
        section, name = key.split(".")
        before = {section: {k: v for k, v in to_dict(getattr(cfg, section)).items() if k != name}}
        for added, neutral in ADDED_LATER.items():  # the section as digested, without this setting
            other_section, other = added.split(".", 1)
            if other_section == section and other != name and before[section].get(other) == neutral:
                del before[section][other]
        old = hashlib.sha256(json.dumps(before, sort_keys=True).encode()).hexdigest()[:16]
        assert cfg.digest(section) == old, key
        assert load_config("tiny", [f"{key}={changed}"]).digest(section) != old, key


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


def test_defaults_agree_and_the_paper_preset_stands_alone():
    from importlib import resources

    from softnav.config import Config

    Config().check()  # the defaults of every section agree (encoder width, projector, LM)
    text = (resources.files("softnav.configs") / "paper.yaml").read_text()
    assert "extends" not in yaml.safe_load(text)
    paper = load_config("paper")
    assert (paper.projector.in_dim, paper.projector.out_dim) == (paper.scene_encoder.embed_dim, paper.lm.hidden_size)


def test_config_command_prints_the_resolved_configuration():
    from typer.testing import CliRunner

    from softnav.cli import app

    result = CliRunner().invoke(app, ["config", "--preset", "paper", "--set", "sim.width=90"])
    assert result.exit_code == 0, result.output
    data = yaml.safe_load(result.output)
    assert data["sim"]["width"] == 90 and data["sim"]["height"] == 640 and data["lm"]["preset"] == "qwen2_5_vl_3b"
    bad = CliRunner().invoke(app, ["config", "--preset", "paper", "--set", "projector.in_dim=3"])
    assert bad.exit_code == 2 and "projector.in_dim = 3" in bad.output and "Traceback" not in bad.output


def test_the_scan_frame_override_is_typed_checked_and_leaves_digests_alone_when_unset():
    cfg = load_config("micro", ["sim.scan_up=[0, 0, 1]", "sim.scan_front=[0, 1, 0]"])
    assert (cfg.sim.scan_up, cfg.sim.scan_front) == ((0.0, 0.0, 1.0), (0.0, 1.0, 0.0))
    plain = to_dict(load_config("micro").sim)
    for key in [k.split(".", 1)[1] for k in ADDED_LATER if k.startswith("sim.")]:
        del plain[key]  # the section before the scan settings existed
    old = hashlib.sha256(json.dumps({"sim": plain}, sort_keys=True).encode()).hexdigest()[:16]
    assert load_config("micro").digest("sim") == old and cfg.digest("sim") != old
    for overrides, message in [
        (["sim.scan_up=[0, 0, 1]"], "set both sim.scan_up and sim.scan_front"),
        (["sim.scan_up=[0, 0, 1]", "sim.scan_front=[0, 1, 1]"], "must be perpendicular"),
        (["sim.scan_up=[0, 0]", "sim.scan_front=[0, 1, 0]"], "must be 3 finite numbers"),
        (["sim.scan_up=[0, 0, 0]", "sim.scan_front=[0, 1, 0]"], "must be non-zero"),
        (["sim.scan_up=z", "sim.scan_front=[0, 1, 0]"], r"sim\.scan_up: expected a list"),
    ]:
        with pytest.raises(ConfigError, match=message):
            load_config("micro", overrides)


def test_the_answer_grammar_must_reach_the_whole_map():
    assert load_config("tiny").decision.integer_digits == 2
    with pytest.raises(ConfigError, match=r"decision.integer_digits = 1 writes at most 9.9 m.*reaches 16.0 m"):
        load_config("tiny", ["decision.integer_digits=1"])
    with pytest.raises(ConfigError, match=r"decision.integer_digits = 4; expected 1, 2 or 3"):
        load_config("tiny", ["decision.integer_digits=4"])
    load_config("tiny", ["decision.integer_digits=1", "mapping.size_cells=380"])  # +-9.5 m: one digit is enough


def test_the_tenths_rule_is_checked_and_set_once_at_the_top_level():
    assert load_config("paper").decision.tenths == "argmax"  # greedy, as the paper decodes
    cfg = load_config("tiny", ["decision.tenths=mean"])
    assert cfg.sft_config("soft").val_tenths == "mean"  # the held-out answers decode as the agent does
    with pytest.raises(ConfigError, match=r"decision.tenths = 'median'; expected one of argmax, mean"):
        load_config("tiny", ["decision.tenths=median"])
    with pytest.raises(ConfigError, match=r"set decision.tenths at the top level, not sft.val_tenths"):
        load_config("tiny", ["sft.val_tenths=mean"])


def test_the_lora_forward_is_checked_when_the_config_is_read():
    assert load_config("tiny").sft_config("soft").lora_forward == "auto"  # the merged weight where it is cheaper
    assert load_config("tiny", ["sft.lora_forward=adapters"]).sft_config("soft").lora_forward == "adapters"
    with pytest.raises(ConfigError, match=r"sft\.lora_forward = 'fast'; expected one of auto, adapters, merged"):
        load_config("tiny", ["sft.lora_forward=fast"])
