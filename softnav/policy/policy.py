"""`SoftNavPolicy`: the one object that is a trained SoftNav policy — built, run, saved, loaded.

It holds the causal LM (with LoRA unless zero-shot), the scene-token projector (``soft``
interface only), the optional token selector, the tokenizer and the prompt it was trained
with; for an agent it also holds the frozen perception parts (visual stream, scene encoder).
Training (`softnav.train.sft`), evaluation (`softnav.evaluate.checkpoints`), the report and the
server all use this class:

- `SoftNavPolicy.build(config, lm, tokenizer, ...)` adds the trainable parts to a frozen base LM
  (SFT), `SoftNavPolicy.random(cfg)` builds seeded random parts (tests, latency);
- `forward(examples)` is the teacher-forced loss of a batch (SFT; a `batcher` turns the
  trainer's examples into a `PromptBatch` inside the forward, so a data-parallel wrapper sees the
  selector's gradient), `embed` and `generate` run a decision's LM part (agent, held-out scoring);
- `save_pretrained(dir)` / `from_pretrained(dir)` write and read the policy directory (format in
  `docs/architecture.md` §4): ``policy_config.json`` (the recipe that trained it; the policy
  reads its own sections, `PolicyConfig`), ``tokenizer/``, ``lora/`` (PEFT), ``projector/`` and
  ``selector/`` (safetensors + JSON);
- `from_checkpoint(dir, cfg)` reads an agent's checkpoint directory (encoder/, policy/,
  optional visual/ and base_lm/; layout in `checkpoint_layout`).

Zero-shot variants (Text-Hint: the paper's base VLM "without LoRA or additional training") use
the base LM alone. The paper preset's visual backbone in a random build is DINOv3 ViT-B/16's
architecture with random weights, since its real weights load from a local path only.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from peft import PeftModel
from safetensors.torch import load_file
from safetensors.torch import save as save_tensors
from torch import nn
from transformers import AutoModelForCausalLM, PreTrainedModel, PreTrainedTokenizerBase

from softnav._configbase import ConfigError, from_dict, to_dict
from softnav._hf import quiet_weight_loading
from softnav.checkpoint_parts import BASE_LM_DIR, ENCODER_DIR, POLICY_DIR
from softnav.encoders.config import VisualConfig
from softnav.encoders.scene import SceneEncoder
from softnav.encoders.text import TextEncoder
from softnav.encoders.visual import VisualStream
from softnav.errors import SoftNavError
from softnav.geometry import format_coordinate
from softnav.persistence import read_json, write_durable, write_json
from softnav.policy.config import LMConfig, LoRAConfig, ProjectorConfig, PromptConfig, SelectorConfig, default_projector
from softnav.policy.decision import Generation, generate_from_embeds
from softnav.policy.injection import PromptBatch, embed_with_injection
from softnav.policy.lm import (
    apply_lora,
    build_tiny_lm,
    build_tokenizer,
    lm_forward,
    load_paper_lm,
    load_tokenizer,
    qwen2_5_vl_3b_config,
    torch_dtype,
)
from softnav.policy.projector import Projector, build_projector
from softnav.policy.prompts import IGNORE_INDEX, INTERFACES, SpecialIds, special_ids
from softnav.policy.selector import TokenSelector

POLICY_CONFIG = "policy_config.json"
SELECTOR_CONFIG = "selector_config.json"
SELECTOR_WEIGHTS = "selector.safetensors"
# DINOv3 ViT-B/16's architecture (the paper's backbone), for random stand-ins and counts.
VITB16 = {"hidden_size": 768, "num_layers": 12, "num_heads": 12, "intermediate_size": 3072, "patch_size": 16}
VITB16_REGISTERS = 4
RANDOM_TOKENIZER_VOCAB = 512  # the random build's BPE vocabulary (the trained base LM's is 1024)

Batcher = Callable[[Sequence[Any], "TokenSelector | None"], PromptBatch]


class ComponentError(SoftNavError, ValueError):
    """A checkpoint directory lacks a part, or its parts disagree with each other or the config."""


@dataclass
class PolicyConfig:
    """The sections of a trained policy's recipe that rebuild the policy (the rest is training)."""

    base_lm: str = ""  # directory of the base LM + tokenizer (tiny: train_base_lm's output; paper: lm.path)
    lm: LMConfig = field(default_factory=LMConfig)
    lora: LoRAConfig = field(default_factory=LoRAConfig)
    projector: ProjectorConfig = field(default_factory=default_projector)
    prompt: PromptConfig = field(default_factory=PromptConfig)
    selector: SelectorConfig = field(default_factory=SelectorConfig)

    @classmethod
    def of(cls, recipe: Any) -> PolicyConfig:
        """The policy's sections of a recipe (an `SFTConfig`, or its dict from a policy directory)."""
        data = to_dict(recipe) if dataclasses.is_dataclass(recipe) else dict(recipe)
        return from_dict(cls, {f.name: data[f.name] for f in dataclasses.fields(cls) if f.name in data})


def load_base_lm(lm: LMConfig, base_lm: str) -> tuple[PreTrainedModel, PreTrainedTokenizerBase]:
    """The frozen base LM and its tokenizer from a local directory (never a download)."""
    if lm.preset == "tiny":
        path = Path(base_lm)
        if not base_lm or not (path / "config.json").is_file():
            raise FileNotFoundError(
                f"sft.base_lm {base_lm!r} holds no base LM (config.json); train one with"
                " softnav.train.base_lm.train_base_lm and point sft.base_lm at its output"
            )
        with quiet_weight_loading():  # the tiny base LM: a few MB
            model = AutoModelForCausalLM.from_pretrained(str(path), local_files_only=True, dtype=torch_dtype(lm.dtype))
        return model, load_tokenizer(path)
    if lm.preset == "qwen2_5_vl_3b":
        path = Path(lm.path or base_lm)
        return load_paper_lm(path, lm.dtype), load_tokenizer(path)
    raise ValueError(f"LM preset {lm.preset!r} is unknown; expected 'tiny' or 'qwen2_5_vl_3b'")


class SoftNavPolicy(nn.Module):
    """LM (+ LoRA), projector, selector, tokenizer and prompt; plus, for an agent, the frozen
    visual stream and scene encoder. Parameters are named ``lm.*``, ``projector.*``, ``selector.*``
    (and ``visual.*``, ``scene_encoder.*`` when present)."""

    def __init__(
        self,
        lm: nn.Module,
        tokenizer: PreTrainedTokenizerBase,
        config: PolicyConfig,
        *,
        projector: Projector | None = None,
        selector: TokenSelector | None = None,
        trained_interface: str | None = None,
        visual: VisualStream | None = None,
        scene_encoder: SceneEncoder | None = None,
        recipe: dict[str, Any] | None = None,
        batcher: Batcher | None = None,
    ) -> None:
        super().__init__()
        self.lm, self.projector, self.selector = lm, projector, selector
        self.visual, self.scene_encoder = visual, scene_encoder
        self.tokenizer = tokenizer
        self.config = config
        self.trained_interface = trained_interface  # None: the zero-shot base LM
        self.recipe = recipe if recipe is not None else to_dict(config)  # what policy_config.json holds
        self.batcher = batcher
        self.ids: SpecialIds = special_ids(tokenizer, config.prompt)

    @property
    def prompt(self) -> PromptConfig:
        """The prompt the policy was trained with (a zero-shot agent may switch its interface)."""
        return self.config.prompt

    @property
    def text_encoder(self) -> TextEncoder:
        assert self.scene_encoder is not None, "a policy without a scene encoder has no text encoder"
        return self.scene_encoder.text_encoder

    @property
    def device(self) -> torch.device:
        return self.lm.device if hasattr(self.lm, "device") else next(self.lm.parameters()).device

    # ------------------------------------------------------------------ building

    @classmethod
    def build(
        cls,
        config: PolicyConfig,
        lm: PreTrainedModel,
        tokenizer: PreTrainedTokenizerBase,
        *,
        entity_dim: int | None,
        instruction_dim: int | None,
        recipe: dict[str, Any] | None = None,
        batcher: Batcher | None = None,
    ) -> SoftNavPolicy:
        """LoRA on the frozen LM, the projector (soft interface only) and the selector (when enabled)."""
        peft_lm = apply_lora(lm, config.lora)
        projector = selector = None
        if config.prompt.interface == "soft":
            hidden = int(lm.get_input_embeddings().embedding_dim)
            if config.projector.out_dim != hidden:
                raise ValueError(
                    f"sft.projector.out_dim is {config.projector.out_dim} but the LM's hidden size is {hidden}"
                )
            if entity_dim is not None and config.projector.in_dim != entity_dim:
                raise ValueError(
                    f"sft.projector.in_dim is {config.projector.in_dim} but the samples' scene embeddings are"
                    f" {entity_dim}-d"
                )
            projector = build_projector(config.projector)
        if config.selector.enabled:
            if instruction_dim is None:
                raise ValueError("the token selector needs the instruction embedding width (samples carry none)")
            selector = TokenSelector(config.projector.in_dim, instruction_dim, config.selector)
        return cls(peft_lm, tokenizer, config, projector=projector, selector=selector,
                   trained_interface=config.prompt.interface, recipe=recipe, batcher=batcher)  # fmt: skip

    @classmethod
    def random(
        cls, cfg: Any, interface: str | None = None, *, lora: bool = True, device: str | torch.device = "cpu"
    ) -> SoftNavPolicy:
        """Seeded random parts shaped by `cfg` (a `softnav.config.Config`), for tests and latency.

        `interface` defaults to `cfg.prompt.interface`; the projector exists for ``soft`` only and the
        selector when `cfg.selector.enabled`. `lora=False` gives the zero-shot shape (no adapters).
        """
        interface = interface or cfg.prompt.interface
        if interface not in INTERFACES:
            raise ComponentError(f"interface {interface!r} is unknown; expected one of {INTERFACES}")
        dev = torch.device(device)
        prompt = dataclasses.replace(cfg.prompt, interface=interface)
        tokenizer = build_tokenizer(
            random_tokenizer_texts(prompt, cfg.seed),
            RANDOM_TOKENIZER_VOCAB,
            [prompt.placeholder_token, prompt.delimiter_token],
        )
        dtype = torch_dtype(cfg.lm.dtype)
        visual = VisualStream(random_visual_config(cfg.visual, cfg.lm.preset)).to(dev)
        scene_encoder = SceneEncoder(cfg.scene_encoder).to(dev)
        lm = _random_lm(cfg.lm, len(tokenizer), dev)
        if lora:
            lm = apply_lora(lm, cfg.lora)
        projector = None
        if interface == "soft":
            with torch.random.fork_rng(devices=[]):
                torch.manual_seed(cfg.seed)
                projector = build_projector(cfg.projector).to(dev, dtype)
        selector = None
        if cfg.selector.enabled:
            with torch.random.fork_rng(devices=[]):
                torch.manual_seed(cfg.seed)
                selector = TokenSelector(cfg.scene_encoder.embed_dim, cfg.scene_encoder.text_dim, cfg.selector)
                selector = selector.to(dev)
        config = PolicyConfig(lm=cfg.lm, lora=cfg.lora, projector=cfg.projector, prompt=prompt, selector=cfg.selector)
        return cls(lm, tokenizer, config, projector=projector, selector=selector,
                   trained_interface=interface if lora else None, visual=visual,
                   scene_encoder=scene_encoder).freeze()  # fmt: skip

    def freeze(self) -> SoftNavPolicy:
        """Every part frozen and in eval mode (nothing is trained at decision time)."""
        self.requires_grad_(False)
        return self.eval()

    def check_widths(self, where: Path | str) -> None:
        """The parts' widths agree with each other (a ComponentError names the two that do not)."""
        hidden = int(self.lm.get_input_embeddings().embedding_dim)
        checks = []
        if self.visual is not None:
            checks.append(("visual.lm_width", self.visual.cfg.lm_width, "the LM's hidden size", hidden))
        embed_dim = self.scene_encoder.cfg.embed_dim if self.scene_encoder is not None else None
        if self.projector is not None:
            if embed_dim is not None:
                checks.append(("projector.in_dim", self.projector.in_dim, "encoder embed_dim", embed_dim))
            checks.append(("projector.out_dim", self.projector.out_dim, "the LM's hidden size", hidden))
        if self.selector is not None and embed_dim is not None:
            checks.append(("selector.entity_dim", self.selector.entity_dim, "encoder embed_dim", embed_dim))
        for name_a, a, name_b, b in checks:
            if a != b:
                raise ComponentError(f"checkpoint {where}: {name_a} = {a} but {name_b} = {b}; they must be equal")

    # ------------------------------------------------------------------ running

    def embed(self, batch: PromptBatch, project: Callable[[torch.Tensor], torch.Tensor] | None = None) -> torch.Tensor:
        """The LM's input embeddings with every placeholder replaced by its vector (visual memory,
        then scene tokens through `project`, by default the projector)."""
        vectors = batch.vectors(project if project is not None else self.projector)
        return embed_with_injection(self.lm, batch.input_ids, vectors, placeholder_id=self.ids.placeholder)

    def generate(
        self,
        embeds: torch.Tensor,
        attention_mask: torch.Tensor,
        *,
        max_new_tokens: int,
        constrained: bool,
        **options: Any,
    ) -> Generation:
        """Greedy answers (constrained: under the coordinate grammar) from a left-padded batch;
        `options` go on to `generate_from_embeds` (`skip_forced`, `prefill_dtype`, `lean`)."""
        return generate_from_embeds(
            self.lm, embeds, attention_mask, tokenizer=self.tokenizer, delimiter_id=self.ids.delimiter,
            pad_id=self.ids.pad, max_new_tokens=max_new_tokens, constrained=constrained, **options,
        )  # fmt: skip

    def forward(self, examples: Sequence[Any]) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(loss, correct label tokens, label tokens) of one teacher-forced micro-batch."""
        if self.batcher is None:
            raise RuntimeError("this policy has no batcher: set one to compute a training loss")
        batch = self.batcher(examples, self.selector).to(self.lm.device)
        out = lm_forward(self.lm, self.embed(batch), batch.attention_mask, labels=batch.labels)
        target = batch.labels[:, 1:]
        mask = target != IGNORE_INDEX
        correct = ((out.logits[:, :-1].argmax(-1) == target) & mask).sum()
        return out.loss, correct, mask.sum()

    # ------------------------------------------------------------------ saving and loading

    def save_pretrained(self, directory: str | Path) -> None:
        """The policy directory (`docs/architecture.md` §4): recipe, tokenizer, LoRA, projector, selector."""
        path = Path(directory)
        path.mkdir(parents=True, exist_ok=True)
        write_json(path / POLICY_CONFIG, self.recipe)
        self.tokenizer.save_pretrained(str(path / "tokenizer"))
        self.lm.save_pretrained(str(path / "lora"))
        if self.projector is not None:
            self.projector.save_pretrained(path / "projector")
        if self.selector is not None:
            out = path / "selector"
            out.mkdir(exist_ok=True)
            sel = self.selector
            write_json(out / SELECTOR_CONFIG, {"entity_dim": sel.entity_dim, "instruction_dim": sel.instruction_dim,
                                               "selector": to_dict(sel.cfg)})  # fmt: skip
            state = {k: v.detach().cpu().contiguous() for k, v in sel.state_dict().items()}
            write_durable(out / SELECTOR_WEIGHTS, save_tensors(state))

    @staticmethod
    def read_recipe(directory: str | Path) -> dict[str, Any]:
        """The JSON recipe a policy directory was trained with (FileNotFoundError if it is none)."""
        path = Path(directory)
        if not (path / POLICY_CONFIG).is_file():
            raise FileNotFoundError(f"{path} holds no trained policy ({POLICY_CONFIG} is missing)")
        recipe = read_json(path / POLICY_CONFIG)
        if not isinstance(recipe, dict):
            raise ValueError(f"{path / POLICY_CONFIG}: expected a JSON object")
        return recipe

    @classmethod
    def from_pretrained(cls, directory: str | Path, base_lm: str | Path | None = None) -> SoftNavPolicy:
        """A trained policy (a final or checkpoint directory), frozen, without perception parts.

        The base LM comes from the recipe's `base_lm` (found by `resolve_base_lm`, from any working
        directory) unless `base_lm` names another copy of it (e.g. after moving the run).
        """
        path = Path(directory)
        recipe = cls.read_recipe(path)
        try:
            config = PolicyConfig.of(recipe)
        except ConfigError as err:
            raise ValueError(f"{path / POLICY_CONFIG}: {err}") from None
        if base_lm is not None:
            config = dataclasses.replace(config, base_lm=str(base_lm))
            recipe = {**recipe, "base_lm": str(base_lm)}
        elif needs_base_lm(config.lm):
            config = dataclasses.replace(config, base_lm=resolve_base_lm(config.base_lm, path))
            recipe = {**recipe, "base_lm": config.base_lm}
        lm, _ = load_base_lm(config.lm, config.base_lm)
        tokenizer = load_tokenizer(path / "tokenizer")
        peft_lm = PeftModel.from_pretrained(lm, str(path / "lora"), is_trainable=False)
        projector = Projector.from_pretrained(path / "projector") if (path / "projector").is_dir() else None
        if config.prompt.interface == "soft" and projector is None:
            raise FileNotFoundError(f"{path} is a soft-interface policy but has no projector/ directory")
        peft_lm.eval()
        return cls(
            peft_lm, tokenizer, config, projector=None if projector is None else projector.eval(),
            selector=_load_selector(path), trained_interface=config.prompt.interface, recipe=recipe,
        )  # fmt: skip

    @classmethod
    def from_checkpoint(
        cls,
        checkpoint_dir: str | Path,
        cfg: Any,
        *,
        zero_shot: bool = False,
        device: str | torch.device = "cpu",
        encoder_dir: str | Path | None = None,
    ) -> SoftNavPolicy:
        """An agent's frozen policy with its perception parts, from a checkpoint directory::

            DIR/encoder/   the frozen scene encoder (SceneEncoder.save_pretrained)
            DIR/policy/    the trained policy (save_pretrained), or policy/final/
            DIR/visual/    optional: a saved visual stream (else rebuilt from `visual`'s seed)
            DIR/base_lm/   optional: the base LM, for the zero-shot agents

        `zero_shot=True` loads the base LM without LoRA, projector or selector (Text-Hint, Rich-Text).
        `encoder_dir` loads that scene encoder instead of DIR/encoder/ (a task's own weights; its
        width must be the projector's input).
        """
        root = Path(checkpoint_dir)
        if not root.is_dir():
            raise ComponentError(f"checkpoint {root} is not a directory")
        if encoder_dir is None and not (root / ENCODER_DIR).is_dir():
            raise ComponentError(f"checkpoint {root} has no encoder/ directory (SceneEncoder.save_pretrained output)")
        dev = torch.device(device)
        scene_encoder = SceneEncoder.from_pretrained(root / ENCODER_DIR if encoder_dir is None else encoder_dir).to(dev)
        saved_visual = root / "visual"
        visual = VisualStream.from_pretrained(saved_visual) if saved_visual.is_dir() else VisualStream(cfg.visual)
        policy_dir = policy_directory(root)
        if zero_shot:
            lm, tokenizer = _zero_shot_lm(root, cfg, policy_dir)
            config = PolicyConfig(lm=cfg.lm, lora=cfg.lora, projector=cfg.projector, prompt=cfg.prompt,
                                  selector=cfg.selector)  # fmt: skip
            policy = cls(lm, tokenizer, config)
        else:
            if policy_dir is None:
                raise ComponentError(
                    f"checkpoint {root} has no trained policy: expected policy/{POLICY_CONFIG} or"
                    f" policy/final/{POLICY_CONFIG} (softnav.train.sft output)"
                )
            policy = cls.from_pretrained(policy_dir)
        policy.visual, policy.scene_encoder = visual, scene_encoder
        policy.check_widths(root if encoder_dir is None else f"{root} with the encoder {encoder_dir}")
        return policy.to(dev).freeze()


def _load_selector(directory: Path) -> TokenSelector | None:
    """The trained token selector of a policy directory, or None when it was trained without one."""
    path = directory / "selector"
    if not path.is_dir():
        return None
    meta = read_json(path / SELECTOR_CONFIG)
    selector = TokenSelector(
        int(meta["entity_dim"]), int(meta["instruction_dim"]), from_dict(SelectorConfig, meta["selector"])
    )
    selector.load_state_dict(load_file(str(path / SELECTOR_WEIGHTS)))
    return selector.eval()


# --------------------------------------------------------------------------- checkpoint layout


def policy_directory(checkpoint_dir: str | Path) -> Path | None:
    """Where the trained policy of a checkpoint lies (`policy/` or `policy/final/`), or None."""
    root = Path(checkpoint_dir) / POLICY_DIR
    for candidate in (root, root / "final"):
        if (candidate / POLICY_CONFIG).is_file():
            return candidate
    return None


def needs_base_lm(lm: LMConfig) -> bool:
    """Whether `load_base_lm` reads the recipe's `base_lm` (the paper LM reads `lm.path` when set)."""
    return lm.preset == "tiny" or not lm.path


def resolve_base_lm(base_lm: str, policy_dir: str | Path) -> str:
    """The directory of a trained policy's base LM, whatever the working directory.

    The trainer writes it absolute; a recipe written before that holds it relative to the directory
    training ran in, so a relative path is looked for under each folder above the policy (nearest
    first), then under the working directory. Where none holds it (the run was moved), the
    checkpoint's own ``base_lm/`` (the link `link_parts` makes) is used. Otherwise a one-line
    ComponentError names the recipe, the path and every place looked in.
    """
    policy_dir = Path(policy_dir).absolute()
    named = Path(base_lm)
    if not base_lm:
        places: list[Path] = []
    elif named.is_absolute():
        places = [named]
    else:
        places = [folder / named for folder in policy_dir.parents] + [Path.cwd() / named]
    own = [parent / BASE_LM_DIR for parent in policy_dir.parents if (parent / POLICY_DIR).is_dir()][:1]
    for place in [*places, *own]:
        if (place / "config.json").is_file():
            return str(place)
    if not base_lm:
        where = "the recipe names none"
    elif named.is_absolute():
        where = f"no config.json in {named}"
    else:
        where = (
            f"no config.json in {named} under any folder above the policy or under the working directory {Path.cwd()}"
        )
    also = f", nor in {own[0]}" if own else ""
    raise ComponentError(
        f"{policy_dir / POLICY_CONFIG}: its base LM {base_lm!r} is not found ({where}{also}); put the base LM"
        " back there, or link it as the checkpoint's base_lm/"
    )


def policy_base_lm(policy_dir: Path) -> str:
    """The base LM a trained policy directory loads (`resolve_base_lm` where the recipe's LM reads it)."""
    recipe = PolicyConfig.of(SoftNavPolicy.read_recipe(policy_dir))
    return resolve_base_lm(recipe.base_lm, policy_dir) if needs_base_lm(recipe.lm) else recipe.base_lm


def link_parts(root: Path, encoder_dir: Path, base_lm_dir: Path | None) -> Path:
    """Make `root` a checkpoint directory whose encoder/ and base_lm/ point (relative links) at
    the shared frozen parts, so that five variants do not hold five copies; returns `root`."""
    root.mkdir(parents=True, exist_ok=True)
    for name, target in ((ENCODER_DIR, encoder_dir), (BASE_LM_DIR, base_lm_dir)):
        link = root / name
        if target is not None and target.exists() and not link.exists():
            link.symlink_to(os.path.relpath(target, root))
    return root


def _zero_shot_lm(checkpoint: Path, cfg: Any, policy_dir: Path | None) -> tuple[nn.Module, PreTrainedTokenizerBase]:
    """The base LM without LoRA: DIR/base_lm, else the policy's own base, else `lm.path`."""
    if (checkpoint / BASE_LM_DIR / "config.json").is_file():
        return load_base_lm(cfg.lm, str(checkpoint / BASE_LM_DIR))
    if policy_dir is not None:
        recipe = PolicyConfig.of(SoftNavPolicy.read_recipe(policy_dir))
        return load_base_lm(recipe.lm, policy_base_lm(policy_dir))
    if cfg.lm.preset == "qwen2_5_vl_3b" and cfg.lm.path:
        return load_base_lm(cfg.lm, cfg.lm.path)
    raise ComponentError(
        f"{checkpoint} holds no base LM for a zero-shot agent: expected base_lm/ (train_base_lm output),"
        " a policy/ directory, or lm.path set for the paper preset"
    )


# --------------------------------------------------------------------------- random parts


def random_tokenizer_texts(prompt: PromptConfig, seed: int = 0) -> list[str]:
    """A small corpus with every word the prompt templates write, and coordinates digit by digit."""
    rng = np.random.default_rng(seed)
    lines = [
        prompt.instruction_template.format(category="chair"),
        "Instruction: Visual memory: tokens, oldest frame first. Scene tokens: frontiers, then objects.",
        "Frontiers: none Objects: none frontier object m ahead ahead-left left behind-left behind behind-right"
        " right ahead-right confidence",
        "You are at heading degrees (0 = start heading, positive = left).",
        "Coordinates are metres from the start: x to the right, y forward. Answer with the coordinate to go to.",
        "Answer:",
    ]
    lines += [format_coordinate(float(x), float(y)) for x, y in rng.uniform(-20, 20, (64, 2))]
    return lines


def random_visual_config(cfg: VisualConfig, lm_preset: str) -> VisualConfig:
    """The visual config a random build uses: the paper preset gets ViT-B/16's architecture."""
    if lm_preset == "qwen2_5_vl_3b" and cfg.backbone_path is None:
        return dataclasses.replace(cfg, **VITB16, num_register_tokens=VITB16_REGISTERS)
    return cfg


def _random_lm(cfg: LMConfig, vocab_size: int, device: torch.device) -> nn.Module:
    if cfg.preset == "tiny":
        return build_tiny_lm(cfg, vocab_size).to(device)
    if cfg.preset == "qwen2_5_vl_3b":
        from transformers import Qwen2_5_VLForConditionalGeneration

        with torch.random.fork_rng(devices=[]), torch.device(device):
            torch.manual_seed(cfg.seed)
            # directly in lm.dtype: building the 3B in fp32 and casting peaked at 16.8 GB
            return Qwen2_5_VLForConditionalGeneration._from_config(qwen2_5_vl_3b_config(), dtype=torch_dtype(cfg.dtype))
    raise ComponentError(f"LM preset {cfg.preset!r} is unknown; expected 'tiny' or 'qwen2_5_vl_3b'")
