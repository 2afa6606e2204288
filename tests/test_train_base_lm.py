"""The base-LM corpus (train homes only, deterministic, correct arithmetic) and its pretraining."""

import re

import numpy as np
import pytest
import torch
from _train_helpers import TINY_LM, one_thread
from transformers import AutoModelForCausalLM

from softnav.geometry import parse_coordinate
from softnav.policy.lm import load_tokenizer
from softnav.sim.homes import generate_home
from softnav.teacher.corpus import DELIMITER, build_corpus
from softnav.train.base_lm import train_base_lm
from softnav.train.config import BaseLMConfig, CorpusConfig

_threads = pytest.fixture(scope="module", autouse=True)(one_thread)
COORD = r"(-?\d+\.\d, -?\d+\.\d)"


@pytest.fixture(scope="module")
def homes():
    return [generate_home(f"train-{i:03d}", "train", 0) for i in range(2)]


def _lines(docs):
    return [line for doc in docs for line in doc.splitlines()]


def test_corpus_is_deterministic_and_refuses_evaluation_homes(homes):
    a = build_corpus(homes, seed=3, arithmetic=50, layouts=1, questions_per_layout=2)
    assert a == build_corpus(homes, seed=3, arithmetic=50, layouts=1, questions_per_layout=2)
    assert a != build_corpus(homes, seed=4, arithmetic=50, layouts=1, questions_per_layout=2)
    evaluation = generate_home("val-000", "val_unseen", 0)
    with pytest.raises(ValueError, match=r"train homes only.*val_unseen"):
        build_corpus([*homes, evaluation], seed=0)
    with pytest.raises(ValueError, match="at least one train home"):
        build_corpus([], seed=0)
    text = "\n".join(a)
    assert "<|scene_token|>" not in text and "Answer with the coordinate to go to" not in text


def test_arithmetic_sentences_are_right(homes):
    lines = _lines(build_corpus(homes, seed=0, arithmetic=400, layouts=0, rooms=0))
    ahead = [ln for ln in lines if " m ahead is " in ln]
    dist = [ln for ln in lines if ln.startswith("The distance from")]
    nearer = [ln for ln in lines if " the nearer of " in ln]
    assert ahead and dist and nearer
    for line in ahead:
        p, h, d, q = re.fullmatch(
            rf"From {COORD} heading (-?\d+) degrees, (\d+\.\d) m ahead is {COORD}{re.escape(DELIMITER)}", line
        ).groups()
        expected = np.asarray(parse_coordinate(p)) + float(d) * np.array(
            [-np.sin(np.radians(int(h))), np.cos(np.radians(int(h)))]
        )
        assert np.allclose(parse_coordinate(q), expected, atol=0.051), line
    for line in dist:
        a, b, d = re.fullmatch(rf"The distance from {COORD} to {COORD} is (\d+\.\d) m\.", line).groups()
        assert abs(np.linalg.norm(np.subtract(parse_coordinate(a), parse_coordinate(b))) - float(d)) <= 0.051, line
    for line in nearer:
        p, a, b, near = re.fullmatch(
            rf"From {COORD} the nearer of {COORD} and {COORD} is {COORD}{re.escape(DELIMITER)}", line
        ).groups()
        da, db = (np.linalg.norm(np.subtract(parse_coordinate(x), parse_coordinate(p))) for x in (a, b))
        assert near == (a if da < db else b), line


def test_home_passages_place_objects_in_their_rooms(homes):
    lines = _lines(build_corpus(homes[:1], seed=0, arithmetic=0, layouts=0, rooms=1))
    rooms = {
        (o.category, next(r.type for r in homes[0].rooms if r.index == o.room).replace("_", " "))
        for o in homes[0].objects
    }
    stated = {m.groups() for ln in lines if (m := re.fullmatch(r"The (.+) is in the (.+)\.", ln))}
    assert stated == {(c.replace("_", " "), r) for c, r in rooms}


def test_pretraining_lowers_the_held_out_loss_and_saves_a_loadable_lm(homes, tmp_path):
    cfg = BaseLMConfig(
        lm=TINY_LM, corpus=CorpusConfig(arithmetic=300, layouts=2, questions_per_layout=4), vocab_size=300,
        seq_len=64, batch_size=8, steps=60, lr=3e-3, warmup_steps=5, progress=False,
    )  # fmt: skip
    result = train_base_lm(homes, tmp_path / "lm", cfg, seed=0)
    assert result.eval_loss_after < result.eval_loss_before - 1.5
    assert result.train_loss_last < result.train_loss_first - 1.5
    model = AutoModelForCausalLM.from_pretrained(str(tmp_path / "lm"), local_files_only=True)
    tokenizer = load_tokenizer(tmp_path / "lm")
    for special in (cfg.placeholder_token, cfg.delimiter_token):
        assert len(tokenizer.encode(special, add_special_tokens=False)) == 1
    assert tokenizer.tokenize("12.5")[:2] == ["1", "2"]  # digits stay single tokens
    ids = torch.tensor([tokenizer.encode("The distance from 1.0, 2.0 to 1.0, 5.0 is 3.0 m.")])
    assert torch.isfinite(model(input_ids=ids, labels=ids).loss)
    assert not list((tmp_path / "lm").glob("*.bin")) and (tmp_path / "lm" / "model.safetensors").is_file()
    with pytest.raises(ValueError, match="tiny preset only"):
        train_base_lm(homes, tmp_path / "x", BaseLMConfig(lm=TINY_LM.__class__(preset="qwen2_5_vl_3b")), seed=0)
