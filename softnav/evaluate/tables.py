"""Tables from result lines: SR / SPL / SoftSPL per agent and split, and paired comparisons.

Every number is recomputed here from the lines (docs/architecture.md §4). Rates print as percentages with
one decimal, as in the paper; differences of rates as percentage points.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from softnav.checkpoint_parts import ENCODER_DIR
from softnav.evaluate.config import EvalConfig
from softnav.evaluate.stats import Comparison, metric_field
from softnav.policy.config import DecisionConfig
from softnav.sim.task import OBJECT_GOAL

# Splits in the task's order; any other split follows, alphabetically.
SPLIT_ORDER = OBJECT_GOAL.split_names
RATE_METRICS = frozenset({"sr", "success", "spl", "soft_spl", "task_success"})
_GROUP_KEYS = ("agent", "split")
_FORMATS = ("markdown", "text")
# recognition an agent has by default is not named in its row: the frontier baselines' ground
# truth, the 3d-policy's own heads; any other (`eval.recogniser=encoder`) is
_OWN_RECOGNISERS = frozenset({"ground-truth", "encoder-heads"})


@dataclass(frozen=True)
class SummaryRow:
    """Means over one group's episodes, as fractions in [0, 1]."""

    agent: str
    split: str
    episodes: int
    sr: float
    spl: float | None  # None: some line of the group does not know it (an imported run's soft_spl)
    soft_spl: float | None


def split_rank(split: str) -> tuple[int, str]:
    return (SPLIT_ORDER.index(split), "") if split in SPLIT_ORDER else (len(SPLIT_ORDER), split)


_PAPER_GUARDRAIL = DecisionConfig().ratio  # every LM line before its ratio was recorded ran with it
_RULE_KEYS = ("recogniser_threshold", "naming_threshold", "exhausted", "reserve_steps", "frontier_distance_weight")
_RULE_DEFAULTS = {name: getattr(EvalConfig(), name) for name in _RULE_KEYS}
# a 3d-policy line written before a setting existed ran with this value (MTU3D's rule throughout),
# whatever the default is now
_RULE_BEFORE_KEY = {
    "recogniser_threshold": 0.0,
    "naming_threshold": 0.0,
    "exhausted": "rescue",
    "reserve_steps": 0,
    "frontier_distance_weight": 0.0,
}
# an encoder recogniser's line from before `exhausted` existed rescued in an exhausted home; none
# written before `reserve_steps` had a reserve
_RECOGNISER_BEFORE_KEY = {"exhausted": "rescue", "reserve_steps": 0}


def agent_label(record: Mapping[str, Any]) -> str:
    """The agent's name, plus its recogniser when that is not the default ground truth, plus any
    stop-rule setting or frontier distance weight that is not the default, plus "frontiers only" for
    an LM agent whose answers snap to frontiers only (`decision.snap_to_objects` off), plus the tenths
    rule of an LM agent that did not write the greedy digit after each point (`decision.tenths`) and its
    guardrail when it is not the paper's r = 2 (`decision.ratio`), plus the
    guardrail of a frontier baseline held to SoftNav's (`eval.frontier_guardrail`), plus "image goals
    visual" for an agent that read GOAT's image goals from their image (`eval.image_goals`), plus
    the encoder a SoftNav agent read in place of its checkpoint's (`eval.scene_encoder`).

    A frontier baseline run with the encoder's recognition is a different agent from the same
    baseline with ground truth, and a 3d-policy with another stop rule is another agent: neither
    may be pooled into one row with the default. A line of an encoder agent that predates a
    setting is read with the value it ran with, so a later change of default cannot hide it.
    """
    extra = record.get("extra") or {}
    extra = extra if isinstance(extra, Mapping) else {}
    label = str(record["agent"])
    recogniser = extra.get("recogniser")
    if recogniser and recogniser not in _OWN_RECOGNISERS:
        label += f" ({recogniser} recogniser)"
    if recogniser == "encoder-heads":
        extra = {**_RULE_BEFORE_KEY, **extra}
    elif recogniser == "encoder":
        extra = {**_RECOGNISER_BEFORE_KEY, **extra}
    changed = [_setting(k, extra[k]) for k, v in _RULE_DEFAULTS.items() if k in extra and extra[k] != v]
    if extra.get("snap_to_objects") is False:  # an LM agent whose answers snap to frontiers only
        changed.append("frontiers only")
    if extra.get("tenths", "argmax") != "argmax":  # an LM agent's digit after the point not greedy
        changed.append(f"tenths={extra['tenths']}")
    if extra.get("guardrail_ratio", _PAPER_GUARDRAIL) != _PAPER_GUARDRAIL:  # an LM agent's other guardrail
        changed.append(f"guardrail r={extra['guardrail_ratio']:g}")
    if "frontier_guardrail" in extra:  # a frontier baseline held to SoftNav's guardrail
        changed.append(f"guardrail r={extra['frontier_guardrail']:g}")
    if extra.get("image_goals") == "visual":  # image goals read from the image, not their name
        changed.append("image goals visual")
    if extra.get("scene_encoder"):  # a SoftNav agent on another encoder than its checkpoint's: its directory
        path = Path(str(extra["scene_encoder"]).rstrip("/"))
        changed.append(f"encoder={path.parent.name if path.name == ENCODER_DIR else path.name}")
    return label + (f" [{', '.join(changed)}]" if changed else "")


def _setting(name: str, value: Any) -> str:
    return f"{name}={value:g}" if isinstance(value, (int, float)) else f"{name}={value}"


def count_once(seen: set[tuple[str, ...]], row: tuple[str, ...], episode_id: str, where: str) -> None:
    """Count an episode once in its table row (`row` starts with the agent's label; `where` names
    the rest): seen twice, it is two runs of one agent, which would be pooled into one row."""
    key = (*row, episode_id)
    if key in seen:
        raise ValueError(
            f"episode {episode_id!r} appears twice for agent {row[0]!r} on {where}: are these two runs of one"
            " agent? Table them separately"
        )
    seen.add(key)


def summarize(records: Iterable[Mapping[str, Any]], by: Sequence[str] = _GROUP_KEYS) -> list[SummaryRow]:
    """One row per (agent, split) group; a key left out of `by` is pooled and shown as "all".

    Grouped by both, an episode that appears twice in one group is an error: two runs of the same
    agent would otherwise be averaged into one row with twice the episodes.
    """
    unknown = [key for key in by if key not in _GROUP_KEYS]
    if unknown:
        raise ValueError(f"summarize can group by {list(_GROUP_KEYS)}, got {unknown}")
    groups: dict[tuple[str, str], list[Mapping[str, Any]]] = {}
    seen: set[tuple[str, ...]] = set()
    for record in records:
        values = {"agent": agent_label(record), "split": record["split"]}
        key = tuple(values[k] if k in by else "all" for k in _GROUP_KEYS)
        if len(by) == len(_GROUP_KEYS):
            count_once(seen, key, str(record["episode_id"]), f"split {key[1]!r}")
        groups.setdefault(key, []).append(record)  # type: ignore[arg-type]
    rows = []
    for (agent, split), members in groups.items():
        rows.append(
            SummaryRow(
                agent=agent,
                split=split,
                episodes=len(members),
                sr=float(np.mean([float(r["success"]) for r in members])),
                spl=_mean_if_known(members, "spl"),
                soft_spl=_mean_if_known(members, "soft_spl"),
            )
        )
    return sorted(rows, key=lambda row: (row.agent, split_rank(row.split)))


def _mean_if_known(members: Sequence[Mapping[str, Any]], name: str) -> float | None:
    """The group's mean of a metric, or None when any of its lines leaves the metric null."""
    values = [r.get(name) for r in members]
    return None if any(v is None for v in values) else float(np.mean([float(v) for v in values]))


def render_table(headers: Sequence[str], rows: Sequence[Sequence[str]], fmt: str, right: Sequence[bool]) -> str:
    """A Markdown pipe table or a space-aligned terminal table."""
    if fmt not in _FORMATS:
        raise ValueError(f"fmt must be one of {_FORMATS}, got {fmt!r}")
    widths = [max(len(h), *(len(r[i]) for r in rows)) if rows else len(h) for i, h in enumerate(headers)]

    def cells(values: Sequence[str]) -> list[str]:
        return [v.rjust(w) if r else v.ljust(w) for v, w, r in zip(values, widths, right, strict=True)]

    if fmt == "markdown":
        rule = [("-" * (w - 1) + ":") if r else "-" * w for w, r in zip(widths, right, strict=True)]
        lines = [cells(headers), rule, *(cells(row) for row in rows)]
        return "\n".join("| " + " | ".join(line) + " |" for line in lines)
    lines = [cells(headers), ["-" * w for w in widths], *(cells(row) for row in rows)]
    return "\n".join("  ".join(line).rstrip() for line in lines)


UNKNOWN = "—"  # a metric some line of the group did not record


def percent(value: float | None) -> str:
    return UNKNOWN if value is None else f"{100.0 * value:.1f}"


def summary_table(
    records: Iterable[Mapping[str, Any] | SummaryRow], fmt: str = "markdown", by: Sequence[str] = _GROUP_KEYS
) -> str:
    """SR / SPL / SoftSPL (%) and episode counts per agent and split.

    Takes result lines (summarised here, grouped `by`) or rows `summarize` already made.
    """
    items = list(records)
    if items and all(isinstance(item, SummaryRow) for item in items):
        rows: list[SummaryRow] = items  # type: ignore[assignment]
    elif any(isinstance(item, SummaryRow) for item in items):
        raise TypeError("summary_table takes result lines or SummaryRows, not a mix of both")
    else:
        rows = summarize(items, by=by)  # type: ignore[arg-type]
    if not rows:
        raise ValueError("summary_table needs at least one result line")
    body = [[r.agent, r.split, str(r.episodes), percent(r.sr), percent(r.spl), percent(r.soft_spl)] for r in rows]
    headers = ["Agent", "Split", "Episodes", "SR", "SPL", "SoftSPL"]
    return render_table(headers, body, fmt, right=[False, False, True, True, True, True])


def format_p_value(p: float) -> str:
    """Four decimals, or "<0.0001" (the floor with 10,000 resamples and the +1 correction)."""
    return "<0.0001" if p < 1e-4 else f"{p:.4f}"


def comparison_table(comparison: Comparison, fmt: str = "markdown") -> str:
    """Per metric: both means with their CIs, B−A with its CI, and the one-sided p-value.

    Rates are in %, their differences in percentage points; other metrics in their own units.
    A last line gives the episode count and the success overlap.
    """
    level = f"{round(100 * comparison.confidence)}%"
    headers = [
        "Metric",
        f"A: {comparison.label_a} [{level} CI]",
        f"B: {comparison.label_b} [{level} CI]",
        "Δ (B−A)",
        f"Δ {level} CI",
        "p (B>A)",
    ]
    body = []
    for name, m in comparison.metrics.items():
        rate = name in RATE_METRICS or metric_field(name) in RATE_METRICS
        scale, digits = (100.0, 1) if rate else (1.0, 3)

        def num(value: float, signed: bool = False, scale: float = scale, digits: int = digits) -> str:
            return f"{scale * value:{'+' if signed else ''}.{digits}f}"

        def interval(ci: tuple[float, float], signed: bool = False) -> str:
            return f"[{num(ci[0], signed)}, {num(ci[1], signed)}]"

        body.append(
            [
                name.upper() if name in ("sr", "spl") else name,
                f"{num(m.mean_a)} {interval(m.ci_a)}",
                f"{num(m.mean_b)} {interval(m.ci_b)}",
                num(m.delta, signed=True) + (" pp" if rate else ""),
                interval(m.delta_ci, signed=True),
                format_p_value(m.p_value),
            ]
        )
    table = render_table(headers, body, fmt, right=[False, True, True, True, True, True])
    footer = (
        f"n = {comparison.n} paired episodes; successes: both {comparison.shared_successes},"
        f" only {comparison.label_a} {comparison.only_a}, only {comparison.label_b} {comparison.only_b},"
        f" neither {comparison.neither}; paired bootstrap, {comparison.resamples} resamples, seed {comparison.seed}."
    )
    return f"{table}\n\n{footer}" if fmt == "markdown" else f"{table}\n{footer}"
