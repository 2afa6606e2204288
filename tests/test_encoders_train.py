"""Encoder training on synthetic decision lists: scene-split validation, accuracies above chance."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import torch
from test_encoders_synthetic import write_synthetic

from softnav._configbase import ConfigError
from softnav.encoders.config import EncoderTrainConfig, SceneEncoderConfig
from softnav.encoders.scene import CALIBRATION_NAME, NovelNameStop, SceneEncoder
from softnav.encoders.text import TextEncoder
from softnav.teacher.decision_lists import load_decision_lists
from softnav.train.encoder import (
    LOG_NAME,
    SEEN_BIAS_CANDIDATES,
    SUMMARY_NAME,
    choose_seen_bias,
    held_out_names,
    held_out_split,
    relabel,
    train_encoder,
    without_names,
)
from softnav.train.holdout import split_by_scene
from softnav.train.stop_calibration import NAMING_WEIGHTS

SMALL = SceneEncoderConfig(embed_dim=64, num_layers=1, num_heads=4, point_hidden=32, crop_hidden=8)


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    root = tmp_path_factory.mktemp("enc")
    write_synthetic(root / "lists", n_scenes=8, decisions_per_scene=24, seed=1)
    cfg = EncoderTrainConfig(epochs=8, batch_size=16, lr=2e-3, val_fraction=0.25, progress=False)
    text = TextEncoder()
    metrics = train_encoder(root / "lists", root / "out", cfg, seed=0, encoder_cfg=SMALL, text_encoder=text)
    return root, metrics, text


def test_split_is_by_scene(tmp_path) -> None:
    write_synthetic(tmp_path, n_scenes=5, decisions_per_scene=2)
    records = load_decision_lists(tmp_path).records
    train, val = split_by_scene(records, 0.4, seed=3)
    assert {r.scene_id for r in train}.isdisjoint({r.scene_id for r in val})
    assert len({r.scene_id for r in val}) == 2 and len(train) + len(val) == len(records)
    assert split_by_scene(records, 0.4, seed=3)[1] == val
    with pytest.raises(ValueError, match="val_fraction"):
        split_by_scene(records, 1.0, seed=0)


def test_held_out_split_gives_the_homes_the_encoder_was_validated_on(tmp_path) -> None:
    write_synthetic(tmp_path / "decisions" / "train", n_scenes=20, decisions_per_scene=2)
    records = load_decision_lists(tmp_path / "decisions" / "train").records
    _, val = split_by_scene(records, EncoderTrainConfig().val_fraction, seed=5)
    (tmp_path / "encoder").mkdir()
    summary = {"seed": 5, "val_scenes": sorted({r.scene_id for r in val})}
    (tmp_path / "encoder" / SUMMARY_NAME).write_text(json.dumps(summary))
    read, train, held_out = held_out_split(tmp_path)
    assert read == summary and len(train) + len(held_out) == len(records)
    assert [(r.scene_id, r.episode_id, r.step) for r in held_out] == [(r.scene_id, r.episode_id, r.step) for r in val]
    summary["val_scenes"] = summary["val_scenes"][1:]  # the list changed since the encoder trained
    (tmp_path / "encoder" / SUMMARY_NAME).write_text(json.dumps(summary))
    with pytest.raises(ValueError, match="the held-out homes differ from the ones the encoder was validated on"):
        held_out_split(tmp_path)


def test_accuracies_rise_above_chance(trained) -> None:
    _, metrics, _ = trained
    for key, margin in (("grounding_top1", 0.3), ("frontier_top1", 0.3), ("open_vocab_top1", 0.3)):
        assert metrics[key] > metrics[f"{key}_chance"] + margin, (key, metrics)
    assert metrics["decision_acc"] > metrics["decision_acc_chance"], metrics


def test_log_and_checkpoint(trained) -> None:
    root, metrics, text = trained
    lines = [json.loads(line) for line in (root / "out" / LOG_NAME).read_text().splitlines()]
    assert [line["epoch"] for line in lines] == list(range(1, 9))
    assert lines[-1]["val"] == metrics
    assert lines[-1]["train_loss"]["frontier"] < lines[0]["train_loss"]["frontier"]
    model = SceneEncoder.from_pretrained(root / "out", text)
    record = load_decision_lists(root / "lists").records[0]
    tokens, out = model.encode_features(record.features, record.instruction)
    assert tokens.embeddings.shape == (record.features.n_frontiers + record.features.n_objects, 64)
    assert torch.isfinite(out.decision_logits).all()


def test_relabelling_names_another_object_in_view(tmp_path) -> None:
    write_synthetic(tmp_path, n_scenes=2, decisions_per_scene=6, seed=4)
    rng = np.random.default_rng(0)
    for record in load_decision_lists(tmp_path).records:
        others = {c for c in record.object_categories if c and c != record.category}
        new = relabel(record, rng)
        if not others:
            assert new is None
            continue
        assert new is not None and new.instruction == new.category and new.category in others
        assert new.object_categories[new.target_object] == new.category and new.is_object_decision
        assert new.best_frontier == -1 and new.features is record.features  # no frontier label; same view
        new.validate()
    one = load_decision_lists(tmp_path).records[0]
    assert relabel(one, np.random.default_rng(5)) == relabel(one, np.random.default_rng(5))


def test_relabelling_share_is_checked(tmp_path) -> None:
    write_synthetic(tmp_path / "lists", n_scenes=2, decisions_per_scene=2)
    cfg = EncoderTrainConfig(epochs=1, progress=False, relabel_fraction=1.5)
    with pytest.raises(ValueError, match=r"relabel_fraction = 1\.5; expected a share in \[0, 1\]"):
        train_encoder(tmp_path / "lists", tmp_path / "out", cfg, seed=0, encoder_cfg=SMALL)


def test_empty_list_is_an_error(tmp_path) -> None:
    write_synthetic(tmp_path / "lists", n_scenes=0, decisions_per_scene=0)
    with pytest.raises(ValueError, match="no decisions"):
        train_encoder(tmp_path / "lists", tmp_path / "out", EncoderTrainConfig(progress=False), seed=0)


def test_zero_shot_metrics_score_novel_names_both_ways(trained) -> None:
    from softnav.pipeline.encoder import zero_shot_metrics

    root, _, text = trained
    model = SceneEncoder.from_pretrained(root / "out", text)
    records = load_decision_lists(root / "lists").records
    train_vocab = ["chair", "sofa", "bed", "toilet"]  # "sink" and "plant" are novel here
    out = zero_shot_metrics(model, records, train_vocab)
    novel_objects = sum(c in ("sink", "plant") for r in records for c in r.object_categories)
    assert out["novel_names"] == 2.0
    assert out["novel_open_vocab_top1_n"] == out["novel_only_open_vocab_top1_n"] == novel_objects
    assert out["novel_open_vocab_top1_chance"] == pytest.approx(1 / 6)  # ranked among all six names
    assert out["novel_only_open_vocab_top1_chance"] == pytest.approx(1 / 2)  # among the novel two
    assert out["novel_only_open_vocab_top1"] >= out["novel_open_vocab_top1"]  # fewer rivals, never worse
    novel_goals_in_view = sum(r.category in ("sink", "plant") and r.is_object_decision for r in records)
    assert out["novel_grounding_top1_n"] == novel_goals_in_view


def test_decision_threshold_calibration_known_answer() -> None:
    from softnav.train.encoder import calibrate_decision_threshold

    logits = np.array([-3.0, -1.0, 0.5, 1.0, 2.0, 4.0])
    labels = np.array([False, False, False, False, True, True])
    out = calibrate_decision_threshold(logits, labels, beta=0.5)
    assert out["decision_threshold"] == pytest.approx(1.5)  # the midpoint that keeps only the two positives
    assert out["precision"] == out["recall"] == out["fbeta"] == 1.0
    assert out["precision_at_0"] == pytest.approx(0.5) and out["recall_at_0"] == 1.0
    assert calibrate_decision_threshold(logits, labels, beta=0.0)["decision_threshold"] == 0.0
    assert calibrate_decision_threshold(logits, np.zeros(6, dtype=bool), beta=0.5)["decision_threshold"] == 0.0
    with pytest.raises(ValueError, match="matching 1-D"):
        calibrate_decision_threshold(logits, labels[:3], beta=0.5)


def test_calibrated_threshold_is_saved_and_loaded(trained, tmp_path) -> None:
    root, _, text = trained
    summary = json.loads((root / "out" / "train_summary.json").read_text())
    model = SceneEncoder.from_pretrained(root / "out", text)
    assert model.decision_threshold == summary["decision_calibration"]["decision_threshold"]
    model.decision_threshold = 1.25
    model.save_pretrained(tmp_path / "copy")
    assert SceneEncoder.from_pretrained(tmp_path / "copy", text).decision_threshold == 1.25
    (tmp_path / "copy" / CALIBRATION_NAME).write_text('{"decision_threshold": "high"}')
    with pytest.raises(ValueError, match="decision_threshold 'high' is not a finite number"):
        SceneEncoder.from_pretrained(tmp_path / "copy", text)


@pytest.mark.parametrize("mode", ["output", "input"])
def test_episode_position_encoder_learns_where_entities_are(trained, tmp_path, mode) -> None:
    """With an episode_position, the position head (and so a linear read-out of the queries) finds
    each entity's episode-frame coordinate in held-out homes; the egocentric encoder's queries do not
    carry it (its features never see the episode frame). With "output", everything but the encoding
    and its head trains exactly as in the egocentric encoder, so the 3d-policy's heads are its."""
    from softnav.encoders.features import collate, episode_xy
    from softnav.pipeline.probe import collect_tokens, probe_report

    root, _, text = trained
    cfg = EncoderTrainConfig(epochs=8, batch_size=16, lr=2e-3, val_fraction=0.25, progress=False)
    episode_cfg = dataclasses.replace(SMALL, episode_position=mode)
    train_encoder(root / "lists", tmp_path, cfg, seed=0, encoder_cfg=episode_cfg, text_encoder=text)
    model = SceneEncoder.from_pretrained(tmp_path, text)
    assert model.episode_positions
    summary = json.loads((tmp_path / "train_summary.json").read_text())
    records = load_decision_lists(root / "lists").records
    fit = [r for r in records if r.scene_id in summary["train_scenes"]]
    held = [r for r in records if r.scene_id in summary["val_scenes"]]
    with torch.no_grad():
        out = model(collate([r.features for r in held]), model.text_features([r.instruction for r in held]))
    slots = out.n_frontier_slots
    errors = []
    for i, r in enumerate(held):
        obj_xy, _ = episode_xy(r.features)
        pred = out.positions[i, slots : slots + r.features.n_objects].numpy()
        errors.extend(np.linalg.norm(pred - obj_xy, axis=1))
    assert np.median(errors) < 1.5, np.median(errors)  # entities lie within ±8 m of the start (mean: ~5 m)
    episode = probe_report(collect_tokens(model, fit, None), collect_tokens(model, held, None))["object"]["raw"]
    ego_model = SceneEncoder.from_pretrained(root / "out", text)
    ego = probe_report(collect_tokens(ego_model, fit, None), collect_tokens(ego_model, held, None))["object"]["raw"]
    assert episode["r2"] > 0.8 and episode["r2"] > ego["r2"] + 0.3, (episode, ego)
    if mode == "output":
        shared = ego_model.state_dict()
        for key, value in model.state_dict().items():
            if not key.startswith(("episode_position.", "position_head.")):
                assert torch.allclose(value, shared[key], atol=1e-6), key
        with torch.no_grad():
            ego_out = ego_model(
                collate([r.features for r in held]), ego_model.text_features([r.instruction for r in held])
            )
        assert torch.allclose(out.grounding_logits, ego_out.grounding_logits, atol=1e-5)
        assert torch.allclose(out.frontier_logits, ego_out.frontier_logits, atol=1e-5)
        assert not torch.allclose(out.queries, ego_out.queries)  # what the projector reads does change


def test_episode_frame_encoder_needs_the_frame(tmp_path) -> None:
    from test_encoders_synthetic import SMALL_FEATURES, make_record

    from softnav.encoders.features import collate

    text = TextEncoder()
    model = SceneEncoder(dataclasses.replace(SMALL, episode_position="output", features=SMALL_FEATURES), text)
    record = make_record(np.random.default_rng(0), "s", "e", 0, SMALL_FEATURES, with_frame=False)
    with pytest.raises(ValueError, match="no episode frame"):
        model(collate([record.features]), model.text_features([record.instruction]))
    with pytest.raises(ValueError, match="episode_position 'world'"):
        SceneEncoder(dataclasses.replace(SMALL, episode_position="world"), text)
    # an egocentric checkpoint saved before the option existed loads as egocentric
    ego = SceneEncoder(SMALL, text)
    ego.save_pretrained(tmp_path)
    data = json.loads((tmp_path / "scene_encoder_config.json").read_text())
    del data["episode_position"]
    (tmp_path / "scene_encoder_config.json").write_text(json.dumps(data))
    assert SceneEncoder.from_pretrained(tmp_path, text).cfg.episode_position == "none"


def test_episode_position_encoder_runs_in_bf16() -> None:
    """A frozen encoder cast to bf16 (runtime.cast_frozen keeps buffers fp32) still encodes."""
    from test_encoders_synthetic import SMALL_FEATURES, make_record

    from softnav.runtime import cast_frozen

    model = SceneEncoder(dataclasses.replace(SMALL, episode_position="output", features=SMALL_FEATURES), TextEncoder())
    record = make_record(np.random.default_rng(0), "s", "e", 0, SMALL_FEATURES)
    reference, _ = model.eval().encode_features(record.features, record.instruction)
    cast_frozen(torch.bfloat16, model)
    tokens, out = model.encode_features(record.features, record.instruction)
    assert out.positions is not None and out.positions.dtype == torch.float32
    assert np.allclose(tokens.embeddings.numpy(), reference.embeddings.numpy(), atol=0.1)


def test_held_out_names_are_never_trained_on(tmp_path) -> None:
    """With every non-val_seen name held out ("sofa", "plant" here), training sees neither, and the
    held-out homes score them zero-shot; the seen-name bias chosen there is saved and read back."""
    write_synthetic(tmp_path / "lists", n_scenes=6, decisions_per_scene=12, seed=2)
    cfg = EncoderTrainConfig(epochs=2, batch_size=16, val_fraction=0.34, progress=False, held_out_names=1.0)
    metrics = train_encoder(tmp_path / "lists", tmp_path / "out", cfg, seed=0, encoder_cfg=SMALL)
    summary = json.loads((tmp_path / "out" / "train_summary.json").read_text())
    assert summary["held_out_names"] == ["plant", "sofa"]
    assert not set(summary["train_vocab"]) & {"plant", "sofa"}
    assert metrics["held_out_names_novel_names"] == 2.0 and "held_out_names_novel_open_vocab_top1" in metrics
    bias = summary["seen_name_bias"]["seen_name_bias"]
    assert bias in SEEN_BIAS_CANDIDATES
    assert SceneEncoder.from_pretrained(tmp_path / "out").seen_name_bias == bias
    stop = summary["novel_name_stop"]  # the stop rule for names outside training, chosen on them
    assert stop["n_real"] > 0 and stop["n"] > stop["n_real"] and stop["naming_weight"] in NAMING_WEIGHTS
    saved = SceneEncoder.from_pretrained(tmp_path / "out").novel_name_stop
    assert saved == NovelNameStop(stop["decision_threshold"], stop["grounding_threshold"], stop["naming_weight"])


def test_name_exemplars_are_chosen_on_the_held_out_homes(tmp_path) -> None:
    """With `name_exemplars`, the grid of shrinkage and ridge strength is scored on the held-out homes
    and the best harmonic mean kept; the seen-name bias is then chosen on the exemplars' logits, and
    both are saved with the encoder, which then names objects by them."""
    write_synthetic(tmp_path / "lists", n_scenes=6, decisions_per_scene=12, seed=2)
    cfg = EncoderTrainConfig(epochs=2, batch_size=16, val_fraction=0.34, progress=False, held_out_names=1.0,
                             name_exemplars=True)  # fmt: skip
    train_encoder(tmp_path / "lists", tmp_path / "out", cfg, seed=0, encoder_cfg=SMALL)
    summary = json.loads((tmp_path / "out" / "train_summary.json").read_text())
    grid, chosen = summary["name_exemplars"]["grid"], summary["name_exemplars"]["chosen"]
    assert len(grid) == 9 and max(row["harmonic"] for row in grid) == next(
        row["harmonic"]
        for row in grid
        if (row["shrinkage"], row["ridge_strength"]) == (chosen["shrinkage"], chosen["ridge_strength"])
    )
    encoder = SceneEncoder.from_pretrained(tmp_path / "out")
    assert encoder.name_exemplars is not None and encoder.name_exemplars.shrinkage == chosen["shrinkage"]
    assert encoder.seen_name_bias == summary["seen_name_bias"]["seen_name_bias"]
    plain = EncoderTrainConfig(epochs=2, batch_size=16, val_fraction=0.34, progress=False, held_out_names=1.0)
    train_encoder(tmp_path / "lists", tmp_path / "plain", plain, seed=0, encoder_cfg=SMALL)
    assert SceneEncoder.from_pretrained(tmp_path / "plain").name_exemplars is None  # the default: by the cosine
    assert not json.loads((tmp_path / "plain" / "train_summary.json").read_text())["name_exemplars"]


def test_a_replicate_at_another_train_seed_keeps_the_held_out_homes_and_names(tmp_path) -> None:
    write_synthetic(tmp_path / "lists", n_scenes=6, decisions_per_scene=12, seed=2)
    runs = {}
    for train_seed in (-1, 1):
        cfg = EncoderTrainConfig(epochs=1, batch_size=16, val_fraction=0.34, progress=False, held_out_names=1.0,
                                 train_seed=train_seed)  # fmt: skip
        train_encoder(tmp_path / "lists", tmp_path / f"run{train_seed}", cfg, seed=0, encoder_cfg=SMALL)
        runs[train_seed] = json.loads((tmp_path / f"run{train_seed}" / "train_summary.json").read_text())
    for key in ("val_scenes", "held_out_names", "seed"):
        assert runs[-1][key] == runs[1][key]
    assert (runs[-1]["train_seed"], runs[1]["train_seed"]) == (0, 1)
    weights = [SceneEncoder.from_pretrained(tmp_path / f"run{s}").state_dict() for s in (-1, 1)]
    assert any(not torch.equal(weights[0][k], weights[1][k]) for k in weights[0])
    with pytest.raises(ConfigError, match="train_seed"):
        EncoderTrainConfig(train_seed=-2).check()


def test_without_names_drops_goals_and_unlabels_objects(tmp_path) -> None:
    write_synthetic(tmp_path, n_scenes=2, decisions_per_scene=8, seed=3)
    records = load_decision_lists(tmp_path).records
    kept = without_names(records, ["sofa"])
    assert len(kept) == sum(r.category != "sofa" for r in records)
    assert all("sofa" not in r.object_categories for r in kept)
    assert [len(r.object_categories) for r in kept] == [
        len(r.object_categories) for r in records if r.category != "sofa"
    ]
    assert held_out_names(["chair", "sofa", "plant", "bed"], 0.5, seed=0) in (["plant"], ["sofa"])  # never val_seen


def test_seen_bias_known_answer() -> None:
    """Two seen names always win by 2 over the right novel name: a bias above 2 fixes the novel
    objects without costing the seen ones (their margin is 5); the smallest such candidate wins."""
    seen = np.array([1.0, 1.0, 0.0])
    logits = np.array([[5.0, 0.0, 0.0], [0.0, 5.0, 0.0], [3.0, 0.0, 1.0], [0.0, 3.0, 1.0]])
    labels = np.array([0, 1, 2, 2])
    out = choose_seen_bias(logits, labels, seen)
    assert out["novel_top1_at_0"] == 0.0 and out["seen_top1"] == 1.0 and out["novel_top1"] == 1.0
    assert out["seen_name_bias"] == 2.25
    with pytest.raises(ValueError, match="both seen and novel"):
        choose_seen_bias(logits[:2], labels[:2], seen)


def test_training_runs_on_its_fixed_threads_and_repeats_bit_for_bit(tmp_path) -> None:
    from safetensors.torch import load_file

    from softnav.encoders.scene import WEIGHTS_NAME

    write_synthetic(tmp_path / "lists", n_scenes=4, decisions_per_scene=8, seed=2)
    cfg = EncoderTrainConfig(epochs=2, batch_size=8, val_fraction=0.25, progress=False, threads=1)
    text = TextEncoder()
    before = torch.get_num_threads()
    torch.set_num_threads(2)  # the machine's default must not leak into the training
    try:
        for name in ("a", "b"):
            train_encoder(tmp_path / "lists", tmp_path / name, cfg, seed=0, encoder_cfg=SMALL, text_encoder=text)
            assert torch.get_num_threads() == 2  # restored after training
        a, b = (load_file(tmp_path / name / WEIGHTS_NAME) for name in ("a", "b"))
    finally:
        torch.set_num_threads(before)
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    assert json.loads((tmp_path / "a" / SUMMARY_NAME).read_text())["threads"] == 1


@pytest.mark.parametrize("threads", [-1, 1.5, True])
def test_thread_count_is_checked(threads) -> None:
    from softnav._configbase import ConfigError

    with pytest.raises(ConfigError, match=r"encoder_training\.threads"):
        EncoderTrainConfig(threads=threads).check()
