"""runtime.precision: what `auto` picks, what a bf16 agent casts, and that bf16 decisions agree with fp32."""

from __future__ import annotations

import copy
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from _train_helpers import one_thread

from softnav.config import load_config
from softnav.geometry import parse_coordinate
from softnav.policy.policy import SoftNavPolicy
from softnav.policy.softnav_agent import SoftNavAgent
from softnav.runtime import PrecisionError, RuntimeConfig, bf16_support, cast_frozen, cpu_flags, resolve_precision

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
from latency import synthetic_frame, synthetic_view

_threads = pytest.fixture(scope="module", autouse=True)(one_thread)  # tiny matmuls: one thread


def test_auto_picks_bf16_only_where_the_hardware_has_it(tmp_path):
    assert bf16_support("cpu", {"avx512f", "amx_bf16", "amx_tile"})[0]
    assert bf16_support("cpu", {"avx512f", "avx512_bf16"})[0]
    supported, why = bf16_support("cpu", {"avx2", "avx512f"})
    assert not supported and "amx_bf16" in why
    assert bf16_support("cuda")[0] and not bf16_support("mps")[0]
    info = tmp_path / "cpuinfo"
    info.write_text("processor\t: 0\nflags\t\t: fpu sse2 avx512f amx_bf16\n\nprocessor\t: 1\nflags\t\t: fpu\n")
    assert cpu_flags(info) == {"fpu", "sse2", "avx512f", "amx_bf16"}
    assert cpu_flags(tmp_path / "missing") == set()
    assert resolve_precision(RuntimeConfig("fp32")) == torch.float32
    assert resolve_precision(RuntimeConfig("bf16")) == torch.bfloat16
    assert resolve_precision(RuntimeConfig("auto"), "cpu", quiet=True) in (torch.float32, torch.bfloat16)
    with pytest.raises(PrecisionError, match="expected one of auto, fp32, bf16"):
        resolve_precision(RuntimeConfig("fp16"))


def test_explicit_bf16_is_honoured_and_said_where_the_cpu_emulates_it(monkeypatch, capsys):
    from softnav import runtime

    monkeypatch.setattr(runtime, "_said", set())
    monkeypatch.setattr(runtime, "cpu_flags", lambda path="/proc/cpuinfo": {"avx2", "fma"})
    assert resolve_precision(RuntimeConfig("bf16"), "cpu") == torch.bfloat16
    assert resolve_precision(RuntimeConfig("bf16"), "cpu") == torch.bfloat16  # said once per process
    said = capsys.readouterr().err
    assert said.count("runtime.precision=bf16") == 1 and "emulated" in said and "auto would pick fp32" in said
    monkeypatch.setattr(runtime, "cpu_flags", lambda path="/proc/cpuinfo": {"avx512f", "amx_bf16"})
    assert resolve_precision(RuntimeConfig("bf16"), "cpu") == torch.bfloat16
    assert resolve_precision(RuntimeConfig("fp32"), "cpu") == torch.float32
    assert capsys.readouterr().err == ""  # nothing to say where bf16 is native, or for fp32


def test_casting_keeps_rotary_frequencies_in_fp32():
    cfg = load_config("micro", ["runtime.precision=bf16"])
    parts = SoftNavPolicy.random(cfg, "soft")
    cast_frozen(torch.bfloat16, parts.visual, parts.lm)
    assert all(p.dtype == torch.bfloat16 for p in parts.lm.parameters())
    buffers = dict(parts.lm.named_buffers())
    assert buffers and all(b.dtype == torch.float32 for name, b in buffers.items() if "inv_freq" in name)


def _agent(precision: str) -> SoftNavAgent:
    # the LM makes every decision (no encoder stop rule in front of it): each one compares its answers
    lm_decides = ["decision.encoder_stop=false", "decision.snap_to_objects=true"]
    cfg = load_config("micro", [*lm_decides, "decision.constrained=true", f"runtime.precision={precision}"])
    return SoftNavAgent(SoftNavPolicy.random(cfg, "soft"), cfg, "soft")


def test_bf16_decisions_agree_with_fp32_on_a_fixed_set():
    """16 fixed synthetic decisions (4-8 frontiers, 6-12 objects, a full visual memory), the same
    seeded random weights in fp32 and in bf16 (the agent casts its parts; the LM's prefill runs
    under autocast). Stated tolerance: the same snapped target on at least 15 of 16 decisions,
    the same answer text on at least 12 (a random LM's logits are close together, so a digit may
    flip), and the visual tokens and the scene queries within 3 % (relative L2) of fp32's.
    Measured on an AMX CPU: 16 of 16 targets, 14 of 16 texts, at most 0.8 % (visual) and 0.6 % (scene)."""
    fp32, bf16 = _agent("fp32"), _agent("bf16")
    assert bf16.dtype == torch.bfloat16 and fp32.dtype == torch.float32
    assert next(bf16.policy.scene_encoder.parameters()).dtype == torch.bfloat16
    same_target = same_text = 0
    for seed in range(16):
        config = load_config("micro")
        view = synthetic_view(config, 4 + seed % 5, 6 + seed % 7, seed)
        rng = np.random.default_rng(seed)
        frames = [synthetic_frame(config, rng) for _ in range(config.visual.memory_frames)]
        decisions = []
        for agent in (fp32, bf16):
            agent.reset()
            for frame in frames:
                agent.observe(frame)
            decisions.append(agent.decide(view))
        a, b = decisions
        parse_coordinate(a.raw_output), parse_coordinate(b.raw_output)  # both well-formed
        same_target += (a.kind, a.entity_id) == (b.kind, b.entity_id)
        same_text += a.raw_output == b.raw_output
        for exact, approx in ([agent.memory.tokens().float() for agent in (fp32, bf16)],
                              [agent.encode_scene(view).tokens.embeddings for agent in (fp32, bf16)]):  # fmt: skip
            assert approx.dtype == exact.dtype == torch.float32
            assert float((approx - exact).norm() / exact.norm()) < 0.03
    assert same_target >= 15 and same_text >= 12, (same_target, same_text)


def test_sft_autocasts_at_the_configured_precision_and_may_switch_in_one_process():
    from softnav.train.sft import _accelerator

    layer = torch.nn.Linear(4, 4)
    for setting, dtype in (("no", torch.float32), ("bf16", torch.bfloat16), ("no", torch.float32)):
        accelerator = _accelerator(setting)
        assert accelerator.mixed_precision == setting
        with accelerator.autocast():
            assert layer(torch.ones(1, 4)).dtype == dtype
    assert load_config("tiny", ["runtime.precision=fp32"]).sft_config("soft").mixed_precision == "no"
    assert load_config("tiny", ["runtime.precision=bf16"]).sft_config("soft").mixed_precision == "bf16"


def test_an_fp32_agent_refuses_components_a_bf16_agent_has_cast():
    from softnav.policy.softnav_agent import AgentSetupError

    cfg = load_config("micro", ["runtime.precision=bf16"])
    parts = SoftNavPolicy.random(cfg, "soft")
    SoftNavAgent(parts, cfg, "soft")
    SoftNavAgent(parts, cfg, "soft")  # a second bf16 agent on them is fine
    with pytest.raises(AgentSetupError, match=r"lower precision.*components of its own"):
        SoftNavAgent(parts, load_config("micro", ["runtime.precision=fp32"]), "soft")


def test_lora_is_merged_into_fp32_weights_unless_the_agent_decides_with_the_unmerged_model():
    from softnav.policy.softnav_agent import AgentSetupError, merged

    fp32 = load_config("micro", ["runtime.precision=fp32"])
    unmerged_cfg = load_config("micro", ["runtime.precision=fp32", "decision.merge_lora=false"])
    parts = SoftNavPolicy.random(fp32, "soft")
    SoftNavAgent(parts, fp32, "soft")
    assert merged(parts.lm)
    SoftNavAgent(parts, fp32, "soft")  # a second merging agent on them is fine
    with pytest.raises(AgentSetupError, match=r"merges LoRA.*components of its own"):
        SoftNavAgent(parts, unmerged_cfg, "soft")
    unmerged = SoftNavPolicy.random(fp32, "soft")
    SoftNavAgent(unmerged, unmerged_cfg, "soft")
    assert not merged(unmerged.lm)


def test_merged_and_unmerged_fp32_agents_decide_alike():
    """The merge is exact to fp32 rounding: on 8 fixed synthetic decisions of seeded random weights
    (LoRA B drawn away from zero, so that the adapters change the answer: without them at least one
    answer differs), the same answer text merged and unmerged."""
    from softnav.policy.softnav_agent import merged

    lm_decides = ["decision.encoder_stop=false", "decision.snap_to_objects=true", "decision.constrained=true"]
    parts = SoftNavPolicy.random(load_config("micro", ["runtime.precision=fp32"]), "soft")
    no_adapters = copy.deepcopy(parts)
    generator = torch.Generator().manual_seed(0)
    with torch.no_grad():
        for name, param in parts.lm.named_parameters():
            if "lora_A" in name or "lora_B" in name:  # A too: PEFT draws it from the global generator
                param.copy_(torch.randn(param.shape, generator=generator) * 0.3)
    agents = []
    for merge, policy in (("true", copy.deepcopy(parts)), ("false", parts), ("false", no_adapters)):
        cfg = load_config("micro", [*lm_decides, "runtime.precision=fp32", f"decision.merge_lora={merge}"])
        agents.append(SoftNavAgent(policy, cfg, "soft"))
    assert merged(agents[0].policy.lm) and not merged(agents[1].policy.lm)
    config = load_config("micro")
    differs_without_adapters = 0
    for seed in range(8):
        view = synthetic_view(config, 4 + seed % 5, 6 + seed % 7, seed)
        rng = np.random.default_rng(seed)
        frames = [synthetic_frame(config, rng) for _ in range(config.visual.memory_frames)]
        answers = []
        for agent in agents:
            agent.reset()
            for frame in frames:
                agent.observe(frame)
            answers.append(agent.decide(view).raw_output)
        assert answers[0] == answers[1], (seed, answers)
        differs_without_adapters += answers[2] != answers[1]
    assert differs_without_adapters > 0
