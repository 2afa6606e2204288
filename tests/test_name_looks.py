"""Naming by observed looks and rival names: the measured look, known answers on synthetic names,
persistence, and the encoder's and the recipe's use of them."""

from __future__ import annotations

import colorsys
import json
import math

import numpy as np
import pytest
import torch
from test_encoders_synthetic import write_synthetic
from test_encoders_train import SMALL
from test_name_exemplars import _encoder_output

from softnav.encoders.config import EncoderTrainConfig
from softnav.encoders.looks import LOOK_DIM, LOOKS_NAME, NameLooks, fit_name_looks, object_looks
from softnav.encoders.scene import RIVALS_NAME, SceneEncoder
from softnav.sim.vocabulary import evaluation_only_categories, goal_categories, train_only_categories
from softnav.teacher.decision_lists import load_decision_lists
from softnav.train.encoder import LOOK_WEIGHTS, rival_names, train_encoder

E = 10  # name-embedding width of the synthetic world


def test_an_object_s_look_is_its_median_colour_in_hsv_and_its_box_size() -> None:
    """Every point of one object has the same colour but one outlier, and a padded point is black: the
    look is that colour (the median ignores the outlier and the pad) in colorsys' HSV, and the logs of
    the box's height and larger and smaller floor extent. An object without points is black."""
    rgb = (0.8, 0.3, 0.1)
    points = torch.zeros(1, 2, 5, 6)
    points[0, 0, :, 3:6] = torch.tensor(rgb)
    points[0, 0, 1, 3:6] = torch.tensor([0.0, 1.0, 0.0])  # one outlier
    mask = torch.ones(1, 2, 5, dtype=torch.bool)
    mask[0, 0, 4] = False  # a padded slot (black) is not a point
    mask[0, 1] = False
    box = torch.zeros(1, 2, 7)
    box[0, :, 3:6] = torch.tensor([0.4, 1.2, 2.0])
    look = object_looks(points, mask, box)
    assert look.shape == (1, 2, LOOK_DIM)
    h, s, v = colorsys.rgb_to_hsv(*rgb)
    expected = [math.cos(2 * math.pi * h), math.sin(2 * math.pi * h), s, v, math.log(1.2), math.log(2.0), math.log(0.4)]
    np.testing.assert_allclose(look[0, 0].numpy(), expected, atol=1e-6)
    np.testing.assert_allclose(look[0, 1, :4].numpy(), [1.0, 0.0, 0.0, 0.0])  # no points: black, hue 0


def test_hue_matches_colorsys_on_every_side_of_the_colour_wheel() -> None:
    rng = np.random.default_rng(0)
    colours = np.vstack([rng.uniform(size=(40, 3)), [[0.5, 0.5, 0.5], [0.0, 0.0, 0.0], [0.2, 0.9, 0.9]]])
    points = torch.tensor(colours, dtype=torch.float32)[None, :, None, :].expand(1, len(colours), 1, 3)
    points = torch.cat([torch.zeros_like(points), points], dim=-1)
    look = object_looks(points, torch.ones(1, len(colours), 1, dtype=torch.bool), torch.ones(1, len(colours), 7))[0]
    for row, colour in zip(look.numpy(), colours, strict=True):
        h, s, v = colorsys.rgb_to_hsv(*colour)
        np.testing.assert_allclose(row[:4], [math.cos(2 * math.pi * h), math.sin(2 * math.pi * h), s, v], atol=1e-5)


def _world(n_names: int, per_name: int, noise: float, seed: int) -> tuple[dict, np.ndarray, list[str]]:
    """Names with random embeddings whose look is a fixed linear map of the embedding, objects that
    look like their name up to Gaussian noise: what the ridge assumes, so a novel name's look is learnable."""
    rng = np.random.default_rng(seed)
    emb = rng.normal(size=(n_names, E))
    names = [f"name{i}" for i in range(n_names)]
    base = emb @ rng.normal(size=(E, LOOK_DIM))
    looks = np.repeat(base, per_name, axis=0) + noise * rng.normal(size=(n_names * per_name, LOOK_DIM))
    return dict(zip(names, emb, strict=True)), looks, [n for n in names for _ in range(per_name)]


def test_novel_names_are_named_by_their_predicted_looks() -> None:
    """Fitted on 40 names, the ridge predicts the other 10 names' looks: their objects are named right
    among those 10 far above chance; a trained name's look is its objects' mean and its variance the
    within-name one, a predicted look's variance is larger."""
    by_name, looks, labels = _world(50, 20, noise=0.1, seed=1)
    trained = {f"name{i}" for i in range(40)}
    keep = [i for i, n in enumerate(labels) if n in trained]
    fitted = fit_name_looks(looks[keep], [labels[i] for i in keep], by_name)
    assert fitted.names == sorted(trained) and fitted.weight == 1.0
    novel = [f"name{i}" for i in range(40, 50)]
    test = [i for i, n in enumerate(labels) if n in set(novel)]
    table = torch.tensor(np.stack([by_name[n] for n in novel]))
    scores = fitted.log_likelihoods(torch.tensor(looks[test]), novel, table).numpy()
    hits = np.array(novel)[scores.argmax(1)] == np.array([labels[i] for i in test])
    assert hits.mean() > 0.9  # chance is 0.1
    first = fitted.names[0]
    mean, var = fitted.looks([first, novel[0]], torch.tensor(np.stack([by_name[first], by_name[novel[0]]])))
    np.testing.assert_allclose(mean[0], looks[[i for i, n in enumerate(labels) if n == first]].mean(0))
    np.testing.assert_allclose(var[0], fitted.within_var)
    assert (var[1] > var[0]).all()
    with pytest.raises(ValueError, match="name embeddings"):
        fitted.looks(novel, table[:, :4])
    with pytest.raises(ValueError, match="attributes"):
        fitted.log_likelihoods(torch.zeros(3, 5), novel, table)


def test_fit_checks_its_input() -> None:
    by_name, looks, labels = _world(6, 3, noise=0.1, seed=2)
    with pytest.raises(ValueError, match="one name each"):
        fit_name_looks(looks[:, :5], labels, by_name)
    with pytest.raises(ValueError, match="at least 3 names"):
        fit_name_looks(looks[:6], labels[:6], by_name)


def test_looks_are_saved_and_loaded(tmp_path) -> None:
    by_name, looks, labels = _world(8, 5, noise=0.1, seed=3)
    fitted = fit_name_looks(looks, labels, by_name)
    fitted.weight = 0.5
    fitted.save(tmp_path)
    back = NameLooks.load(tmp_path)
    assert back is not None and back.names == fitted.names and back.weight == 0.5
    np.testing.assert_array_equal(back.ridge, fitted.ridge)
    assert NameLooks.load(tmp_path / "elsewhere") is None
    data = json.loads((tmp_path / LOOKS_NAME).read_text())
    (tmp_path / LOOKS_NAME).write_text(json.dumps({**data, "within_var": [-1.0] * LOOK_DIM}))
    with pytest.raises(ValueError, match="positive variances"):
        NameLooks.load(tmp_path)
    (tmp_path / LOOKS_NAME).write_text(json.dumps({k: v for k, v in data.items() if k != "ridge"}))
    with pytest.raises(ValueError, match="not a name-looks file"):
        NameLooks.load(tmp_path)


def test_the_encoder_adds_the_looks_to_its_name_logits(tmp_path) -> None:
    """With name looks, the outputs carry each object's look and the name logits gain `weight` times
    their log-likelihood (in `name_logits` and `naming_probs` alike); they survive a save and load.
    Without them, the outputs carry no look and the logits are the encoder's own."""
    encoder = SceneEncoder(SMALL).eval()
    encoder.vocabulary = ["chair", "sofa", "bed", "lamp", "table"]
    plain = _encoder_output(encoder)
    assert plain.object_looks is None
    names = [*encoder.vocabulary, "armchair"]
    embeddings = encoder.text_encoder.encode(names)
    rng = np.random.default_rng(5)
    by_name = dict(zip(names, embeddings.numpy(), strict=True))
    labels = [names[i % 5] for i in range(40)]
    encoder.name_looks = fit_name_looks(rng.normal(size=(40, LOOK_DIM)), labels, by_name)
    encoder.name_looks.weight = 0.7
    out = _encoder_output(encoder)
    assert out.object_looks is not None and out.object_looks.shape == (1, 3, LOOK_DIM)
    extra = encoder.name_looks.log_likelihoods(out.object_looks, names, embeddings)
    looks, encoder.name_looks = encoder.name_looks, None
    own = encoder.name_logits(out, names, embeddings)  # the same objects, named without the looks
    encoder.name_looks = looks
    torch.testing.assert_close(encoder.name_logits(out, names, embeddings), (own.double() + 0.7 * extra).float())
    with pytest.raises(ValueError, match="carries none"):
        encoder.name_logits(plain, names, embeddings)
    encoder.save_pretrained(tmp_path)
    loaded = SceneEncoder.from_pretrained(tmp_path)
    assert loaded.name_looks is not None and loaded.name_looks.weight == 0.7
    torch.testing.assert_close(loaded.naming_probs(out, "armchair"), encoder.naming_probs(out, "armchair"))


def test_name_looks_are_chosen_on_the_held_out_homes(tmp_path) -> None:
    """With `name_looks`, the looks are fitted on the training homes and their weight chosen on the
    held-out homes by the best harmonic mean of the grid (weight 0 = off: the encoder then keeps no
    looks); the seen-name bias is chosen after, on the logits with the looks, and all of it is saved."""
    write_synthetic(tmp_path / "lists", n_scenes=6, decisions_per_scene=12, seed=2)
    cfg = EncoderTrainConfig(epochs=2, batch_size=16, val_fraction=0.34, progress=False, held_out_names=1.0,
                             name_exemplars=True, name_looks=True)  # fmt: skip
    train_encoder(tmp_path / "lists", tmp_path / "out", cfg, seed=0, encoder_cfg=SMALL)
    summary = json.loads((tmp_path / "out" / "train_summary.json").read_text())
    grid, chosen = summary["name_looks"]["grid"], summary["name_looks"]["chosen"]
    assert [row["weight"] for row in grid] == list(LOOK_WEIGHTS)
    best = max(row["harmonic"] for row in grid)
    assert next(row["harmonic"] for row in grid if row["weight"] == chosen["weight"]) == best
    assert all(row["harmonic"] < best for row in grid if row["weight"] < chosen["weight"])  # ties: the smaller
    encoder = SceneEncoder.from_pretrained(tmp_path / "out")
    if chosen["weight"] == 0:
        assert encoder.name_looks is None
    else:
        assert encoder.name_looks is not None and encoder.name_looks.weight == chosen["weight"]
    assert encoder.seen_name_bias == summary["seen_name_bias"]["seen_name_bias"]


def test_rival_names_compete_with_a_novel_goal_s_name(tmp_path) -> None:
    """A rival name takes probability from a novel goal's name (never from itself when it is the
    goal), a trained goal keeps its entry, and the rivals survive a save and load."""
    encoder = SceneEncoder(SMALL).eval()
    encoder.vocabulary = ["chair", "sofa", "bed"]
    out = _encoder_output(encoder)
    alone = encoder.naming_probs(out, "armchair")
    encoder.rival_names = ["stool", "armchair"]
    with_rivals = encoder.naming_probs(out, "armchair")
    assert (with_rivals < alone).all()  # "stool" competes; "armchair" is not its own rival
    names = ["chair", "sofa", "bed", "stool", "armchair"]
    expected = torch.softmax(encoder.name_logits(out, names, encoder.text_encoder.encode(names)), -1)[..., -1]
    torch.testing.assert_close(with_rivals, expected)
    trained = encoder.naming_probs(out, "sofa")
    names = ["chair", "sofa", "bed", "stool", "armchair"]
    torch.testing.assert_close(
        trained, torch.softmax(encoder.name_logits(out, names, encoder.text_encoder.encode(names)), -1)[..., 1]
    )
    encoder.save_pretrained(tmp_path)
    assert SceneEncoder.from_pretrained(tmp_path).rival_names == ["armchair", "stool"]
    (tmp_path / RIVALS_NAME).write_text('{"stool": 1}')
    with pytest.raises(ValueError, match="list of category names"):
        SceneEncoder.from_pretrained(tmp_path)


def test_the_background_vocabulary_holds_no_trained_held_out_home_or_evaluation_name(tmp_path) -> None:
    """`rival_names` are training-vocabulary names absent from training and from the held-out homes;
    never an evaluation-only name."""
    write_synthetic(tmp_path / "lists", n_scenes=4, decisions_per_scene=6, seed=3)
    records = load_decision_lists(tmp_path / "lists").records
    train_vocab = ["chair", "bed", "toilet"]
    rivals = rival_names(train_vocab, records)
    held_out_home_names = {c for r in records for c in r.object_categories if c} | {r.category for r in records}
    assert rivals and not set(rivals) & (set(train_vocab) | held_out_home_names)
    assert not set(rivals) & set(evaluation_only_categories())
    assert set(rivals) <= set(goal_categories("val_seen")) | set(train_only_categories())
    assert rivals == sorted(rivals)
