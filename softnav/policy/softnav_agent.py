"""The SoftNav agent: the paper's Algorithm 1 as a `DecisionAgent` on the shared protocol.

`observe(frame)`: the frozen visual stream turns every observed RGB frame into 15 tokens and pushes
them to a rolling `VisualMemory` of K frames (Alg. 1 lines 3-4). Every interface keeps it: the
paper's Text-Hint and Rich-Text rows differ from SoftNav only in how the 3D information reaches
the LM (Table III: "All rows share the same PQ3D backend and VLM"; eq. 3 puts M_t first).

`decide(view)`: frozen scene encoder on the agent's own map → `SceneTokens`, frontiers first
(line 5) → optional top-K selector → prompt for the interface (soft tokens, or the entities as
text) → placeholders replaced at the embedding level (lines 6-7) → greedy decoding, constrained
when `decision.constrained` (line 8) → parse and snap with the r = 2 guardrail, objects as
candidates, rescue when nothing is eligible (lines 9-13). An unparseable answer takes
`decision.fallback_decision` (the nearest frontier, else rescue) with ``parse_ok=False``, which the
protocol counts. With no frontier and no object at all the LM is not run: the rescue rule decides.

With `decision.encoder_stop` the scene encoder's `StopRule` (the 3d-policy's, from the same forward
that gives the tokens) decides first: an object it accepts is driven to and stopped at, and with
no frontier left its exhausted-home choice is taken; the LM is run only to choose where to explore.
With `decision.snap_to_objects` off as well, the answer snaps to frontiers only: the paper's frontier
decision (§III-D), which leaves open how its agent stops (docs/deviations.md §4).

Snapping uses every frontier and object the agent has, not only those shown to the LM (with the
selector or a budget the answer may name any of them). The scene encoder reads the goal category
("toilet") through the `ViewEncoder` seam (`policy.scene_encoding`), exactly as its decision lists were collected; the
prompt and the selector read the instruction sentence (`instruction_for`: "Find the toilet."), which
SFT samples must carry as their `instruction`.

Timings: `last_timing` and `timings` (one `DecisionTiming` per decision) hold seconds per part;
the latency benchmark reads them. Visual time is what `observe` spent since the previous
decision. On CUDA every part is timed after a synchronize.

Precision (`runtime.precision`, bf16 where the device has it): the visual stream, the scene
encoder, the projector and the selector are cast to the compute dtype when the agent is built
(`runtime.cast_frozen`). The LM keeps its weights in `lm.dtype` (tiny: fp32; paper: bf16) and
runs its prefill under autocast in the compute dtype; the one-position decoding steps after it
run in the weights' dtype. On an AMX CPU a bf16 matrix product over the prompt's ~300 positions
is about 7x faster than fp32, but over one position it is about 6x slower (oneDNN's small-M
path), so a bf16 copy of the tiny LM would lose more in decoding than it gains in the prefill.
The LoRA adapters are merged into fp32 LM weights (`decision.merge_lora`, exact to fp32
rounding): the prefill and every decoding step then run 7 matrix products per layer instead of
21 at the tiny preset's full rank. bf16 weights (the paper preset) keep LoRA separate, since a
merge would round most of its small update away; with `decision.merge_lora=false` every decision
is the one of the unmerged model that SFT trained, bit for bit.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import torch
from peft import PeftModel

from softnav.encoders.image_goal import ImageGoalMap
from softnav.encoders.visual import FrameMemory
from softnav.errors import SoftNavError
from softnav.policy.agents import StopRule, stop_rule
from softnav.policy.config import DecisionConfig, PromptConfig
from softnav.policy.decision import decide_from_text
from softnav.policy.injection import collate
from softnav.policy.policy import SoftNavPolicy
from softnav.policy.prompts import INTERFACES, build_inputs, instruction_for, special_ids
from softnav.policy.protocol import AgentView, rescue_decision
from softnav.policy.scene_encoding import (
    EncodedView,
    HeadReadout,
    ImageGoalSceneEncoder,
    ViewEncoder,
    as_view_encoder,
    goal_name,
)
from softnav.policy.selector import select_scene_tokens
from softnav.runtime import cast_frozen, resolve_precision
from softnav.types import Decision, EpisodeSpec, Frame, Pose


class AgentSetupError(SoftNavError, ValueError):
    """The agent was asked for an interface its policy was not trained for."""


@dataclass
class DecisionTiming:
    """Seconds spent per part of one decision (`visual`: encoding the frames kept since the last one)."""

    visual: float = 0.0
    visual_frames: int = 0
    encoder: float = 0.0
    selector: float = 0.0
    prompt: float = 0.0  # tokenising and collating
    projector: float = 0.0
    injection: float = 0.0  # token embedding + masked_scatter
    lm_prefill: float = 0.0  # the first forward over the whole prompt
    lm_decode: float = 0.0  # every later step of greedy decoding (forwards, masking, argmax)
    decode_tokens: int = 0
    snap: float = 0.0
    total: float = 0.0  # decide() from entry to return (visual excluded)
    prompt_tokens: int = 0
    scene_tokens: int = 0
    visual_tokens: int = 0

    def to_dict(self) -> dict[str, float | int]:
        return dataclasses.asdict(self)


class _Clock:
    """perf_counter with a CUDA synchronize first, so GPU work is charged to the part that queued it."""

    def __init__(self, device: torch.device) -> None:
        self.cuda = device.type == "cuda"

    def now(self) -> float:
        if self.cuda:
            torch.cuda.synchronize()
        return time.perf_counter()


@dataclass
class _ForwardLog:
    """Start and end times of each forward of the LM (the first is the prefill)."""

    clock: _Clock
    spans: list[tuple[float, float]] = field(default_factory=list)
    _start: float = 0.0

    def before(self, module: Any, args: Any, kwargs: Any) -> None:
        self._start = self.clock.now()

    def after(self, module: Any, args: Any, kwargs: Any, output: Any) -> None:
        self.spans.append((self._start, self.clock.now()))


def _floating_dtypes(*modules: torch.nn.Module | None) -> set[torch.dtype]:
    """The dtypes of the floating-point parameters of `modules` (None: none)."""
    return {p.dtype for m in modules if m is not None for p in m.parameters() if p.is_floating_point()}


def merged(lm: PeftModel) -> bool:
    """Whether every LoRA layer of `lm` is merged into its base weights."""
    layers = [m for m in lm.modules() if hasattr(m, "merged") and hasattr(m, "lora_A")]
    return bool(layers) and all(m.merged for m in layers)


class SoftNavAgent:
    """SoftNav (soft tokens), Text-Hint or Rich-Text, one code path; `interface` picks the prompt."""

    def __init__(
        self,
        policy: SoftNavPolicy,
        cfg: Any,
        interface: str = "soft",
        *,
        name: str | None = None,
        use_visual_memory: bool = True,
        image_goals: ImageGoalMap | None = None,
    ) -> None:
        if interface not in INTERFACES:
            raise AgentSetupError(f"interface {interface!r} is unknown; expected one of {INTERFACES}")
        trained = policy.trained_interface
        if trained is not None and trained != interface:
            raise AgentSetupError(
                f"the policy was trained for the {trained!r} interface, not {interface!r}; load a checkpoint"
                f" trained for {interface!r} or use the zero-shot base LM"
            )
        if interface == "soft" and policy.projector is None:
            raise AgentSetupError("the soft interface needs a projector; the policy holds none")
        if policy.visual is None or policy.scene_encoder is None:
            raise AgentSetupError("an agent's policy needs its visual stream and scene encoder (from_checkpoint)")
        # runtime.precision (module docstring): the parts that only ever run over many positions
        # hold their weights in the compute dtype; the LM keeps lm.dtype and autocasts its prefill
        self.dtype = resolve_precision(cfg.runtime, policy.device)
        fp32_lm = policy.lm.get_input_embeddings().weight.dtype == torch.float32
        lora = isinstance(policy.lm, PeftModel)
        merge = cfg.decision.merge_lora and fp32_lm and lora
        frozen = (policy.visual, policy.scene_encoder, policy.projector, policy.selector)
        if self.dtype == torch.float32 and _floating_dtypes(*frozen) - {torch.float32}:
            raise AgentSetupError(
                "this policy's encoders were cast to a lower precision by an agent before this one; an fp32"
                " agent needs components of its own (load or build the policy again)"
            )
        if lora and merged(policy.lm) and not merge:
            raise AgentSetupError(
                "this policy was set up for an agent that merges LoRA into the LM (decision.merge_lora);"
                " an agent of the unmerged model needs components of its own (load or build the policy again)"
            )
        cast_frozen(self.dtype, *frozen)
        if merge and not merged(policy.lm):
            policy.lm.merge_adapter()  # exact to fp32 rounding: a third of the matrix products at full rank
        self.policy = policy
        self.scene_encoder: ViewEncoder = (
            as_view_encoder(policy.scene_encoder)
            if image_goals is None
            else ImageGoalSceneEncoder(policy.scene_encoder, image_goals)
        )
        self.name = name or {"soft": "softnav"}.get(interface, interface)
        self.interface = interface
        self.prompt_cfg: PromptConfig = dataclasses.replace(policy.prompt, interface=interface)
        radius = cfg.decision.object_snap_radius
        if not isinstance(radius, (int, float)) or not 0 <= radius < float("inf"):
            raise AgentSetupError(f"decision.object_snap_radius {radius!r}: expected metres >= 0 (0: no radius)")
        self.decision_cfg: DecisionConfig = cfg.decision
        self.stop_rule: StopRule | None = None
        if cfg.decision.encoder_stop:
            try:
                self.stop_rule = stop_rule(cfg.eval)
                self.stop_rule.check(self.scene_encoder)
            except ValueError as err:
                raise AgentSetupError(f"decision.encoder_stop: {err}") from None
        self.use_visual_memory = use_visual_memory
        self.memory = FrameMemory(policy.visual, cfg.visual.memory_frames)
        self.ids = special_ids(policy.tokenizer, self.prompt_cfg)
        self._clock = _Clock(policy.device)
        self.timings: list[DecisionTiming] = []
        self.last_timing: DecisionTiming | None = None
        self.last_prompt_text = ""
        # the encoder heads' readout at the last decision the LM took (None where the stop rule, a
        # rescue or an encoder without heads decided): what the 3d-policy would choose in that state
        self.last_lm_readout: HeadReadout | None = None

    # ------------------------------------------------------------------ protocol

    def reset(self, episode: EpisodeSpec | None = None) -> None:
        """A new episode: empty visual memory and timings."""
        self.memory.reset()
        self.timings = []
        self.last_timing = None
        self.last_lm_readout = None

    def observe(self, frame: Frame) -> None:
        """Keep one frame for the rolling visual memory (encoded at the next decision)."""
        if not self.use_visual_memory:
            return
        self.memory.add(frame.rgb)

    @torch.no_grad()
    def decide(self, view: AgentView) -> Decision:
        """One decision (module docstring); fills `last_timing`."""
        clock = self._clock
        timing = DecisionTiming()
        start = clock.now()
        timing.visual_frames = self.memory.flush()
        timing.visual = clock.now() - start
        start = clock.now()
        self.last_lm_readout = None
        if not view.frontiers and not view.objects:
            decision = rescue_decision(view.position)
        else:
            decision = self._decide_with_lm(view, timing)
        timing.total = clock.now() - start
        self.timings.append(timing)
        self.last_timing = timing
        return decision

    # ------------------------------------------------------------------ parts

    def instruction(self, category: str) -> str:
        """The sentence the scene encoder and the prompt read ("Find the toilet.")."""
        return instruction_for(category, self.prompt_cfg)

    def encode_scene(self, view: AgentView) -> EncodedView:
        """The frozen scene encoder over the agent's own map, frontiers first (read as it was trained),
        with the heads' verdict the stop rule reads (`decision.encoder_stop`)."""
        naming = self.stop_rule is not None and self.stop_rule.needs_naming(
            self.scene_encoder, goal_name(self.scene_encoder, view)
        )
        return self.scene_encoder.encode_view(view, naming=naming)

    def _stop_rule_decision(self, view: AgentView, encoded: EncodedView) -> Decision | None:
        """`decision.encoder_stop`: the stop rule's decision (a goal object, or with no frontier left
        its exhausted-home choice), or None when the LM is to choose a frontier."""
        if self.stop_rule is None:
            return None
        if encoded.heads is None:
            raise AgentSetupError("decision.encoder_stop needs a scene encoder with navigation heads")
        return self.stop_rule.decide(self.scene_encoder, encoded.heads, view)

    def _timed(self, fn: Callable[..., Any], *args: Any) -> tuple[Any, float]:
        start = self._clock.now()
        out = fn(*args)
        return out, self._clock.now() - start

    def _decide_with_lm(self, view: AgentView, timing: DecisionTiming) -> Decision:
        c = self.policy
        instruction = self.instruction(view.instruction)
        encoded, timing.encoder = self._timed(self.encode_scene, view)
        ruled = self._stop_rule_decision(view, encoded)
        if ruled is not None:
            return ruled
        self.last_lm_readout = encoded.heads
        scene = encoded.tokens
        if c.selector is not None:
            embedding = self.scene_encoder.text_encoder.encode([instruction])[0].to(c.device)
            scene, timing.selector = self._timed(select_scene_tokens, scene, c.selector, embedding)
        visual = self.memory.tokens() if self.use_visual_memory else None

        start = self._clock.now()
        pose = Pose(tuple(float(v) for v in view.position), float(view.yaw))  # type: ignore[arg-type]
        inputs = build_inputs(
            c.tokenizer,
            self.prompt_cfg,
            scene,
            instruction=instruction,
            agent_pose=pose,
            frame=view.frame,
            visual=visual,
        )
        batch = collate([inputs], self.ids.pad, padding_side="left").to(c.device)
        timing.prompt = self._clock.now() - start
        timing.prompt_tokens = int(batch.input_ids.shape[1])
        timing.scene_tokens = int(inputs.scene_embeddings.shape[0])
        timing.visual_tokens = 0 if visual is None else int(visual.shape[0])

        def project(queries: torch.Tensor) -> torch.Tensor:
            assert c.projector is not None
            out, timing.projector = self._timed(c.projector, queries)
            return out

        start = self._clock.now()
        embeds = c.embed(batch, project if c.projector is not None else None)
        timing.injection = self._clock.now() - start - timing.projector

        log = _ForwardLog(self._clock)
        hooks = [
            c.lm.register_forward_pre_hook(log.before, with_kwargs=True),
            c.lm.register_forward_hook(log.after, with_kwargs=True),
        ]
        try:
            start = self._clock.now()
            generation = c.generate(
                embeds,
                batch.attention_mask,
                max_new_tokens=self.decision_cfg.max_new_tokens,
                constrained=self.decision_cfg.constrained,
                skip_forced=self.decision_cfg.skip_forced_tokens,
                lean=self.decision_cfg.lean_decode,
                prefill_dtype=self.dtype,
                integer_digits=self.decision_cfg.integer_digits,
                tenths=self.decision_cfg.tenths,
            )
            end = self._clock.now()
        finally:
            for hook in hooks:
                hook.remove()
        prefill_end = log.spans[0][1] if log.spans else end
        timing.lm_prefill = prefill_end - start
        timing.lm_decode = end - prefill_end
        timing.decode_tokens = len(generation.token_ids[0])
        self.last_prompt_text = inputs.prompt_text

        start = self._clock.now()
        decision = decide_from_text(
            generation.texts[0], view.frontiers, view.objects, view.position, view.frame, self.decision_cfg
        )
        timing.snap = self._clock.now() - start
        return decision
