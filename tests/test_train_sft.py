"""The SFT trainer: only projector/LoRA/selector move, exact resume (also after SIGKILL), text variants, loading."""

import json
import math
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from _train_helpers import make_base_lm, make_samples, one_thread, tiny_sft_config
from accelerate import Accelerator
from safetensors.torch import load_file

from softnav.policy.policy import SoftNavPolicy
from softnav.train.config import SFTConfig
from softnav.train.sft import (
    build_policy,
    parameter_groups,
    train_sft,
    train_step,
    warmup_cosine,
)

HERE = Path(__file__).parent
POLICY_FILES = ("lora/adapter_model.safetensors", "projector/projector.safetensors", "selector/selector.safetensors")

_threads = pytest.fixture(scope="module", autouse=True)(one_thread)


@pytest.fixture(scope="module")
def base_lm(tmp_path_factory):
    return make_base_lm(tmp_path_factory.mktemp("base") / "lm")


@pytest.fixture(scope="module")
def samples():
    return make_samples()


def _policy_tensors(directory: Path) -> dict[str, torch.Tensor]:
    out = {}
    for name in POLICY_FILES:
        if (directory / name).is_file():
            out.update({f"{name}:{k}": v for k, v in load_file(str(directory / name)).items()})
    return out


def _assert_same(a: dict[str, torch.Tensor], b: dict[str, torch.Tensor]) -> None:
    assert a.keys() == b.keys() and a
    for key in a:
        assert torch.equal(a[key], b[key]), key


@pytest.mark.parametrize(("interface", "selector"), [("soft", False), ("soft", True), ("text-hint", False)])
def test_a_step_moves_only_projector_lora_and_selector(base_lm, samples, interface, selector):
    cfg = tiny_sft_config(base_lm, interface=interface, selector=selector)
    torch.manual_seed(0)
    module, _ = build_policy(cfg, samples)
    module.train()
    before = {n: p.detach().clone() for n, p in module.named_parameters()}
    trainable = {n for n, p in module.named_parameters() if p.requires_grad}
    assert all(("lora_" in n) or n.startswith(("projector.", "selector.")) for n in trainable)
    assert any(n.startswith("projector.") for n in trainable) == (interface == "soft")
    assert any(n.startswith("selector.") for n in trainable) == selector
    optimizer = torch.optim.AdamW(parameter_groups(module, cfg))
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, lambda s: 1.0)
    stats = train_step(Accelerator(cpu=True), module, optimizer, scheduler, [samples[:2], samples[2:4]], 1.0)
    assert math.isfinite(stats.loss) and 0.0 <= stats.token_accuracy <= 1.0 and stats.grad_norm > 0
    changed = {n for n, p in module.named_parameters() if not torch.equal(p, before[n])}
    assert changed <= trainable
    frozen = set(before) - trainable
    assert frozen and not (changed & frozen)
    assert any("lora_B" in n for n in changed)
    assert any(n.startswith("projector.") for n in changed) == (interface == "soft")
    assert any(n.startswith("selector.") for n in changed) == selector
    names = {g["name"] for g in optimizer.param_groups}
    assert "lora" in names and ("projector" in names) == (interface == "soft")
    assert stats.lrs["lora"] == pytest.approx(cfg.lora_lr)


def test_a_step_reports_its_gradient_norm_before_clipping(base_lm, samples):
    """The logged norm is the one the step's gradients had, clipped or not; clipping changes the
    update, not the figure (a spike in the log is the gradient's, not the clip's bound)."""
    cfg = tiny_sft_config(base_lm)
    norms, moved = [], []
    for clip in (0.0, 1e-4):
        torch.manual_seed(0)
        module, _ = build_policy(cfg, samples)
        module.train()
        before = {n: p.detach().clone() for n, p in module.named_parameters() if p.requires_grad}
        optimizer = torch.optim.SGD(parameter_groups(module, cfg))
        scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, lambda s: 1.0)
        torch.manual_seed(1)
        stats = train_step(Accelerator(cpu=True), module, optimizer, scheduler, [samples[:2]], clip)
        norms.append(stats.grad_norm)
        after = {n: p.detach() for n, p in module.named_parameters() if n in before}
        moved.append(sum(float((after[n] - before[n]).norm() ** 2) for n in before))
    assert norms[0] > 1e-3 and norms[1] == pytest.approx(norms[0], rel=1e-5)
    assert moved[1] < moved[0]  # SGD: the clipped step is the shorter one


def test_optimizer_groups_carry_the_paper_learning_rates():
    cfg = SFTConfig()
    assert (cfg.projector_lr, cfg.lora_lr, cfg.warmup_steps, cfg.batch_size, cfg.grad_accum, cfg.epochs) == (
        1e-4, 2e-5, 100, 4, 4, 6,
    )  # fmt: skip
    assert warmup_cosine(0, 100, 1000) == pytest.approx(0.01)
    assert warmup_cosine(99, 100, 1000) == pytest.approx(1.0)
    assert warmup_cosine(550, 100, 1000) == pytest.approx(0.5)
    assert warmup_cosine(1000, 100, 1000, 0.1) == pytest.approx(0.1)


def test_resume_from_a_checkpoint_reproduces_the_straight_run(base_lm, samples, tmp_path):
    selector = True  # projector, LoRA and selector all resume (the SIGKILL test covers the plain soft policy)
    cfg = tiny_sft_config(base_lm, selector=selector, epochs=3)
    straight = train_sft(samples, tmp_path / "straight", cfg, evaluate=False)
    assert straight.steps == 6
    cut = tiny_sft_config(base_lm, selector=selector, epochs=3, max_steps=2)
    train_sft(samples, tmp_path / "cut", cut, evaluate=False)  # stops at the step-2 checkpoint
    resumed = train_sft(samples, tmp_path / "cut", cfg, evaluate=False)  # rebuilds everything from disk
    assert resumed.steps == 6
    a, b = _policy_tensors(straight.final_dir), _policy_tensors(resumed.final_dir)
    _assert_same(a, b)
    assert any(k.startswith("selector/") for k in a) == selector
    assert (tmp_path / "straight" / "metrics.jsonl").read_text() == (tmp_path / "cut" / "metrics.jsonl").read_text()
    other = train_sft(
        samples, tmp_path / "other", tiny_sft_config(base_lm, selector=selector, epochs=3, seed=1), evaluate=False
    )
    c = _policy_tensors(other.final_dir)
    assert any(not torch.equal(a[k], c[k]) for k in a), "a different seed should give different weights"


def test_train_seed_varies_only_the_run_not_its_samples(base_lm, samples, tmp_path):
    def run(name: str, **seeds: int):
        result = train_sft(samples, tmp_path / name, tiny_sft_config(base_lm, epochs=1, **seeds), evaluate=False)
        state = json.loads(next((tmp_path / name / "checkpoints").glob("step-*/trainer_state.json")).read_text())
        return _policy_tensors(result.final_dir), state["data_digest"]

    default, digest = run("default")
    same, same_digest = run("same", train_seed=0)  # train_seed = seed: the default run, bit for bit
    _assert_same(default, same)
    other, other_digest = run("other", train_seed=5)
    assert any(not torch.equal(default[k], other[k]) for k in default), "another train_seed trains otherwise"
    assert digest == same_digest == other_digest  # the same training samples in the same split
    _, split_digest = run("split", seed=1, train_seed=0)
    assert split_digest != digest  # sft.seed still draws the split
    with pytest.raises(ValueError, match=r"sft\.train_seed must be >= 0, or -1"):
        tiny_sft_config(base_lm, train_seed=-2).validate()


def test_resume_after_sigkill_reproduces_the_straight_run(base_lm, samples, tmp_path):
    straight = train_sft(samples, tmp_path / "straight", tiny_sft_config(base_lm, epochs=3), evaluate=False)
    run = tmp_path / "killed"
    proc = subprocess.run(
        [sys.executable, str(HERE / "train_kill_script.py"), str(base_lm), str(run), "3", "3"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == -9, proc.stderr[-2000:]
    assert sorted(p.name for p in (run / "checkpoints").iterdir()) == ["step-000002"]
    assert not (run / "final").exists()
    # A checkpoint cut mid-write (as a kill during saving leaves it) must be ignored and removed.
    shutil.copytree(run / "checkpoints" / "step-000002", run / "checkpoints" / "step-000004.tmp")
    (run / "checkpoints" / "step-000004.tmp" / "optimizer.safetensors").write_bytes(b"torn")
    resumed = train_sft(samples, run, tiny_sft_config(base_lm, epochs=3), evaluate=False)
    assert not (run / "checkpoints" / "step-000004.tmp").exists()
    _assert_same(_policy_tensors(straight.final_dir), _policy_tensors(resumed.final_dir))
    lines = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
    assert [x["step"] for x in lines] == list(range(1, 7))  # the killed run's step 3 line is not kept twice


def test_resume_refuses_a_changed_config(base_lm, samples, tmp_path):
    train_sft(samples, tmp_path, tiny_sft_config(base_lm, max_steps=2), evaluate=False)
    with pytest.raises(ValueError, match=r"different config \(keys \['lora_lr'\]\)"):
        train_sft(samples, tmp_path, tiny_sft_config(base_lm, lora_lr=1e-3), evaluate=False)


@pytest.mark.parametrize("interface", ["text-hint", "rich-text"])
def test_text_interfaces_train_without_a_projector_and_load(base_lm, samples, tmp_path, interface):
    result = train_sft(samples, tmp_path, tiny_sft_config(base_lm, interface=interface))
    assert not (result.final_dir / "projector").exists()
    policy = SoftNavPolicy.from_pretrained(result.final_dir)
    lm, projector, cfg = policy.lm, policy.projector, policy.config
    assert projector is None and cfg.prompt.interface == interface
    assert any("lora_" in n for n, _ in lm.named_parameters())
    assert result.val["n"] > 0 and math.isfinite(result.val["loss"])


def test_final_policy_loads_with_its_trained_weights_and_scores(base_lm, samples, tmp_path):
    result = train_sft(samples, tmp_path, tiny_sft_config(base_lm, selector=True))
    moved = tmp_path / "moved_base"
    shutil.copytree(base_lm, moved)
    policy = SoftNavPolicy.from_pretrained(result.final_dir, base_lm=moved)
    lm, projector, tokenizer, cfg = policy.lm, policy.projector, policy.tokenizer, policy.config
    assert cfg.base_lm == str(moved) and projector is not None and cfg.selector.enabled and policy.selector is not None
    saved = load_file(str(result.final_dir / "projector" / "projector.safetensors"))
    for key, value in projector.state_dict().items():
        assert torch.equal(value, saved[key])
    lora = {n: p for n, p in lm.named_parameters() if "lora_B" in n}
    assert lora and any(p.abs().sum() > 0 for p in lora.values())  # LoRA B starts at zero: it was trained
    val = json.loads((result.final_dir / "eval.json").read_text())["val"]
    expected = {"loss", "token_accuracy", "parse_rate", "coordinate_error_mean", "nearest_entity_is_target"}
    assert expected <= set(val) and 0.0 <= val["parse_rate"] <= 1.0
    assert len(tokenizer.encode(cfg.prompt.placeholder_token, add_special_tokens=False)) == 1
    assert not list(tmp_path.rglob("*.bin")) and not list(tmp_path.rglob("*.pt")) and not list(tmp_path.rglob("*.pkl"))


def test_bad_configs_and_inputs_give_clear_errors(base_lm, samples, tmp_path):
    with pytest.raises(ValueError, match="selector needs the soft interface"):
        tiny_sft_config(base_lm, interface="text-hint", selector=True).validate()
    with pytest.raises(ValueError, match="grad_accum must be >= 1"):
        tiny_sft_config(base_lm, grad_accum=0).validate()
    with pytest.raises(FileNotFoundError, match="holds no base LM"):
        train_sft(samples, tmp_path, tiny_sft_config(tmp_path / "missing"))
    cfg = tiny_sft_config(base_lm)
    cfg.projector.in_dim = 7
    with pytest.raises(ValueError, match=r"projector\.in_dim is 7"):
        train_sft(samples, tmp_path / "x", cfg)
    with pytest.raises(FileNotFoundError, match="holds no trained policy"):
        SoftNavPolicy.from_pretrained(tmp_path)


def test_sft_loss_falls_on_the_training_samples(base_lm, samples, tmp_path):
    cfg = tiny_sft_config(base_lm, epochs=10, grad_accum=1, save_every=0, val_fraction=0.0)
    train_sft(samples, tmp_path, cfg, evaluate=False)
    losses = [json.loads(x)["loss"] for x in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    assert len(losses) == 60
    assert sum(losses[-6:]) / 6 < sum(losses[:3]) / 3 - 0.3


def test_held_out_decisions_follow_the_agents_decoding(base_lm, samples, tmp_path):
    """With `val_constrained` the held-out answers are decoded under the coordinate grammar, as the
    agent decodes them with `decision.constrained`: every answer parses, trained or not."""
    result = train_sft(samples, tmp_path, tiny_sft_config(base_lm, max_steps=1, val_constrained=True))
    assert result.val["n"] > 0 and result.val["parse_rate"] == 1.0
    assert result.val["coordinate_error_mean"] is not None


def test_held_out_is_scored_both_ways_and_may_be_given(base_lm, samples, tmp_path):
    """eval.json holds the held-out scores under free decoding and under the grammar; explicit
    held-out samples replace the split, and may not share a home with the training samples."""
    train, held = samples[:8], samples[8:]
    result = train_sft(train, tmp_path / "a", tiny_sft_config(base_lm, max_steps=1), held_out=held)
    saved = json.loads((result.final_dir / "eval.json").read_text())
    assert saved["n_train"] == 8 and saved["val"] == saved["val_by_decoding"]["free"] == result.val
    assert saved["val_by_decoding"]["grammar"]["parse_rate"] == 1.0 and saved["val_by_decoding"]["grammar"]["n"] == 4
    with pytest.raises(ValueError, match="share homes"):
        train_sft(samples, tmp_path / "b", tiny_sft_config(base_lm, max_steps=1), held_out=held)


def test_the_recipe_stores_the_base_lm_absolute_and_old_relative_checkpoints_still_resume(
    base_lm, samples, tmp_path, monkeypatch
):
    """Trained with a relative base-LM path, the policy loads from any working directory."""
    monkeypatch.chdir(base_lm.parent)
    cut = train_sft(samples, tmp_path / "run", tiny_sft_config(Path(base_lm.name), epochs=3, max_steps=2),
                    evaluate=False)  # fmt: skip
    checkpoints = sorted(p for p in (tmp_path / "run").rglob("policy_config.json"))
    assert checkpoints and all(json.loads(p.read_text())["base_lm"] == str(base_lm) for p in checkpoints)
    # a checkpoint written before paths were stored absolute held the relative one: it still resumes
    for path in checkpoints:
        recipe = json.loads(path.read_text())
        path.write_text(json.dumps({**recipe, "base_lm": base_lm.name}))
    resumed = train_sft(samples, tmp_path / "run", tiny_sft_config(Path(base_lm.name), epochs=3), evaluate=False)
    assert resumed.steps == 6 and cut.steps == 2
    monkeypatch.chdir(tmp_path)
    assert SoftNavPolicy.from_pretrained(resumed.final_dir).recipe["base_lm"] == str(base_lm)


def test_frontier_targets_train_and_score_only_the_teachers_frontier_decisions(base_lm, samples, tmp_path):
    """`sft.frontier_targets` (from `decision.encoder_stop`): the teacher's object decisions are left
    out of training and scoring (the encoder's stop rule takes them), and a held-out answer snaps
    among the decision's frontiers only."""
    from softnav.train.data import lm_decisions
    from softnav.train.sft import evaluate_policy
    from softnav.types import FRONTIER, OBJECT

    train, held = samples[:8], samples[8:]
    kinds = [s.target_kind for s in samples]
    assert FRONTIER in kinds and OBJECT in kinds  # the fixture has both, so the filter is tested
    frontier_train = lm_decisions(train, True)
    assert lm_decisions(train, False) == train
    assert frontier_train == [s for s in train if s.target_kind == FRONTIER]
    cfg = tiny_sft_config(base_lm, max_steps=1, frontier_targets=True)
    result = train_sft(train, tmp_path / "a", cfg, held_out=held)
    saved = json.loads((result.final_dir / "eval.json").read_text())
    assert saved["n_train"] == len(frontier_train)
    assert result.val["n"] == len(lm_decisions(held, True))
    # every parsed answer snaps to a frontier: its snapped entity is of the (frontier) target's kind
    module, _ = build_policy(cfg, train)
    scores = evaluate_policy(module, lm_decisions(held, True), 4, constrained=True, frontiers_only=True)
    assert scores["parse_rate"] == 1.0 and scores["nearest_entity_kind_is_target_kind"] == 1.0


def test_sorted_within_steps_keeps_each_steps_samples_and_pads_less():
    import numpy as np

    from softnav.train.data import sorted_within_steps

    rng = np.random.default_rng(0)
    lengths = rng.integers(200, 1600, 203)
    order = rng.permutation(203)
    step = 16
    out = sorted_within_steps(order, lengths, step)
    assert sorted(out) == list(range(203))
    for lo in range(0, 203, step):  # the last window is short, as an epoch's last step is
        assert set(out[lo : lo + step]) == set(order[lo : lo + step])
        assert list(lengths[out[lo : lo + step]]) == sorted(lengths[order[lo : lo + step]])

    def padded(o):  # tokens processed when micro-batches of 4 are cut in this order and padded to their longest
        return sum(int(lengths[o[i : i + 4]].max()) * len(o[i : i + 4]) for i in range(0, len(o), 4))

    assert padded(out) < padded(order)
    with pytest.raises(ValueError, match="step_samples must be >= 1"):
        sorted_within_steps(order, lengths, 0)
    with pytest.raises(ValueError, match="lengths has 10 entries"):
        sorted_within_steps(order, lengths[:10], step)


def test_sort_micro_batches_feeds_each_step_its_samples_sorted_and_resumes(base_lm, samples, tmp_path, monkeypatch):
    """`sft.sort_micro_batches`: each optimizer step takes the same samples as without it, its
    micro-batches cut from them in order of prompt length; a cut run resumes to the straight one."""
    import softnav.train.sft as sft
    from softnav.train.data import prompt_lengths

    seen: dict[str, list[list[list[tuple[str, int]]]]] = {}
    original = sft.train_step

    def recording(name):
        def step(accelerator, model, optimizer, scheduler, micro_batches, grad_clip):
            seen[name].append([[(s.episode_id, s.step) for s in mb] for mb in micro_batches])
            return original(accelerator, model, optimizer, scheduler, micro_batches, grad_clip)

        return step

    for name, on in (("plain", False), ("sorted", True)):
        seen[name] = []
        monkeypatch.setattr(sft, "train_step", recording(name))
        train_sft(samples, tmp_path / name, tiny_sft_config(base_lm, interface="text-hint", epochs=3,
                                                              sort_micro_batches=on), evaluate=False)  # fmt: skip
    assert len(seen["plain"]) == len(seen["sorted"]) == 6
    cfg = tiny_sft_config(base_lm, interface="text-hint")
    _, tokenizer = build_policy(cfg, samples)
    by_key = {(s.episode_id, s.step): s for s in samples}
    length = dict(zip(by_key, prompt_lengths(list(by_key.values()), tokenizer, cfg.prompt), strict=True))
    reordered = 0
    for plain, ordered in zip(seen["plain"], seen["sorted"], strict=True):
        assert sorted(k for mb in plain for k in mb) == sorted(k for mb in ordered for k in mb)
        flat = [length[k] for mb in ordered for k in mb]
        assert flat == sorted(flat)
        reordered += plain != ordered
    assert reordered > 0  # the fixture's prompts differ in length, so some step is cut otherwise
    monkeypatch.setattr(sft, "train_step", original)
    straight = _policy_tensors(tmp_path / "sorted" / "final")
    cut = tmp_path / "cut"
    train_sft(samples, cut, tiny_sft_config(base_lm, interface="text-hint", epochs=3, max_steps=2,
                                            sort_micro_batches=True), evaluate=False)  # fmt: skip
    resumed = train_sft(samples, cut, tiny_sft_config(base_lm, interface="text-hint", epochs=3,
                                                      sort_micro_batches=True), evaluate=False)  # fmt: skip
    _assert_same(straight, _policy_tensors(resumed.final_dir))
