"""Predicted name exemplars: known answers on synthetic embeddings, persistence, and the encoder's use."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from test_encoders_train import SMALL

from softnav.encoders.exemplars import EXEMPLARS_META, NameExemplars, fit_name_exemplars, fit_temperature
from softnav.encoders.scene import SceneEncoder

E, D = 12, 6  # name-embedding and object-embedding widths of the synthetic world


def _world(n_names: int, per_name: int, noise: float, seed: int) -> tuple[dict, np.ndarray, list[str], np.ndarray]:
    """Names with random unit embeddings; each object is a fixed linear map of its name's embedding
    plus Gaussian noise: the structure the exemplars assume, so a novel name's exemplar is learnable."""
    rng = np.random.default_rng(seed)
    emb = rng.normal(size=(n_names, E))
    emb /= np.linalg.norm(emb, axis=1, keepdims=True)
    names = [f"name{i}" for i in range(n_names)]
    a = rng.normal(size=(E, D))
    x = np.repeat(emb @ a, per_name, axis=0) + noise * rng.normal(size=(n_names * per_name, D))
    labels = [n for n in names for _ in range(per_name)]
    return dict(zip(names, emb, strict=True)), x, labels, a


def test_novel_names_are_named_by_their_predicted_exemplars() -> None:
    """Fitted on 40 names, the ridge predicts the other 10 names' exemplars: their objects are named
    right among those 10 far above chance, and a trained name's exemplar is its objects' mean."""
    by_name, x, labels, _ = _world(50, 20, noise=0.05, seed=0)
    names = sorted(by_name, key=lambda n: int(n[4:]))
    trained, novel = names[:40], names[40:]
    keep = [i for i, n in enumerate(labels) if n in set(trained)]
    ex = fit_name_exemplars(x[keep], [labels[i] for i in keep], by_name, shrinkage=0.1, ridge_strength=0.01)
    assert ex.names == sorted(trained)
    white = x @ ex.whiten
    first = [i for i, n in enumerate(labels) if n == ex.names[0]]
    np.testing.assert_allclose(ex.means[0], white[first].mean(0), atol=1e-9)
    test = [i for i, n in enumerate(labels) if n in set(novel)]
    table = torch.tensor(np.stack([by_name[n] for n in novel]))
    logits = ex.logits(torch.tensor(x[test]), ex.exemplars(novel, table)).numpy()
    hits = np.array(novel)[logits.argmax(1)] == np.array([labels[i] for i in test])
    assert hits.mean() > 0.9  # chance is 0.1
    pair = torch.tensor(np.stack([by_name[ex.names[0]], by_name[novel[0]]]))
    trained_rows = ex.exemplars([ex.names[0], "nameless"], pair)
    np.testing.assert_allclose(trained_rows[0], ex.means[0])  # a trained name: its mean, whatever its embedding
    with pytest.raises(ValueError, match="name embeddings"):
        ex.exemplars(novel, table[:, :5])


def test_temperature_follows_the_spread_of_a_name_s_objects() -> None:
    """Noisier objects make a name's probability less sure, so the fitted temperature rises."""
    temperatures = []
    for noise in (0.05, 0.5):
        by_name, x, labels, _ = _world(30, 20, noise=noise, seed=1)
        ex = fit_name_exemplars(x, labels, by_name, shrinkage=0.1, ridge_strength=0.1)
        _, x_new, labels_new, _ = _world(30, 10, noise=noise, seed=1)  # same names and map, new objects
        temperatures.append(fit_temperature(ex, x_new, labels_new))
    assert temperatures[0] < temperatures[1]
    with pytest.raises(ValueError, match="trained names"):
        fit_temperature(ex, x[:3], ["unknown"] * 3)


def test_fit_checks_its_settings() -> None:
    by_name, x, labels, _ = _world(5, 4, noise=0.1, seed=2)
    with pytest.raises(ValueError, match="shrinkage"):
        fit_name_exemplars(x, labels, by_name, shrinkage=0.0, ridge_strength=1.0)
    with pytest.raises(ValueError, match="at least two names"):
        fit_name_exemplars(x[:4], labels[:4], by_name, shrinkage=0.1, ridge_strength=1.0)


def test_exemplars_are_saved_and_loaded(tmp_path) -> None:
    by_name, x, labels, _ = _world(8, 5, noise=0.1, seed=3)
    ex = fit_name_exemplars(x, labels, by_name, shrinkage=0.3, ridge_strength=1.0)
    ex.temperature = 3.5
    ex.save(tmp_path)
    back = NameExemplars.load(tmp_path)
    assert back is not None and back.names == ex.names and back.temperature == 3.5 and back.shrinkage == 0.3
    np.testing.assert_array_equal(back.ridge, ex.ridge)
    assert NameExemplars.load(tmp_path / "elsewhere") is None
    meta = json.loads((tmp_path / EXEMPLARS_META).read_text())
    (tmp_path / EXEMPLARS_META).write_text(json.dumps({**meta, "temperature": -1}))
    with pytest.raises(ValueError, match="temperature"):
        NameExemplars.load(tmp_path)
    (tmp_path / EXEMPLARS_META).unlink()
    with pytest.raises(FileNotFoundError, match=EXEMPLARS_META):
        NameExemplars.load(tmp_path)


def _encoder_output(encoder: SceneEncoder, n_objects: int = 3):
    from softnav.encoders.features import SceneBatch

    b = SceneBatch(
        object_points=torch.rand(1, n_objects, 8, 6), object_point_mask=torch.ones(1, n_objects, 8, dtype=torch.bool),
        object_box=torch.rand(1, n_objects, 7), object_mask=torch.ones(1, n_objects, dtype=torch.bool),
        frontier_feats=torch.rand(1, 1, 9), frontier_crops=torch.zeros(1, 1, 2, 24, 24),
        frontier_mask=torch.ones(1, 1, dtype=torch.bool), object_episode_xy=torch.zeros(1, n_objects, 2),
        frontier_episode_xy=torch.zeros(1, 1, 2),
    )  # fmt: skip
    with torch.no_grad():
        return encoder(b, encoder.text_features(["find the chair"]))


def test_the_encoder_names_by_exemplars_when_it_has_them(tmp_path) -> None:
    """Without exemplars, names rank by the open-vocabulary cosine; with them, by the exemplars'
    log-likelihood, in `name_logits` and in `naming_probs` alike; they survive a save and load."""
    encoder = SceneEncoder(SMALL).eval()
    encoder.vocabulary = ["chair", "sofa", "bed"]
    out = _encoder_output(encoder)
    names = ["chair", "sofa", "bed", "armchair"]
    embeddings = encoder.text_encoder.encode(names)
    torch.testing.assert_close(encoder.name_logits(out, names, embeddings), encoder.open_vocab_logits(out, embeddings))
    rng = np.random.default_rng(4)
    objects = rng.normal(size=(30, SMALL.text_dim))
    by_name = dict(zip(names[:3], embeddings[:3].numpy(), strict=True))
    encoder.name_exemplars = fit_name_exemplars(objects, [names[i % 3] for i in range(30)], by_name, 0.5, 1.0)
    encoder.name_exemplars.temperature = 7.0
    expected = encoder.name_exemplars.logits(out.object_text, encoder.name_exemplars.exemplars(names, embeddings))
    torch.testing.assert_close(encoder.name_logits(out, names, embeddings), expected)
    torch.testing.assert_close(encoder.naming_probs(out, "armchair"), torch.softmax(expected, -1)[..., -1])
    encoder.save_pretrained(tmp_path)
    loaded = SceneEncoder.from_pretrained(tmp_path)
    assert loaded.name_exemplars is not None and loaded.name_exemplars.temperature == 7.0
    torch.testing.assert_close(loaded.naming_probs(out, "armchair"), encoder.naming_probs(out, "armchair"))
