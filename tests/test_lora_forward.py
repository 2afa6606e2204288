"""LoRA layers trained through the merged weight W + s·B·A: PEFT's values and gradients, the cost
rule that picks it, PEFT's own forward wherever it does not apply, and SFT runs that agree."""

import copy
import json

import pytest
import torch
from _train_helpers import TINY_LM, make_base_lm, make_samples, one_thread, tiny_sft_config
from peft.tuners.lora.layer import Linear as LoraLinear

from softnav.policy.config import LoRAConfig
from softnav.policy.lm import apply_lora, build_tiny_lm
from softnav.policy.policy import POLICY_CONFIG
from softnav.train.config import SFTConfig
from softnav.train.lora_forward import merged_is_cheaper, use_lora_forward
from softnav.train.sft import _checkpoint_dirs, train_sft

_threads = pytest.fixture(scope="module", autouse=True)(one_thread)
ALL = ["q_proj", "k_proj", "v_proj", "o_proj", "gate_proj", "up_proj", "down_proj"]


def _lora_lm(rank: int, dropout: float, mode: str) -> torch.nn.Module:
    """The tests' tiny Qwen2 (hidden 64) with LoRA on every projection, B drawn away from zero so
    that A has a gradient; the same weights for every `mode`."""
    torch.manual_seed(0)
    lora = LoRAConfig(r=rank, alpha=rank, dropout=dropout, target_modules=ALL)
    lm = apply_lora(build_tiny_lm(TINY_LM, vocab_size=97), lora)
    for name, parameter in lm.named_parameters():
        if "lora_B" in name:
            torch.nn.init.normal_(parameter, std=0.05)
    use_lora_forward(lm, mode)
    return lm.train()


def _loss_and_gradients(
    lm: torch.nn.Module, ids: torch.Tensor, bf16: bool = False
) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    torch.manual_seed(1)  # the dropout masks
    with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):  # as accelerate's mixed precision runs SFT
        loss = lm(input_ids=ids, labels=ids).loss
    loss.backward()
    return loss.detach(), {n: p.grad.clone() for n, p in lm.named_parameters() if p.requires_grad}


@pytest.mark.parametrize("dropout", [0.0, 0.3])
def test_the_merged_weight_gives_peft_values_and_gradients(dropout):
    ids = torch.randint(0, 97, (2, 24), generator=torch.Generator().manual_seed(2))
    loss_a, grads_a = _loss_and_gradients(_lora_lm(64, dropout, "adapters"), ids)
    loss_m, grads_m = _loss_and_gradients(_lora_lm(64, dropout, "merged"), ids)
    assert torch.allclose(loss_a, loss_m, rtol=1e-5, atol=1e-6)
    assert grads_a.keys() == grads_m.keys() and any("lora_A" in k for k in grads_a)
    for name in grads_a:
        assert torch.allclose(grads_a[name], grads_m[name], rtol=1e-4, atol=1e-6), name
    assert any(grads_a[name].abs().max() > 1e-4 for name in grads_a if "lora_A" in name)  # A is being trained


def test_under_bf16_autocast_the_merged_weight_trains_as_the_adapters_do():
    ids = torch.randint(0, 97, (2, 24), generator=torch.Generator().manual_seed(2))
    loss_a, grads_a = _loss_and_gradients(_lora_lm(64, 0.1, "adapters"), ids, bf16=True)
    loss_m, grads_m = _loss_and_gradients(_lora_lm(64, 0.1, "merged"), ids, bf16=True)
    assert torch.allclose(loss_a, loss_m, rtol=2e-2)
    for name in grads_a:  # bf16 keeps 8 bits: the gradients agree as a whole, not digit for digit
        cosine = torch.nn.functional.cosine_similarity(grads_a[name].flatten(), grads_m[name].flatten(), dim=0)
        assert grads_a[name].abs().max() == 0 or cosine > 0.98, name


def _adapter_calls(lm: torch.nn.Module, ids: torch.Tensor) -> int:
    """How many LoRA A modules ran during one forward: PEFT's forward runs them, the merged weight does not."""
    calls = []
    adapters = [m for n, m in lm.named_modules() if n.endswith("lora_A.default")]
    hooks = [m.register_forward_hook(lambda *_: calls.append(1)) for m in adapters]
    lm(input_ids=ids)
    for hook in hooks:
        hook.remove()
    return len(calls)


def test_auto_takes_the_merged_weight_only_where_it_is_cheaper():
    # the tiny preset's full-rank LoRA (256 wide, rank 256, a micro-batch of four 381-token samples)
    assert merged_is_cheaper(256, 768, 256, 1524, dropout=True)
    assert merged_is_cheaper(256, 128, 256, 1524, dropout=False)
    # the paper's rank 8 on Qwen2.5-VL-3B's 2,048-wide projections, with or without dropout
    assert not merged_is_cheaper(2048, 2048, 8, 1524, dropout=True)
    assert not merged_is_cheaper(2048, 11008, 8, 1524, dropout=False)
    # one position (decoding) never pays for forming the weight
    assert not merged_is_cheaper(256, 256, 256, 1, dropout=False)

    ids = torch.randint(0, 97, (4, 64), generator=torch.Generator().manual_seed(2))  # 256 positions
    layers = 2 * len(ALL)
    full, low = _lora_lm(64, 0.0, "auto"), _lora_lm(4, 0.0, "auto")
    assert _adapter_calls(full, ids) == 0  # rank 64 on a 64-wide LM: every layer merged
    assert _adapter_calls(low, ids) == layers  # rank 4: PEFT's adapters everywhere
    assert _adapter_calls(_lora_lm(64, 0.0, "adapters"), ids) == layers
    full.eval()  # decoding and held-out scoring run PEFT's forward, bit for bit
    reference = _lora_lm(64, 0.0, "adapters").eval()
    assert _adapter_calls(full, ids) == layers
    with torch.no_grad():
        assert torch.equal(full(input_ids=ids).logits, reference(input_ids=ids).logits)


def test_the_merged_weight_leaves_what_it_cannot_compute_to_peft():
    lm = _lora_lm(64, 0.0, "merged")
    ids = torch.randint(0, 97, (1, 8), generator=torch.Generator().manual_seed(3))
    layers = [m for m in lm.modules() if type(m) is LoraLinear]
    with lm.disable_adapter():  # disabled adapters: the base model alone, as PEFT computes it
        assert _adapter_calls(lm, ids) == 0
    assert use_lora_forward(lm, "merged") == len(layers)
    for layer in layers:
        layer.merge()  # merged into the base weights: PEFT's forward runs the base layer alone
    with torch.no_grad():
        merged_logits = lm(input_ids=ids).logits
    assert use_lora_forward(lm, "adapters") == 0 and all("forward" not in m.__dict__ for m in layers)
    with torch.no_grad():
        assert torch.equal(lm(input_ids=ids).logits, merged_logits)
    with pytest.raises(ValueError, match=r"sft\.lora_forward 'fast'"):
        use_lora_forward(lm, "fast")
    with pytest.raises(ValueError, match=r"sft\.lora_forward must be one of auto, adapters, merged"):
        SFTConfig(lora_forward="fast").validate()


def test_a_copied_model_trains_through_its_own_weights():
    lm = _lora_lm(64, 0.0, "merged")
    twin = copy.deepcopy(lm)  # a copied layer's forward is bound to the copy, not to the original
    with torch.no_grad():
        for name, parameter in twin.named_parameters():
            if "lora_B" in name:
                parameter.zero_()
        ids = torch.randint(0, 97, (1, 8), generator=torch.Generator().manual_seed(4))
        with lm.disable_adapter():
            base = lm(input_ids=ids).logits
        assert torch.allclose(twin(input_ids=ids).logits, base, atol=1e-6)
        assert not torch.allclose(lm(input_ids=ids).logits, base, atol=1e-3)


@pytest.fixture(scope="module")
def base_lm(tmp_path_factory):
    return make_base_lm(tmp_path_factory.mktemp("base") / "lm")


def test_sft_through_the_merged_weight_follows_the_adapters_run(base_lm, tmp_path):
    samples = make_samples()
    full_rank = LoRAConfig(r=64, alpha=64, dropout=0.1, target_modules=ALL)
    runs = {}
    for mode in ("adapters", "merged"):
        cfg = tiny_sft_config(base_lm, lora=full_rank, lora_forward=mode, epochs=1)
        train_sft(samples, tmp_path / mode, cfg, evaluate=False)
        runs[mode] = [json.loads(x)["loss"] for x in (tmp_path / mode / "metrics.jsonl").read_text().splitlines()]
    assert len(runs["adapters"]) >= 2
    assert runs["merged"] == pytest.approx(runs["adapters"], rel=1e-4)


def test_a_checkpoint_from_before_the_setting_resumes_as_the_adapters_it_trained(base_lm, tmp_path):
    samples = make_samples()
    train_sft(samples, tmp_path, tiny_sft_config(base_lm, lora_forward="adapters", max_steps=2), evaluate=False)
    for checkpoint in _checkpoint_dirs(tmp_path):  # as such a run stored its recipe: without the key
        recipe = json.loads((checkpoint / POLICY_CONFIG).read_text())
        del recipe["lora_forward"]
        (checkpoint / POLICY_CONFIG).write_text(json.dumps(recipe))
    with pytest.raises(ValueError, match=r"different config \(keys \['lora_forward'\]\)"):
        train_sft(samples, tmp_path, tiny_sft_config(base_lm, lora_forward="auto"), evaluate=False)
    resumed = train_sft(samples, tmp_path, tiny_sft_config(base_lm, lora_forward="adapters"), evaluate=False)
    assert resumed.steps > 2
