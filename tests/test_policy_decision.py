"""Decoding and snapping: delimiter stops, constrained answers always parse, guardrail and rescue."""

import numpy as np
import pytest
import torch
from torch import nn

from softnav.geometry import CoordinateParseError, EpisodeFrame, parse_coordinate
from softnav.policy.config import DecisionConfig, LMConfig, PromptConfig
from softnav.policy.decision import (
    CoordinateGrammar,
    constrained_vocabulary,
    decide_from_text,
    eligible_frontiers,
    eligible_waypoints,
    generate_from_embeds,
    snap_to_candidate,
)
from softnav.policy.lm import build_tiny_lm, build_tokenizer, lm_forward
from softnav.policy.prompts import special_ids
from softnav.types import FRONTIER, OBJECT, Frontier, SceneObject

CFG = PromptConfig()
FRAME = EpisodeFrame((0.0, 0.0, 0.0), 0.0)  # episode x = world x, episode y = -world z


@pytest.fixture(scope="module")
def tokenizer():
    corpus = ["Answer:\n0.5, 3.2 -1.0, 12.5 frontier object 0.0, 0.0 ,, .. -- 10 11 99"] * 4
    return build_tokenizer(corpus, 300, [CFG.placeholder_token, CFG.delimiter_token])


class ScriptedLM(nn.Module):
    """Emits a fixed token sequence, then keeps proposing `after`; counts its forward calls."""

    def __init__(self, script: list[int], after: int, vocab: int) -> None:
        super().__init__()
        self.embed = nn.Embedding(vocab, 4)
        self.script, self.after, self.vocab, self.calls = script, after, vocab, 0

    def get_input_embeddings(self) -> nn.Module:
        return self.embed

    def forward(self, inputs_embeds, attention_mask, position_ids, use_cache, past_key_values=None):
        token = self.script[self.calls] if self.calls < len(self.script) else self.after
        self.calls += 1
        logits = torch.zeros(inputs_embeds.shape[0], inputs_embeds.shape[1], self.vocab)
        logits[:, -1, token] = 1.0
        return type("Out", (), {"logits": logits, "past_key_values": "kv"})()


def test_generation_stops_at_the_delimiter(tokenizer):
    ids = special_ids(tokenizer, CFG)
    script = [*tokenizer.encode("1.5, -2.0", add_special_tokens=False), ids.delimiter]
    junk = tokenizer.encode("9", add_special_tokens=False)[0]
    lm = ScriptedLM(script, junk, len(tokenizer))
    out = generate_from_embeds(
        lm,
        torch.zeros(1, 3, 4),
        torch.ones(1, 3, dtype=torch.long),
        tokenizer=tokenizer,
        delimiter_id=ids.delimiter,
        pad_id=ids.pad,
        max_new_tokens=40,
    )
    assert out.texts == ["1.5, -2.0"] and out.finished == [True]
    assert out.token_ids[0] == script and lm.calls == len(script)


def test_generation_without_delimiter_stops_at_max_new_tokens(tokenizer):
    ids = special_ids(tokenizer, CFG)
    lm = ScriptedLM([], tokenizer.encode("9", add_special_tokens=False)[0], len(tokenizer))
    out = generate_from_embeds(
        lm,
        torch.zeros(1, 2, 4),
        torch.ones(1, 2, dtype=torch.long),
        tokenizer=tokenizer,
        delimiter_id=ids.delimiter,
        pad_id=ids.pad,
        max_new_tokens=5,
    )
    assert out.texts == ["99999"] and out.finished == [False]
    with pytest.raises(ValueError, match="left-padded"):
        generate_from_embeds(
            lm,
            torch.zeros(1, 2, 4),
            torch.tensor([[1, 0]]),
            tokenizer=tokenizer,
            delimiter_id=ids.delimiter,
            pad_id=ids.pad,
        )


def test_cached_greedy_decoding_matches_full_recomputation(tokenizer):
    ids = special_ids(tokenizer, CFG)
    lm = build_tiny_lm(LMConfig(hidden_size=32, intermediate_size=64, num_layers=2, seed=4), len(tokenizer)).eval()
    torch.manual_seed(0)
    embeds = torch.randn(2, 6, 32)
    mask = torch.tensor([[0, 0, 1, 1, 1, 1], [1, 1, 1, 1, 1, 1]])
    out = generate_from_embeds(
        lm, embeds, mask, tokenizer=tokenizer, delimiter_id=ids.delimiter, pad_id=ids.pad, max_new_tokens=4
    )
    embed = lm.get_input_embeddings()
    for row in range(2):
        keep = mask[row].bool()
        seq, tokens = embeds[row : row + 1, keep], []
        for _ in range(len(out.token_ids[row])):
            with torch.no_grad():
                logits = lm_forward(lm, seq, torch.ones(seq.shape[:2], dtype=torch.long)).logits
            tokens.append(int(logits[0, -1].argmax()))
            seq = torch.cat([seq, embed(torch.tensor([[tokens[-1]]]))], dim=1)
        assert tokens == out.token_ids[row]


def _reference_constrained(lm, embeds, mask, tokenizer, delimiter, max_new_tokens):
    """Greedy constrained decoding with one full forward (no cache) per token, row by row."""
    vocab = constrained_vocabulary(tokenizer, delimiter, lm.get_input_embeddings().num_embeddings)
    embed, answers = lm.get_input_embeddings(), []
    for row in range(embeds.shape[0]):
        seq, state, tokens = embeds[row : row + 1, mask[row].bool()], CoordinateGrammar.start, []
        while len(tokens) < max_new_tokens and (not tokens or tokens[-1] != delimiter):
            with torch.no_grad():
                logits = lm_forward(lm, seq, torch.ones(seq.shape[:2], dtype=torch.long)).logits[0, -1]
            allowed = torch.full_like(logits, float("-inf"))
            allowed[vocab.allowed(state)] = 0.0
            tokens.append(int((logits + allowed).argmax()))
            state = vocab.next_state(state, tokens[-1])
            seq = torch.cat([seq, embed(torch.tensor([[tokens[-1]]]))], dim=1)
        answers.append(tokens)
    return answers


class CountingLM(nn.Module):
    """Wraps an LM and counts forwards and the positions they ran over."""

    def __init__(self, lm: nn.Module) -> None:
        super().__init__()
        self.lm, self.calls, self.positions = lm, 0, 0

    def get_input_embeddings(self) -> nn.Module:
        return self.lm.get_input_embeddings()

    def forward(self, cache=None, logits_to_keep=0, **kwargs):
        self.calls += 1
        self.positions += kwargs["inputs_embeds"].shape[1]
        return self.lm(cache=cache, logits_to_keep=logits_to_keep, **kwargs)


def test_skipping_forced_tokens_gives_the_tokens_of_one_forward_per_token(tokenizer):
    """fp32: the cached decoder that skips grammar-forced tokens (a batch whose rows finish at
    different steps and skip at different steps) writes exactly the no-cache reference's tokens,
    with fewer forwards than tokens."""
    ids = special_ids(tokenizer, CFG)
    for seed in range(6):
        lm = build_tiny_lm(LMConfig(hidden_size=32, intermediate_size=64, num_layers=2, seed=seed), len(tokenizer))
        lm = lm.eval()
        torch.manual_seed(seed)
        embeds = torch.randn(3, 7, 32) * 2.0
        mask = torch.tensor([[0, 0, 1, 1, 1, 1, 1], [1, 1, 1, 1, 1, 1, 1], [0, 0, 0, 0, 1, 1, 1]])
        expected = _reference_constrained(lm, embeds, mask, tokenizer, ids.delimiter, 15)
        runs = {}
        for skip in (False, True):
            counted = CountingLM(lm)
            out = generate_from_embeds(
                counted, embeds, mask, tokenizer=tokenizer, delimiter_id=ids.delimiter, pad_id=ids.pad,
                max_new_tokens=15, constrained=True, skip_forced=skip,
            )  # fmt: skip
            assert out.token_ids == expected, (seed, skip)
            runs[skip] = counted.calls
        longest = max(len(t) for t in expected)
        assert runs[False] == longest  # the prefill, then one forward per token but the last
        assert runs[True] <= longest - 2  # at least ", " and the delimiter skipped on the longest row


def test_grammar_forces_the_separator_and_the_delimiter(tokenizer):
    ids = special_ids(tokenizer, CFG)
    vocab = constrained_vocabulary(tokenizer, ids.delimiter, len(tokenizer))
    grammar = CoordinateGrammar()
    after_first = grammar.advance(grammar.start, "1.5")
    accepted = grammar.advance(grammar.start, "1.5, 2.0")
    assert vocab.forced(grammar.start) is None and vocab.forced(grammar.advance(grammar.start, "1")) is None
    assert vocab.forced(accepted) == ids.delimiter
    forced = vocab.forced(after_first)  # "," unless the tokenizer merged ", " into one token
    assert forced is not None and vocab.texts[forced] in (",", ", ")
    assert vocab.forced(grammar.advance(grammar.start, "0")) is not None  # no leading zeros: "0" then "."


def test_grammar_accepts_what_the_formatter_writes_and_nothing_else():
    grammar = CoordinateGrammar()
    for good in ["0.5, 3.2", "-12.0, 999.9", "0.0, -0.1"]:
        state = grammar.advance(grammar.start, good)
        assert state is not None and grammar.accepting(state)
    for bad in ["05.1, 1.0", "1.55, 2.0", "1.5,2.0", "1, 2", "--1.0, 1.0", "1234.0, 1.0"]:
        state = grammar.advance(grammar.start, bad)
        assert state is None or not grammar.accepting(state), bad


def test_a_two_digit_grammar_stops_at_99_9_and_forces_the_dot_after_two_digits(tokenizer):
    grammar = CoordinateGrammar(integer_digits=2)
    for good in ["-12.0, 99.9", "0.5, -3.2"]:
        assert grammar.accepting(grammar.advance(grammar.start, good)), good
    for bad in ["100.0, 1.0", "1.0, -123.4"]:
        state = grammar.advance(grammar.start, bad)
        assert state is None or not grammar.accepting(state), bad
    ids = special_ids(tokenizer, CFG)
    vocab = constrained_vocabulary(tokenizer, ids.delimiter, len(tokenizer), integer_digits=2)
    assert vocab.texts[vocab.forced(grammar.advance(grammar.start, "-42"))] == "."
    three_digits = constrained_vocabulary(tokenizer, ids.delimiter, len(tokenizer))
    assert three_digits.forced(CoordinateGrammar().advance(CoordinateGrammar.start, "42")) is None  # a choice
    lm = build_tiny_lm(LMConfig(hidden_size=32, intermediate_size=64, num_layers=1, seed=0), len(tokenizer))
    torch.manual_seed(0)
    embeds = torch.randn(4, 5, 32) * 3.0
    out = generate_from_embeds(
        lm, embeds, torch.ones(4, 5, dtype=torch.long), tokenizer=tokenizer, delimiter_id=ids.delimiter,
        pad_id=ids.pad, max_new_tokens=15, constrained=True, integer_digits=2,
    )  # fmt: skip
    for text in out.texts:
        assert all(abs(v) < 100 for v in parse_coordinate(text)), text
    with pytest.raises(ValueError, match="integer_digits"):
        CoordinateGrammar(integer_digits=4)


def test_constrained_decoding_always_parses_on_random_lms(tokenizer):
    ids = special_ids(tokenizer, CFG)
    for seed in range(8):
        lm = build_tiny_lm(LMConfig(hidden_size=32, intermediate_size=64, num_layers=1, seed=seed), len(tokenizer))
        torch.manual_seed(seed)
        embeds = torch.randn(4, 5, 32) * 3.0
        mask = torch.ones(4, 5, dtype=torch.long)
        out = generate_from_embeds(
            lm,
            embeds,
            mask,
            tokenizer=tokenizer,
            delimiter_id=ids.delimiter,
            pad_id=ids.pad,
            max_new_tokens=15,
            constrained=True,
        )
        assert all(out.finished)
        for text in out.texts:
            parse_coordinate(text)
    free = generate_from_embeds(
        lm, embeds, mask, tokenizer=tokenizer, delimiter_id=ids.delimiter, pad_id=ids.pad, max_new_tokens=15
    )
    with pytest.raises(CoordinateParseError):  # the same random LM, unconstrained, does not happen to parse
        parse_coordinate(free.texts[0])
    with pytest.raises(ValueError, match="max_new_tokens"):
        generate_from_embeds(
            lm,
            embeds,
            mask,
            tokenizer=tokenizer,
            delimiter_id=ids.delimiter,
            pad_id=ids.pad,
            max_new_tokens=8,
            constrained=True,
        )


def frontier(fid: int, x: float, z: float) -> Frontier:
    point = np.array([x, 0.0, z])
    return Frontier(fid, point, point, 1.0, 1.0)


def obj(oid: int, x: float, z: float) -> SceneObject:
    center = np.array([x, 0.5, z])
    return SceneObject(oid, oid, np.zeros((1, 3), np.float32), np.zeros((1, 3), np.uint8), center - 0.2, center + 0.2)


AGENT = np.array([0.0, 0.0, 0.0])


def test_snapping_honours_the_distance_ratio_guardrail():
    near, mid, far = frontier(1, 1.0, 0.0), frontier(2, 0.0, -1.9), frontier(3, 0.0, -5.0)
    # The answer points straight at the far frontier, which is 5x the nearest distance: ineligible.
    decision = snap_to_candidate((0.0, 5.0), [near, mid, far], [], AGENT, FRAME, ratio=2.0)
    assert decision.kind == FRONTIER and decision.entity_id == 2 and not decision.rescue
    assert np.allclose(decision.target, mid.waypoint) and not decision.stop_at_target
    loose = snap_to_candidate((0.0, 5.0), [near, mid, far], [], AGENT, FRAME, ratio=6.0)
    assert loose.entity_id == 3


def test_the_guardrail_mask_is_the_same_on_frontiers_and_on_their_waypoints():
    near, mid, far = frontier(1, 1.0, 0.0), frontier(2, 0.0, -1.9), frontier(3, 0.0, -5.0)
    mask = eligible_frontiers([near, mid, far], AGENT, 2.0)
    assert mask.tolist() == [True, True, False]
    waypoints = np.stack([f.waypoint for f in (near, mid, far)])
    assert eligible_waypoints(waypoints, AGENT, 2.0).tolist() == mask.tolist()
    assert eligible_waypoints(waypoints, AGENT, 2.0, ratio_floor=3.0).tolist() == [True, True, True]  # 2 x 3 m
    assert eligible_frontiers([], AGENT, 2.0).shape == (0,)
    with pytest.raises(ValueError, match="ratio must be >= 1"):
        eligible_waypoints(waypoints, AGENT, 0.5)


def test_objects_are_candidates_unless_disabled():
    frontiers, objects = [frontier(1, 2.0, 0.0)], [obj(7, 0.0, -3.0)]
    decision = snap_to_candidate((0.1, 2.9), frontiers, objects, AGENT, FRAME)
    assert decision.kind == OBJECT and decision.entity_id == 7 and decision.stop_at_target
    assert np.allclose(decision.target, [0.0, 0.0, -3.0])
    no_objects = snap_to_candidate((0.1, 2.9), frontiers, objects, AGENT, FRAME, include_objects=False)
    assert no_objects.kind == FRONTIER and no_objects.entity_id == 1


def test_an_object_radius_keeps_a_far_answer_from_stopping_at_the_nearest_object():
    frontiers, objects = [frontier(1, 2.0, 0.0)], [obj(7, 0.0, -3.0)]
    answer = (0.6, 2.2)  # nearer the object (about 1 m) than the frontier, but not at it
    assert snap_to_candidate(answer, frontiers, objects, AGENT, FRAME).kind == OBJECT
    assert snap_to_candidate(answer, frontiers, objects, AGENT, FRAME, object_radius=0.5).entity_id == 1
    assert snap_to_candidate(answer, frontiers, objects, AGENT, FRAME, object_radius=1.5).entity_id == 7
    assert snap_to_candidate(answer, [], objects, AGENT, FRAME, object_radius=0.5).rescue  # nothing near: explore
    for bad in (-1.0, float("nan")):
        with pytest.raises(ValueError, match="object_radius must be a finite number"):
            snap_to_candidate(answer, frontiers, objects, AGENT, FRAME, object_radius=bad)


def test_rescue_when_nothing_is_left_and_objects_alone_are_enough():
    rescue = snap_to_candidate((1.0, 1.0), [], [], np.array([1.0, 0.0, 2.0]), FRAME)
    assert rescue.rescue and rescue.entity_id == -1 and np.allclose(rescue.target, [1.0, 0.0, 2.0])
    only_object = snap_to_candidate((1.0, 1.0), [], [obj(4, 1.0, -1.0)], AGENT, FRAME)
    assert not only_object.rescue and only_object.kind == OBJECT
    hidden = snap_to_candidate((1.0, 1.0), [], [obj(4, 1.0, -1.0)], AGENT, FRAME, include_objects=False)
    assert hidden.rescue


def test_unparseable_answer_falls_back_to_the_nearest_frontier():
    cfg = DecisionConfig()
    frontiers = [frontier(1, 4.0, 0.0), frontier(2, 0.0, 1.0)]
    decision = decide_from_text("go left", frontiers, [obj(3, 0.0, -0.5)], AGENT, FRAME, cfg)
    assert not decision.parse_ok and decision.entity_id == 2 and decision.raw_output == "go left"
    assert decide_from_text("??", [], [obj(3, 0.0, -0.5)], AGENT, FRAME, cfg).rescue
    parsed = decide_from_text("0.0, -1.0", frontiers, [], AGENT, FRAME, cfg)
    assert parsed.parse_ok and parsed.entity_id == 2


def test_the_lean_decoding_step_gives_the_lm_s_own_logits_bit_for_bit_and_the_same_tokens(tokenizer):
    """The tiny Qwen2 with a trained-like LoRA (non-zero B), a left-padded batch: the lean steps
    write the tokens of the LM's own forward, with one LM call (the prefill) instead of one a step."""
    import copy

    from softnav.policy.config import LoRAConfig
    from softnav.policy.lm import apply_lora, lean_decode_step, lean_decode_supported, output_cache, positions_from_mask

    ids = special_ids(tokenizer, CFG)
    for seed in range(4):
        base = build_tiny_lm(LMConfig(hidden_size=32, intermediate_size=64, num_layers=2, seed=seed), len(tokenizer))
        lm = apply_lora(base, LoRAConfig(r=4, alpha=8, dropout=0.1))
        torch.manual_seed(seed)
        for name, param in lm.named_parameters():
            if "lora_B" in name:
                param.data.normal_(0, 0.3)
        lm = lm.eval()
        assert lean_decode_supported(lm)
        embeds = torch.randn(3, 7, 32) * 2.0
        mask = torch.tensor([[0, 0, 1, 1, 1, 1, 1], [1, 1, 1, 1, 1, 1, 1], [0, 0, 0, 0, 1, 1, 1]])
        with torch.no_grad():
            out = lm_forward(lm, embeds, mask, positions_from_mask(mask), use_cache=True, last_logits_only=True)
            cache = output_cache(out)
            step_ids = torch.tensor([[5, 6], [ids.pad, 7], [8, 9]])
            step_mask = torch.cat([mask, torch.tensor([[1, 1], [0, 1], [1, 1]])], dim=1)
            positions = torch.tensor([[5, 6], [7, 7], [3, 4]])
            embed = lm.get_input_embeddings()
            own = lm_forward(lm, embed(step_ids), step_mask, positions, cache=copy.deepcopy(cache), use_cache=True,
                             last_logits_only=True).logits  # fmt: skip
            lean = lean_decode_step(lm, embed(step_ids), step_mask, positions, copy.deepcopy(cache))
            assert torch.equal(own, lean), seed
            merged = copy.deepcopy(lm)
            merged.merge_adapter()  # as a bf16 agent merges its fp32 LM: the base layers alone run
            own_merged = lm_forward(merged, embed(step_ids), step_mask, positions, cache=copy.deepcopy(cache),
                                    use_cache=True, last_logits_only=True).logits  # fmt: skip
            lean_merged = lean_decode_step(merged, embed(step_ids), step_mask, positions, copy.deepcopy(cache))
            assert torch.equal(own_merged, lean_merged), seed
        for constrained in (False, True):
            runs = {}
            for use_lean in (False, True):
                calls: list[int] = []
                hook = lm.register_forward_pre_hook(lambda *_, calls=calls: calls.append(1))
                runs[use_lean] = generate_from_embeds(
                    lm, embeds, mask, tokenizer=tokenizer, delimiter_id=ids.delimiter, pad_id=ids.pad,
                    max_new_tokens=15, constrained=constrained, lean=use_lean,
                )  # fmt: skip
                hook.remove()
                assert (len(calls) == 1) == use_lean
            assert runs[True].token_ids == runs[False].token_ids, (seed, constrained)
    lm.train()
    assert not lean_decode_supported(lm)  # dropout would run: the LM's own forward then


class PlannedLM(ScriptedLM):
    """Proposes one planned logits row per forward: a token id (one-hot) or a full logits vector."""

    def __init__(self, plan: list, vocab: int) -> None:
        super().__init__([], 0, vocab)
        self.plan = plan

    def forward(self, inputs_embeds, attention_mask, position_ids, use_cache, past_key_values=None):
        step = self.plan[min(self.calls, len(self.plan) - 1)]
        self.calls += 1
        logits = torch.zeros(inputs_embeds.shape[0], inputs_embeds.shape[1], self.vocab)
        if isinstance(step, int):
            logits[:, -1, step] = 1.0
        else:
            logits[:, -1] = step
        return type("Out", (), {"logits": logits, "past_key_values": "kv"})()


def _char_ids(tokenizer, delimiter: int) -> dict[str, int]:
    vocab = constrained_vocabulary(tokenizer, delimiter, len(tokenizer))
    return {t: i for i, t in sorted(vocab.texts.items(), reverse=True) if len(t) == 1}


def _unsure_tenths(char: dict[str, int], vocab: int, peak: str, peak_logit: float) -> torch.Tensor:
    """Logits with every digit at 0 and `peak` at `peak_logit`: argmax writes `peak`; with a low peak
    the digits are nearly uniform and their mean is near 4.5."""
    logits = torch.full((vocab,), -30.0)
    for d in "0123456789":
        logits[char[d]] = 0.0
    logits[char[peak]] = peak_logit
    return logits


@pytest.mark.parametrize("constrained", [False, True])
def test_the_mean_tenths_rule_writes_the_digit_nearest_the_mean_and_changes_nothing_else(tokenizer, constrained):
    ids = special_ids(tokenizer, CFG)
    char = _char_ids(tokenizer, ids.delimiter)
    n = len(tokenizer)
    unsure = _unsure_tenths(char, n, "8", 0.5)  # p(8) = 0.155, each other digit 0.094: mean 4.72
    sure = _unsure_tenths(char, n, "8", 10.0)  # p(8) > 0.99: mean 7.99
    plan = [char["1"], char["."], unsure, char[","], char[" "], char["-"], char["2"], char["."], sure, ids.delimiter]

    def answer(tenths: str) -> str:
        out = generate_from_embeds(
            PlannedLM(plan, n), torch.zeros(1, 2, 4), torch.ones(1, 2, dtype=torch.long), tokenizer=tokenizer,
            delimiter_id=ids.delimiter, pad_id=ids.pad, max_new_tokens=16, constrained=constrained,
            skip_forced=False, tenths=tenths,
        )  # fmt: skip
        assert out.finished == [True]
        return out.texts[0]

    assert answer("argmax") == "1.8, -2.8"
    assert answer("mean") == "1.5, -2.8"  # a flat distribution's mean; a confident LM keeps its digit
    with pytest.raises(ValueError, match="tenths 'median': expected one of argmax, mean"):
        answer("median")


def test_the_mean_tenths_rule_leaves_a_free_answer_that_is_no_digit_alone(tokenizer):
    ids = special_ids(tokenizer, CFG)
    char = _char_ids(tokenizer, ids.delimiter)
    plan = [char["1"], char["."], ids.delimiter]  # the LM ends its answer where a digit would go
    out = generate_from_embeds(
        PlannedLM(plan, len(tokenizer)), torch.zeros(1, 2, 4), torch.ones(1, 2, dtype=torch.long),
        tokenizer=tokenizer, delimiter_id=ids.delimiter, pad_id=ids.pad, max_new_tokens=16, tenths="mean",
    )  # fmt: skip
    assert out.texts == ["1."]
    with pytest.raises(CoordinateParseError):  # it does not parse, as under argmax
        parse_coordinate(out.texts[0])
