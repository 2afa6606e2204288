"""The answer's loss by place: every character and token of a coordinate gets its place, and the
places' losses add back up to the teacher-forced loss the trainer reports."""

import numpy as np
import pytest
from _train_helpers import make_base_lm, make_samples, one_thread, tiny_sft_config

from softnav.geometry import format_coordinate
from softnav.train.answer_places import PLACES, character_places, loss_by_place, token_places

_threads = pytest.fixture(scope="module", autouse=True)(one_thread)


def test_every_character_of_a_coordinate_has_its_place() -> None:
    assert character_places("-3.2, 10.5") == [
        "sign", "units", "format", "tenths", "format", "format", "tens", "units", "format", "tenths",
    ]  # fmt: skip
    assert character_places("0.0, -12.7")[5:] == ["sign", "tens", "units", "format", "tenths"]


def test_a_token_takes_the_place_of_its_first_character_that_is_not_a_space() -> None:
    # Qwen-style pieces: the minus of y shares its token with the space, the delimiter follows the text
    pieces = ["3", ".", "2", ",", " -", "1", ".", "5", "<|coord_end|>"]
    assert token_places(pieces, "3.2, -1.5") == [
        "units", "format", "tenths", "format", "sign", "units", "format", "tenths", "format",
    ]  # fmt: skip
    assert token_places(["1", "0", ".", "5"], "10.5") == ["tens", "units", "format", "tenths"]


def test_losses_by_place_add_up_to_the_teacher_forced_loss(tmp_path) -> None:
    import torch

    from softnav.train.sft import build_policy

    samples = make_samples(n_scenes=2, per_scene=3)
    module, tokenizer = build_policy(tiny_sft_config(make_base_lm(tmp_path / "lm")), samples)
    module.eval()
    by_place = loss_by_place(module, samples, batch_size=4)
    assert set(by_place) == set(PLACES) and all(by_place[p] is not None for p in ("units", "tenths", "format"))

    total = count = 0.0
    counts = {p: 0 for p in PLACES}
    for s in samples:
        text = format_coordinate(*s.target_xy)
        pieces = [tokenizer.decode([i]) for i in tokenizer.encode(text, add_special_tokens=False)]
        for place in token_places([*pieces, "<|coord_end|>"], text):
            counts[place] += 1
    for place, n in counts.items():
        if n:
            total, count = total + by_place[place] * n, count + n
    with torch.no_grad():
        losses = [(float(module([s])[0]), int(module([s])[2])) for s in samples]
    expected = sum(loss * n for loss, n in losses) / sum(n for _, n in losses)
    assert count == sum(n for _, n in losses)
    assert np.isclose(total / count, expected, rtol=1e-4)


def test_the_sft_command_prints_the_loss_by_place_inline() -> None:
    from softnav.cli import _score_text

    assert _score_text({"sign": 0.25, "units": None, "tenths": 2.3}) == "sign 0.2500, units None, tenths 2.3000"
    assert _score_text(143) == "143" and _score_text(0.5) == "0.5000"
