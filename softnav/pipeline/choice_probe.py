"""Choice-decodability probe: can a scorer over a decision's entities find the teacher's choice in
the tokens the LM receives?

The soft interface asks the LM to name one entity of a decision (by writing its coordinate). The
learning study found that it names the teacher's entity no more often than chance. That has two
possible causes: the LM cannot learn the choice, or the choice cannot be read from the tokens at
all (the teacher chose with heads that see more than the tokens, or its choices follow no rule a
small model can pick up from about 1,400 decisions). This probe tells them apart.

Per decision, a scorer gives each entity one logit from its token, and a softmax over the
decision's entities is fitted (cross-entropy) to the teacher's chosen entity, on the training
decisions of the learning study's pool (`pipeline.learning_study.study_split`), and scored on
its held-out train homes: the share of held-out decisions whose top-scored entity is the
teacher's (top-1), and top-3. Scorers: linear on the token; a one-hidden-layer MLP on the token;
the same MLP on the token joined with the decision's mean token (the context the teacher's
decision head reads). Features are standardised on the fit decisions. The L2 penalty of each
scorer is chosen by cross-validation grouped by home within the fit decisions, so the held-out
homes choose nothing.

How well the teacher's own head scores (the stored `SceneTokens.scores`: frontier softmax, object
grounding sigmoid) are reproduced is reported as the share of held-out decisions where the
probe's top entity is the teacher's top-scored one, and the mean within-decision Spearman rank
correlation of the probe's logits with those scores. Reference rows on the same decisions: a
uniformly random entity, the nearest entity and the nearest frontier to the agent, and the
argmax of the teacher's own scores (the ceiling: where that misses, the teacher's rule chose by
something other than the argmax, e.g. a grounded object below the stop threshold).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from softnav.teacher.sft_samples import SFTSample
from softnav.types import FRONTIER

# L2 on the weight matrices, added to the mean cross-entropy: the grid each scorer's CV chooses from
PENALTIES = {"linear": (1e-4, 1e-3, 1e-2), "mlp": (1e-3, 1e-2), "mlp_context": (1e-3, 1e-2)}
SCORERS = ("linear", "mlp", "mlp_context")


@dataclass
class ChoiceSet:
    """Decisions padded to their largest entity count: tokens, which rows are entities, the teacher's
    choice, its head scores (NaN where absent), entity kinds, distances to the agent, and homes."""

    tokens: np.ndarray  # (n, N, D) float32
    mask: np.ndarray  # (n, N) bool
    target: np.ndarray  # (n,) int64
    scores: np.ndarray  # (n, N) float64
    kinds: np.ndarray  # (n, N) int64, -1 where padded
    distance: np.ndarray  # (n, N) float64 metres from the agent (horizontal), inf where padded
    homes: np.ndarray  # (n,) object

    def __len__(self) -> int:
        return len(self.target)

    def subset(self, keep: np.ndarray) -> ChoiceSet:
        return ChoiceSet(*(getattr(self, f)[keep] for f in self.__dataclass_fields__))


def choice_set(samples: Sequence[SFTSample], tokens: Sequence[np.ndarray] | None = None) -> ChoiceSet:
    """The decisions of `samples` (their scene tokens, or the given per-sample `tokens`, e.g. projected)."""
    if not samples:
        raise ValueError("choice probe: no decisions given")
    rows = [np.asarray(s.scene.embeddings, np.float32) for s in samples] if tokens is None else list(tokens)
    if len(rows) != len(samples):
        raise ValueError(f"choice probe: {len(rows)} token arrays for {len(samples)} decisions")
    bad = [s.episode_id for s in samples if not 0 <= s.target_index < len(s.scene.kinds)]
    if bad:
        raise ValueError(f"choice probe: decisions of episode(s) {bad[:3]} have no teacher target among their entities")
    n, width, dim = len(samples), max(len(r) for r in rows), rows[0].shape[1]
    out = ChoiceSet(
        np.zeros((n, width, dim), np.float32), np.zeros((n, width), bool), np.zeros(n, np.int64),
        np.full((n, width), np.nan), np.full((n, width), -1, np.int64), np.full((n, width), np.inf),
        np.array([s.scene_id for s in samples], dtype=object),
    )  # fmt: skip
    for i, (s, r) in enumerate(zip(samples, rows, strict=True)):
        k = len(r)
        if k != len(s.scene.kinds) or r.shape[1] != dim:
            raise ValueError(f"choice probe: decision {i} has tokens {r.shape} for {len(s.scene.kinds)} entities")
        out.tokens[i, :k], out.mask[i, :k], out.target[i] = r, True, s.target_index
        out.kinds[i, :k] = s.scene.kinds
        if s.scene.scores is not None:
            out.scores[i, :k] = s.scene.scores
        offset = np.asarray(s.scene.positions, np.float64)[:, [0, 2]] - np.asarray(s.agent.position)[[0, 2]]
        out.distance[i, :k] = np.linalg.norm(offset, axis=1)
    return out


# --------------------------------------------------------------------------- the scorers


class Scorer(nn.Module):
    """One logit per entity: linear, or an MLP; `context` joins each token with its decision's mean token."""

    def __init__(self, dim: int, kind: str, hidden: int = 32) -> None:
        super().__init__()
        if kind not in SCORERS:
            raise ValueError(f"choice probe scorer {kind!r}: expected one of {', '.join(SCORERS)}")
        self.context = kind == "mlp_context"
        width = 2 * dim if self.context else dim
        self.net: nn.Module = (
            nn.Linear(width, 1)
            if kind == "linear"
            else nn.Sequential(nn.Linear(width, hidden), nn.GELU(), nn.Linear(hidden, 1))
        )

    def forward(self, rows: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """`rows` (M, width): the entities of every decision in order; `mask` (n, N) where they sit."""
        logits = torch.full(mask.shape, float("-inf"), dtype=rows.dtype)
        return logits.masked_scatter(mask, self.net(rows).squeeze(-1))


@dataclass
class FittedScorer:
    scorer: Scorer
    mean: np.ndarray
    scale: np.ndarray
    penalty: float

    @torch.no_grad()
    def logits(self, data: ChoiceSet) -> np.ndarray:
        rows, mask = _inputs(data, self.mean, self.scale, self.scorer.context)
        return self.scorer(rows, mask).double().numpy()


def _inputs(data: ChoiceSet, mean: np.ndarray, scale: np.ndarray, context: bool) -> tuple[torch.Tensor, torch.Tensor]:
    """The standardised entity rows (M, D), with their decision's mean row joined when `context`."""
    z = (data.tokens - mean) / scale
    rows = z[data.mask]
    if context:
        m = data.mask[..., None]
        means = (np.where(m, z, 0.0).sum(1) / m.sum(1).clip(1))[:, None, :]
        rows = np.concatenate([rows, np.broadcast_to(means, z.shape)[data.mask]], axis=1)
    return torch.from_numpy(rows.astype(np.float32)), torch.from_numpy(data.mask)


def fit_scorer(data: ChoiceSet, kind: str, penalty: float, steps: int = 150, seed: int = 0) -> FittedScorer:
    """Full-batch Adam on the decisions' softmax cross-entropy plus `penalty` x the squared weights
    (seeded: a refit gives the same scorer)."""
    flat = data.tokens[data.mask].astype(np.float64)
    mean, scale = flat.mean(0), flat.std(0)
    scale = np.where(scale > 1e-8, scale, 1.0)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        scorer = Scorer(data.tokens.shape[-1], kind)
    rows, mask = _inputs(data, mean, scale, scorer.context)
    target = torch.from_numpy(data.target)
    optimiser = torch.optim.Adam(scorer.parameters(), lr=1e-2 if kind == "linear" else 3e-3)
    matrices = [p for p in scorer.parameters() if p.ndim == 2]
    for _ in range(steps):
        optimiser.zero_grad()
        loss = nn.functional.cross_entropy(scorer(rows, mask), target)
        loss = loss + penalty * sum((p**2).sum() for p in matrices)
        loss.backward()
        optimiser.step()
    return FittedScorer(scorer.eval(), mean, scale, penalty)


def choose_penalty(
    data: ChoiceSet, kind: str, penalties: Sequence[float] | None = None, folds: int = 3, steps: int = 150
) -> float:
    """The L2 penalty with the least held-out cross-entropy under CV grouped by home (as the score
    holds out whole homes). One home: the middle of the grid."""
    penalties = PENALTIES[kind] if penalties is None else penalties
    names = np.unique(data.homes)
    if len(names) < 2:
        return float(penalties[len(penalties) // 2])
    order = np.random.default_rng(0).permutation(len(names))
    fold_of = {names[i]: k % min(folds, len(names)) for k, i in enumerate(order)}
    fold = np.array([fold_of[h] for h in data.homes])
    losses = []
    for penalty in penalties:
        total = 0.0
        for k in np.unique(fold):
            held = fold == k
            fitted = fit_scorer(data.subset(~held), kind, penalty, steps)
            total += _nll(fitted.logits(data.subset(held)), data.target[held]) * int(held.sum())
        losses.append(total)
    return float(penalties[int(np.argmin(losses))])


# --------------------------------------------------------------------------- scoring


def _nll(logits: np.ndarray, target: np.ndarray) -> float:
    t = torch.from_numpy(logits)
    return float(nn.functional.cross_entropy(t, torch.from_numpy(target)))


def _rank(values: np.ndarray) -> np.ndarray:
    order = np.argsort(values, kind="stable")
    ranks = np.empty(len(values))
    ranks[order] = np.arange(len(values))
    for v in np.unique(values):  # ties share their mean rank
        same = values == v
        if same.sum() > 1:
            ranks[same] = ranks[same].mean()
    return ranks


def spearman(a: np.ndarray, b: np.ndarray) -> float:
    """Spearman rank correlation of two vectors (NaN when either is constant or has < 2 entries)."""
    if len(a) < 2:
        return float("nan")
    ra, rb = _rank(np.asarray(a, np.float64)), _rank(np.asarray(b, np.float64))
    if ra.std() == 0 or rb.std() == 0:
        return float("nan")
    return float(np.corrcoef(ra, rb)[0, 1])


def score_choices(logits: np.ndarray, data: ChoiceSet) -> dict[str, Any]:
    """Top-1 / top-3 agreement with the teacher's choice, by the target's kind, and how the logits
    reproduce the teacher's head scores (top-1 agreement with their argmax, mean Spearman)."""
    logits = np.where(data.mask, logits, -np.inf)
    top = np.argsort(-logits, axis=1, kind="stable")
    hit1 = top[:, 0] == data.target
    hit3 = (top[:, :3] == data.target[:, None]).any(1)
    target_kind = data.kinds[np.arange(len(data)), data.target]
    out: dict[str, Any] = {
        "top1": float(hit1.mean()), "top3": float(hit3.mean()), "n": len(data),
        "top1_frontier_targets": _share(hit1[target_kind == FRONTIER]),
        "top1_object_targets": _share(hit1[target_kind != FRONTIER]),
    }  # fmt: skip
    has = ~np.isnan(np.where(data.mask, data.scores, 0.0)).any(1)
    if has.any():
        best = np.argmax(np.where(data.mask, data.scores, -np.inf), axis=1)
        rho = [spearman(logits[i, data.mask[i]], data.scores[i, data.mask[i]]) for i in np.flatnonzero(has)]
        rho = [r for r in rho if np.isfinite(r)]
        out["top1_vs_teacher_score_argmax"] = float((top[has, 0] == best[has]).mean())
        out["spearman_vs_teacher_scores"] = float(np.mean(rho)) if rho else None
    return out


def _share(hits: np.ndarray) -> float | None:
    return float(hits.mean()) if len(hits) else None


def references(data: ChoiceSet) -> dict[str, dict[str, Any]]:
    """The same scores for rules that need no fitting: random entity (expected), nearest entity,
    nearest frontier, and the teacher's own head scores."""
    out: dict[str, dict[str, Any]] = {
        "random_entity": {"top1": float((1.0 / data.mask.sum(1)).mean()), "n": len(data)},
        "nearest_entity": score_choices(-data.distance, data),
        "nearest_frontier": score_choices(np.where(data.kinds == FRONTIER, -data.distance, -np.inf), data),
    }
    has = ~np.isnan(np.where(data.mask, data.scores, 0.0)).any(1)
    if has.all():
        out["teacher_scores"] = score_choices(np.where(data.mask, data.scores, -np.inf), data)
    return out


def choice_probe(
    fit: ChoiceSet,
    test: ChoiceSet,
    scorers: Sequence[str] = SCORERS,
    steps: int = 150,
    log: Callable[[str], None] | None = None,
) -> dict[str, dict[str, Any]]:
    """{scorer: held-out figures, L2 penalty chosen, fit-set top-1} for each scorer."""
    out = {}
    for kind in scorers:
        t0 = time.perf_counter()
        penalty = choose_penalty(fit, kind, steps=steps)
        fitted = fit_scorer(fit, kind, penalty, steps)
        out[kind] = {
            **score_choices(fitted.logits(test), test),
            "fit_top1": score_choices(fitted.logits(fit), fit)["top1"],
            "penalty": penalty, "n_fit": len(fit),
        }  # fmt: skip
        if log is not None:
            log(f"{kind}: top-1 {out[kind]['top1']:.3f} (penalty {penalty:g}, {time.perf_counter() - t0:.0f} s)")
    return out


@torch.no_grad()
def project(samples: Sequence[SFTSample], projector: nn.Module) -> list[np.ndarray]:
    """Each decision's soft tokens: its scene tokens through a (trained) projector."""
    projector.eval()
    return [
        projector(torch.as_tensor(np.asarray(s.scene.embeddings), dtype=torch.float32)).float().numpy() for s in samples
    ]


def format_rows(rows: dict[str, dict[str, Any]]) -> list[str]:
    """One line per scorer or reference: top-1, top-3 and the teacher-score figures."""

    def pct(v: Any) -> str:
        return "    –" if v is None else f"{100 * v:5.1f}"

    lines = []
    for name, r in rows.items():
        rho = r.get("spearman_vs_teacher_scores")
        lines.append(
            f"{name:18s} top-1 {pct(r.get('top1'))} %  top-3 {pct(r.get('top3'))} %"
            f"  (frontier targets {pct(r.get('top1_frontier_targets'))}, object targets"
            f" {pct(r.get('top1_object_targets'))})"
            f"  = teacher-score argmax {pct(r.get('top1_vs_teacher_score_argmax'))}"
            f"  spearman {'–' if rho is None else f'{rho:.2f}'}"
            + (f"  fit top-1 {pct(r['fit_top1'])}" if "fit_top1" in r else "")
        )
    return lines


def run_choice_probe(
    samples_dir: str | Path,
    val_fraction: float,
    seed: int,
    projector: str | Path | None = None,
    scorers: Sequence[str] = SCORERS,
    steps: int = 150,
    log: Callable[[str], None] | None = None,
) -> dict[str, Any]:
    """The probe on an SFT sample pool, split as the learning study splits it: scene tokens, and
    with `projector` (a trained projector or `softnav train sft`/`train study` checkpoint) the soft
    tokens it makes of them."""
    from softnav.pipeline.learning_study import study_split
    from softnav.pipeline.probe import load_projector
    from softnav.teacher.sft_samples import load_sft_samples

    fit_samples, test_samples = study_split(load_sft_samples(samples_dir), val_fraction, seed)
    fit, test = choice_set(fit_samples), choice_set(test_samples)
    result: dict[str, Any] = {
        "samples": str(samples_dir), "fit_decisions": len(fit), "fit_homes": len(set(fit.homes)),
        "held_out_decisions": len(test), "held_out_homes": sorted(set(test.homes)),
        "entities_per_decision": float(test.mask.sum(1).mean()),
        "references": references(test), "scene_tokens": choice_probe(fit, test, scorers, steps, log),
    }  # fmt: skip
    if projector is not None:
        proj = load_projector(projector)
        width = int(np.asarray(fit_samples[0].scene.embeddings).shape[1])
        if proj.in_dim != width:
            raise ValueError(f"--projector {projector}: in_dim {proj.in_dim} != the samples' token width {width}")
        pfit = choice_set(fit_samples, project(fit_samples, proj))
        ptest = choice_set(test_samples, project(test_samples, proj))
        result["projector"] = str(projector)
        result["soft_tokens"] = choice_probe(pfit, ptest, [k for k in scorers if k != "mlp_context"], steps, log)
    return result
