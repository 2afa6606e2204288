"""One typed `Config` composed from every part's own config, loaded from YAML presets.

Presets live in `softnav/configs/<name>.yaml` (shipped with the package so `--preset tiny`
works from any install); a preset may `extends:` another and override only what differs.
Overrides from the command line use dotted keys: ``--set sim.width=180``.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import yaml

from softnav._configbase import ConfigError, from_dict, merge, to_dict
from softnav.encoders.config import (
    EPISODE_POSITIONS,
    EncoderTrainConfig,
    ImageGoalConfig,
    SceneEncoderConfig,
    VisualConfig,
)
from softnav.evaluate.config import IMAGE_GOAL_INPUTS, EvalConfig, ReproduceConfig
from softnav.mapping.config import MappingConfig, PerceptionConfig
from softnav.policy.config import (
    TENTHS_RULES,
    DecisionConfig,
    LMConfig,
    LoRAConfig,
    ProjectorConfig,
    PromptConfig,
    ProtocolConfig,
    SelectorConfig,
    default_projector,
)
from softnav.runtime import PRECISIONS, RuntimeConfig, mixed_precision, resolve_precision
from softnav.serve.config import ServeConfig
from softnav.sim.config import RENDERERS, DatasetConfig, HomeConfig, MultiGoalConfig, SimConfig
from softnav.train.config import LORA_FORWARDS, BaseLMConfig, SFTConfig

# Sections of `sft` and `base_lm` that the top level owns: a trained directory stores the full
# SFTConfig (so it rebuilds itself), but a preset sets these once, at the top.
_SHARED_PARTS = {"sft": ("lm", "lora", "projector", "prompt", "selector"), "base_lm": ("lm",)}
# counts that must be positive in every command: refused when the config loads, before any work
_POSITIVE_COUNTS = ("sim.max_steps", "eval.episodes_per_split", "eval.workers")
# counts where 0 means "none set" (no cap; the benchmark's own episodes)
_NON_NEGATIVE_COUNTS = ("reproduce.sft_samples", "reproduce.sft_episodes_per_home")


@dataclass
class Config:
    preset: str = "tiny"
    seed: int = 0
    sim: SimConfig = field(default_factory=SimConfig)
    homes: HomeConfig = field(default_factory=HomeConfig)
    dataset: DatasetConfig = field(default_factory=DatasetConfig)
    multigoal: MultiGoalConfig = field(default_factory=MultiGoalConfig)
    mapping: MappingConfig = field(default_factory=MappingConfig)
    perception: PerceptionConfig = field(default_factory=PerceptionConfig)
    protocol: ProtocolConfig = field(default_factory=ProtocolConfig)
    scene_encoder: SceneEncoderConfig = field(default_factory=SceneEncoderConfig)
    encoder_training: EncoderTrainConfig = field(default_factory=EncoderTrainConfig)
    visual: VisualConfig = field(default_factory=VisualConfig)
    image_goal: ImageGoalConfig = field(default_factory=ImageGoalConfig)
    projector: ProjectorConfig = field(default_factory=default_projector)
    lm: LMConfig = field(default_factory=LMConfig)
    lora: LoRAConfig = field(default_factory=LoRAConfig)
    prompt: PromptConfig = field(default_factory=PromptConfig)
    decision: DecisionConfig = field(default_factory=DecisionConfig)
    selector: SelectorConfig = field(default_factory=SelectorConfig)
    sft: SFTConfig = field(default_factory=SFTConfig)
    base_lm: BaseLMConfig = field(default_factory=BaseLMConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)
    reproduce: ReproduceConfig = field(default_factory=ReproduceConfig)
    runtime: RuntimeConfig = field(default_factory=RuntimeConfig)
    serve: ServeConfig = field(default_factory=ServeConfig)

    def sft_config(self, interface: str, selector_k: int | None = None, base_lm_dir: str = "") -> SFTConfig:
        """The SFT recipe for one variant, with the policy's parts from the top-level sections."""
        selector = dataclasses.replace(self.selector, enabled=selector_k is not None, k=selector_k or self.selector.k)
        # projector alignment (sft.align_samples) is for the soft variants: the text ones have no projector
        align = self.sft.align_samples if interface == "soft" else 0
        return dataclasses.replace(
            self.sft, align_samples=align, base_lm=base_lm_dir or self.sft.base_lm, seed=self.seed, lm=self.lm,
            lora=self.lora, projector=self.projector, prompt=dataclasses.replace(self.prompt, interface=interface),
            selector=selector,
            val_constrained=self.decision.constrained, val_tenths=self.decision.tenths,
            mixed_precision=mixed_precision(self.compute_dtype()),
            frontier_targets=self.decision.encoder_stop,
        )  # fmt: skip

    def compute_dtype(self, device: str | None = None) -> Any:
        """`runtime.precision` resolved for `device` (default: CUDA when there is one, as the trainer
        and `softnav eval` pick it, else the CPU)."""
        import torch

        if device is None:
            device = "cuda" if torch.cuda.is_available() else "cpu"
        return resolve_precision(self.runtime, device)

    def base_lm_config(self) -> BaseLMConfig:
        """The base-LM recipe with the LM architecture and special tokens of the top-level sections."""
        return dataclasses.replace(
            self.base_lm, lm=self.lm, placeholder_token=self.prompt.placeholder_token,
            delimiter_token=self.prompt.delimiter_token,
        )  # fmt: skip

    def to_dict(self) -> dict[str, Any]:
        return to_dict(self)

    def _check_answer_digits(self, where: str) -> None:
        """The coordinate grammar's digits reach every point of the map grid (centred on the start)."""
        digits = self.decision.integer_digits
        if isinstance(digits, bool) or digits not in (1, 2, 3):
            raise ConfigError(f"{where}: decision.integer_digits = {digits!r}; expected 1, 2 or 3")
        reach = self.mapping.size_cells * self.mapping.resolution / 2
        if reach >= 10**digits:
            raise ConfigError(
                f"{where}: decision.integer_digits = {digits} writes at most {10**digits - 0.1:.1f} m, but the map"
                f" grid (mapping.size_cells x mapping.resolution) reaches {reach:.1f} m from the start; raise it"
            )

    def check(self, where: str = "config") -> Config:
        """Widths that must agree across parts do; otherwise a ConfigError says which."""
        pairs = [
            ("projector.in_dim", self.projector.in_dim, "scene_encoder.embed_dim", self.scene_encoder.embed_dim),
            ("visual.lm_width", self.visual.lm_width, "projector.out_dim", self.projector.out_dim),
        ]
        if self.lm.preset == "tiny":
            pairs.append(("projector.out_dim", self.projector.out_dim, "lm.hidden_size", self.lm.hidden_size))
        for name_a, a, name_b, b in pairs:
            if a != b:
                raise ConfigError(f"{where}: {name_a} = {a} but {name_b} = {b}; they must be equal")
        for names, least, expected in ((_POSITIVE_COUNTS, 1, "a positive integer"),
                                       (_NON_NEGATIVE_COUNTS, 0, "an integer >= 0")):  # fmt: skip
            for name in names:
                section, key = name.split(".")
                value = getattr(getattr(self, section), key)
                if isinstance(value, bool) or not isinstance(value, int) or value < least:
                    raise ConfigError(f"{where}: {name} = {value!r}; expected {expected}")
        fbeta = self.encoder_training.decision_fbeta
        if not isinstance(fbeta, (int, float)) or not 0.0 <= fbeta < float("inf"):
            raise ConfigError(f"{where}: encoder_training.decision_fbeta = {fbeta!r}; expected a number >= 0")
        if self.scene_encoder.episode_position not in EPISODE_POSITIONS:
            raise ConfigError(
                f"{where}: scene_encoder.episode_position = {self.scene_encoder.episode_position!r}; expected one of"
                f" {', '.join(EPISODE_POSITIONS)}"
            )
        self.encoder_training.check(where)
        self.image_goal.check(f"{where}: image_goal")
        if self.eval.image_goals not in IMAGE_GOAL_INPUTS:
            raise ConfigError(
                f"{where}: eval.image_goals = {self.eval.image_goals!r}; expected one of {', '.join(IMAGE_GOAL_INPUTS)}"
            )
        if self.runtime.precision not in PRECISIONS:
            raise ConfigError(
                f"{where}: runtime.precision = {self.runtime.precision!r}; expected one of {', '.join(PRECISIONS)}"
            )
        if self.sft.mixed_precision != SFTConfig().mixed_precision:
            raise ConfigError(f"{where}: set runtime.precision at the top level, not sft.mixed_precision")
        if self.sft.frontier_targets != SFTConfig().frontier_targets:
            raise ConfigError(f"{where}: set decision.encoder_stop at the top level, not sft.frontier_targets")
        if self.sft.val_tenths != SFTConfig().val_tenths:
            raise ConfigError(f"{where}: set decision.tenths at the top level, not sft.val_tenths")
        if self.sft.lora_forward not in LORA_FORWARDS:
            raise ConfigError(
                f"{where}: sft.lora_forward = {self.sft.lora_forward!r}; expected one of {', '.join(LORA_FORWARDS)}"
            )
        if self.decision.tenths not in TENTHS_RULES:
            raise ConfigError(
                f"{where}: decision.tenths = {self.decision.tenths!r}; expected one of {', '.join(TENTHS_RULES)}"
            )
        self.sim.check_scan_frame(where)
        self._check_answer_digits(where)
        if not self.decision.snap_to_objects and not self.decision.encoder_stop:
            raise ConfigError(
                f"{where}: decision.snap_to_objects = false and decision.encoder_stop = false: nothing would ever"
                " stop at an object; set decision.encoder_stop=true (the scene encoder's stop rule decides)"
            )
        if not self.decision.snap_to_objects and self.decision.object_snap_radius:
            raise ConfigError(f"{where}: decision.object_snap_radius applies only with decision.snap_to_objects=true")
        if self.sim.renderer not in RENDERERS:
            raise ConfigError(f"{where}: sim.renderer = {self.sim.renderer!r}; expected one of {', '.join(RENDERERS)}")
        defaults = {"sft": SFTConfig(), "base_lm": BaseLMConfig()}
        for section, parts in _SHARED_PARTS.items():
            for part in parts:
                if getattr(getattr(self, section), part) != getattr(defaults[section], part):
                    raise ConfigError(f"{where}: set '{part}' at the top level, not under '{section}.{part}'")
        return self

    def digest(self, *sections: str, leave_out: tuple[str, ...] = ()) -> str:
        """A short hash of some sections, to tell whether stored outputs match this config. A
        setting in `ADDED_LATER` at the value that reproduces earlier outputs is left out, so that
        adding a setting does not invalidate what was stored before it existed; so is each
        `leave_out` name (a section, or section.key)."""
        data = {name: to_dict(getattr(self, name)) for name in (sections or [f.name for f in dataclasses.fields(self)])}
        for name in leave_out:
            section, _, key = name.partition(".")
            if key and isinstance(data.get(section), dict):
                data[section].pop(key, None)
            elif not key:
                data.pop(section, None)
        for key, neutral in ADDED_LATER.items():
            section, name = key.split(".", 1)
            if section in data and data[section].get(name) == neutral:
                del data[section][name]
        return hashlib.sha256(json.dumps(data, sort_keys=True).encode()).hexdigest()[:16]


# settings added after outputs keyed by `Config.digest` were stored, with the value each had
# implicitly before (section.name: value)
# (encoder_training.loss_position weighs a head that only an encoder with an episode_position has, so
# every value reproduces the egocentric encoders stored before it existed; its default is listed)
ADDED_LATER: dict[str, Any] = {
    "encoder_training.relabel_fraction": 0.0,
    "eval.geodesic_tolerance": 0.05,
    "eval.reserve_steps": 0,
    "sim.scenes_dir": "",  # the scan settings change nothing for generated homes
    "sim.scan_floor_tolerance": 0.1,
    "sim.scan_step_height": 0.1,
    "decision.lean_decode": True,  # the same tokens either way
    "sim.scan_up": [],
    "sim.scan_front": [],
    "scene_encoder.episode_position": "none",
    "encoder_training.name_exemplars": False,  # names ranked by the cosine, as before exemplars existed
    "encoder_training.name_looks": False,  # names read the embedding alone, as before looks existed
    "encoder_training.rival_names": False,  # a novel name competed with the trained names alone
    "encoder_training.train_seed": -1,  # the run's seed was the optimisation's
    "encoder_training.loss_position": 1.0,
    "sft.align_samples": 0,  # projector alignment before SFT; none before it existed
    "sft.init_from": "",
    "decision.integer_digits": 3,  # the grammar's bound before it was a setting
    "decision.tenths": "argmax",  # greedy decoding's digit after the point
    "decision.encoder_stop": False,  # the LM decided every stop before the encoder's rule could
    "sft.frontier_targets": False,
    "sft.train_seed": -1,  # the run's seed was sft.seed
    # encoders were trained on torch's default threads, two on the 2-core machines that made them
    "encoder_training.threads": 2,
    "eval.frontier_guardrail": False,  # frontier baselines chose among every frontier before
    "eval.image_goals": "category",  # image goals were given as their category before the visual path
    # bf16 agents (every stored LM row) merged LoRA before it was a setting; fp32 agents did not,
    # which gives the same answers to fp32 rounding
    "decision.merge_lora": True,
}


def available_presets() -> list[str]:
    return sorted(
        p.name[: -len(".yaml")] for p in resources.files("softnav.configs").iterdir() if p.name.endswith(".yaml")
    )


def _preset_data(name_or_path: str, seen: tuple[str, ...] = ()) -> dict[str, Any]:
    path = Path(name_or_path)
    if path.suffix in (".yaml", ".yml") and path.exists():
        text, label = path.read_text(), str(path)
    else:
        resource = resources.files("softnav.configs") / f"{name_or_path}.yaml"
        if not resource.is_file():
            raise ConfigError(
                f"unknown preset '{name_or_path}': expected one of {available_presets()} or a YAML file path"
            )
        text, label = resource.read_text(), f"preset '{name_or_path}'"
    if label in seen:
        raise ConfigError(f"{label}: 'extends' forms a cycle through {list(seen)}")
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as err:
        raise ConfigError(f"{label}: not valid YAML ({err})") from None
    if data is None:
        raise ConfigError(f"{label}: empty; expected a mapping of config sections (e.g. `extends: tiny` and overrides)")
    if not isinstance(data, dict):
        raise ConfigError(f"{label}: expected a mapping at the top level")
    parent = data.pop("extends", None)
    if parent is not None:
        data = merge(_preset_data(str(parent), (*seen, label)), data)
    return data


def parse_override(text: str) -> dict[str, Any]:
    """``"sim.width=180"`` -> ``{"sim": {"width": 180}}`` with the value read as YAML."""
    if "=" not in text:
        raise ConfigError(f"override '{text}': expected KEY=VALUE with a dotted key, e.g. sim.width=180")
    key, raw = text.split("=", 1)
    value: Any = yaml.safe_load(raw)
    for part in reversed(key.strip().split(".")):
        value = {part: value}
    return value


def load_config(preset: str = "tiny", overrides: list[str] | None = None, seed: int | None = None) -> Config:
    data = _preset_data(preset)
    data.setdefault("preset", Path(preset).stem)
    for item in overrides or []:
        data = merge(data, parse_override(item))
    if seed is not None:
        data["seed"] = seed
    return from_dict(Config, data, where=f"preset '{preset}'").check(f"preset '{preset}'")
