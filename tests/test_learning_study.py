"""The learning study: fixed held-out train homes, nested training sets, both decodings scored,
a point that resumes after a kill, and its table and figure."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from _train_helpers import make_base_lm, make_samples, one_thread, tiny_sft_config
from safetensors.torch import load_file
from typer.testing import CliRunner

from softnav.cli import app
from softnav.pipeline.learning_study import (
    compare_point_errors,
    compare_points,
    load_points,
    parse_reference,
    plot_scaling,
    plot_training_curves,
    replicate_groups,
    rescore_point,
    run_point,
    score_point_on,
    study_split,
    study_table,
    training_curve,
    training_subset,
)
from softnav.teacher.sft_samples import SFTSampleWriter, load_sft_samples, target_label

HERE = Path(__file__).parent
_threads = pytest.fixture(scope="module", autouse=True)(one_thread)


def _write_pool(directory: Path, samples) -> Path:
    writer = SFTSampleWriter(directory)
    episodes: dict[str, list] = {}
    for s in samples:
        episodes.setdefault(s.episode_id, []).append(s)
    for episode_id, rows in episodes.items():
        for s in rows:
            writer.add(s)
        writer.end_episode(episode_id)
    writer.close()
    return directory


@pytest.fixture(scope="module")
def base_lm(tmp_path_factory):
    return make_base_lm(tmp_path_factory.mktemp("base") / "lm")


@pytest.fixture(scope="module")
def pool(tmp_path_factory):
    # 5 homes of 4 samples: val_fraction 0.3 holds out 2 homes (8 samples) and trains on 12
    return _write_pool(tmp_path_factory.mktemp("pool") / "sft", make_samples(n_scenes=5, per_scene=4))


def test_held_out_homes_stay_put_and_training_sets_are_nested() -> None:
    small, large = make_samples(n_scenes=5, per_scene=2), make_samples(n_scenes=5, per_scene=6)
    (_, held_small), (train_large, held_large) = study_split(small, 0.3, 0), study_split(large, 0.3, 0)
    assert {s.scene_id for s in held_small} == {s.scene_id for s in held_large} and len(held_small) == 4
    assert not {s.scene_id for s in train_large} & {s.scene_id for s in held_large}
    keys = [{(s.episode_id, s.step) for s in training_subset(train_large, n, 0)} for n in (3, 9, 18)]
    assert keys[0] < keys[1] < keys[2] and len(keys[2]) == 18
    with pytest.raises(ValueError, match="--train-samples 19: expected 1 to 18"):
        training_subset(train_large, 19, 0)
    with pytest.raises(ValueError, match="holds out no home"):
        study_split(small, 0.0, 0)


def _tensors(point: Path) -> dict[str, torch.Tensor]:
    final = point / "policy" / "final"
    out = {}
    for name in ("lora/adapter_model.safetensors", "projector/projector.safetensors"):
        out.update({f"{name}:{k}": v for k, v in load_file(str(final / name)).items()})
    return out


def test_a_point_scores_both_decodings_and_resumes_after_a_kill(base_lm, pool, tmp_path) -> None:
    straight = run_point(tiny_sft_config(base_lm, epochs=3), "softnav", pool, None, None, tmp_path / "straight", 8)
    assert straight["n_train"] == 8 and straight["n_held_out"] == 8 and len(straight["held_out_homes"]) == 2
    assert straight["steps"] == 6 and straight["grammar"]["parse_rate"] == 1.0  # the grammar always parses
    assert set(straight["free"]) == set(straight["grammar"]) and straight["free"]["n"] == 8

    killed = tmp_path / "killed"
    proc = subprocess.run(
        [sys.executable, str(HERE / "study_kill_script.py"), str(base_lm), str(pool), str(killed), "3"],
        capture_output=True, text=True, timeout=180,
    )  # fmt: skip
    assert proc.returncode == -9, proc.stderr[-2000:]
    assert not (killed / "study.json").exists() and (killed / "policy" / "checkpoints" / "step-000002").is_dir()
    resumed = run_point(tiny_sft_config(base_lm, epochs=3), "softnav", pool, None, None, killed, 8)
    a, b = _tensors(tmp_path / "straight"), _tensors(killed)
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    for decoding in ("free", "grammar"):
        assert resumed[decoding] == straight[decoding]

    # a finished point is read back, not trained again (even with another recipe asked for)
    done = killed / "study.json"
    stamp = done.stat().st_mtime_ns
    again = run_point(tiny_sft_config(base_lm, epochs=9), "softnav", pool, None, None, killed, 8)
    assert again == json.loads(done.read_text()) and done.stat().st_mtime_ns == stamp


def test_a_point_scores_its_training_samples_and_a_rescore_agrees(base_lm, pool, tmp_path) -> None:
    """A point also scores as many of its training samples as it holds out (does it fit them?); a
    rescore of the finished point rebuilds it from its files and gets the same figures."""
    record = run_point(tiny_sft_config(base_lm, epochs=2), "softnav", pool, None, None, tmp_path / "p", 8)
    assert record["train_free"]["n"] == 8 and record["lora"]["r"] == tiny_sft_config(base_lm).lora.r
    assert record["recipe"]["train_seed"] == -1  # a replicate's own seed would show here
    for key in ("nearest_entity_in_teacher_top3", "nearest_entity_kind_is_target_kind"):
        assert key in record["free"] and key in record["train_free"]
    trained = (tmp_path / "p" / "policy" / "final" / "val_decisions-free.jsonl").read_text()
    assert len(trained.splitlines()) == 8
    again = rescore_point(tmp_path / "p", pool)
    assert again["free"] == record["free"] and again["train_free"] == record["train_free"]
    assert (tmp_path / "p" / "policy" / "final" / "val_decisions-free.jsonl").read_text() == trained
    same = compare_points(tmp_path / "p", tmp_path / "p", resamples=200)
    assert same.n == 8 and same.metrics["sr"].delta == 0.0
    errors = compare_point_errors(tmp_path / "p", tmp_path / "p", resamples=200)
    parsed = [json.loads(x) for x in trained.splitlines() if "error" in json.loads(x)]
    if len(parsed) == 8:  # every answer parsed: the errors pair, and a point is never below itself
        assert errors.delta == 0.0 and errors.p_b_lower == 1.0 and errors.n == 8
    else:  # an unparsed answer has no error to pair
        assert errors is None
    assert json.loads((tmp_path / "p" / "study.json").read_text()) == again
    assert record["tenths"] == again["tenths"] == "argmax"
    mean = rescore_point(tmp_path / "p", pool, tenths="mean")  # both decodings again, under the other rule
    assert mean["tenths"] == "mean" and mean["grammar"]["n"] == mean["free"]["n"] == 8
    grammar = (tmp_path / "p" / "policy" / "final" / "val_decisions-grammar.jsonl").read_text().splitlines()
    assert len(grammar) == 8 and all(json.loads(x)["episode_id"] for x in grammar)
    with pytest.raises(FileNotFoundError, match=r"no study\.json"):
        rescore_point(tmp_path / "missing", pool)
    # every decision of another directory (here the whole pool, training homes too) scored by the point
    scores, lines = score_point_on(tmp_path / "p", pool)
    assert scores["grammar"]["n"] == len(lines) == len(load_sft_samples(pool)) and scores["tenths"] == "argmax"
    assert scores["grammar"]["parse_rate"] == 1.0  # the grammar always parses


def test_the_table_and_the_figure_show_every_point(base_lm, pool, tmp_path) -> None:
    for n in (4, 12):
        run_point(tiny_sft_config(base_lm, max_steps=1), "softnav", pool, None, None, tmp_path / f"n{n}", n)
    points = load_points([tmp_path / "n4", tmp_path / "n12" / "study.json"])
    rows = study_table(points)
    assert len(rows) == 4 and rows[2].startswith("| n4 | softnav | 4 | 1 |") and "| n12 | softnav | 12 |" in rows[3]
    sign, units, tenths = rows[2].rstrip(" |").split("| ")[-1].split(" / ")  # the answer's loss by place
    assert all(float(v) > 0 for v in (sign, units, tenths))
    figure = plot_scaling(points, tmp_path / "fig" / "scaling.png")
    assert figure.stat().st_size > 10_000
    chance = [parse_reference("random frontier=0.153"), parse_reference("a = b=0.5")]
    assert chance == [("random frontier", 0.153), ("a = b", 0.5)]
    with_chance = plot_scaling(points, tmp_path / "fig" / "scaling-chance.png", chance)
    assert with_chance.read_bytes() != figure.read_bytes()  # the reference lines are drawn
    for bad in ("0.153", "random=", "random=1.5", "=0.2"):
        with pytest.raises(ValueError, match="LABEL=SHARE"):
            parse_reference(bad)
    with pytest.raises(FileNotFoundError, match=r"no study\.json"):
        load_points([tmp_path])
    curve = training_curve(tmp_path / "n4")  # one step each: its loss, rate and gradient norm
    assert curve.steps.tolist() == [1] and curve.loss[0] > 0 and curve.lora_lr[0] > 0 and curve.grad_norm[0] > 0
    named = [(name, training_curve(tmp_path / name)) for name in ("n4", "n12")]
    curves = plot_training_curves(named, tmp_path / "fig" / "curves.png")
    assert curves.stat().st_size > 10_000
    (tmp_path / "copies").mkdir()
    copy = tmp_path / "copies" / "n4.json"
    copy.write_text((tmp_path / "n4" / "study.json").read_text())
    with pytest.raises(FileNotFoundError, match="carries no training curve"):
        training_curve(copy.parent)
    # the command's stdout is the table alone (the docs redirect it into a file); what it wrote, on stderr
    args = ["study-table", str(tmp_path / "n4"), str(tmp_path / "n12"), "--curves", str(tmp_path / "cli.png")]
    shown = CliRunner().invoke(app, args)
    assert shown.exit_code == 0, shown.output
    assert shown.stdout.splitlines() == rows and "cli.png" in shown.stderr and (tmp_path / "cli.png").is_file()


def _record(n: int, agreement: float, train_seed: int | None = None, epochs: int = 6) -> dict:
    """A finished point's record, as much of it as the curve reads."""
    recipe = {"epochs": epochs, "projector_lr": 1e-3, "lora_lr": 1e-3}
    if train_seed is not None:  # points trained before the option record no seed
        recipe["train_seed"] = train_seed
    scores = {"parse_rate": 1.0, "nearest_entity_is_target": agreement, "coordinate_error_median": 1.0}
    return {"agent": "softnav", "n_train": n, "pool": "p", "recipe": recipe, "free": scores, "grammar": scores}


def test_replicates_of_a_size_are_grouped_and_other_recipes_refused(tmp_path) -> None:
    """Points of one agent and size that differ only in sft.train_seed are one size's runs; the
    figure draws their mean and each run. Another recipe or pool at that size, or a seed twice, is refused."""
    points = [
        ("n300", _record(300, 0.1)),
        ("n4800-run1", _record(4800, 0.3, train_seed=1)),
        ("n4800", _record(4800, 0.6)),  # before sft.train_seed: its run's seed was sft.seed
    ]
    groups = replicate_groups(points)
    assert [(n, [name for name, _ in runs]) for n, runs in groups["softnav"]] == [
        (300, ["n300"]),
        (4800, ["n4800-run1", "n4800"]),
    ]
    once = plot_scaling(points[:2], tmp_path / "one-run-each.png")
    both = plot_scaling(points, tmp_path / "replicates.png")
    assert once.stat().st_size > 10_000 and both.read_bytes() != once.read_bytes()
    with pytest.raises(ValueError, match=r"n4800 and n4800-e8: .*differ in recipe;"):
        replicate_groups([points[2], ("n4800-e8", _record(4800, 0.3, epochs=8))])
    with pytest.raises(ValueError, match=r"the same sft\.train_seed twice"):
        replicate_groups([points[2], ("again", _record(4800, 0.5, train_seed=-1))])
    # a pool regenerated at the same path (another encoder's teacher) is another run, not a replicate
    first_pool = {**_record(4800, 0.6), "pool_samples": 7446, "n_held_out": 105}
    regenerated = {**_record(4800, 0.5, train_seed=1), "pool_samples": 7638, "n_held_out": 104}
    with pytest.raises(ValueError, match=r"differ in n_held_out, pool_samples;"):
        replicate_groups([("n4800", first_pool), ("n4800-regenerated", regenerated)])


def test_alignment_examples_show_one_entity_and_answer_its_coordinate() -> None:
    from softnav.train.alignment import alignment_samples

    samples = make_samples(n_scenes=2, per_scene=3)
    examples = alignment_samples(samples, 10, seed=0)
    assert len(examples) == 10 and len({(e.episode_id, e.step, e.extra["aligned_entity"]) for e in examples}) == 10
    for e in examples:
        source = next(s for s in samples if (s.episode_id, s.step) == (e.episode_id, e.step))
        j = e.extra["aligned_entity"]
        assert len(e.scene.kinds) == 1 and e.target_index == 0 and e.visual is None
        np.testing.assert_array_equal(np.asarray(e.scene.embeddings)[0], np.asarray(source.scene.embeddings)[j])
        assert e.target_label == target_label(source.frame, source.scene.positions[j])
        e.validate()


def test_sft_starts_from_the_aligned_weights(base_lm, pool, tmp_path) -> None:
    """With `align_samples`, stage 1 trains into OUT/align/ and SFT starts from its weights (and the
    two stages resume separately); without, SFT starts from the fresh projector."""
    from softnav.train.alignment import train_with_alignment
    from softnav.train.sft import build_policy, load_weights

    samples = load_sft_samples(pool)[:8]
    cfg = tiny_sft_config(base_lm, max_steps=1, align_samples=12)
    result, aligned = train_with_alignment(samples, tmp_path / "a", cfg, evaluate=False)
    assert aligned is not None and aligned.steps == 3 and result.steps == 1  # 12 examples / 4 per step
    fresh, _ = build_policy(cfg, samples)
    before = {k: v.clone() for k, v in fresh.projector.state_dict().items()}
    load_weights(fresh, tmp_path / "a" / "align" / "final")
    stage1 = load_file(str(tmp_path / "a" / "align" / "final" / "projector" / "projector.safetensors"))
    assert all(torch.equal(fresh.projector.state_dict()[k], stage1[k]) for k in stage1)
    assert any(not torch.equal(before[k], stage1[k]) for k in stage1)  # stage 1 moved the projector
    plain, none = train_with_alignment(samples, tmp_path / "b", tiny_sft_config(base_lm, max_steps=1), evaluate=False)
    assert none is None and not (tmp_path / "b" / "align").exists()
    a, b = _tensors_of(result.final_dir), _tensors_of(plain.final_dir)
    assert any(not torch.equal(a[k], b[k]) for k in a)


def _tensors_of(final: Path) -> dict[str, torch.Tensor]:
    return load_file(str(final / "projector" / "projector.safetensors"))


def test_the_alignment_stage_is_scored_on_single_entities_of_the_held_out_homes(base_lm, pool, tmp_path) -> None:
    """Stage 1 writes one token's coordinate: it is scored on that, on entities of held-out homes only."""
    from softnav.train.alignment import train_with_alignment

    samples = load_sft_samples(pool)
    train, held_out = study_split(samples, 0.3, 0)
    cfg = tiny_sft_config(base_lm, max_steps=1, align_samples=8)
    _, aligned = train_with_alignment(train, tmp_path / "a", cfg, held_out=held_out)
    entities = sum(len(s.scene.kinds) for s in held_out)
    assert aligned is not None and aligned.val["n"] == min(200, entities)
    assert aligned.val["loss_by_place"]["units"] is not None
    lines = (tmp_path / "a" / "align" / "final" / "val_decisions-free.jsonl").read_text().splitlines()
    held_homes = {s.scene_id for s in held_out}
    assert len(lines) == aligned.val["n"]
    assert {json.loads(x)["episode_id"].split("@")[0] for x in lines} <= {s.episode_id for s in held_out}
    assert not held_homes & {s.scene_id for s in train}
