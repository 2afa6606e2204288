"""Language-model backends, LoRA on the language model only, and the tiny preset's tokenizer.

Any HF causal LM that accepts ``inputs_embeds`` works. Two presets (docs/architecture.md §5):

- ``tiny``: a random-initialised Qwen2 of a few million parameters, with a byte-level BPE
  tokenizer trained here that splits digits one by one (coordinates tokenise digit by digit).
- ``qwen2_5_vl_3b``: Qwen2.5-VL-3B from a local directory, used text-only: visual memory and
  scene tokens arrive as ``inputs_embeds``, never through its vision tower. For parameter
  counts it is also built from its public config alone on the meta device (no download).

Rotary positions: every forward here passes explicit ``position_ids`` computed from the
attention mask (`positions_from_mask`), in training and at every generation step, and
`reset_rope_state` clears Qwen2.5-VL's cached ``rope_deltas`` first. With explicit position ids
the model never consults that cache, so a training forward after ``generate`` (or the reverse)
cannot pick up stale M-RoPE offsets. Text-only M-RoPE with equal t/h/w ids is plain 1-D RoPE.
"""

from __future__ import annotations

import functools
import inspect
import re
import weakref
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import torch
from peft import LoraConfig, PeftModel, get_peft_model
from tokenizers import Tokenizer, decoders, models, pre_tokenizers, trainers
from torch import nn
from transformers import (
    PreTrainedModel,
    PreTrainedTokenizerFast,
    Qwen2_5_VLConfig,
    Qwen2_5_VLForConditionalGeneration,
    Qwen2Config,
    Qwen2ForCausalLM,
)

from softnav.policy.config import LMConfig, LoRAConfig

PAD_TOKEN = "<|pad|>"
EOS_TOKEN = "<|endoftext|>"
_DTYPES = {"float32": torch.float32, "bfloat16": torch.bfloat16, "float16": torch.float16}


def torch_dtype(name: str) -> torch.dtype:
    if name not in _DTYPES:
        raise ValueError(f"dtype {name!r} is not supported; expected one of {sorted(_DTYPES)}")
    return _DTYPES[name]


# --------------------------------------------------------------------------- tokenizer


def build_tokenizer(
    texts: Iterable[str], vocab_size: int, special_tokens: Iterable[str] = ()
) -> PreTrainedTokenizerFast:
    """Train a byte-level BPE on `texts` whose pre-tokenizer isolates every digit.

    `special_tokens` (the placeholder and the delimiter) become single ids that BPE never
    merges; ``<|pad|>`` and ``<|endoftext|>`` are always added. Deterministic for a given corpus.
    """
    specials = [PAD_TOKEN, EOS_TOKEN] + [t for t in special_tokens if t not in (PAD_TOKEN, EOS_TOKEN)]
    minimum = len(pre_tokenizers.ByteLevel.alphabet()) + len(specials)
    if vocab_size < minimum:
        raise ValueError(f"vocab_size {vocab_size} is too small: a byte-level BPE needs at least {minimum}")
    core = Tokenizer(models.BPE())
    core.pre_tokenizer = pre_tokenizers.Sequence(
        [pre_tokenizers.Digits(individual_digits=True), pre_tokenizers.ByteLevel(add_prefix_space=False)]
    )
    core.decoder = decoders.ByteLevel()
    trainer = trainers.BpeTrainer(
        vocab_size=vocab_size,
        special_tokens=specials,
        initial_alphabet=pre_tokenizers.ByteLevel.alphabet(),
        show_progress=False,
    )
    core.train_from_iterator(list(texts), trainer=trainer)
    tokenizer = PreTrainedTokenizerFast(tokenizer_object=core, pad_token=PAD_TOKEN, eos_token=EOS_TOKEN)
    tokenizer.add_special_tokens({"additional_special_tokens": specials[2:]})
    return tokenizer


def load_tokenizer(directory: str | Path) -> PreTrainedTokenizerFast:
    path = Path(directory)
    if not path.is_dir():
        raise FileNotFoundError(f"tokenizer directory {path} does not exist")
    return PreTrainedTokenizerFast.from_pretrained(str(path), local_files_only=True)


# --------------------------------------------------------------------------- models


def build_tiny_lm(cfg: LMConfig, vocab_size: int) -> Qwen2ForCausalLM:
    """A small random-initialised Qwen2 (seeded by `cfg.seed`, without touching the global RNG)."""
    if cfg.hidden_size % cfg.num_heads or cfg.num_heads % cfg.num_kv_heads:
        raise ValueError(
            f"LM heads do not divide: hidden_size {cfg.hidden_size}, num_heads {cfg.num_heads},"
            f" num_kv_heads {cfg.num_kv_heads}"
        )
    config = Qwen2Config(
        vocab_size=vocab_size,
        hidden_size=cfg.hidden_size,
        intermediate_size=cfg.intermediate_size,
        num_hidden_layers=cfg.num_layers,
        num_attention_heads=cfg.num_heads,
        num_key_value_heads=cfg.num_kv_heads,
        max_position_embeddings=cfg.max_position_embeddings,
        rope_parameters={"rope_type": "default", "rope_theta": cfg.rope_theta},
        tie_word_embeddings=cfg.tie_word_embeddings,
    )
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(cfg.seed)
        # built in its dtype (no fp32 copy first; rotary frequencies stay fp32)
        return Qwen2ForCausalLM._from_config(config, dtype=torch_dtype(cfg.dtype))


def qwen2_5_vl_3b_config() -> Qwen2_5_VLConfig:
    """Qwen2.5-VL-3B-Instruct's public config.json, as a config object (no download)."""
    text = {
        "vocab_size": 151936,
        "hidden_size": 2048,
        "intermediate_size": 11008,
        "num_hidden_layers": 36,
        "num_attention_heads": 16,
        "num_key_value_heads": 2,
        "max_position_embeddings": 128000,
        "rms_norm_eps": 1e-6,
        "sliding_window": 32768,
        "max_window_layers": 70,
        "rope_parameters": {"rope_type": "default", "mrope_section": [16, 24, 24], "rope_theta": 1000000.0},
        "bos_token_id": 151643,
        "eos_token_id": 151645,
    }
    vision = {
        "depth": 32,
        "hidden_size": 1280,
        "intermediate_size": 3420,
        "num_heads": 16,
        "in_channels": 3,
        "out_hidden_size": 2048,
        "patch_size": 14,
        "spatial_merge_size": 2,
        "temporal_patch_size": 2,
        "window_size": 112,
        "fullatt_block_indexes": [7, 15, 23, 31],
        "tokens_per_second": 2,
    }
    return Qwen2_5_VLConfig(
        text_config=text,
        vision_config=vision,
        tie_word_embeddings=True,
        image_token_id=151655,
        video_token_id=151656,
        vision_start_token_id=151652,
        vision_end_token_id=151653,
    )


def tiny_qwen2_5_vl_config(vocab_size: int = 512) -> Qwen2_5_VLConfig:
    """A Qwen2.5-VL of the same structure at toy sizes (tests: vision tower has up/down_proj too)."""
    text = {
        "vocab_size": vocab_size,
        "hidden_size": 64,
        "intermediate_size": 128,
        "num_hidden_layers": 2,
        "num_attention_heads": 4,
        "num_key_value_heads": 2,
        "max_position_embeddings": 1024,
        "rope_parameters": {"rope_type": "default", "mrope_section": [2, 3, 3], "rope_theta": 10000.0},
        "bos_token_id": None,
        "eos_token_id": None,
    }
    vision = {
        "depth": 2,
        "hidden_size": 32,
        "intermediate_size": 64,
        "num_heads": 2,
        "out_hidden_size": 64,
        "patch_size": 14,
        "spatial_merge_size": 2,
        "temporal_patch_size": 2,
        "window_size": 112,
        "fullatt_block_indexes": [1],
    }
    return Qwen2_5_VLConfig(text_config=text, vision_config=vision, image_token_id=vocab_size - 1)


def build_meta_paper_lm(config: Qwen2_5_VLConfig | None = None) -> Qwen2_5_VLForConditionalGeneration:
    """The paper's LM with every tensor on the meta device: shapes and counts, no memory, no weights."""
    with torch.device("meta"):
        return Qwen2_5_VLForConditionalGeneration(config or qwen2_5_vl_3b_config())


def load_paper_lm(path: str | Path, dtype: str = "bfloat16") -> Qwen2_5_VLForConditionalGeneration:
    """Qwen2.5-VL-3B from a local directory only; a missing directory is an error, never a download."""
    directory = Path(path)
    if not (directory / "config.json").is_file():
        raise FileNotFoundError(
            f"LM path {str(directory)!r} holds no config.json; the paper preset loads Qwen2.5-VL-3B from a"
            " local directory (set lm.path), nothing is downloaded"
        )
    return Qwen2_5_VLForConditionalGeneration.from_pretrained(
        str(directory), dtype=torch_dtype(dtype), local_files_only=True
    )


def build_lm(cfg: LMConfig, vocab_size: int | None = None) -> PreTrainedModel:
    """The LM a config names: the tiny preset needs the tokenizer's `vocab_size`."""
    if cfg.preset == "tiny":
        if vocab_size is None:
            raise ValueError("the tiny LM preset needs vocab_size (the trained tokenizer's length)")
        return build_tiny_lm(cfg, vocab_size)
    if cfg.preset == "qwen2_5_vl_3b":
        return load_paper_lm(cfg.path, cfg.dtype)
    raise ValueError(f"LM preset {cfg.preset!r} is unknown; expected 'tiny' or 'qwen2_5_vl_3b'")


# --------------------------------------------------------------------------- LoRA


def _unwrap(model: nn.Module) -> nn.Module:
    return model.get_base_model() if isinstance(model, PeftModel) else model


def decoder_prefix(model: nn.Module) -> str:
    """Qualified name of the module holding the LM's decoder layers ("model" or "model.language_model")."""
    root = _unwrap(model)
    decoder = root.get_decoder() if hasattr(root, "get_decoder") else None
    for name, module in root.named_modules():
        if module is decoder and name:
            return name
    raise ValueError(f"{type(root).__name__} exposes no decoder via get_decoder(); cannot place LoRA on it")


def lora_target_regex(model: nn.Module, target_modules: Iterable[str]) -> str:
    """A full-match regex for the LM's own decoder layers only (never a vision tower's or DINOv3's)."""
    names = sorted(set(target_modules))
    if not names or any(not re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*", n) for n in names):
        raise ValueError(f"LoRA target_modules must be plain module names like 'q_proj', got {names}")
    prefix = re.escape(decoder_prefix(model))
    return rf"{prefix}\.layers\.\d+\.(?:self_attn|mlp)\.(?:{'|'.join(names)})"


def apply_lora(model: PreTrainedModel, cfg: LoRAConfig) -> PeftModel:
    """Freeze the base and wrap it with LoRA adapters on the language model's projections."""
    regex = lora_target_regex(model, cfg.target_modules)
    lora = LoraConfig(
        r=cfg.r,
        lora_alpha=cfg.alpha,
        lora_dropout=cfg.dropout,
        target_modules=regex,
        bias="none",
        task_type="CAUSAL_LM",
    )
    for parameter in model.parameters():
        parameter.requires_grad_(False)
    peft_model = get_peft_model(model, lora)
    hit = [name for name, _ in peft_model.named_modules() if name.endswith("lora_A")]
    if not hit:
        raise ValueError(f"LoRA regex {regex!r} matched no module of {type(model).__name__}")
    return peft_model


def load_lora(model: PreTrainedModel, directory: str | Path, trainable: bool = False) -> PeftModel:
    path = Path(directory)
    if not (path / "adapter_config.json").is_file():
        raise FileNotFoundError(f"{path} holds no LoRA adapter (adapter_config.json)")
    return PeftModel.from_pretrained(model, str(path), is_trainable=trainable)


# --------------------------------------------------------------------------- forward


_ROPE_STATE: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def reset_rope_state(model: nn.Module) -> None:
    """Clear Qwen2.5-VL's cached M-RoPE offsets (a no-op for models without them).

    Which modules hold offsets is found once per model: walking every module of the LM at each
    forward cost about a millisecond per decoding step of the tiny LM.
    """
    root = _unwrap(model)
    holders = _ROPE_STATE.get(root)
    if holders is None:
        holders = _ROPE_STATE[root] = [m for m in root.modules() if hasattr(m, "rope_deltas")]
    for module in holders:
        module.rope_deltas = None


def positions_from_mask(attention_mask: torch.Tensor) -> torch.Tensor:
    """Position ids counting real tokens only, so left and right padding give the same positions."""
    return (attention_mask.long().cumsum(-1) - 1).clamp(min=0)


@functools.cache
def _forward_parameters(model_type: type) -> frozenset[str]:
    return frozenset(inspect.signature(model_type.forward).parameters)


def _cache_keyword(model: nn.Module) -> str:
    return "cache" if "cache" in _forward_parameters(type(_unwrap(model))) else "past_key_values"


def output_cache(outputs: Any) -> Any:
    """The KV cache of a model output, whichever name this transformers version gives it."""
    cache = getattr(outputs, "cache", None)
    return cache if cache is not None else getattr(outputs, "past_key_values", None)


def lm_forward(
    model: nn.Module,
    inputs_embeds: torch.Tensor,
    attention_mask: torch.Tensor,
    position_ids: torch.Tensor | None = None,
    cache: Any = None,
    use_cache: bool = False,
    labels: torch.Tensor | None = None,
    last_logits_only: bool = False,
) -> Any:
    """One forward from embeddings with explicit position ids (see the module docstring).

    `last_logits_only`: logits of the last position only (what greedy decoding reads; the paper
    LM's 152k-word head over every prompt position is most of a prefill's arithmetic otherwise).
    """
    reset_rope_state(model)
    if position_ids is None:
        position_ids = positions_from_mask(attention_mask)
    kwargs: dict[str, Any] = {
        "inputs_embeds": inputs_embeds,
        "attention_mask": attention_mask,
        "position_ids": position_ids,
        "use_cache": use_cache,
    }
    if cache is not None:
        kwargs[_cache_keyword(model)] = cache
    if labels is not None:
        kwargs["labels"] = labels
    if last_logits_only and "logits_to_keep" in _forward_parameters(type(_unwrap(model))):
        kwargs["logits_to_keep"] = 1
    return model(**kwargs)


def lean_decode_supported(model: nn.Module) -> bool:
    """Whether `lean_decode_step` can run this LM: a plain Qwen2 causal LM (the tiny preset's),
    in eval mode, every layer full attention. Others (the paper's Qwen2.5-VL) take `lm_forward`."""
    from transformers.models.qwen2.modeling_qwen2 import Qwen2ForCausalLM

    root = _unwrap(model)
    return (
        type(root) is Qwen2ForCausalLM
        and not root.training
        and all(kind == "full_attention" for kind in root.config.layer_types)
    )


def lean_decode_step(
    model: nn.Module, inputs_embeds: torch.Tensor, attention_mask: torch.Tensor, position_ids: torch.Tensor, cache: Any
) -> torch.Tensor:
    """The last position's logits of one cached decoding step, with `cache` updated in place.

    The same modules and the same operations, in the same order, as the LM's own forward with
    `logits_to_keep=1` (so the same numbers, bit for bit), without the per-call plumbing of
    transformers and PEFT around them (argument merging, output capture, kwarg deprecation
    wrappers, output objects), which is most of a step's cost for a small LM.
    Only for a model that `lean_decode_supported` accepts.
    """
    from transformers.masking_utils import create_causal_mask
    from transformers.modeling_utils import ALL_ATTENTION_FUNCTIONS
    from transformers.models.qwen2.modeling_qwen2 import apply_rotary_pos_emb, eager_attention_forward

    root = _unwrap(model)
    body = root.model
    linear = _linear
    mask = create_causal_mask(
        config=body.config, inputs_embeds=inputs_embeds, attention_mask=attention_mask, cache=cache,
        position_ids=position_ids,
    )  # fmt: skip
    hidden = inputs_embeds
    cos, sin = body.rotary_emb(hidden, position_ids)
    attend = ALL_ATTENTION_FUNCTIONS.get_interface(body.config._attn_implementation, eager_attention_forward)
    kwargs = {"position_ids": position_ids, "use_cache": True}
    for layer in body.layers[: body.config.num_hidden_layers]:
        attn = layer.self_attn
        residual = hidden
        x = layer.input_layernorm(hidden)
        shape = (*x.shape[:-1], -1, attn.head_dim)
        query = linear(attn.q_proj, x).view(shape).transpose(1, 2)
        key = linear(attn.k_proj, x).view(shape).transpose(1, 2)
        value = linear(attn.v_proj, x).view(shape).transpose(1, 2)
        query, key = apply_rotary_pos_emb(query, key, cos, sin)
        key, value = cache.update(key, value, attn.layer_idx, kwargs=kwargs)
        out, _ = attend(
            attn, query, key, value, mask, dropout=0.0, scaling=attn.scaling, sliding_window=attn.sliding_window,
            **kwargs,
        )  # fmt: skip
        hidden = residual + linear(attn.o_proj, out.reshape(*x.shape[:-1], -1).contiguous())
        residual = hidden
        x, mlp = layer.post_attention_layernorm(hidden), layer.mlp
        hidden = residual + linear(mlp.down_proj, mlp.act_fn(linear(mlp.gate_proj, x)) * linear(mlp.up_proj, x))
    hidden = body.norm(hidden)
    return linear(root.lm_head, hidden[:, -1:, :])


def _linear(module: nn.Module, x: torch.Tensor) -> torch.Tensor:
    """`module(x)` for an `nn.Linear` or a PEFT LoRA linear, by the same operations as their forward
    (base, then each active adapter's ``B(A(x)) * scaling`` added; merged: the base alone), without
    the module call; any case those forwards treat specially (disabled, dropout active, a LoRA
    variant, a dtype cast) is left to the module itself."""
    if type(module) is nn.Linear:
        return torch.nn.functional.linear(x, module.weight, module.bias)
    from peft.tuners.lora.layer import Linear as LoraLinear

    base = getattr(module, "base_layer", None)
    if type(module) is not LoraLinear or type(base) is not nn.Linear or module.training or module.disable_adapters:
        return module(x)
    if module.merged:  # the adapters live in the base weights: PEFT's forward runs the base layer alone
        return torch.nn.functional.linear(x, base.weight, base.bias)
    if module.lora_variant:
        return module(x)
    adapters = [name for name in module.active_adapters if name in module.lora_A]
    if any(module.lora_A[name].weight.dtype != x.dtype for name in adapters):
        return module(x)
    result = torch.nn.functional.linear(x, base.weight, base.bias)
    for name in adapters:
        down = torch.nn.functional.linear(x, module.lora_A[name].weight)
        result = result + torch.nn.functional.linear(down, module.lora_B[name].weight) * module.scaling[name]
    return result
