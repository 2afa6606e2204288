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
from softnav.encoders.config import EncoderTrainConfig, SceneEncoderConfig, VisualConfig
from softnav.evaluate.config import EvalConfig
from softnav.mapping.config import MappingConfig
from softnav.policy.config import (
    DecisionConfig,
    LMConfig,
    LoRAConfig,
    ProjectorConfig,
    PromptConfig,
    ProtocolConfig,
    SelectorConfig,
)
from softnav.sim.config import DatasetConfig, HomeConfig, SimConfig


@dataclass
class Config:
    preset: str = "tiny"
    seed: int = 0
    sim: SimConfig = field(default_factory=SimConfig)
    homes: HomeConfig = field(default_factory=HomeConfig)
    dataset: DatasetConfig = field(default_factory=DatasetConfig)
    mapping: MappingConfig = field(default_factory=MappingConfig)
    protocol: ProtocolConfig = field(default_factory=ProtocolConfig)
    scene_encoder: SceneEncoderConfig = field(default_factory=SceneEncoderConfig)
    encoder_training: EncoderTrainConfig = field(default_factory=EncoderTrainConfig)
    visual: VisualConfig = field(default_factory=VisualConfig)
    projector: ProjectorConfig = field(default_factory=ProjectorConfig)
    lm: LMConfig = field(default_factory=LMConfig)
    lora: LoRAConfig = field(default_factory=LoRAConfig)
    prompt: PromptConfig = field(default_factory=PromptConfig)
    decision: DecisionConfig = field(default_factory=DecisionConfig)
    selector: SelectorConfig = field(default_factory=SelectorConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)

    def to_dict(self) -> dict[str, Any]:
        return to_dict(self)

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
        return self

    def digest(self, *sections: str) -> str:
        """A short hash of some sections, to tell whether stored outputs match this config."""
        data = {name: to_dict(getattr(self, name)) for name in (sections or [f.name for f in dataclasses.fields(self)])}
        return hashlib.sha256(json.dumps(data, sort_keys=True).encode()).hexdigest()[:16]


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
        data = yaml.safe_load(text) or {}
    except yaml.YAMLError as err:
        raise ConfigError(f"{label}: not valid YAML ({err})") from None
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
