"""Train the scene encoder's four heads from stored decision lists (no simulator).

Validation holds out whole scenes (never decisions of a scene seen in training), so the figures
say how the encoder does in homes it has not seen. Losses per batch:

* grounding: BCE per object ("is it an instance of the goal category?") plus a listwise term,
  -log of the softmax mass on the goal instances, for decisions that have one in view;
* frontier choice: cross-entropy over the decision's frontiers toward the teacher's best one;
* decision: BCE of "go to an object" against the teacher's choice;
* open vocabulary: cross-entropy of each labelled object's cosines to the training vocabulary's
  category-name embeddings (CLIP-style; val uses train + val names, so unseen names are scored);
* position (only an encoder with an `episode_position`): Huber loss (metres, quadratic within
  1 m) of the position head's episode-frame (x, y) of every entity. With `episode_position:
  output` it reaches only the positional encoding and the head, whose gradients are clipped on
  their own, so the rest of the encoder trains as the `none` encoder does.

With `relabel_fraction` > 0 a seeded share of each batch's decisions is replaced by a hindsight
relabelling (`relabel`): the instruction becomes the name of another object in view, which is
then the goal. Validation and calibration always see the real decisions.

Held-out train names (`held_out_names`): a seeded share of the training-only names is removed from
the training decisions (`without_names`). On the held-out homes these names are then as new to the
encoder as an evaluation split's, which is where the zero-shot figures on train names and the
seen-name bias of calibrated stacking (`choose_seen_bias`) come from.

One JSON line per epoch goes to `out_dir/train_log.jsonl` (train losses; val accuracies and their
chance levels). After the last epoch the decision head's threshold is calibrated on the same
held-out homes (`calibrate_decision_threshold`, F-beta with `decision_fbeta`), so is the stop rule
for goal names outside training (`train.stop_calibration`, on the held-out names), and the encoder
is saved with `save_pretrained(out_dir)`, calibration included.
"""

from __future__ import annotations

import dataclasses
import json
import math
from collections.abc import Iterator, Sequence
from pathlib import Path

import numpy as np
import torch
from torch.nn import functional as F
from tqdm import tqdm

from softnav.checkpoint_parts import ENCODER_DIR
from softnav.encoders.config import EncoderTrainConfig, SceneEncoderConfig
from softnav.encoders.exemplars import NameExemplars, fit_name_exemplars, fit_temperature
from softnav.encoders.features import collate
from softnav.encoders.looks import LOOK_DIM, MIN_NAMES, NameLooks, fit_name_looks, object_looks
from softnav.encoders.scene import SceneEncoder, SceneOutput
from softnav.encoders.text import TextEncoder
from softnav.geometry import EpisodeFrame
from softnav.runtime import torch_threads
from softnav.sim.vocabulary import goal_categories, train_only_categories
from softnav.teacher.decision_lists import DecisionRecord, load_decision_lists, with_episode_frames
from softnav.train.holdout import split_by_scene

LOG_NAME = "train_log.jsonl"
SUMMARY_NAME = "train_summary.json"


def held_out_split(run: str | Path) -> tuple[dict, list[DecisionRecord], list[DecisionRecord]]:
    """An encoder run's summary and its train decisions split into (train, held-out) homes as its
    training split them (`RUN/encoder`, `RUN/decisions/train`); the train side keeps every name
    (`trained_split` drops the held-out ones). ValueError if the split no longer gives the homes
    the encoder was validated on (a changed decision list or `val_fraction`)."""
    run = Path(run)
    summary = json.loads((run / ENCODER_DIR / SUMMARY_NAME).read_text())
    records = load_decision_lists(run / "decisions" / "train").records
    train, val = split_by_scene(records, EncoderTrainConfig().val_fraction, summary["seed"])
    if sorted({r.scene_id for r in val}) != summary["val_scenes"]:
        raise ValueError(f"{run}: the held-out homes differ from the ones the encoder was validated on")
    return summary, train, val


def trained_split(run: str | Path) -> tuple[dict, list[DecisionRecord], list[DecisionRecord]]:
    """`held_out_split` with the train side as the encoder trained on it: its held-out names
    dropped (`without_names`), so that a check or a refit on those names sees them as novel."""
    summary, train, val = held_out_split(run)
    return summary, without_names(train, summary["held_out_names"]), val


def vocabulary(records: list[DecisionRecord]) -> list[str]:
    """Every name the records hold: the instructions' categories and the objects' labels, sorted."""
    names = {c for r in records for c in r.object_categories if c} | {r.category for r in records}
    return sorted(names)


def held_out_names(names: list[str], share: float, seed: int) -> list[str]:
    """A seeded `share` of `names` that are not val_seen names, sorted: the names training never sees.
    val_seen names are never held out, so the val_seen split is still a split of seen names."""
    protected = set(goal_categories("val_seen"))
    pool = sorted(n for n in names if n not in protected)
    order = np.random.default_rng([seed, 11]).permutation(len(pool))
    return sorted(pool[i] for i in order[: round(share * len(pool))])


def without_names(records: list[DecisionRecord], names: list[str]) -> list[DecisionRecord]:
    """The records as if `names` did not exist: decisions with such a goal dropped, objects of such a
    name left unlabelled (still objects, so never a goal)."""
    drop = set(names)
    if not drop:
        return records
    return [
        dataclasses.replace(r, object_categories=[c if c not in drop else "" for c in r.object_categories])
        for r in records
        if r.category not in drop
    ]


def relabel(record: DecisionRecord, rng: np.random.Generator) -> DecisionRecord | None:
    """The decision as if the instruction had named another object in view (None: nothing to name).

    The right decision is then "go to an object" of that name; which frontier is best for it is
    unknown, so the relabelled decision carries no frontier label."""
    names = sorted({c for c in record.object_categories if c and c != record.category})
    if not names:
        return None
    name = names[int(rng.integers(len(names)))]
    return dataclasses.replace(
        record,
        instruction=name,
        category=name,
        target_object=record.object_categories.index(name),
        is_object_decision=True,
        best_frontier=-1,
        extra={**record.extra, "relabelled_from": record.category},
    )


def _relabelled(chunk: list[DecisionRecord], fraction: float, rng: np.random.Generator) -> list[DecisionRecord]:
    if fraction <= 0:
        return chunk
    return [(relabel(r, rng) or r) if rng.random() < fraction else r for r in chunk]


def _labels(
    records: list[DecisionRecord], vocab: dict[str, int], n_obj: int, device: torch.device
) -> dict[str, torch.Tensor]:
    b = len(records)
    goal = torch.zeros(b, n_obj, dtype=torch.bool)
    category = torch.full((b, n_obj), -1, dtype=torch.long)
    for i, r in enumerate(records):
        for j, name in enumerate(r.object_categories):
            goal[i, j] = name == r.category
            category[i, j] = vocab.get(name, -1)
        if r.target_object >= 0:
            goal[i, r.target_object] = True
    labels = {
        "goal": goal,
        "category": category,
        "best_frontier": torch.tensor([r.best_frontier for r in records], dtype=torch.long),
        "is_object": torch.tensor([float(r.is_object_decision) for r in records]),
    }
    return {key: value.to(device) for key, value in labels.items()}


def _losses(
    model: SceneEncoder, out: SceneOutput, labels: dict[str, torch.Tensor], names: torch.Tensor
) -> dict[str, torch.Tensor]:
    zero = out.decision_logits.sum() * 0.0
    obj_mask, goal = out.object_mask, labels["goal"]
    losses = {}
    if obj_mask.any():
        bce = F.binary_cross_entropy_with_logits(out.grounding_logits[obj_mask], goal[obj_mask].float())
        has_goal = goal.any(1)
        listwise = zero
        if has_goal.any():
            logits = out.grounding_logits[has_goal]
            pos = logits.masked_fill(~goal[has_goal], -1e4).logsumexp(1)
            listwise = (logits.logsumexp(1) - pos).mean()
        losses["grounding"] = bce + listwise
    else:
        losses["grounding"] = zero
    has_fr = labels["best_frontier"] >= 0
    losses["frontier"] = (
        F.cross_entropy(out.frontier_logits[has_fr], labels["best_frontier"][has_fr]) if has_fr.any() else zero
    )
    losses["decision"] = F.binary_cross_entropy_with_logits(out.decision_logits, labels["is_object"])
    known = labels["category"] >= 0
    if known.any():
        logits = model.open_vocab_logits(out, names)[known]
        losses["open_vocab"] = F.cross_entropy(logits, labels["category"][known])
    else:
        losses["open_vocab"] = zero
    if out.positions is not None:
        mask = torch.cat([out.frontier_mask, out.object_mask], dim=1)
        # Huber in metres (quadratic within 1 m): half a metre off still pulls, as the LM needs
        losses["position"] = F.smooth_l1_loss(out.positions[mask], labels["episode_xy"][mask], beta=1.0)
    return losses


class _Tally:
    """Counts of correct predictions and their chance levels over an evaluation pass."""

    def __init__(self) -> None:
        self.hits: dict[str, float] = {}
        self.counts: dict[str, float] = {}
        self.chance: dict[str, float] = {}

    def add(self, key: str, hits: float, count: float, chance: float) -> None:
        self.hits[key] = self.hits.get(key, 0.0) + hits
        self.counts[key] = self.counts.get(key, 0.0) + count
        self.chance[key] = self.chance.get(key, 0.0) + chance

    def result(self) -> dict[str, float]:
        out = {}
        for key, count in self.counts.items():
            if count:
                out[key] = self.hits[key] / count
                out[f"{key}_chance"] = self.chance[key] / count
                out[f"{key}_n"] = count
        return out


def batched_outputs(
    model: SceneEncoder, records: list[DecisionRecord], batch_size: int
) -> Iterator[tuple[list[DecisionRecord], SceneOutput]]:
    """The model's outputs over `records`, `batch_size` decisions at a time (callers set eval/no-grad)."""
    device = next(model.parameters()).device
    for start in range(0, len(records), batch_size):
        chunk = records[start : start + batch_size]
        batch = collate([r.features for r in chunk]).to(device)
        yield chunk, model(batch, model.text_features([r.instruction for r in chunk]))


@torch.no_grad()
def evaluate_encoder(
    model: SceneEncoder, records: list[DecisionRecord], vocab: list[str], batch_size: int = 32
) -> dict[str, float]:
    """Grounding / frontier-choice top-1, decision accuracy and open-vocab top-1 over `records`."""
    model.eval()
    index = {name: i for i, name in enumerate(vocab)}
    device = next(model.parameters()).device
    names = (model.text_encoder.encode(vocab) if vocab else torch.zeros(0, model.cfg.text_dim)).to(device)
    tally = _Tally()
    positives = sum(r.is_object_decision for r in records) / max(len(records), 1)
    for chunk, out in batched_outputs(model, records, batch_size):
        labels = _labels(chunk, index, out.object_mask.shape[1], device)
        has_goal = labels["goal"].any(1)
        if has_goal.any():
            top = out.grounding_logits.argmax(1)
            hit = labels["goal"][torch.arange(len(chunk)), top] & has_goal
            chance = (labels["goal"].sum(1).float() / out.object_mask.sum(1).clamp_min(1))[has_goal].sum()
            tally.add("grounding_top1", float(hit.sum()), float(has_goal.sum()), float(chance))
        has_fr = labels["best_frontier"] >= 0
        if has_fr.any():
            hit = (out.frontier_logits.argmax(1) == labels["best_frontier"]) & has_fr
            chance = (1.0 / out.frontier_mask.sum(1).clamp_min(1).float())[has_fr].sum()
            tally.add("frontier_top1", float(hit.sum()), float(has_fr.sum()), float(chance))
        correct = (out.decision_logits > 0).float() == labels["is_object"]
        tally.add("decision_acc", float(correct.sum()), len(chunk), max(positives, 1 - positives) * len(chunk))
        known = labels["category"] >= 0
        if known.any() and len(vocab):
            pred = model.name_logits(out, vocab, names).argmax(-1)
            hit = (pred == labels["category"]) & known
            tally.add("open_vocab_top1", float(hit.sum()), float(known.sum()), float(known.sum()) / len(vocab))
    return tally.result()


@torch.no_grad()
def object_name_logits(
    model: SceneEncoder, records: list[DecisionRecord], vocab: list[str], batch_size: int = 32
) -> tuple[np.ndarray, np.ndarray]:
    """(n, V) name logits (`SceneEncoder.name_logits`) of every object of `records` whose label is in
    `vocab`, and the (n,) index of that label."""
    model.eval()
    index = {name: i for i, name in enumerate(vocab)}
    device = next(model.parameters()).device
    names = model.text_encoder.encode(vocab).to(device)
    rows, labels = [], []
    for chunk, out in batched_outputs(model, records, batch_size):
        logits = model.name_logits(out, vocab, names).float().cpu()
        for i, record in enumerate(chunk):
            for j, name in enumerate(record.object_categories):
                if name in index:
                    rows.append(logits[i, j])
                    labels.append(index[name])
    if not rows:
        return np.zeros((0, len(vocab))), np.zeros(0, dtype=np.int64)
    return torch.stack(rows).numpy().astype(np.float64), np.array(labels, dtype=np.int64)


def top1_hits(logits: np.ndarray, labels: np.ndarray, seen: np.ndarray, bias: float) -> np.ndarray:
    """Calibrated stacking: top-1 hits with `bias` taken off every seen name's logit."""
    return (logits - bias * seen[None, :]).argmax(1) == labels


# 0 to 60 in the logits' units: scaled cosines need up to 30, observed looks' log-likelihoods add to them
SEEN_BIAS_CANDIDATES = tuple(round(0.25 * k, 2) for k in range(241))


def choose_seen_bias(
    logits: np.ndarray, labels: np.ndarray, seen: np.ndarray, candidates: Sequence[float] = SEEN_BIAS_CANDIDATES
) -> dict[str, float]:
    """The seen-name bias with the best harmonic mean of seen-object and novel-object top-1 (the
    generalised zero-shot protocol's usual criterion; ties: the smallest bias), among `candidates`
    (in the logits' units). `seen` marks the trained names among the logits' columns; both kinds of
    object must be present."""
    seen = np.asarray(seen, dtype=np.float64)
    is_seen = seen[labels] > 0
    if is_seen.all() or not is_seen.any():
        raise ValueError("choose_seen_bias needs objects of both seen and novel names")

    def scores(bias: float) -> tuple[float, float, float]:
        hits = top1_hits(logits, labels, seen, bias)
        a, b = float(hits[is_seen].mean()), float(hits[~is_seen].mean())
        return a, b, (2 * a * b / (a + b) if a + b > 0 else 0.0)

    best = max(candidates, key=lambda g: (round(scores(g)[2], 12), -g))
    a, b, h = scores(best)
    a0, b0, h0 = scores(0.0)
    return {
        "seen_name_bias": float(best), "seen_top1": a, "novel_top1": b, "harmonic": h,
        "seen_top1_at_0": a0, "novel_top1_at_0": b0, "harmonic_at_0": h0,
        "n_seen": float(is_seen.sum()), "n_novel": float((~is_seen).sum()),
    }  # fmt: skip


def zero_shot_metrics(
    model: SceneEncoder, records: list[DecisionRecord], train_vocab: list[str], seen_bias: float | None = None
) -> dict[str, float]:
    """Grounding and open-vocabulary top-1 on names the encoder never trained on.

    Candidates for open vocabulary are the training names plus every name of the split, so an
    unseen "armchair" must beat "chair" (generalised zero-shot). `novel_*` figures count only
    objects (open vocab) or decisions (grounding: the instruction itself) whose category is absent
    from training. `novel_only_open_vocab_top1` is the classic zero-shot protocol: the same novel
    objects, ranked among the novel names alone, which separates "knows what it looks like" from
    the bias toward training names that generalised zero-shot also measures. `*_calibrated` are the
    generalised figures with calibrated stacking: `seen_bias` (default: the encoder's own) taken off
    every training name's logit; `seen_open_vocab_top1*` score the objects of training names.
    `novel_grounding_top1_named` (an encoder with a `novel_name_stop` that reads the naming head):
    grounding top-1 of novel goals in view by the stop rule's goal probability for such names.
    """
    if not records:
        raise ValueError("zero-shot grounding needs at least one decision record")
    split_names = set(vocabulary(records))
    known = set(train_vocab)
    novel = split_names - known
    vocab = sorted(known | split_names)
    out = {f"all_{k}": v for k, v in evaluate_encoder(model, records, vocab).items()}
    novel_goal = [r for r in records if r.category in novel]
    if novel_goal:
        scores = evaluate_encoder(model, novel_goal, vocab)
        for key in ("grounding_top1", "decision_acc"):
            for suffix in ("", "_chance", "_n"):
                if key + suffix in scores:
                    out[f"novel_{key}{suffix}"] = scores[key + suffix]
    masked = [
        dataclasses.replace(r, object_categories=[c if c in novel else "" for c in r.object_categories])
        for r in records
    ]
    scores = evaluate_encoder(model, masked, vocab)
    for suffix in ("", "_chance", "_n"):
        if "open_vocab_top1" + suffix in scores:
            out[f"novel_open_vocab_top1{suffix}"] = scores["open_vocab_top1" + suffix]
    if novel:
        scores = evaluate_encoder(model, masked, sorted(novel))
        for suffix in ("", "_chance", "_n"):
            if "open_vocab_top1" + suffix in scores:
                out[f"novel_only_open_vocab_top1{suffix}"] = scores["open_vocab_top1" + suffix]
    stop = model.novel_name_stop
    in_view = [r for r in novel_goal if r.is_object_decision or r.category in r.object_categories]
    if stop is not None and stop.naming_weight > 0 and in_view and model.vocabulary:
        from softnav.train.stop_calibration import best_objects, stop_readouts

        _, hits = best_objects(stop_readouts(model, in_view), stop.naming_weight)
        out["novel_grounding_top1_named"] = float(hits.mean())
        out["novel_grounding_top1_named_n"] = float(len(hits))
    bias = model.seen_name_bias if seen_bias is None else float(seen_bias)
    logits, labels = object_name_logits(model, records, vocab)
    seen = np.array([name in known for name in vocab], dtype=np.float64)
    is_seen = seen[labels] > 0 if len(labels) else np.zeros(0, dtype=bool)
    for tag, value in (("", 0.0), ("_calibrated", bias)):
        hits = top1_hits(logits, labels, seen, value) if len(labels) else np.zeros(0, dtype=bool)
        for kind, mask in (("seen", is_seen), ("novel", ~is_seen)):
            if mask.any():
                out[f"{kind}_open_vocab_top1{tag}"] = float(hits[mask].mean())
                out[f"{kind}_open_vocab_top1{tag}_n"] = float(mask.sum())
    out["seen_name_bias"] = bias
    out["vocab_size"] = float(len(vocab))
    out["novel_names"] = float(len(novel))
    return out


@torch.no_grad()
def decision_logits(model: SceneEncoder, records: list[DecisionRecord], batch_size: int = 32) -> np.ndarray:
    """The decision head's logit for every record (eval mode)."""
    model.eval()
    logits = [out.decision_logits.cpu() for _, out in batched_outputs(model, records, batch_size)]
    return torch.cat(logits).numpy().astype(np.float64) if logits else np.zeros(0)


def calibrate_decision_threshold(logits: np.ndarray, is_object: np.ndarray, beta: float) -> dict[str, float]:
    """The logit threshold with the best F-beta of "go to an object" (ties: the one nearest 0).

    Candidates are 0 and the midpoints between consecutive distinct logits. With no positive
    label, or `beta` 0, the threshold stays 0. Returns the threshold with its precision, recall
    and F-beta, and the same figures at 0 for comparison.
    """
    logits, is_object = np.asarray(logits, dtype=np.float64), np.asarray(is_object, dtype=bool)
    if logits.shape != is_object.shape or logits.ndim != 1:
        raise ValueError(f"logits {logits.shape} and labels {is_object.shape} must be matching 1-D arrays")

    def scores(t: float) -> tuple[float, float, float]:
        pred = logits > t
        tp = float((pred & is_object).sum())
        precision = tp / max(float(pred.sum()), 1.0)
        recall = tp / max(float(is_object.sum()), 1.0)
        b2 = beta * beta
        f = (1 + b2) * precision * recall / (b2 * precision + recall) if precision + recall > 0 else 0.0
        return precision, recall, f

    best = 0.0
    if beta > 0 and is_object.any():
        values = np.unique(logits)
        candidates = [0.0, *((values[1:] + values[:-1]) / 2.0).tolist()]
        best = max(candidates, key=lambda t: (round(scores(t)[2], 12), -abs(t)))
    p, r, f = scores(best)
    p0, r0, f0 = scores(0.0)
    return {
        "decision_threshold": float(best), "precision": p, "recall": r, "fbeta": f, "beta": float(beta),
        "precision_at_0": p0, "recall_at_0": r0, "fbeta_at_0": f0, "n": float(len(logits)),
    }  # fmt: skip


def calibrate_encoder(model: SceneEncoder, val: list[DecisionRecord], beta: float) -> dict[str, float]:
    """Set `model.decision_threshold` from held-out decisions; returns the calibration figures."""
    labels = np.array([r.is_object_decision for r in val])
    calibration = calibrate_decision_threshold(decision_logits(model, val), labels, beta)
    model.decision_threshold = calibration["decision_threshold"]
    return calibration


def _lr_factor(step: int, warmup: int, total: int) -> float:
    """Linear warmup, then cosine decay to 10 %: long runs on little data settle instead of drifting."""
    if step < warmup:
        return (step + 1) / warmup
    progress = (step - warmup) / max(total - warmup, 1)
    return 0.1 + 0.9 * 0.5 * (1.0 + math.cos(math.pi * min(progress, 1.0)))


def train_encoder(
    decision_dir: str | Path,
    out_dir: str | Path,
    cfg: EncoderTrainConfig,
    seed: int,
    encoder_cfg: SceneEncoderConfig | None = None,
    text_encoder: TextEncoder | None = None,
    frames: dict[str, EpisodeFrame] | None = None,
) -> dict[str, float]:
    """Train a scene encoder on a decision list; returns the final validation metrics. `frames` (by
    episode id) fills in the episode frame of lists collected before it was recorded, which an
    encoder with an `episode_position` needs. It runs on `cfg.threads` torch threads, so that a
    rerun on the same machine gives the same weights."""
    cfg.check("train_encoder")
    with torch_threads(cfg.threads):
        return _train_encoder(decision_dir, out_dir, cfg, seed, encoder_cfg, text_encoder, frames)


def _train_encoder(
    decision_dir: str | Path,
    out_dir: str | Path,
    cfg: EncoderTrainConfig,
    seed: int,
    encoder_cfg: SceneEncoderConfig | None,
    text_encoder: TextEncoder | None,
    frames: dict[str, EpisodeFrame] | None,
) -> dict[str, float]:
    data = load_decision_lists(decision_dir)
    if not data.records:
        raise ValueError(f"decision list {decision_dir} holds no decisions to train on")
    run_seed = cfg.optimisation_seed(seed)  # weights, batch order, relabelling; `seed` keeps the split
    enc_cfg = dataclasses.replace(encoder_cfg or SceneEncoderConfig(), features=data.features, seed=run_seed)
    records = data.records
    if enc_cfg.episode_position != "none":
        records = with_episode_frames(records, frames or {})
    train, val = split_by_scene(records, cfg.val_fraction, seed)
    held_out = held_out_names(vocabulary(train), cfg.held_out_names, seed)
    train = without_names(train, held_out)
    if not train:
        raise ValueError(f"decision list {decision_dir}: no training decision is left once names are held out")
    train_vocab = vocabulary(train)
    eval_vocab = sorted(set(train_vocab) | set(vocabulary(val)))
    out_path = Path(out_dir)
    out_path.mkdir(parents=True, exist_ok=True)
    log_path = out_path / LOG_NAME
    log_path.write_text("")

    torch.manual_seed(run_seed)
    device = torch.device(cfg.device)
    model = SceneEncoder(enc_cfg, text_encoder).to(device)
    names = model.text_encoder.encode(train_vocab).to(device)
    vocab_index = {name: i for i, name in enumerate(train_vocab)}
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    total_steps = cfg.epochs * ((len(train) + cfg.batch_size - 1) // cfg.batch_size)
    warmup = min(cfg.warmup_steps, max(total_steps - 1, 0))
    schedule = torch.optim.lr_scheduler.LambdaLR(opt, lambda step: _lr_factor(step, warmup, total_steps))
    weights = {"grounding": cfg.loss_grounding, "frontier": cfg.loss_frontier, "decision": cfg.loss_decision,
               "open_vocab": cfg.loss_open_vocab}  # fmt: skip
    if model.episode_positions:
        weights["position"] = cfg.loss_position
    clip_groups = model.clip_groups()
    generator = torch.Generator().manual_seed(run_seed)
    relabel_rng = np.random.default_rng([run_seed, 7])
    steps_per_epoch = (len(train) + cfg.batch_size - 1) // cfg.batch_size
    bar = tqdm(total=cfg.epochs * steps_per_epoch, desc="encoder", disable=not cfg.progress)
    metrics: dict[str, float] = {}
    for epoch in range(cfg.epochs):
        model.train()
        order = torch.randperm(len(train), generator=generator).tolist()
        sums = dict.fromkeys(weights, 0.0)
        for start in range(0, len(order), cfg.batch_size):
            chunk = _relabelled([train[i] for i in order[start : start + cfg.batch_size]], cfg.relabel_fraction,
                                relabel_rng)  # fmt: skip
            batch = collate([r.features for r in chunk]).to(device)
            out = model(batch, model.text_features([r.instruction for r in chunk]))
            labels = _labels(chunk, vocab_index, out.object_mask.shape[1], device)
            labels["episode_xy"] = torch.cat([batch.frontier_episode_xy, batch.object_episode_xy], dim=1)
            losses = _losses(model, out, labels, names)
            total = sum(weights[k] * v for k, v in losses.items())
            opt.zero_grad(set_to_none=True)
            total.backward()
            for params in clip_groups:
                torch.nn.utils.clip_grad_norm_(params, cfg.grad_clip)
            opt.step()
            schedule.step()
            for key, value in losses.items():
                sums[key] += float(value.detach()) / steps_per_epoch
            bar.update(1)
            bar.set_postfix(loss=f"{float(total.detach()):.3f}")
        metrics = evaluate_encoder(model, val, eval_vocab) if val else {}
        line = {"epoch": epoch + 1, "train_loss": sums, "val": metrics, "n_train": len(train), "n_val": len(val)}
        with open(log_path, "a") as fh:
            fh.write(json.dumps(line) + "\n")
    bar.close()
    calibration = calibrate_encoder(model, val, cfg.decision_fbeta) if val else {}
    naming = calibrate_naming(model, train, val, train_vocab, cfg, seed)
    metrics = {**metrics, **{f"held_out_names_{k}": v for k, v in naming["held_out_names_zero_shot"].items()}}
    model.eval().cpu()
    model.save_pretrained(out_path)
    summary = {
        "seed": seed, "train_seed": run_seed, "threads": torch.get_num_threads(), "train_vocab": train_vocab,
        "eval_vocab": eval_vocab,
        "final_val": metrics, "decision_calibration": calibration, "held_out_names": held_out, **naming,
        "train_scenes": sorted({r.scene_id for r in train}), "val_scenes": sorted({r.scene_id for r in val}),
    }  # fmt: skip
    (out_path / SUMMARY_NAME).write_text(json.dumps(summary, indent=1))
    return metrics


def calibrate_naming(
    model: SceneEncoder, train: list[DecisionRecord], val: list[DecisionRecord], train_vocab: list[str],
    cfg: EncoderTrainConfig, seed: int,
) -> dict[str, dict]:  # fmt: skip
    """Everything about names that is chosen after training on the held-out homes (`val`): the name
    exemplars (with `cfg.name_exemplars`), the name looks (with `cfg.name_looks`), the rival names
    (with `cfg.rival_names`), the seen-name bias of calibrated stacking, the stop rule for goal names
    outside training, and the zero-shot figures on the held-out names. Sets them on `model` (and its
    `vocabulary`); returns the summary's entries. `train` is the training homes' decisions as
    trained on (held-out names unlabelled)."""
    model.vocabulary = list(train_vocab)  # what naming_probs ranks a name against
    out: dict[str, dict] = {"name_exemplars": {}, "name_looks": {}, "seen_name_bias": {},
                            "held_out_names_zero_shot": {}, "novel_name_stop": {}}  # fmt: skip
    novel = set(vocabulary(val)) - set(train_vocab)
    if not val:
        return out
    eval_vocab = sorted(set(train_vocab) | set(vocabulary(val)))
    if cfg.name_exemplars and novel:
        model.name_exemplars, out["name_exemplars"] = choose_name_exemplars(model, train, val, train_vocab, eval_vocab)
    if cfg.name_looks and novel:
        model.name_looks, out["name_looks"] = choose_name_looks(model, train, val, train_vocab, eval_vocab, seed)
    model.rival_names = rival_names(train_vocab, val) if cfg.rival_names else []
    out["rival_names"] = {"names": len(model.rival_names)}
    logits, labels = object_name_logits(model, val, eval_vocab)
    seen = np.array([name in set(train_vocab) for name in eval_vocab], dtype=np.float64)
    if len(labels) and 0 < (seen[labels] > 0).sum() < len(labels):
        out["seen_name_bias"] = choose_seen_bias(logits, labels, seen)
        model.seen_name_bias = out["seen_name_bias"]["seen_name_bias"]
    if novel:
        from softnav.train.stop_calibration import calibrate_novel_name_stop

        out["novel_name_stop"] = calibrate_novel_name_stop(model, val, train_vocab, cfg.decision_fbeta, seed)
        out["held_out_names_zero_shot"] = zero_shot_metrics(model, val, train_vocab)
    return out


def labelled_object_looks(
    records: list[DecisionRecord], vocab: list[str], batch_size: int = 64
) -> tuple[np.ndarray, list[str]]:
    """(n, 7) observed look (`encoders.looks.object_looks`) of every object of `records` whose label is
    in `vocab`, in the order of `object_name_logits` and `object_texts`, and its label."""
    keep, rows, labels = set(vocab), [], []
    for start in range(0, len(records), batch_size):
        chunk = records[start : start + batch_size]
        batch = collate([r.features for r in chunk])
        looks = object_looks(batch.object_points, batch.object_point_mask, batch.object_box).numpy()
        for i, record in enumerate(chunk):
            named = [(j, name) for j, name in enumerate(record.object_categories) if name in keep]
            rows += [looks[i, j] for j, _ in named]
            labels += [name for _, name in named]
    return np.array(rows, dtype=np.float64).reshape(len(rows), LOOK_DIM), labels


def rival_names(train_vocab: list[str], val: list[DecisionRecord]) -> list[str]:
    """The background vocabulary: names of the training vocabulary (`sim/vocabulary.py`: val_seen
    and training-only names) that training never named (`train_vocab`) and the held-out homes do not
    hold (held-out names seen only in training homes, unlabelled, count; names never drawn too). None
    of them is an evaluation-only name (the vocabulary's near-duplicate rule), and none is a novel
    name of the held-out homes, so a goal chosen on there meets them as it meets them on a
    validation split: as rivals that are never its own objects' names."""
    present = set(train_vocab) | set(vocabulary(val))
    return sorted(n for n in goal_categories("val_seen") + train_only_categories() if n not in present)


LOOK_WEIGHTS = (0.0, 0.25, 0.5, 1.0, 2.0, 4.0)  # the name looks' weight beside the encoder's own logits


def choose_name_looks(
    model: SceneEncoder, train: list[DecisionRecord], val: list[DecisionRecord], train_vocab: list[str],
    eval_vocab: list[str], seed: int,
) -> tuple[NameLooks | None, dict]:  # fmt: skip
    """Name looks fitted on the training homes' trained-name objects, their weight beside the encoder's
    own name logits (its exemplars, when set) chosen on the held-out homes by the best harmonic mean
    of seen and novel top-1 under calibrated stacking (as `choose_seen_bias`). None when weight 0
    wins (the looks do not help) or too few names were trained on. Returns them and the figures."""
    model.name_looks = None
    train_looks, train_labels = labelled_object_looks(train, train_vocab)
    if len(set(train_labels)) < MIN_NAMES:
        return None, {"skipped": f"{len(set(train_labels))} trained names; name looks need {MIN_NAMES}"}
    embeddings = model.text_encoder.encode(eval_vocab)
    by_name = dict(zip(eval_vocab, embeddings.float().numpy(), strict=True))
    looks = fit_name_looks(train_looks, train_labels, by_name, seed)
    own, labels = object_name_logits(model, val, eval_vocab)
    val_looks, _ = labelled_object_looks(val, eval_vocab)
    scores = looks.log_likelihoods(torch.from_numpy(val_looks), eval_vocab, embeddings)
    seen = np.array([n in set(train_vocab) for n in eval_vocab], dtype=np.float64)
    grid = [{"weight": w, **choose_seen_bias(own + w * scores.numpy(), labels, seen)} for w in LOOK_WEIGHTS]
    best = max(grid, key=lambda row: (round(row["harmonic"], 12), -row["weight"]))  # ties: the smaller weight
    looks.weight = float(best["weight"])
    figures = {"chosen": {"weight": looks.weight, "ridge_strength": looks.ridge_strength}, "grid": grid}
    return (looks if looks.weight > 0 else None), figures


EXEMPLAR_SHRINKAGE = (0.03, 0.1, 0.3)
EXEMPLAR_RIDGE = (0.3, 1.0, 3.0)


@torch.no_grad()
def object_texts(
    model: SceneEncoder, records: list[DecisionRecord], names: set[str], batch_size: int = 32
) -> tuple[np.ndarray, list[str]]:
    """Every object of `records` labelled with one of `names`: its (n, D) fp32 open-vocabulary
    embedding, and its name."""
    model.eval()
    rows, labels = [], []
    for chunk, out in batched_outputs(model, records, batch_size):
        text = out.object_text.float().cpu().numpy()
        for i, record in enumerate(chunk):
            for j, name in enumerate(record.object_categories):
                if name in names:
                    rows.append(text[i, j])
                    labels.append(name)
    return np.array(rows, dtype=np.float32).reshape(len(rows), -1), labels


def choose_name_exemplars(
    model: SceneEncoder, train: list[DecisionRecord], val: list[DecisionRecord], train_vocab: list[str],
    eval_vocab: list[str],
) -> tuple[NameExemplars, dict]:  # fmt: skip
    """Name exemplars fitted on the training homes' objects for each shrinkage and ridge strength of
    the grid, their temperature fitted on the held-out homes' trained-name objects; kept: the one
    whose calibrated stacking has the best harmonic mean of seen and novel top-1 on the held-out
    homes (as `choose_seen_bias`). Returns it and the grid's figures."""
    x_train, y_train = object_texts(model, train, set(train_vocab))
    x_val, y_val = object_texts(model, val, set(eval_vocab))
    embeddings = model.text_encoder.encode(eval_vocab)
    by_name = dict(zip(eval_vocab, embeddings.float().numpy(), strict=True))
    index = {n: i for i, n in enumerate(eval_vocab)}
    labels = np.array([index[n] for n in y_val])
    seen = np.array([n in set(train_vocab) for n in eval_vocab], dtype=np.float64)
    grid, best, best_harmonic = [], None, -1.0
    for shrinkage in EXEMPLAR_SHRINKAGE:
        for strength in EXEMPLAR_RIDGE:
            exemplars = fit_name_exemplars(x_train, y_train, by_name, shrinkage, strength)
            exemplars.temperature = fit_temperature(exemplars, x_val, y_val)
            logits = exemplars.scores(torch.from_numpy(x_val), exemplars.exemplars(eval_vocab, embeddings))
            logits = (logits / exemplars.temperature).numpy()
            row = {"shrinkage": shrinkage, "ridge_strength": strength, "temperature": exemplars.temperature,
                   **choose_seen_bias(logits, labels, seen)}  # fmt: skip
            grid.append(row)
            if round(row["harmonic"], 12) > best_harmonic:  # ties: the first, the least shrunk and ridged
                best, best_harmonic = exemplars, round(row["harmonic"], 12)
    assert best is not None
    return best, {"chosen": {"shrinkage": best.shrinkage, "ridge_strength": best.ridge_strength,
                             "temperature": best.temperature}, "grid": grid}  # fmt: skip
