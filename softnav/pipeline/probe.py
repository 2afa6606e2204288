"""Decodability probe: can a linear read-out find an entity's episode-frame coordinate in its token?

The soft interface asks the LM to write ``"x, y"`` (metres from the episode start, x right, y
forward: `geometry.EpisodeFrame`, as `policy.prompts` and `policy.decision` read and write it)
for an entity that it sees only as an embedding. If no linear map recovers that coordinate from
the embedding, the LM has to learn the rotation and translation through the pose it reads as
text; the text interfaces hand it the coordinate to copy.

The probe is a ridge regression from each token to its entity's coordinate, one for frontiers and
one for objects, for the raw scene tokens (the encoder's queries) and for the projected soft
tokens (the projector's output, what the LM receives). It is fitted on decisions of the encoder's
training homes and scored on its held-out train homes (the scene split `train/encoder.py` made,
read from the encoder's `train_summary.json`): R² (the mean over x and y, against the scored
homes' own mean) and the median Euclidean error in metres. The ridge strength is chosen by
cross-validation grouped by home within the fit homes, so the scored homes choose nothing.
Features are standardised on the fit homes. The reference row "mean" predicts the fit homes'
mean coordinate: the error a token without position information is held to. The diagnostic row
"raw_egocentric" probes the raw tokens for the entity's (right, forward) offset from the agent
instead: where the episode-frame probe fails and this one succeeds, the tokens know where an
entity is, but only in the frame of the agent's pose at the decision.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from softnav.checkpoint_parts import POLICY_DIR
from softnav.encoders.features import collate, episode_xy
from softnav.encoders.scene import SceneEncoder
from softnav.policy.config import ProjectorConfig
from softnav.policy.projector import CONFIG_NAME as PROJECTOR_CONFIG
from softnav.policy.projector import Projector
from softnav.teacher.decision_lists import DecisionRecord
from softnav.types import FRONTIER, OBJECT

ALPHAS = (1e-4, 1e-3, 1e-2, 1e-1, 1.0, 10.0, 100.0, 1000.0, 10000.0)
KINDS = {"frontier": FRONTIER, "object": OBJECT}


@dataclass
class RidgeProbe:
    """Ridge regression on standardised features with an unpenalised intercept."""

    alpha: float
    mean: np.ndarray
    scale: np.ndarray
    weights: np.ndarray  # (D, K)
    intercept: np.ndarray  # (K,)

    @classmethod
    def fit(cls, x: np.ndarray, y: np.ndarray, alpha: float) -> RidgeProbe:
        x, y = _check(x, y)
        mean, scale = x.mean(0), x.std(0)
        scale = np.where(scale > 1e-8, scale, 1.0)
        z = (x - mean) / scale
        y_mean = y.mean(0)
        d = z.shape[1]
        weights = np.linalg.solve(z.T @ z + alpha * np.eye(d), z.T @ (y - y_mean))
        return cls(float(alpha), mean, scale, weights, y_mean)

    def predict(self, x: np.ndarray) -> np.ndarray:
        return ((np.asarray(x, np.float64) - self.mean) / self.scale) @ self.weights + self.intercept


def _check(x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
    if x.ndim != 2 or y.ndim != 2 or len(x) != len(y):
        raise ValueError(f"probe expects features (n, d) and targets (n, k) with the same n, got {x.shape}, {y.shape}")
    if len(x) < 2:
        raise ValueError(f"probe needs at least 2 samples to fit, got {len(x)}")
    if not (np.isfinite(x).all() and np.isfinite(y).all()):
        raise ValueError("probe features and targets must be finite (an entity without an episode frame?)")
    return x, y


def choose_alpha(
    x: np.ndarray, y: np.ndarray, groups: np.ndarray, alphas: tuple[float, ...] = ALPHAS, folds: int = 5
) -> float:
    """The ridge strength with the least squared error under cross-validation grouped by `groups`
    (homes): each fold holds out whole homes, as the score does. One group: the smallest alpha
    that is not ill-posed is not knowable, so the middle of the grid is returned."""
    x, y = _check(x, y)
    names = np.unique(groups)
    if len(names) < 2:
        return float(alphas[len(alphas) // 2])
    order = np.random.default_rng(0).permutation(len(names))
    fold_of = {names[i]: k % min(folds, len(names)) for k, i in enumerate(order)}
    fold = np.array([fold_of[g] for g in groups])
    errors = []
    for alpha in alphas:
        sse = 0.0
        for k in np.unique(fold):
            held = fold == k
            probe = RidgeProbe.fit(x[~held], y[~held], alpha)
            sse += float(((probe.predict(x[held]) - y[held]) ** 2).sum())
        errors.append(sse)
    return float(alphas[int(np.argmin(errors))])


def score(pred: np.ndarray, y: np.ndarray) -> dict[str, float]:
    """R² (mean over the coordinates, against `y`'s own mean) and the median Euclidean error."""
    pred, y = np.asarray(pred, np.float64), np.asarray(y, np.float64)
    sst = ((y - y.mean(0)) ** 2).sum(0)
    sse = ((y - pred) ** 2).sum(0)
    r2 = 1.0 - sse / np.where(sst > 0, sst, 1.0)
    error = np.linalg.norm(pred - y, axis=1)
    return {
        "r2": float(r2.mean()), "r2_x": float(r2[0]), "r2_y": float(r2[-1]),
        "median_error_m": float(np.median(error)), "p90_error_m": float(np.quantile(error, 0.9)), "n": len(y),
    }  # fmt: skip


def probe(
    fit_x: np.ndarray, fit_y: np.ndarray, fit_groups: np.ndarray, test_x: np.ndarray, test_y: np.ndarray
) -> dict[str, Any]:
    """Fit on the fit homes (alpha by grouped CV among them), score on the test homes."""
    alpha = choose_alpha(fit_x, fit_y, fit_groups)
    fitted = RidgeProbe.fit(fit_x, fit_y, alpha)
    return {**score(fitted.predict(test_x), test_y), "alpha": alpha, "n_fit": len(fit_y)}


@dataclass
class TokenSet:
    """Every entity of some decisions: its tokens, episode-frame coordinate and home."""

    raw: dict[str, list[np.ndarray]] = field(default_factory=lambda: {k: [] for k in KINDS})
    projected: dict[str, list[np.ndarray]] = field(default_factory=lambda: {k: [] for k in KINDS})
    xy: dict[str, list[np.ndarray]] = field(default_factory=lambda: {k: [] for k in KINDS})
    egocentric: dict[str, list[np.ndarray]] = field(default_factory=lambda: {k: [] for k in KINDS})
    scene: dict[str, list[np.ndarray]] = field(default_factory=lambda: {k: [] for k in KINDS})

    def arrays(self, kind: str, which: str, target: str = "xy") -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(tokens, targets, homes) of one kind; `which` raw or projected, `target` xy or egocentric."""
        tokens = getattr(self, which)[kind]
        if not tokens:
            return np.zeros((0, 0)), np.zeros((0, 2)), np.zeros(0, dtype=object)
        return np.concatenate(tokens), np.concatenate(getattr(self, target)[kind]), np.concatenate(self.scene[kind])


@torch.no_grad()
def collect_tokens(
    encoder: SceneEncoder, records: list[DecisionRecord], projector: Projector | None, batch_size: int = 32
) -> TokenSet:
    """The encoder's query per entity (and its projection) with the entity's episode-frame (x, y)."""
    missing = sorted({r.episode_id for r in records if r.features.episode_frame is None})
    if missing:
        raise ValueError(f"decisions of episode(s) {missing[:3]} carry no episode frame: fill it in first")
    encoder.eval()
    device = next(encoder.parameters()).device
    out = TokenSet()
    for start in range(0, len(records), batch_size):
        chunk = records[start : start + batch_size]
        result = encoder(
            collate([r.features for r in chunk]).to(device), encoder.text_features([r.instruction for r in chunk])
        )
        slots = result.n_frontier_slots
        projected = projector(result.queries).float().cpu().numpy() if projector is not None else None
        queries = result.queries.float().cpu().numpy()
        for i, record in enumerate(chunk):
            nf, no = record.features.n_frontiers, record.features.n_objects
            f = record.features
            obj_xy, fr_xy = episode_xy(f)
            for kind, rows, xy, ego in (
                ("frontier", slice(0, nf), fr_xy, f.frontier_feats[:, [0, 2]]),
                ("object", slice(slots, slots + no), obj_xy, f.object_box[:, [0, 2]]),
            ):
                if not len(xy):
                    continue
                out.egocentric[kind].append(np.asarray(ego, np.float64))
                out.raw[kind].append(queries[i, rows])
                if projected is not None:
                    out.projected[kind].append(projected[i, rows])
                out.xy[kind].append(xy)
                out.scene[kind].append(np.array([record.scene_id] * len(xy), dtype=object))
    return out


def probe_report(fit: TokenSet, test: TokenSet) -> dict[str, dict[str, dict[str, Any]]]:
    """{kind: {"raw" | "projected" | "mean" | "raw_egocentric": figures}} for frontiers and objects."""
    report: dict[str, dict[str, dict[str, Any]]] = {}
    for kind in KINDS:
        rows: dict[str, dict[str, Any]] = {}
        for name, which, target in (("raw", "raw", "xy"), ("projected", "projected", "xy")):
            fx, fy, fg = fit.arrays(kind, which, target)
            tx, ty, _ = test.arrays(kind, which, target)
            if len(fy) >= 2 and len(ty):
                rows[name] = probe(fx, fy, fg, tx, ty)
        _, fy, _ = fit.arrays(kind, "raw")
        _, ty, _ = test.arrays(kind, "raw")
        if len(fy) and len(ty):
            rows["mean"] = {**score(np.broadcast_to(fy.mean(0), ty.shape), ty), "n_fit": len(fy)}
        fx, fy, fg = fit.arrays(kind, "raw", "egocentric")
        tx, ty, _ = test.arrays(kind, "raw", "egocentric")
        if len(fy) >= 2 and len(ty):
            rows["raw_egocentric"] = probe(fx, fy, fg, tx, ty)
        report[kind] = rows
    return report


def load_projector(path: str | Path) -> Projector:
    """A trained projector: its own directory, or a trained checkpoint's `policy/final/projector`."""
    root = Path(path)
    for candidate in (
        root,
        root / "projector",
        root / "final" / "projector",
        root / POLICY_DIR / "final" / "projector",
    ):
        if (candidate / PROJECTOR_CONFIG).is_file():
            return Projector.from_pretrained(candidate).eval()
    raise FileNotFoundError(
        f"--projector {root}: no trained projector there (expected {PROJECTOR_CONFIG} in it or in"
        " policy/final/projector/ of a `softnav train sft` checkpoint)"
    )


def held_out_split(
    records: list[DecisionRecord], summary: dict[str, Any], where: str
) -> tuple[list[DecisionRecord], list[DecisionRecord]]:
    """(fit, test): decisions of the encoder's training homes and of its held-out train homes."""
    train_scenes, val_scenes = set(summary.get("train_scenes", [])), set(summary.get("val_scenes", []))
    if not val_scenes:
        raise ValueError(f"{where}: the encoder kept no train homes aside (val_scenes is empty); nothing to score on")
    fit = [r for r in records if r.scene_id in train_scenes]
    test = [r for r in records if r.scene_id in val_scenes]
    if not fit or not test:
        raise ValueError(
            f"{where}: the decisions hold {len(fit)} decisions of the encoder's training homes and {len(test)} of its"
            " held-out homes; use the decision lists the encoder was trained from"
        )
    return fit, test


def format_report(report: dict[str, dict[str, dict[str, Any]]]) -> list[str]:
    """One line per entity kind and token: R², median and 90th-percentile error, sample counts."""
    lines = []
    for kind, rows in report.items():
        for which, r in rows.items():
            alpha = f"  alpha {r['alpha']:g}" if "alpha" in r else ""
            lines.append(
                f"{kind:9s} {which:15s} R² {r['r2']:6.3f}  median {r['median_error_m']:5.2f} m  p90"
                f" {r['p90_error_m']:5.2f} m  (fit n={r['n_fit']}, held-out n={r['n']}){alpha}"
            )
    return lines


def write_report(path: Path, data: dict[str, Any]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(data, indent=1, sort_keys=True))
    tmp.replace(path)


def run_probe(
    checkpoint: str | Path,
    data_dir: Path,
    projector_cfg: ProjectorConfig,
    decisions: str | Path | None = None,
    projector: str | Path | None = None,
    seed: int = 0,
) -> dict[str, Any]:
    """The probe on a `softnav train encoder --out` directory (or an encoder directory with
    `--decisions`): raw tokens, and projected ones through the trained projector at `projector`
    or, without one, a fresh projector initialised from `seed` (the report says which)."""
    from softnav.policy.agents import load_frozen_encoder, resolve_encoder_dir
    from softnav.policy.projector import build_projector
    from softnav.sim.task import OBJECT_GOAL
    from softnav.teacher.decision_lists import load_decision_lists, with_episode_frames
    from softnav.train.encoder import SUMMARY_NAME

    encoder_dir = resolve_encoder_dir(checkpoint)
    summary_path = encoder_dir / SUMMARY_NAME
    if not summary_path.is_file():
        raise FileNotFoundError(
            f"--checkpoint {checkpoint}: no {SUMMARY_NAME} (which homes it held out) in {encoder_dir}"
        )
    summary = json.loads(summary_path.read_text())
    decision_dir = Path(decisions) if decisions is not None else Path(checkpoint) / "decisions" / "train"
    if not decision_dir.is_dir():
        raise FileNotFoundError(
            f"--decisions {decision_dir}: not a directory (the train decision lists of the encoder)"
        )
    encoder = load_frozen_encoder(encoder_dir)
    frames = OBJECT_GOAL.episode_frames(data_dir, "train")
    records = with_episode_frames(load_decision_lists(decision_dir).records, frames)
    fit, test = held_out_split(records, summary, str(decision_dir))
    if projector is not None:
        proj, which = load_projector(projector), f"trained ({projector})"
    else:
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            proj = build_projector(projector_cfg)
        which = f"fresh random {projector_cfg.kind} (seed {seed}): no trained projector given"
    if proj.in_dim != encoder.cfg.embed_dim:
        raise ValueError(f"projector in_dim {proj.in_dim} != the encoder's embed_dim {encoder.cfg.embed_dim}")
    proj.eval()
    report = probe_report(collect_tokens(encoder, fit, proj), collect_tokens(encoder, test, proj))
    return {
        "encoder": str(encoder_dir), "episode_position": encoder.cfg.episode_position, "decisions": str(decision_dir),
        "projector": which, "fit_homes": sorted({r.scene_id for r in fit}),
        "held_out_homes": sorted({r.scene_id for r in test}), "fit_decisions": len(fit),
        "held_out_decisions": len(test),
        "probe": report,
    }  # fmt: skip
