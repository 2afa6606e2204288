"""Configuration of the decision protocol and of the SoftNav policy's parts."""

from __future__ import annotations

from dataclasses import dataclass, field

from softnav.encoders.config import SceneEncoderConfig


@dataclass
class ProtocolConfig:
    """The decision protocol every agent shares (MTU3D's and the paper's)."""

    look_around_turns: int = 12  # 12 x 30 degrees at each decision
    max_decisions: int = 60
    max_steps_per_target: int = 80  # follower steps before the agent decides again
    object_stop_radius: float = 0.2  # follower radius around the (snapped) object target, then STOP
    frontier_reach_radius: float = 0.5  # a frontier target counts as reached within this
    observe_while_driving: bool = True  # map every step on the way, not only when looking around


@dataclass
class ProjectorConfig:
    """Scene-token projector (paper eq. 2): a config string in the style of LLaVA's builder."""

    kind: str = "mlp2x_gelu_ln"  # "linear", "linear_ln", "mlp{N}x_gelu", "mlp{N}x_gelu_ln"
    in_dim: int = 768  # the paper's: 768-d scene tokens into Qwen2.5-VL-3B's 2048
    out_dim: int = 2048


@dataclass
class LMConfig:
    """The causal LM. `tiny` is a random-initialised Qwen2; `qwen2_5_vl_3b` loads from `path`."""

    preset: str = "tiny"  # "tiny" | "qwen2_5_vl_3b"
    path: str = ""  # local directory of the paper preset's weights (never a hub id)
    dtype: str = "float32"  # "float32" | "bfloat16" | "float16"
    hidden_size: int = 256
    num_layers: int = 4
    num_heads: int = 4
    num_kv_heads: int = 2
    intermediate_size: int = 768
    max_position_embeddings: int = 4096
    rope_theta: float = 10000.0
    tie_word_embeddings: bool = True
    seed: int = 0


@dataclass
class LoRAConfig:
    """LoRA on the language model's projections only (paper §IV-A: r 8, alpha 32)."""

    r: int = 8
    alpha: int = 32
    dropout: float = 0.05
    target_modules: list[str] = field(default_factory=lambda: ["q_proj", "v_proj", "up_proj", "down_proj"])


@dataclass
class PromptConfig:
    """How a decision's inputs become one token sequence (see `softnav.policy.prompts`)."""

    interface: str = "soft"  # "soft" | "text-hint" | "rich-text"
    max_entities: int = 128  # frontiers + objects shown to the LM; see prompts.select_entities
    instruction_template: str = "Find the {category}."
    placeholder_token: str = "<|scene_token|>"  # one id for every injected vector (visual and scene)
    delimiter_token: str = "<|coord_end|>"  # ends the answer; the label's last token
    confidence_decimals: int = 2


# How the digit after a number's point is chosen: the LM's most likely (greedy decoding), or the
# one nearest the mean of its distribution over the ten digits (`decision.generate_from_embeds`)
TENTHS_RULES = ("argmax", "mean")


@dataclass
class DecisionConfig:
    """Decoding the LM's answer and snapping it to a candidate (paper §III-D)."""

    max_new_tokens: int = 16
    constrained: bool = False  # logits mask: only a well-formed coordinate, then the delimiter
    # constrained: digits before the point (1-3). 2 reaches +-99.9 m, past every preset's map grid
    # (640 cells x 5 cm: +-16 m), so a third digit could only name a point off the map
    integer_digits: int = 2
    # the digit after each number's point (TENTHS_RULES): "argmax" (greedy, the paper's) or "mean";
    # on held-out train homes "mean" did not help episodes, so every preset decodes greedily
    # (docs/results-learning-study.md, "The digit after the point")
    tenths: str = "argmax"
    skip_forced_tokens: bool = True  # constrained: no forward for a token the grammar forces (same tokens)
    lean_decode: bool = True  # decoding steps without transformers' per-call plumbing (same logits, bit for bit)
    # LoRA merged into the LM's weights where they are fp32 (exact to fp32 rounding: at the tiny
    # preset's full rank, 7 matrix products per layer instead of 21); false: the unmerged model that
    # SFT trained, bit for bit. bf16 weights (the paper preset) are never merged: rounding would eat
    # most of LoRA's small update
    merge_lora: bool = True
    ratio: float = 2.0  # frontier guardrail r: ineligible if > r x the nearest frontier's distance
    ratio_floor: float = 0.5  # metres: the guardrail's reference distance is at least this
    snap_to_objects: bool = True  # detected objects are candidates (choosing one = drive there and STOP)
    object_snap_radius: float = 0.0  # metres; > 0: an object is a candidate only within this of the answer
    # the scene encoder's stop rule (eval.recogniser_threshold, eval.naming_threshold, eval.exhausted:
    # the 3d-policy's) is asked first at every decision; an object it accepts is driven to and stopped
    # at without asking the LM, which then only ever explores. With snap_to_objects off this is the
    # paper's frontier decision (§III-D: the answer snaps to frontiers only)
    encoder_stop: bool = False


@dataclass
class SelectorConfig:
    """Optional instruction-conditioned top-K token selector (paper Table VI)."""

    enabled: bool = False
    k: int = 32
    hidden_dim: int = 128
    num_heads: int = 4
    gradient: str = "straight_through"  # "straight_through" | "weight"


def default_projector() -> ProjectorConfig:
    """The projector between the default scene encoder and the default LM (both 256 wide): the
    default wherever one config holds all three (`softnav.config.Config`, `SFTConfig`), so that
    those defaults agree with each other."""
    return ProjectorConfig(in_dim=SceneEncoderConfig().embed_dim, out_dim=LMConfig().hidden_size)
