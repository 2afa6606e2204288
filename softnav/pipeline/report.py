"""The report of `softnav reproduce`: every number recomputed from the per-episode result lines.

Writes `OUT/README.md` with the OVON table, the representation-gap ablation, the paired-bootstrap
significance table (SoftNav vs Text-Hint), token selection, the decision table on held-out SFT
samples, and the figures: per-episode SPL (SoftNav vs Text-Hint), UMAP of raw / projected /
text-serialised entity embeddings with K-means colours, a few trajectories, and per-decision
latency by part; plus the exact configuration, seeds and software versions.
"""

from __future__ import annotations

import importlib.metadata
import json
import platform
from pathlib import Path
from typing import Any

import numpy as np

from softnav.checkpoint_parts import POLICY_DIR
from softnav.evaluate.results import read_results
from softnav.evaluate.stats import paired_bootstrap
from softnav.evaluate.tables import format_p_value, summarize
from softnav.evaluate.variants import BY_NAME, reproduced_trained
from softnav.pipeline.layout import ReproductionSetup
from softnav.sim.task import OBJECT_GOAL

# The paper's tables: which agents make their rows, in the paper's order (labels from the variants).
OVON_ROWS = ("random-frontier", "nearest-frontier", "3d-policy", "text-hint", "rich-text", "text-hint-lora", "softnav")
ABLATION_ROWS = tuple((name, BY_NAME[name].label) for name in ("text-hint", "rich-text", "text-hint-lora", "softnav"))
SELECTION_ROWS = (("softnav", "all"), ("softnav-select-32", "32"), ("softnav-select-96", "96"))
SPLIT_NAMES = {name: OBJECT_GOAL.split(name).label for name in OBJECT_GOAL.eval_splits}
# The paper's zero-shot transfer (HM3D; its GOAT-Bench and SG3D tables), shown beside the rows measured here
PAPER_TRANSFER = (
    "The paper (HM3D): SoftNav zero-shot on GOAT-Bench SR / SPL 67.2 / 29.0, 63.2 / 25.8, 64.2 / 24.7 on"
    " val_seen, val_seen_synonyms, val_unseen (MTU3D 52.2 / 30.5, 48.4 / 30.3, 47.2 / 27.7); on SG3D"
    " s-SR / t-SR / SPL 47.2 / 16.6 / 14.7 (MTU3D 23.8 / 8.0 / 16.5)."
)
CLUSTERS = 8  # K-means clusters of the UMAP figure and of its agreement numbers (C5)
PACKAGES = ("softnav", "torch", "transformers", "peft", "accelerate", "numpy", "scipy", "embreex", "scikit-fmm")


def _lines(rep: ReproductionSetup, agent: str, split: str) -> list[dict[str, Any]]:
    path = rep.results_file(agent, split)
    return read_results(path) if path.exists() else []


def _sr_spl(lines: list[dict[str, Any]]) -> str:
    if not lines:
        return "– | –"
    row = summarize(lines, by=())[0]
    return f"{100 * row.sr:.1f} | {100 * row.spl:.1f}"


def _split_table(rep: ReproductionSetup, rows: tuple[tuple[str, str], ...], first: str) -> list[str]:
    head = f"| {first} | " + " | ".join(f"{SPLIT_NAMES[s]} SR | SPL" for s in SPLIT_NAMES) + " |"
    out = [head, "|---|" + "---:|---:|" * len(SPLIT_NAMES)]
    for agent, label in rows:
        out.append(f"| {label} | " + " | ".join(_sr_spl(_lines(rep, agent, s)) for s in SPLIT_NAMES) + " |")
    return out


def _significance(rep: ReproductionSetup, a: str, b: str) -> list[str]:
    out = [
        "| Split | Metric | Δ (B−A) | 95% CI | p (B>A) | n | both / only A / only B |",
        "|---|---|---:|---|---:|---:|---|",
    ]
    for split in SPLIT_NAMES:
        la, lb = _lines(rep, a, split), _lines(rep, b, split)
        if not la or not lb:
            continue
        comp = paired_bootstrap(la, lb, seed=rep.cfg.seed, label_a=a, label_b=b).to_json()
        for metric in ("sr", "spl"):
            m = comp[metric]
            out.append(
                f"| {SPLIT_NAMES[split]} | Δ{metric.upper()} | {m['delta']:+.3f} | [{m['delta_ci'][0]:.3f},"
                f" {m['delta_ci'][1]:.3f}] | {format_p_value(m['p_value'])} | {comp['n']} |"
                f" {comp['shared_successes']} / {comp['only_a']} / {comp['only_b']} |"
            )
    return out


def _multigoal_section(rep: ReproductionSetup) -> list[str]:
    """The transfer's tables (GOAT, SG3D) and SoftNav against each baseline, paired by episode."""
    from softnav.evaluate.multigoal_tables import compare_multigoal, multigoal_table
    from softnav.sim.task import task_named

    tasks = tuple(rep.cfg.reproduce.tasks)
    runs = {
        (task, agent, split): read_results(path)
        for task in tasks
        for agent in ("softnav", "3d-policy", "nearest-frontier")
        for split in task_named(task).eval_splits
        if (path := rep.results_file(agent, split, task)).exists()
    }
    if not runs:
        return []
    encoders = (
        "each task's scene encoder is trained on that task's train split (`reproduce.task_encoders`,"
        " as the paper trains PQ3D for each benchmark); SoftNav reads it under its OVON projector, LoRA and LM"
        if rep.cfg.reproduce.task_encoders
        else "the scene encoder is the OVON-trained one"
    )
    out = [
        "## Multi-goal transfer: GOAT and SG3D, zero-shot (rates in %)",
        "",
        f"SoftNav is the policy trained on OVON alone; {encoders} (docs/deviations.md §16). GOAT: SR and SPL"
        " over every sub-task, task SR, partial success, and SR / SPL per goal type (sub-tasks); SG3D: s-SR,"
        " t-SR and SPL per step.",
        "",
        multigoal_table([line for lines in runs.values() for line in lines]),
        "",
        PAPER_TRANSFER,
        "",
        "| Task | Split | B vs A | ΔSR (partial) | p | ΔSPL | p | Δtask SR | p | n |",
        "|---|---|---|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for (task, agent, split), lines in runs.items():
        soft = runs.get((task, "softnav", split))
        if agent == "softnav" or not soft or {r["episode_id"] for r in soft} != {r["episode_id"] for r in lines}:
            continue
        m = compare_multigoal(lines, soft, seed=rep.cfg.seed, label_a=agent, label_b="softnav").to_json()
        cells = [f"{m[k]['delta']:+.3f} | {format_p_value(m[k]['p_value'])}" for k in ("sr", "spl", "task_success")]
        out.append(f"| {task} | {split} | softnav vs {agent} | " + " | ".join(cells) + f" | {m['n']} |")
    return out


def _decision_table(rep: ReproductionSetup) -> list[str]:

    out = [
        "| Variant | held-out samples | parse rate | nearest entity = teacher's | coord. error mean (m) | median (m) |",
        "|---|---:|---:|---:|---:|---:|",
    ]
    for agent in (v.name for v in reproduced_trained()):
        path = rep.checkpoint(agent) / POLICY_DIR / "final" / "eval.json"
        if not path.exists():
            continue
        val = json.loads(path.read_text())
        val = val.get("val", val)

        def num(key: str, pct: bool = False, val: dict = val) -> str:
            value = val.get(key)
            return "–" if value is None else (f"{100 * value:.1f}%" if pct else f"{value:.2f}")

        out.append(
            f"| {agent} | {val.get('n', 0)} | {num('parse_rate', True)} | {num('nearest_entity_is_target', True)} |"
            f" {num('coordinate_error_mean')} | {num('coordinate_error_median')} |"
        )
    return out


def _versions() -> list[str]:
    out = [f"- python {platform.python_version()} on {platform.platform()}"]
    for name in PACKAGES:
        try:
            out.append(f"- {name} {importlib.metadata.version(name)}")
        except importlib.metadata.PackageNotFoundError:
            out.append(f"- {name}: not installed")
    return out


def _per_episode_figures(rep: ReproductionSetup) -> list[str]:
    from softnav.evaluate.figures import plot_per_episode_spl

    out = []
    for split in ("val_seen", "val_unseen"):
        a, b = _lines(rep, "text-hint", split), _lines(rep, "softnav", split)
        if not a or not b:
            continue
        name = f"per_episode_spl_{split}.png"
        plot_per_episode_spl(a, b, rep.out / name, label_a="Text-Hint", label_b="SoftNav", title=SPLIT_NAMES[split])
        out.append(f"![per-episode SPL, {split}]({name})")
    return out


def _umap_figure(rep: ReproductionSetup) -> list[str]:
    """UMAP of the entity embeddings: raw, through SoftNav's projector, and as Text-Hint text."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import umap

    from softnav.evaluate.cluster_agreement import cluster_agreement, entity_representations
    from softnav.teacher.sft_samples import load_sft_samples

    policy_dir = rep.checkpoint("softnav") / POLICY_DIR / "final"
    if not policy_dir.exists():
        return []
    samples = load_sft_samples(rep.sft_samples_dir)[:200]
    views = entity_representations(policy_dir, samples)
    raw, projected, serialised = views["raw"], views["projected"], views["serialised"]
    colours, agreement = cluster_agreement(
        raw, {"projected": projected, "serialised": serialised}, k=CLUSTERS, seed=rep.cfg.seed
    )
    fig, axes = plt.subplots(1, 3, figsize=(13, 4.4))
    for ax, (title, data) in zip(axes, (("raw scene tokens", raw), ("projected (SoftNav)", projected),
                                        ("text-serialised (Text-Hint)", serialised)), strict=True):  # fmt: skip
        # seeded, hence one job; the layout pinned so a umap-learn upgrade does not silently change the figure
        projection = umap.UMAP(
            n_neighbors=15, min_dist=0.1, random_state=rep.cfg.seed, n_jobs=1, compatibility_layout=True
        )
        xy = projection.fit_transform(data)
        ax.scatter(xy[:, 0], xy[:, 1], c=colours, cmap="tab10", s=4)
        ax.set_title(f"{title}, {data.shape[1]}-d")
        ax.set_xticks([])
        ax.set_yticks([])
    fig.suptitle(f"UMAP of entity embeddings; colours: K-means (k = {CLUSTERS}) on the raw embeddings")
    fig.tight_layout()
    fig.savefig(rep.out / "umap_embeddings.png", dpi=110)
    plt.close(fig)
    return [
        "![UMAP of entity embeddings](umap_embeddings.png)",
        "",
        f"Cluster agreement with the raw scene tokens (K-means, k = {CLUSTERS}, on {len(raw)} entities of"
        f" {len(samples)} SFT samples; adjusted Rand index, 1 = the same clusters, 0 = unrelated):"
        f" projected (SoftNav) **{agreement['projected']:.3f}**, text-serialised (Text-Hint)"
        f" **{agreement['serialised']:.3f}**.",
    ]


def _trajectory_figures(rep: ReproductionSetup) -> list[str]:
    """The SoftNav episodes drawn during the evaluation stage (no episode is run again here)."""
    return [f"![trajectory](trajectories/{p.name})" for p in sorted((rep.out / "trajectories").glob("*.png"))]


def _time_table(stages: dict[str, Any]) -> list[str]:
    """Seconds per stage, and the evaluation's episode time per agent (summed over workers)."""
    out = ["| stage | seconds |", "|---|---:|", *[f"| {n} | {i['seconds']:.0f} |" for n, i in stages.items()]]
    per_split = (stages.get("eval") or {}).get("detail") or {}
    if per_split:
        by_agent: dict[str, float] = {}
        for key, info in per_split.items():
            agent = key.split(":")[0]
            by_agent[agent] = by_agent.get(agent, 0.0) + float(info.get("episode_seconds_now", 0.0))
        out += ["", "Evaluation, episode seconds per agent over the three splits (both workers' time added up;"
                " 0 where the lines came from an earlier, resumed run):", "", "| agent | episode seconds |",
                "|---|---:|", *[f"| {a} | {s:.0f} |" for a, s in by_agent.items()]]  # fmt: skip
    return out


def _latency_figure(rep: ReproductionSetup) -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from softnav.config import load_config
    from softnav.evaluate.checkpoints import build_softnav_agent
    from softnav.policy.protocol import run_decision_agent
    from softnav.sim.benchmark import load_episodes
    from softnav.sim.env import make_env

    checkpoint = rep.checkpoint("softnav")
    if not (checkpoint / POLICY_DIR).exists():
        return []
    cfg = load_config(rep.preset, rep.overrides, seed=rep.cfg.seed)
    agent = build_softnav_agent("softnav", cfg, str(checkpoint))
    env = make_env(cfg.sim, rep.data_dir)
    run_decision_agent(env, agent, load_episodes(rep.data_dir, "val_seen")[0], cfg.protocol, cfg.mapping,
                       camera_height=cfg.sim.camera_height)  # fmt: skip
    parts = ("visual", "encoder", "projector", "injection", "lm_prefill", "lm_decode", "snap")
    means = {p: 1000 * float(np.mean([getattr(t, p) for t in agent.timings])) for p in parts}
    fig, ax = plt.subplots(figsize=(7, 3.2))
    ax.barh(list(means), list(means.values()), color="tab:red")
    ax.set_xlabel("ms per decision (mean over one episode's decisions, this CPU)")
    ax.invert_yaxis()
    fig.tight_layout()
    fig.savefig(rep.out / "latency.png", dpi=110)
    plt.close(fig)
    (rep.out / "latency.json").write_text(json.dumps({"decisions": len(agent.timings), "ms": means}, indent=2))
    return ["![per-decision latency](latency.png)", "", "| part | ms |", "|---|---:|"] + [
        f"| {p} | {v:.2f} |" for p, v in means.items()
    ]


def write_report(rep: ReproductionSetup) -> Path:
    stages = json.loads((rep.out / "stages.json").read_text())
    lines = [
        f"# SoftNav reproduction on the embedded benchmark (preset `{rep.preset}`, seed {rep.cfg.seed})",
        "",
        f"{rep.episodes} episodes per split and agent. Every number below is recomputed from the result lines"
        " in `results/<agent>/<split>.jsonl`.",
        "",
        "## OVON table (SR, SPL in %)",
        "",
        *_split_table(rep, tuple((a, a) for a in OVON_ROWS), "Agent"),
        "",
        "`random-frontier` and `nearest-frontier` recognise goals with the same trained encoder as `3d-policy`.",
        "",
        "## Representation-gap ablation (same encoder and LM; only the interface differs)",
        "",
        *_split_table(rep, ABLATION_ROWS, "Input to the LM"),
        "",
        "## Significance: SoftNav (B) vs Text-Hint (A), paired bootstrap, 10,000 resamples",
        "",
        *_significance(rep, "text-hint", "softnav"),
        "",
        "Text-Hint + LoRA (A) vs SoftNav (B), the same LoRA training on text (C1: LoRA alone does not close the gap):",
        "",
        *_significance(rep, "text-hint-lora", "softnav"),
        "",
        "Rich-Text (A) vs SoftNav (B):",
        "",
        *_significance(rep, "rich-text", "softnav"),
        "",
        "3d-policy, the teacher (A), vs SoftNav, its student (B) (C3: the student beats its teacher):",
        "",
        *_significance(rep, "3d-policy", "softnav"),
        "",
        *_multigoal_section(rep),
        "",
        "## Token selection (val_seen)",
        "",
        "| Variant | K | SR | SPL |",
        "|---|---:|---:|---:|",
        *[f"| {a} | {k} | {_sr_spl(_lines(rep, a, 'val_seen'))} |" for a, k in SELECTION_ROWS],
        "",
        "## Decisions on held-out SFT samples (train homes held out by scene)",
        "",
        *_decision_table(rep),
        "",
        "## Figures",
        "",
        *_per_episode_figures(rep),
        "",
        *_umap_figure(rep),
        "",
        *_trajectory_figures(rep),
        "",
        *_latency_figure(rep),
        "",
        "## Where the time went",
        "",
        *_time_table(stages),
        "",
        "## Configuration, seeds and software",
        "",
        f"- preset `{rep.preset}`, overrides {rep.overrides or 'none'}, seed {rep.cfg.seed};"
        " the full configuration is in `config.json`",
        *_versions(),
    ]
    path = rep.out / "README.md"
    path.write_text("\n".join(lines) + "\n")
    return path
