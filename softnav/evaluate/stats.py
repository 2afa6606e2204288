"""Paired bootstrap between two runs over the same episodes (the paper's Table "significance").

Episodes are paired by `episode_id`; each resample draws episodes with replacement and takes
both runs' values for the drawn episodes, so the spread of B−A reflects only how the runs
differ, not how hard the episodes are. The one-sided p-value for H1: B > A is

    p = (1 + #{resamples with delta* <= 0}) / (resamples + 1)

The +1 counts the observed data as one of the resamples (Davison & Hinkley 1997; North et al.
2002): a finite bootstrap can never show p = 0, and the smallest reportable p is 1/(R+1),
which is what "p < 0.0001" means with R = 10,000. Identical runs give delta* = 0 everywhere,
hence p = 1.
"""

from __future__ import annotations

import math
import os
import warnings
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
from scipy import stats as scipy_stats

from softnav.errors import SoftNavError
from softnav.evaluate.results import read_results_file, select

# Metric name -> result field; any other name is read from the field of the same name.
METRIC_FIELDS = {"sr": "success"}
# fields that say which episode a line is: two lines under one id must agree on them to be paired
EPISODE_FIELDS = ("scene_id", "object_category", "geodesic_distance")
_GEODESIC_TOLERANCE = 1e-3  # metres; both runs store the episode's own value (4 decimals)
# A resampled delta this close to 0 is a tie (counts as <= 0): float sums of ±x need not cancel exactly.
_TIES = 1e-12
P_VALUE_DEFINITION = "(1 + #{delta* <= 0}) / (resamples + 1), one-sided, H1: B > A"


class PairingError(SoftNavError, ValueError):
    """Two runs do not cover the same episodes, so they cannot be paired."""


@dataclass(frozen=True)
class MetricComparison:
    """One metric of a paired comparison; CIs are (low, high) at the comparison's confidence."""

    mean_a: float
    mean_b: float
    ci_a: tuple[float, float]
    ci_b: tuple[float, float]
    delta: float
    delta_ci: tuple[float, float]
    p_value: float


@dataclass(frozen=True)
class Comparison:
    """A paired bootstrap of run B against run A over `n` shared episodes."""

    metrics: dict[str, MetricComparison]
    n: int
    shared_successes: int
    only_a: int
    only_b: int
    neither: int
    label_a: str
    label_b: str
    resamples: int
    seed: int
    confidence: float
    p_value_definition: str = field(default=P_VALUE_DEFINITION)

    def to_json(self) -> dict[str, Any]:
        """{"sr": {...}, "spl": {...}, "n", "shared_successes", "only_a", "only_b", ...}."""
        out: dict[str, Any] = {}
        for name, metric in self.metrics.items():
            item = asdict(metric)
            for key in ("ci_a", "ci_b", "delta_ci"):
                item[key] = list(item[key])
            out[name] = item
        out.update(
            n=self.n,
            shared_successes=self.shared_successes,
            only_a=self.only_a,
            only_b=self.only_b,
            neither=self.neither,
            label_a=self.label_a,
            label_b=self.label_b,
            resamples=self.resamples,
            seed=self.seed,
            confidence=self.confidence,
            p_value_definition=self.p_value_definition,
        )
        return out


def metric_field(metric: str) -> str:
    return METRIC_FIELDS.get(metric, metric)


def pair_records(
    a_records: Sequence[Mapping[str, Any]],
    b_records: Sequence[Mapping[str, Any]],
    label_a: str = "A",
    label_b: str = "B",
) -> tuple[list[str], list[Mapping[str, Any]], list[Mapping[str, Any]]]:
    """Sorted shared episode ids and the two runs' records in that order.

    Raises `PairingError` naming the ids each run lacks, or an id a run lists twice.
    """
    by_id = []
    splits = {str(r.get("split")) for records in (a_records, b_records) for r in records}
    for label, records in ((label_a, a_records), (label_b, b_records)):
        index: dict[str, Mapping[str, Any]] = {}
        for record in records:
            # an episode is one split's (pooled OVON splits reuse scene:id), so pooled files pair
            # by split and id; a single split keeps its plain ids
            episode_id = record["episode_id"] if len(splits) == 1 else f"{record.get('split')}/{record['episode_id']}"
            if episode_id in index:
                raise PairingError(f"{label} holds episode {episode_id!r} twice")
            index[episode_id] = record
        by_id.append(index)
    ids_a, ids_b = set(by_id[0]), set(by_id[1])
    if ids_a != ids_b:

        def listing(ids: set[str]) -> str:
            shown = sorted(ids)[:10]
            more = f" and {len(ids) - len(shown)} more" if len(ids) > len(shown) else ""
            return f"{shown}{more}"

        parts = []
        if ids_a - ids_b:
            parts.append(f"{len(ids_a - ids_b)} episode(s) missing from {label_b}: {listing(ids_a - ids_b)}")
        if ids_b - ids_a:
            parts.append(f"{len(ids_b - ids_a)} episode(s) missing from {label_a}: {listing(ids_b - ids_a)}")
        raise PairingError("runs do not cover the same episodes; " + "; ".join(parts))
    if not ids_a:
        raise PairingError(f"{label_a} and {label_b} hold no episodes to compare")
    ids = sorted(ids_a)
    for episode_id in ids:
        _check_same_episode(episode_id, by_id[0][episode_id], by_id[1][episode_id], label_a, label_b)
    return ids, [by_id[0][i] for i in ids], [by_id[1][i] for i in ids]


def _check_same_episode(
    episode_id: str, a: Mapping[str, Any], b: Mapping[str, Any], label_a: str, label_b: str
) -> None:
    """Refuse a pair whose lines share an id but not an episode (another benchmark or seed)."""
    for name in EPISODE_FIELDS:
        x, y = a.get(name), b.get(name)
        same = (
            abs(x - y) <= _GEODESIC_TOLERANCE
            if name == "geodesic_distance" and isinstance(x, (int, float)) and isinstance(y, (int, float))
            else x == y
        )
        if not same:
            raise PairingError(
                f"episode {episode_id!r} is another episode in {label_b} than in {label_a} ({name} {y!r} vs {x!r}):"
                " the files share ids but not episodes (another benchmark or seed); compare runs on the same episodes"
            )


def _values(records: Sequence[Mapping[str, Any]], metric: str, label: str) -> np.ndarray:
    name = metric_field(metric)
    out = np.empty(len(records), dtype=np.float64)
    for i, record in enumerate(records):
        value = record.get(name)
        if isinstance(value, bool):
            value = float(value)
        if value is None:
            raise ValueError(
                f"{label} episode {record.get('episode_id')!r}: metric {metric!r} (field {name!r}) is null: that"
                " run did not record it, so it cannot be compared on it"
            )
        if not isinstance(value, (int, float)) or not math.isfinite(value):
            raise ValueError(
                f"{label} episode {record.get('episode_id')!r}: metric {metric!r} (field {name!r}) must be a finite"
                f" number, got {value!r}"
            )
        out[i] = value
    return out


def mean_ci(values: np.ndarray, resamples: int, confidence: float, seed: int) -> tuple[float, float]:
    """Bootstrap CI of a mean (scipy's BCa); a constant sample has the point interval."""
    values = np.asarray(values, dtype=np.float64)
    if values.size < 2 or np.all(values == values[0]):
        return float(values[0]), float(values[0])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", category=scipy_stats.DegenerateDataWarning)
        result = scipy_stats.bootstrap(
            (values,),
            np.mean,
            n_resamples=resamples,
            confidence_level=confidence,
            method="BCa",
            random_state=np.random.default_rng(seed),
            batch=max(1, min(resamples, 2_000_000 // max(values.size, 1))),
        )
    low, high = float(result.confidence_interval.low), float(result.confidence_interval.high)
    if not (math.isfinite(low) and math.isfinite(high)):  # BCa can fail on tiny, lumpy samples
        means = values[np.random.default_rng(seed).integers(0, values.size, (resamples, values.size))].mean(axis=1)
        low, high = (float(q) for q in np.quantile(means, [(1 - confidence) / 2, (1 + confidence) / 2]))
    return low, high


def _check_resamples(resamples: Any) -> None:
    if not isinstance(resamples, int) or resamples < 100:
        raise ValueError(f"resamples must be an integer >= 100, got {resamples!r}")


def _resample_chunks(n: int, resamples: int, rng: np.random.Generator) -> Iterator[tuple[slice, np.ndarray]]:
    """`resamples` resamples of n indices with replacement, drawn in chunks to bound memory: each
    chunk's rows of the output, and its (rows, n) indices."""
    chunk = max(1, 4_000_000 // n)
    for start in range(0, resamples, chunk):
        stop = min(resamples, start + chunk)
        yield slice(start, stop), rng.integers(0, n, size=(stop - start, n))


def _resampled_sums(values: Sequence[np.ndarray], resamples: int, rng: np.random.Generator) -> list[np.ndarray]:
    """Each array's sum over `resamples` resamples of its indices with replacement (the same
    indices for every array: the pairing)."""
    out = [np.empty(resamples, dtype=np.float64) for _ in values]
    for rows, index in _resample_chunks(values[0].size, resamples, rng):
        for v, o in zip(values, out, strict=True):
            o[rows] = v[index].sum(axis=1)
    return out


def _paired_resample_deltas(a: np.ndarray, b: np.ndarray, resamples: int, rng: np.random.Generator) -> np.ndarray:
    """mean(b*) − mean(a*) for `resamples` paired resamples."""
    return _resampled_sums([b - a], resamples, rng)[0] / a.size


def paired_bootstrap(
    a_records: Sequence[Mapping[str, Any]],
    b_records: Sequence[Mapping[str, Any]],
    metrics: Sequence[str] = ("sr", "spl"),
    resamples: int = 10_000,
    seed: int = 0,
    confidence: float = 0.95,
    label_a: str = "A",
    label_b: str = "B",
) -> Comparison:
    """Paired bootstrap of run B against run A for each metric ("sr" is `success`; others are fields).

    Every metric uses the same resampled episode indices, so their CIs are jointly consistent.
    """
    _check_resamples(resamples)
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence must lie in (0, 1), got {confidence!r}")
    if not metrics:
        raise ValueError("metrics must name at least one metric, e.g. ('sr', 'spl')")
    _, recs_a, recs_b = pair_records(a_records, b_records, label_a, label_b)
    tail = (1.0 - confidence) / 2.0
    results: dict[str, MetricComparison] = {}
    for k, metric in enumerate(metrics):
        a = _values(recs_a, metric, label_a)
        b = _values(recs_b, metric, label_b)
        # One generator per comparison seed: the same seed draws the same episode indices per metric.
        deltas = _paired_resample_deltas(a, b, resamples, np.random.default_rng(seed))
        low, high = np.quantile(deltas, [tail, 1.0 - tail])
        results[metric] = MetricComparison(
            mean_a=float(a.mean()),
            mean_b=float(b.mean()),
            # Same seed for both runs: the same episodes are drawn, so identical runs get identical CIs.
            ci_a=mean_ci(a, resamples, confidence, seed + 1 + k),
            ci_b=mean_ci(b, resamples, confidence, seed + 1 + k),
            delta=float(b.mean() - a.mean()),
            delta_ci=(float(low), float(high)),
            p_value=float((1 + np.count_nonzero(deltas <= _TIES)) / (resamples + 1)),
        )
    success_a = _values(recs_a, "sr", label_a) > 0.5
    success_b = _values(recs_b, "sr", label_b) > 0.5
    return Comparison(
        metrics=results,
        n=len(recs_a),
        shared_successes=int(np.sum(success_a & success_b)),
        only_a=int(np.sum(success_a & ~success_b)),
        only_b=int(np.sum(~success_a & success_b)),
        neither=int(np.sum(~success_a & ~success_b)),
        label_a=label_a,
        label_b=label_b,
        resamples=resamples,
        seed=seed,
        confidence=confidence,
    )


@dataclass(frozen=True)
class RatioComparison:
    """A paired cluster bootstrap of a rate (a ratio of sums) of run B against run A."""

    rate_a: float
    rate_b: float
    delta: float  # rate_b - rate_a
    delta_ci: tuple[float, float]
    p_b_better: float  # one-sided, P_VALUE_DEFINITION
    p_a_better: float  # the other side: (1 + #{delta* >= 0}) / (resamples + 1)
    clusters: int
    trials: int
    resamples: int
    seed: int


def _cluster_counts(
    successes: Mapping[str, Sequence[float]], trials: Sequence[float]
) -> tuple[list[np.ndarray], np.ndarray]:
    """Per-cluster success and trial counts as float arrays, refused unless they are 1-D, of one
    length, 0 <= successes <= trials in every cluster, and some cluster holds a trial."""
    arrays = [np.asarray(x, dtype=np.float64) for x in successes.values()]
    n = np.asarray(trials, dtype=np.float64)
    if not all(x.ndim == 1 and x.size == n.size for x in arrays) or n.ndim != 1:
        names = ", ".join(successes)
        shapes = ", ".join(str(x.shape) for x in (*arrays, n))
        raise ValueError(f"{names} and trials: expected 1-D arrays of one length, got shapes {shapes}")
    if np.any(n < 0) or any(np.any(x < 0) or np.any(x > n) for x in arrays):
        raise ValueError("successes and trials: expected 0 <= successes <= trials in every cluster")
    if n.sum() == 0:
        raise ValueError("trials: no cluster holds a trial")
    return arrays, n


def cluster_ratio_ci(
    successes: Sequence[float], trials: Sequence[float], resamples: int = 10_000, seed: int = 0,
    confidence: float = 0.95,
) -> tuple[float, float]:  # fmt: skip
    """The interval of a success rate pooled over clusters (cluster i holds `trials[i]` trials, of
    which `successes[i]` succeeded), resampling clusters whole: one policy's share of decisions
    when the decisions of one episode are not independent (`paired_ratio_bootstrap` pairs two)."""
    (hits,), n = _cluster_counts({"successes": successes}, trials)
    _check_resamples(resamples)
    gained, held = _resampled_sums([hits, n], resamples, np.random.default_rng(seed))
    tail = (1.0 - confidence) / 2.0
    low, high = np.quantile(gained / np.maximum(held, 1.0), [tail, 1.0 - tail])
    return float(low), float(high)


def paired_ratio_bootstrap(
    successes_a: Sequence[float],
    successes_b: Sequence[float],
    trials: Sequence[float],
    resamples: int = 10_000,
    seed: int = 0,
    confidence: float = 0.95,
) -> RatioComparison:
    """Paired bootstrap of a success rate pooled over clusters: cluster i (an episode) holds
    `trials[i]` trials (its sub-tasks of one goal type), of which A and B each succeeded on some.
    Clusters are resampled whole, since the trials of one lifelong episode share a map and are not
    independent, and each resample's rate is its sums' ratio (an episode with more trials weighs more),
    unlike `paired_bootstrap`, which averages one value per episode."""
    (a, b), n = _cluster_counts({"successes_a": successes_a, "successes_b": successes_b}, trials)
    _check_resamples(resamples)
    gained, held = _resampled_sums([b - a, n], resamples, np.random.default_rng(seed))
    deltas = gained / np.maximum(held, 1.0)
    tail = (1.0 - confidence) / 2.0
    low, high = np.quantile(deltas, [tail, 1.0 - tail])
    total = float(n.sum())
    return RatioComparison(
        rate_a=float(a.sum() / total),
        rate_b=float(b.sum() / total),
        delta=float((b.sum() - a.sum()) / total),
        delta_ci=(float(low), float(high)),
        p_b_better=float((1 + np.count_nonzero(deltas <= _TIES)) / (resamples + 1)),
        p_a_better=float((1 + np.count_nonzero(deltas >= -_TIES)) / (resamples + 1)),
        clusters=int(a.size),
        trials=int(total),
        resamples=resamples,
        seed=seed,
    )


@dataclass(frozen=True)
class MedianComparison:
    """A paired bootstrap of the median of a per-item quantity (e.g. an error) of run B against run A."""

    median_a: float
    median_b: float
    delta: float  # median_b - median_a
    delta_ci: tuple[float, float]
    p_b_lower: float  # one-sided, H1: B's median is lower: (1 + #{delta* >= 0}) / (resamples + 1)
    n: int
    resamples: int
    seed: int


def paired_median_bootstrap(
    values_a: Sequence[float],
    values_b: Sequence[float],
    resamples: int = 10_000,
    seed: int = 0,
    confidence: float = 0.95,
) -> MedianComparison:
    """Paired bootstrap of median(B) − median(A) over items resampled together: for a quantity
    where lower is better and whose median, not mean, is the reported figure (the learning study's
    coordinate error, whose mean a few far-off answers dominate)."""
    a, b = (np.asarray(x, dtype=np.float64) for x in (values_a, values_b))
    if not (a.ndim == b.ndim == 1 and a.size == b.size and a.size > 0):
        raise ValueError(
            f"values_a and values_b: expected two non-empty 1-D arrays of one length, got {a.shape}, {b.shape}"
        )
    if not (np.all(np.isfinite(a)) and np.all(np.isfinite(b))):
        raise ValueError("values_a and values_b: expected finite numbers")
    _check_resamples(resamples)
    deltas = np.empty(resamples, dtype=np.float64)
    for rows, index in _resample_chunks(a.size, resamples, np.random.default_rng(seed)):
        deltas[rows] = np.median(b[index], axis=1) - np.median(a[index], axis=1)
    tail = (1.0 - confidence) / 2.0
    low, high = np.quantile(deltas, [tail, 1.0 - tail])
    return MedianComparison(
        median_a=float(np.median(a)),
        median_b=float(np.median(b)),
        delta=float(np.median(b) - np.median(a)),
        delta_ci=(float(low), float(high)),
        p_b_lower=float((1 + np.count_nonzero(deltas >= -_TIES)) / (resamples + 1)),
        n=int(a.size),
        resamples=resamples,
        seed=seed,
    )


def compare_files(
    path_a: str | os.PathLike[str],
    path_b: str | os.PathLike[str],
    split: str | None = None,
    metrics: Sequence[str] = ("sr", "spl"),
    resamples: int = 10_000,
    seed: int = 0,
    confidence: float = 0.95,
    label_a: str | None = None,
    label_b: str | None = None,
    prepare: Callable[[Mapping[str, Any]], Mapping[str, Any]] | None = None,
) -> Comparison:
    """`paired_bootstrap` of two results files (optionally one split); labels default to the paths;
    `prepare` maps each line first (a multi-goal line to its episode scores).

    Files whose headers name different benchmarks are refused: their episodes differ even where
    their ids agree."""
    file_a, file_b = read_results_file(path_a), read_results_file(path_b)
    run_a, run_b = file_a.identity, file_b.identity
    if run_a is not None and run_b is not None:
        bench_a, bench_b, split_a = run_a["benchmark"], run_b["benchmark"], run_a["split"]
        if bench_a != bench_b and split_a == run_b["split"]:
            raise PairingError(
                f"{path_a} was run on benchmark {bench_a} but {path_b} on {bench_b} ({split_a}): their episodes"
                " differ even where their ids agree; compare runs on the same benchmark"
            )
    a = select(file_a.records, split=split)
    b = select(file_b.records, split=split)
    if prepare is not None:
        a, b = [prepare(r) for r in a], [prepare(r) for r in b]
    return paired_bootstrap(
        a,
        b,
        metrics=metrics,
        resamples=resamples,
        seed=seed,
        confidence=confidence,
        label_a=label_a or str(path_a),
        label_b=label_b or str(path_b),
    )
