"""The stop rule for a goal name the encoder never trained on, chosen on held-out train names.

Why a second rule: the decision threshold (`calibrate_decision_threshold`) and the grounding
threshold (`eval.recogniser_threshold`) are set on held-out train decisions, nearly all of whose
goals are trained names. A name absent from training gets lower grounding logits, so both the
best grounding probability and the decision logit (which adds a multiple of the best grounding
logit) fall short of them, and the stop rarely fires for such a goal. The stop rule uses this rule
instead when the instruction's name is outside the encoder's training vocabulary
(`policy.agents.StopRule`); a trained name keeps the first one.

It is chosen on the held-out train homes, for the names training never saw there
(`encoder_training.held_out_names`, plus names that occur only in those homes). Real decisions
with such a goal are few (the goal is in view in a handful), so hindsight relabelling
(`train.encoder.relabel`'s rule) adds, for every held-out decision, each such name with an object
in view as a goal to stop at, and one such name that is not in view as a goal to explore for.
Decisions are weighted so that those with the goal in view weigh their share among all held-out
decisions. The goal probability may also read the open-vocabulary head (`NovelNameStop.naming_weight`,
`policy.agents.novel_goal_probs`): its naming probability, ranked by calibrated stacking against
every training name, says an object is not better named by a name the encoder knows. The weight
and the two thresholds together maximise F-beta of "stop at a goal object" (a stop at another
object is a false one).
"""

from __future__ import annotations

import dataclasses

import numpy as np
import torch

from softnav.encoders.scene import NovelNameStop, SceneEncoder
from softnav.policy.agents import novel_goal_probs
from softnav.teacher.decision_lists import DecisionRecord
from softnav.train.encoder import batched_outputs

CANDIDATE_QUANTILES = tuple(k / 40 for k in range(41))  # both thresholds' candidates: these quantiles
NAMING_WEIGHTS = (0.0, 0.5, 1.0, 2.0, 4.0, 8.0)  # how much the goal probability reads the naming head (ties: less)


def choose_stop_thresholds(
    decision_logits: np.ndarray,
    top_probs: np.ndarray,
    top_is_goal: np.ndarray,
    goal_in_view: np.ndarray,
    weights: np.ndarray,
    beta: float,
    decision_candidates: np.ndarray | None = None,
    grounding_candidates: np.ndarray | None = None,
) -> dict[str, float]:
    """The (decision, grounding) thresholds with the best weighted F-beta of "stop at a goal object".

    One entry per decision: its decision logit, its best grounding probability, whether that best
    object is a goal instance and whether any goal is in view. A stop (logit above the first,
    probability at least the second) is right when the best object is a goal. Candidates default to
    the 40-quantiles of the logits and of the probabilities. Ties: the larger thresholds (fewer stops)."""
    arrays = [np.asarray(a, dtype=np.float64) for a in (decision_logits, top_probs, weights)]
    logits, probs, w = arrays
    hit, positive = np.asarray(top_is_goal, dtype=bool), np.asarray(goal_in_view, dtype=bool)
    if not (logits.ndim == 1 and all(a.shape == logits.shape for a in (probs, w, hit, positive))):
        raise ValueError("choose_stop_thresholds needs matching 1-D arrays, one entry per decision")
    if (hit & ~positive).any():
        raise ValueError("choose_stop_thresholds: a best object that is a goal needs the goal in view")
    if not positive.any() or beta <= 0:
        raise ValueError("choose_stop_thresholds needs decisions with the goal in view and beta > 0")
    if decision_candidates is None:
        decision_candidates = np.unique(np.quantile(logits, CANDIDATE_QUANTILES))
    if grounding_candidates is None:
        grounding_candidates = np.unique(np.quantile(probs, CANDIDATE_QUANTILES))
    n_pos, b2 = float(w[positive].sum()), beta * beta

    def scores(t_dec: float, t_ground: float) -> tuple[float, float, float]:
        stop = (logits > t_dec) & (probs >= t_ground)
        tp, stops = float(w[stop & hit].sum()), float(w[stop].sum())
        precision, recall = tp / max(stops, 1e-12), tp / n_pos
        f = (1 + b2) * precision * recall / (b2 * precision + recall) if tp > 0 else 0.0
        return precision, recall, f

    grid = [(float(d), float(g)) for d in decision_candidates for g in grounding_candidates]
    best = max(grid, key=lambda dg: (round(scores(*dg)[2], 12), dg[1], dg[0]))
    p, r, f = scores(*best)
    return {"decision_threshold": best[0], "grounding_threshold": best[1], "precision": p, "recall": r,
            "fbeta": f, "beta": float(beta)}  # fmt: skip


def novel_goal_decisions(
    records: list[DecisionRecord], train_vocab: list[str], seed: int
) -> tuple[list[DecisionRecord], np.ndarray]:
    """Held-out decisions whose goal is a name absent from `train_vocab`: the real ones, plus the
    relabelled ones (see the module docstring), and each one's weight."""
    known = set(train_vocab)
    novel = sorted({c for r in records for c in r.object_categories if c and c not in known})
    novel_set = set(novel)
    rng = np.random.default_rng([seed, 13])
    out = [r for r in records if r.category not in known]
    for r in records:
        in_view = sorted({c for c in r.object_categories if c in novel_set and c != r.category})
        extra = {**r.extra, "relabelled_from": r.category}
        for name in in_view:
            target = r.object_categories.index(name)
            out.append(dataclasses.replace(r, instruction=name, category=name, target_object=target,
                                           is_object_decision=True, best_frontier=-1, extra=extra))  # fmt: skip
        absent = [n for n in novel if n not in in_view and n != r.category]
        if absent:
            name = absent[int(rng.integers(len(absent)))]
            out.append(dataclasses.replace(r, instruction=name, category=name, target_object=-1,
                                           is_object_decision=False, best_frontier=-1, extra=extra))  # fmt: skip
    goal = np.array([goal_in_view_of(r) for r in out], dtype=bool)
    share = float(np.mean([goal_in_view_of(r) for r in records])) if records else 0.0
    weights = np.where(goal, share / max(goal.mean(), 1e-12), (1 - share) / max(1 - goal.mean(), 1e-12))
    return out, weights


def goal_mask(record: DecisionRecord) -> np.ndarray:
    """Which of the decision's objects are goal instances (its name, or its target object)."""
    goal = np.array([c == record.category for c in record.object_categories], dtype=bool)
    if record.target_object >= 0:
        goal[record.target_object] = True
    return goal


def goal_in_view_of(record: DecisionRecord) -> bool:
    """Whether a goal instance is among the decision's objects."""
    return bool(goal_mask(record).any())


@torch.no_grad()
def stop_readouts(model: SceneEncoder, records: list[DecisionRecord], batch_size: int = 32) -> dict[str, np.ndarray]:
    """Per decision: the decision logit, every object's grounding and naming probability (the
    encoder's `naming_probs` for the instruction), which objects are goal instances, and whether a
    goal is in view: what the stop rule reads."""
    model.eval()
    logits, grounding, naming = [], [], []
    for chunk, out in batched_outputs(model, records, batch_size):
        out = out.float()
        names = {name: model.naming_probs(out, name).cpu().numpy() for name in {r.instruction for r in chunk}}
        probs = torch.sigmoid(out.grounding_logits).cpu().numpy()
        for i, record in enumerate(chunk):
            n = len(record.object_categories)
            logits.append(float(out.decision_logits[i]))
            grounding.append(probs[i, :n].astype(np.float64))
            naming.append(names[record.instruction][i, :n].astype(np.float64))
    return {
        "decision_logits": np.array(logits), "grounding": grounding, "naming": naming,
        "goal": [goal_mask(r) for r in records], "goal_in_view": np.array([goal_in_view_of(r) for r in records]),
    }  # fmt: skip


def best_objects(readouts: dict, naming_weight: float) -> tuple[np.ndarray, np.ndarray]:
    """Per decision: the stop rule's best goal probability at `naming_weight`, and whether that object
    is a goal instance (no object: probability 0, not a goal)."""
    top, hit = [], []
    for g, nm, goal in zip(readouts["grounding"], readouts["naming"], readouts["goal"], strict=True):
        if not len(g):
            top.append(0.0)
            hit.append(False)
            continue
        probs = novel_goal_probs(g, nm, naming_weight)
        best = int(np.argmax(probs))
        top.append(float(probs[best]))
        hit.append(bool(goal[best]))
    return np.array(top), np.array(hit, dtype=bool)


def calibrate_novel_name_stop(
    model: SceneEncoder, val: list[DecisionRecord], train_vocab: list[str], beta: float, seed: int
) -> dict[str, float]:
    """Set `model.novel_name_stop` from the held-out decisions `val` (the model's `vocabulary` must be
    `train_vocab`); returns the figures, with those of the trained names' rule (the encoder's decision
    threshold, grounding 0.5, no naming) on the same decisions."""
    if sorted(model.vocabulary) != sorted(train_vocab):
        raise ValueError("calibrate_novel_name_stop: the encoder's vocabulary must be the names it trained on")
    records, weights = novel_goal_decisions(val, train_vocab, seed)
    if not records:
        return {}
    readouts = stop_readouts(model, records)
    if not readouts["goal_in_view"].any():
        return {}
    rows = {}
    for weight in NAMING_WEIGHTS:
        top, hit = best_objects(readouts, weight)
        rows[weight] = choose_stop_thresholds(readouts["decision_logits"], top, hit, readouts["goal_in_view"],
                                              weights, beta)  # fmt: skip
        rows[weight]["goal_top1"] = float(hit[readouts["goal_in_view"]].mean())
    weight = max(NAMING_WEIGHTS, key=lambda w: (round(rows[w]["fbeta"], 12), -w))
    chosen = rows[weight]
    top, hit = best_objects(readouts, 0.0)
    before = choose_stop_thresholds(
        readouts["decision_logits"], top, hit, readouts["goal_in_view"], weights, beta,
        decision_candidates=np.array([model.decision_threshold]), grounding_candidates=np.array([0.5]),
    )  # fmt: skip
    model.novel_name_stop = NovelNameStop(chosen["decision_threshold"], chosen["grounding_threshold"], weight)
    real = np.array(["relabelled_from" not in r.extra for r in records])
    return {
        **chosen, "naming_weight": weight,
        **{f"{k}_at_trained_names_rule": before[k] for k in ("precision", "recall", "fbeta")},
        **{f"fbeta_at_naming_weight_{w:g}": rows[w]["fbeta"] for w in NAMING_WEIGHTS},
        **{f"goal_top1_at_naming_weight_{w:g}": rows[w]["goal_top1"] for w in NAMING_WEIGHTS},
        "n": float(len(records)), "n_goal_in_view": float(readouts["goal_in_view"].sum()),
        "n_real": float(real.sum()), "n_real_goal_in_view": float((real & readouts["goal_in_view"]).sum()),
    }  # fmt: skip
