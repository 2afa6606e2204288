"""The learning study: how well a SoftNav variant learns, at one SFT recipe and one data size,
scored on held-out TRAIN homes (never a validation split).

A point is one SFT run: a trained variant (`softnav`, `text-hint-lora`, ...), a number of training
samples, and the recipe (config overrides). Every point of a sample pool is scored on the same
held-out decisions: the pool's split by scene at `sft.val_fraction` (`train.holdout`, the rule the
SFT trainer itself uses), so points of different sizes and recipes compare. A point's training
samples are the first N of a seeded permutation of the other homes' samples, so a smaller point's
samples are part of a larger one's (the data-scaling curve adds data, it does not redraw it).

The held-out decisions are scored as the trainer scores them (`train.sft.score_both_decodings`):
parse rate, the share whose nearest entity is the teacher's target (the snapped target), and the
coordinate error, under free greedy decoding and under the coordinate grammar. Training resumes
from its checkpoints after a kill (`train_sft`); a finished point writes `study.json` and a rerun
returns it without training.
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import math
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from softnav._configbase import to_dict
from softnav.checkpoint_parts import BASE_LM_DIR, POLICY_DIR
from softnav.config import Config
from softnav.evaluate.variants import trained_variants
from softnav.persistence import write_durable, write_json
from softnav.teacher.sft_samples import SFTSample, load_sft_samples
from softnav.train.config import SFTConfig
from softnav.train.data import lm_decisions
from softnav.train.holdout import split_by_scene

RESULT_NAME = "study.json"
DECODINGS = ("free", "grammar")
RECIPE_KEYS = (
    "epochs",
    "max_steps",
    "projector_lr",
    "lora_lr",
    "warmup_steps",
    "batch_size",
    "grad_accum",
    "align_samples",
    "train_seed",  # a replicate's optimisation seed (-1: sft.seed)
)


def study_split(pool: Sequence[SFTSample], val_fraction: float, seed: int) -> tuple[list[SFTSample], list[SFTSample]]:
    """(train pool, held-out decisions): whole homes held out, the same for every point of the pool."""
    train, held_out = split_by_scene(pool, val_fraction, seed)
    if not held_out:
        raise ValueError(f"sft.val_fraction {val_fraction}: holds out no home; the study needs held-out homes")
    return train, held_out


def training_subset(train: Sequence[SFTSample], n: int, seed: int) -> list[SFTSample]:
    """The first `n` samples of a seeded permutation: nested across sizes, spread over homes."""
    if n < 1 or n > len(train):
        raise ValueError(f"--train-samples {n}: expected 1 to {len(train)} (the pool's samples outside held-out homes)")
    order = np.random.default_rng([seed, 7]).permutation(len(train))
    return [train[i] for i in sorted(order[:n])]


def point_samples(
    sft: SFTConfig, samples_dir: Path, n_train: int, held_out_dir: Path | None = None
) -> tuple[list[SFTSample], list[SFTSample], list[SFTSample]]:
    """(pool, training samples, held-out decisions) of a point, as `run_point` draws them."""
    pool = load_sft_samples(samples_dir)
    reference = pool if held_out_dir is None else load_sft_samples(held_out_dir)
    _, held_out = study_split(reference, sft.val_fraction, sft.seed)
    held_homes = {s.scene_id for s in held_out}
    # the homes are split on the whole pool, so a point is held out on the same homes either way
    train_pool = lm_decisions([s for s in pool if s.scene_id not in held_homes], sft.frontier_targets)
    held_out = lm_decisions(held_out, sft.frontier_targets)
    return pool, training_subset(train_pool, n_train, sft.seed), held_out


def _point_recipe(out: Path, tenths: str | None) -> tuple[dict[str, Any], SFTConfig, Path]:
    """(study record, SFT recipe, final policy directory) of a finished point; the recipe reads its
    base LM through the point's own link, and `tenths` (when given) replaces its decoding rule."""
    from softnav._configbase import from_dict
    from softnav.policy.policy import SoftNavPolicy

    record_path = out / RESULT_NAME
    if not record_path.is_file():
        raise FileNotFoundError(f"{out}: no {RESULT_NAME}; expected a finished `softnav train study --out` directory")
    record = json.loads(record_path.read_text())
    final = out / POLICY_DIR / "final"
    sft = from_dict(SFTConfig, SoftNavPolicy.read_recipe(final), str(final))
    base = out / BASE_LM_DIR
    sft = dataclasses.replace(sft, base_lm=str(base.resolve()) if base.exists() else sft.base_lm, init_from="")
    if tenths is not None:
        sft = dataclasses.replace(sft, val_tenths=tenths)
    return record, sft, final


def rescore_point(
    out: Path, samples_dir: Path, held_out_dir: Path | None = None, tenths: str | None = None
) -> dict[str, Any]:
    """Score a finished point's final policy again on its held-out decisions (both decodings) and on
    as many of its training samples (free decoding, as a point run now records them): for points
    trained before those readouts existed, or decoded with another `tenths` rule (default: the one it
    was scored with). Writes them into its study.json as `free` and `grammar` (updated) and
    `train_free`, and the held-out decisions one per line for `compare_points`."""
    from softnav.train.sft import build_policy, decisions_name, evaluate_policy, load_weights, score_both_decodings

    record, sft, final = _point_recipe(out, tenths)
    _, train, held_out = point_samples(sft, samples_dir, record["n_train"], held_out_dir)
    module, _ = build_policy(sft, train)
    load_weights(module, final)
    lines: dict[str, list[dict[str, Any]]] = {}
    only = sft.frontier_targets
    scores = score_both_decodings(
        module, held_out, sft.val_batch_size, lines, frontiers_only=only, tenths=sft.val_tenths
    )
    for decoding in DECODINGS:
        record[decoding] = {**record[decoding], **scores[decoding]}
        text = "".join(json.dumps(x) + "\n" for x in lines[decoding])
        write_durable(final / decisions_name(decoding), text.encode())
    pick = np.random.default_rng([sft.seed, 11]).permutation(len(train))[: len(held_out)]
    record["train_free"] = evaluate_policy(
        module, [train[i] for i in sorted(pick)], sft.val_batch_size, frontiers_only=only, tenths=sft.val_tenths
    )
    record["tenths"] = sft.val_tenths
    write_json(out / RESULT_NAME, record)
    return record


def score_point_on(
    out: Path, samples_dir: Path, tenths: str | None = None
) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    """A finished point's scores (under the grammar, as the agent decodes at the tiny preset, and
    free) on every decision of another sample directory, e.g. the teacher's decisions on a
    validation split's episodes (`collect_sft_samples(split=...)`): does the choice it learned on
    train homes carry over there? Returns (scores by decoding, the grammar's decision lines)."""
    from softnav.train.sft import GRAMMAR, build_policy, load_weights, score_both_decodings

    _, sft, final = _point_recipe(out, tenths)
    decisions = lm_decisions(load_sft_samples(samples_dir), sft.frontier_targets)
    if not decisions:
        raise ValueError(f"{samples_dir}: no decisions to score (the teacher succeeded in none of its episodes?)")
    module, _ = build_policy(sft, decisions)
    load_weights(module, final)
    lines: dict[str, list[dict[str, Any]]] = {}
    scores = score_both_decodings(
        module, decisions, sft.val_batch_size, lines, frontiers_only=sft.frontier_targets, tenths=sft.val_tenths
    )
    return {"tenths": sft.val_tenths, **scores}, lines[GRAMMAR]


def point_config(cfg: Config, agent: str, base_lm_dir: Path | None) -> SFTConfig:
    """The SFT recipe of one trained variant under `cfg` (as `softnav train sft` builds it)."""
    variants = {v.name: v for v in trained_variants()}
    if agent not in variants:
        raise ValueError(f"--agent {agent!r}: expected one of {', '.join(variants)} (the others are not trained)")
    v = variants[agent]
    assert v.interface is not None
    base = str(base_lm_dir.resolve()) if base_lm_dir is not None else cfg.lm.path
    return cfg.sft_config(v.interface, selector_k=v.selector_k, base_lm_dir=base)


def run_point(
    sft: SFTConfig,
    agent: str,
    samples_dir: Path,
    encoder_dir: Path | None,
    base_lm_dir: Path | None,
    out: Path,
    n_train: int,
    held_out_dir: Path | None = None,
    overrides: Sequence[str] = (),
    on_step: Callable[[int], None] | None = None,
) -> dict[str, Any]:
    """Train one point into `out` (a checkpoint `softnav eval --checkpoint` reads) and score it.

    The held-out homes are those of `held_out_dir`'s split (default: the pool's own), and the
    held-out decisions are its samples in them: a larger pool collected later (more episodes in the
    same homes) keeps the held-out decisions of the first, and trains on the rest of its homes."""
    from softnav.policy.policy import link_parts
    from softnav.train.alignment import train_with_alignment

    done = out / RESULT_NAME
    if done.is_file():
        return json.loads(done.read_text())
    pool, train, held_out = point_samples(sft, samples_dir, n_train, held_out_dir)
    root = out
    if encoder_dir is not None:  # a checkpoint for `softnav eval` (tests train the policy alone)
        root = link_parts(out, encoder_dir.resolve(), base_lm_dir.resolve() if base_lm_dir else None)

    stamps: list[tuple[int, float]] = []

    def step_done(step: int) -> None:
        stamps.append((step, time.perf_counter()))
        if on_step is not None:
            on_step(step)

    result, aligned = train_with_alignment(
        train, root / POLICY_DIR, sft, on_step=step_done, held_out=held_out, score_training=len(held_out)
    )
    evaluation = json.loads((result.final_dir / "eval.json").read_text())
    per_step = sft.batch_size * sft.grad_accum
    rate = None
    if len(stamps) >= 2:  # this session's steps after its first (which also paid for warm-up)
        (s0, t0), (s1, t1) = stamps[0], stamps[-1]
        rate = (s1 - s0) * per_step / max(t1 - t0, 1e-9)
    record = {
        "agent": agent,
        "interface": sft.prompt.interface,
        "n_train": len(train),
        "train_homes": len({s.scene_id for s in train}),
        "n_held_out": len(held_out),
        "held_out_homes": sorted({s.scene_id for s in held_out}),
        "pool_samples": len(pool),
        "pool": str(samples_dir),
        "held_out_from": str(held_out_dir or samples_dir),
        "overrides": list(overrides),
        "recipe": {k: to_dict(sft)[k] for k in RECIPE_KEYS},
        "tenths": sft.val_tenths,  # how its held-out answers chose the digit after each point
        "lora": to_dict(sft.lora),
        "base_lm": sft.base_lm,
        "steps": result.steps,
        "epochs_run": result.steps * per_step / len(train),
        "last_loss": result.last_loss,
        "samples_per_second": rate,
        "seconds_this_session": result.seconds,
        "align_steps": None if aligned is None else aligned.steps,
        "align_seconds_this_session": None if aligned is None else aligned.seconds,
        # stage 1 scored on single-entity examples of the held-out homes (free decoding)
        "align_held_out": None if aligned is None else aligned.val,
        **{decoding: evaluation["val_by_decoding"][decoding] for decoding in DECODINGS},
        "train_free": evaluation.get("train_free"),  # as many training samples, free decoding
    }
    write_json(done, record)
    return record


def _decision_lines(point: Path) -> list[dict[str, Any]]:
    """A finished point's held-out decisions, free decoding, one record each."""
    from softnav.train.sft import FREE, decisions_name

    path = point / POLICY_DIR / "final" / decisions_name(FREE)
    if not path.is_file():
        raise FileNotFoundError(f"{point}: no policy/final/{path.name}; rescore it (train study --rescore)")
    return [json.loads(x) for x in path.read_text().splitlines() if x.strip()]


def compare_points(a: Path, b: Path, resamples: int = 10_000, seed: int = 0) -> Any:
    """Paired bootstrap of point B against point A over their held-out decisions (free decoding):
    "sr" is target = teacher's, and the share whose snapped entity is in the teacher's top 3."""
    return compare_decisions(_decision_lines(a), _decision_lines(b), a.name, b.name, resamples, seed)


def compare_point_errors(a: Path, b: Path, resamples: int = 10_000, seed: int = 0) -> Any:
    """Paired bootstrap of B's median coordinate error against A's on the same held-out decisions
    (free decoding), or None where a decision has no error to pair (an answer that did not parse,
    or a point scored before its lines carried one: rescore it)."""
    return compare_decision_errors(_decision_lines(a), _decision_lines(b), str(a), str(b), resamples, seed)


def compare_decisions(
    lines_a: Sequence[dict[str, Any]], lines_b: Sequence[dict[str, Any]], label_a: str, label_b: str,
    resamples: int = 10_000, seed: int = 0,
) -> Any:  # fmt: skip
    """`compare_points` on two policies' decision lines (`evaluate_policy(records=...)`) of the same
    decisions, wherever they were scored."""
    from softnav.evaluate.stats import paired_bootstrap

    return paired_bootstrap(
        lines_a, lines_b, ("sr", "in_teacher_top3"), resamples, seed, label_a=label_a, label_b=label_b
    )


def compare_decision_errors(
    lines_a: Sequence[dict[str, Any]], lines_b: Sequence[dict[str, Any]], label_a: str, label_b: str,
    resamples: int = 10_000, seed: int = 0,
) -> Any:  # fmt: skip
    """`compare_point_errors` on two policies' decision lines of the same decisions."""
    from softnav.evaluate.stats import paired_median_bootstrap

    errors_a = {x["episode_id"]: x.get("error") for x in lines_a}
    errors_b = {x["episode_id"]: x.get("error") for x in lines_b}
    if set(errors_a) != set(errors_b):
        raise ValueError(
            f"{label_a} and {label_b}: not the same held-out decisions; compare points of one held-out split"
        )
    ids = list(errors_a)  # A's order
    if any(errors_a[i] is None or errors_b[i] is None for i in ids):
        return None
    return paired_median_bootstrap([errors_a[i] for i in ids], [errors_b[i] for i in ids], resamples, seed)


# --------------------------------------------------------------------------- table and figure


def _pct(value: float | None) -> str:
    return "–" if value is None else f"{100 * value:.1f}"


def _m(value: float | None) -> str:
    return "–" if value is None or not math.isfinite(value) else f"{value:.2f}"


def _places(by_place: dict[str, float | None] | None) -> str:
    """Sign, units and tenths losses of a point scored with `train.answer_places` ("–" before it)."""
    if not by_place:
        return "–"
    return " / ".join(_m(by_place.get(place)) for place in ("sign", "units", "tenths"))


def _seed(seed: int) -> str:
    return "sft.seed" if seed == -1 else str(seed)


def study_table(points: Sequence[tuple[str, dict[str, Any]]]) -> list[str]:
    """Markdown rows: one per point (its name, recipe, and the held-out scores both ways)."""
    out = [
        "| point | agent | train samples | steps | epochs | proj. lr | LoRA lr | train seed | tenths | parse free"
        " | parse grammar"
        " | target = teacher's, free | grammar | in teacher's top 3, free | median error free (m) | grammar (m)"
        " | answer to its snapped entity, free (m) | token acc. | training samples: target = teacher's"
        " | their median error (m) | samples/s | answer loss by place, free: sign / units / tenths (nats) |",
        "|---|---|" + "---:|" * 6 + "---|" + "---:|" * 13,
    ]
    for name, r in points:
        f, g, rec = r["free"], r["grammar"], r["recipe"]
        rate = r.get("samples_per_second")
        fit = r.get("train_free") or {}
        out.append(
            f"| {name} | {r['agent']} | {r['n_train']} | {r['steps']} | {r['epochs_run']:.1f} |"
            f" {rec['projector_lr']:g} | {rec['lora_lr']:g} | {_seed(train_seed(r))} | {r.get('tenths', 'argmax')} |"
            f" {_pct(f['parse_rate'])} | {_pct(g['parse_rate'])} |"
            f" {_pct(f['nearest_entity_is_target'])} | {_pct(g['nearest_entity_is_target'])} |"
            f" {_pct(f.get('nearest_entity_in_teacher_top3'))} |"
            f" {_m(f['coordinate_error_median'])} | {_m(g['coordinate_error_median'])} |"
            f" {_m(f.get('snap_distance_median'))} | {100 * f['token_accuracy']:.1f} |"
            f" {_pct(fit.get('nearest_entity_is_target'))} |"
            f" {_m(fit.get('coordinate_error_median'))} | {'–' if rate is None else f'{rate:.1f}'} |"
            f" {_places(f.get('loss_by_place'))} |"
        )
    return out


def parse_reference(text: str) -> tuple[str, float]:
    """`LABEL=SHARE` (a share in [0, 1], e.g. "random frontier=0.153") for `plot_scaling`'s references."""
    label, sep, value = text.rpartition("=")
    try:
        share = float(value)
    except ValueError:
        share = math.nan
    if not sep or not label.strip() or not 0.0 <= share <= 1.0:
        raise ValueError(
            f"--chance {text!r}: expected LABEL=SHARE with a share in [0, 1], e.g. 'random frontier=0.153'"
        )
    return label.strip(), share


def train_seed(record: dict[str, Any]) -> int:
    """A point's `sft.train_seed` (-1: the run's seed was `sft.seed`; points trained before the
    option existed record none, and ran at `sft.seed`)."""
    return int(record["recipe"].get("train_seed", -1))


def _run_identity(record: dict[str, Any]) -> dict[str, Any]:
    """Everything that defines a point's run except its optimisation seed: points equal here are
    replicates of one recipe."""
    recipe = {k: v for k, v in record["recipe"].items() if k != "train_seed"}
    return {
        # a pool's path names where it was collected, not what: a pool regenerated or extended at the
        # same path (another encoder, more episodes) differs in its size and in its held-out decisions
        "pool": record.get("pool"),
        "pool_samples": record.get("pool_samples"),
        "held_out_from": record.get("held_out_from"),
        "n_held_out": record.get("n_held_out"),
        "base_lm": record.get("base_lm"),
        "recipe": recipe,
        "lora": record.get("lora"),
        "tenths": record.get("tenths", "argmax"),
    }


def replicate_groups(
    points: Sequence[tuple[str, dict[str, Any]]],
) -> dict[str, list[tuple[int, list[tuple[str, dict[str, Any]]]]]]:
    """Per agent, its points by training-set size: [(n_train, [(name, record), ...])], sorted by
    size. Points of one agent and size are replicates (they differ only in `sft.train_seed`); a
    different recipe, pool or base LM at the same size is refused, since a curve draws one recipe,
    and so is a seed run twice."""
    by_key: dict[tuple[str, int], list[tuple[str, dict[str, Any]]]] = {}
    for name, record in points:
        by_key.setdefault((record["agent"], int(record["n_train"])), []).append((name, record))
    out: dict[str, list[tuple[int, list[tuple[str, dict[str, Any]]]]]] = {}
    for (agent, n), group in sorted(by_key.items()):
        first_name, first = group[0]
        for name, record in group[1:]:
            a, b = _run_identity(first), _run_identity(record)
            if a != b:
                differ = sorted(k for k in a if a[k] != b[k])
                raise ValueError(
                    f"points {first_name} and {name}: both {agent} at {n} training samples, but they"
                    f" differ in {', '.join(differ)}; a scaling curve draws replicates of one recipe"
                    " (points that differ only in sft.train_seed): pass one of them"
                )
        seeds = [train_seed(r) for _, r in group]
        if len(set(seeds)) < len(seeds):
            names = ", ".join(name for name, _ in group)
            raise ValueError(f"points {names}: the same sft.train_seed twice at {n} samples; one run is counted once")
        out.setdefault(agent, []).append((n, group))
    return out


def _panel_value(record: dict[str, Any], decoding: str, key: str, share: bool) -> float:
    y = record[decoding][key]
    return np.nan if y is None else (100 * y if share else y)


def plot_scaling(
    points: Sequence[tuple[str, dict[str, Any]]], path: Path, references: Sequence[tuple[str, float]] = ()
) -> Path:
    """The data-scaling figure: held-out scores against training samples, one line per agent and
    decoding. Replicates of a size (`replicate_groups`) draw each run as a small dot and the line
    through their mean, so the spread between runs of one recipe shows. `references` (label, share)
    are drawn across the agreement panel: the chance levels a point's agreement with the teacher is
    read against."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = (
        ("parse_rate", "parse rate", True),
        ("nearest_entity_is_target", "snapped target = teacher's", True),
        ("coordinate_error_median", "median coordinate error (m)", False),
    )
    groups = replicate_groups(points)
    replicated = any(len(runs) > 1 for series in groups.values() for _, runs in series)
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.8))
    for ax, (key, title, share) in zip(axes, panels, strict=True):
        for agent, series in groups.items():
            xs = [n for n, _ in series]
            for decoding, style in (("free", "-o"), ("grammar", "--s")):
                runs = [[_panel_value(r, decoding, key, share) for _, r in group] for _, group in series]
                mean = " (mean of its runs)" if replicated else ""
                (line,) = ax.plot(xs, [np.mean(ys) for ys in runs], style, label=f"{agent}, {decoding}{mean}")
                if replicated:
                    dots = [(n, y) for n, ys in zip(xs, runs, strict=True) for y in ys]
                    ax.plot(*zip(*dots, strict=True), ".", color=line.get_color(), alpha=0.6, markersize=5)
        ax.set_xscale("log")
        ax.set_xticks(sorted({n for series in groups.values() for n, _ in series}))
        ax.get_xaxis().set_major_formatter(matplotlib.ticker.ScalarFormatter())
        ax.get_xaxis().set_minor_formatter(matplotlib.ticker.NullFormatter())
        if key == "nearest_entity_is_target":
            for (label, share), style in zip(references, itertools.cycle((":", "-.", (0, (1, 3))))):
                ax.axhline(100 * share, color="grey", linestyle=style, linewidth=1, label=label)
            if references:
                ax.legend(fontsize=7, loc="upper left")
        ax.set_ylim(0, 105 if key == "parse_rate" else None)  # from zero: small differences look small
        ax.set_xlabel("SFT training samples")
        ax.set_title(title + (" (%)" if share else ""))
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7)
    fig.suptitle("Held-out train-home decisions against SFT data", fontsize=10)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def load_points(paths: Sequence[Path]) -> list[tuple[str, dict[str, Any]]]:
    """(name, record) for each point directory (named for it) or point file (a directory's study.json,
    or a copy named NAME.json as the results folder keeps them)."""
    out = []
    for p in paths:
        file = p if p.suffix == ".json" else p / RESULT_NAME
        if not file.is_file():
            raise FileNotFoundError(f"{p}: no {RESULT_NAME}; expected a finished `softnav train study --out` directory")
        out.append((file.parent.name if file.name == RESULT_NAME else file.stem, json.loads(file.read_text())))
    return out


@dataclasses.dataclass(frozen=True)
class TrainingCurve:
    """A point's SFT run, one entry per logged optimiser step."""

    steps: np.ndarray
    loss: np.ndarray
    lora_lr: np.ndarray
    grad_norm: np.ndarray  # before clipping; NaN for runs logged before the trainer recorded it


def training_curve(point: Path) -> TrainingCurve:
    """A point's training curve from its metrics log (`train.sft`, which drops a killed run's lines
    past its checkpoint on resume, so no step is counted twice)."""
    from softnav.train.sft import METRICS_NAME

    path = point / POLICY_DIR / METRICS_NAME
    if not path.is_file():
        raise FileNotFoundError(
            f"{point}: no {POLICY_DIR}/{METRICS_NAME}; expected a `softnav train study --out` directory"
            " (a point's copied study.json carries no training curve)"
        )
    rows = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
    by_step = {int(r["step"]): r for r in rows if "loss" in r}  # validation lines carry no loss
    steps = sorted(by_step)
    if not steps:
        raise ValueError(f"{path}: no training step logged yet")
    return TrainingCurve(
        steps=np.array(steps),
        loss=np.array([by_step[k]["loss"] for k in steps], dtype=float),
        lora_lr=np.array([by_step[k]["lr"].get("lora", np.nan) for k in steps], dtype=float),
        grad_norm=np.array([by_step[k].get("grad_norm", np.nan) for k in steps], dtype=float),
    )


def _running_mean(steps: np.ndarray, values: np.ndarray, window: int) -> tuple[np.ndarray, np.ndarray]:
    """(step, mean of the `window` values up to it), the window shortened to a run shorter than it."""
    w = min(window, len(values))
    return steps[w - 1 :], np.convolve(values, np.ones(w) / w, mode="valid")


def plot_training_curves(curves: Sequence[tuple[str, TrainingCurve]], path: Path, window: int = 50) -> Path:
    """Training loss and gradient norm (running means over `window` steps) and the learning rate
    against the optimiser step, one line per named curve (`training_curve`): replicates and
    schedules of one recipe side by side, to see where their held-out scores part (a spike, a
    plateau, the schedule)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if window < 1:
        raise ValueError(f"window {window}: expected a number of steps >= 1")
    fig, (loss_ax, norm_ax, lr_ax) = plt.subplots(1, 3, figsize=(15, 3.8))
    any_norm = False
    for name, curve in curves:
        loss_ax.plot(*_running_mean(curve.steps, curve.loss, window), label=name, linewidth=1.2)
        if np.isfinite(curve.grad_norm).all():
            norm_ax.plot(*_running_mean(curve.steps, curve.grad_norm, window), label=name, linewidth=1.2)
            any_norm = True
        lr_ax.plot(curve.steps, curve.lora_lr, label=name, linewidth=1.2)
    loss_ax.set_title(f"training loss (running mean of {window} steps)")
    norm_ax.set_title("gradient norm before clipping (same mean)")
    if not any_norm:
        norm_ax.text(0.5, 0.5, "not logged by these runs", ha="center", va="center", transform=norm_ax.transAxes)
    lr_ax.set_title("LoRA learning rate")
    for ax in (loss_ax, norm_ax, lr_ax):
        ax.set_xlabel("optimiser step")
        ax.grid(alpha=0.3)
    loss_ax.legend(fontsize=7)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path
