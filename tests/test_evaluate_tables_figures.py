"""Tables recompute from lines; figures render and refuse malformed input."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from softnav.evaluate.figures import plot_episode_topdown, plot_per_episode_spl, plot_summary
from softnav.evaluate.stats import PairingError, paired_bootstrap
from softnav.evaluate.tables import comparison_table, format_p_value, summarize, summary_table
from softnav.geometry import MapGrid
from softnav.types import Frontier


def rec(eid: str, agent: str, split: str, success: float, spl: float, soft: float) -> dict:
    return {"episode_id": eid, "agent": agent, "split": split, "success": success, "spl": spl, "soft_spl": soft}


LINES = [
    rec("e1", "softnav", "val_unseen", 1.0, 0.5, 0.6),
    rec("e2", "softnav", "val_unseen", 0.0, 0.0, 0.2),
    rec("e3", "softnav", "val_seen", 1.0, 0.25, 0.3),
    rec("e4", "softnav", "val_seen", 1.0, 0.75, 0.9),
    rec("e5", "softnav", "val_seen", 0.0, 0.0, 0.1),
    rec("e6", "text_hint", "val_seen", 1.0, 0.4, 0.4),
]


def test_summary_recomputes_means_per_agent_and_split() -> None:
    rows = summarize(LINES)
    assert [(r.agent, r.split, r.episodes) for r in rows] == [
        ("softnav", "val_seen", 3),
        ("softnav", "val_unseen", 2),
        ("text_hint", "val_seen", 1),
    ]
    assert rows[0].sr == pytest.approx(2 / 3) and rows[0].spl == pytest.approx(1 / 3)
    assert rows[0].soft_spl == pytest.approx(1.3 / 3)
    pooled = summarize(LINES, by=("agent",))
    assert [(r.split, r.episodes) for r in pooled] == [("all", 5), ("all", 1)]


def test_summary_keeps_recognisers_apart_and_refuses_duplicate_episodes() -> None:
    gt = {**rec("e1", "nearest-frontier", "val_seen", 1.0, 0.5, 0.5), "extra": {"recogniser": "ground-truth"}}
    enc = {
        **rec("e1", "nearest-frontier", "val_seen", 0.0, 0.0, 0.1),
        "extra": {"recogniser": "encoder", "exhausted": "best-object"},
    }
    rows = summarize([gt, enc])
    assert [(r.agent, r.episodes, r.sr) for r in rows] == [
        ("nearest-frontier", 1, 1.0),
        ("nearest-frontier (encoder recogniser)", 1, 0.0),
    ]
    with pytest.raises(ValueError, match="'e1' appears twice for agent 'nearest-frontier' on split 'val_seen'"):
        summarize([gt, gt])
    assert summarize([gt, gt], by=("split",))[0].episodes == 2  # pooling on purpose is allowed
    rule = {
        "recogniser": "encoder-heads",
        "recogniser_threshold": 0.5,
        "naming_threshold": 0.0,
        "exhausted": "best-object",
    }
    default = {**rec("e1", "3d-policy", "val_seen", 1.0, 0.5, 0.5), "extra": rule}
    named = {**rec("e1", "3d-policy", "val_seen", 0.0, 0.0, 0.1), "extra": {**rule, "naming_threshold": 0.5}}
    assert [r.agent for r in summarize([default, named])] == ["3d-policy", "3d-policy [naming_threshold=0.5]"]
    # a line from before the stop rule existed ran MTU3D's rule: never pooled with today's default
    mtu3d = {**rec("e1", "3d-policy", "val_seen", 0.0, 0.0, 0.1), "extra": {"recogniser": "encoder-heads"}}
    assert [r.agent for r in summarize([default, mtu3d])] == [
        "3d-policy",
        "3d-policy [recogniser_threshold=0, exhausted=rescue]",
    ]
    # a line from before `exhausted` existed rescued in an exhausted home, the 3d-policy's and the
    # encoder recogniser's alike; today's default is not named
    before = {**named, "extra": {**rule, "exhausted": None}}
    before["extra"].pop("exhausted")
    assert [r.agent for r in summarize([default, before])] == ["3d-policy", "3d-policy [exhausted=rescue]"]
    enc_before = {**enc, "extra": {"recogniser": "encoder"}}
    assert [r.agent for r in summarize([enc, enc_before])] == [
        "nearest-frontier (encoder recogniser)",
        "nearest-frontier (encoder recogniser) [exhausted=rescue]",
    ]
    assert summarize([gt])[0].agent == "nearest-frontier"  # ground truth has no such setting
    # an LM agent whose stops are the encoder's (decision.encoder_stop) and whose answers snap to
    # frontiers only is neither the LM-stopping agent nor the encoder stop alone
    lm = rec("e1", "softnav", "val_seen", 0.0, 0.0, 0.1)
    ruled = {**lm, "extra": {**enc["extra"], "snap_to_objects": True}}
    frontiers = {**lm, "extra": {**enc["extra"], "snap_to_objects": False}}
    # greedy tenths, as every line before the setting existed, is not named; the mean rule is
    greedy = {**frontiers, "extra": {**frontiers["extra"], "tenths": "argmax"}}
    mean = {**lm, "episode_id": "e2", "extra": {**frontiers["extra"], "tenths": "mean"}}
    # the paper's guardrail (every line before the ratio was recorded) is not named; another is
    paper = {**lm, "episode_id": "e3", "extra": {**frontiers["extra"], "guardrail_ratio": 2.0}}
    wide = {**lm, "episode_id": "e3", "extra": {**frontiers["extra"], "guardrail_ratio": 1000.0}}
    assert sorted(r.agent for r in summarize([lm, ruled, greedy, mean, paper, wide])) == [
        "softnav",
        "softnav (encoder recogniser)",
        "softnav (encoder recogniser) [frontiers only, guardrail r=1000]",
        "softnav (encoder recogniser) [frontiers only, tenths=mean]",
        "softnav (encoder recogniser) [frontiers only]",
    ]


def test_summary_table_markdown_and_text() -> None:
    markdown = summary_table(LINES, fmt="markdown")
    lines = markdown.splitlines()
    assert [h.strip() for h in lines[0].split("|")[1:-1]] == ["Agent", "Split", "Episodes", "SR", "SPL", "SoftSPL"]
    assert "| softnav   | val_seen   |        3 |  66.7 | 33.3 |    43.3 |" in lines
    assert lines[1].startswith("| ---") and lines[1].endswith(": |")
    assert summary_table(summarize(LINES)) == markdown
    text = summary_table(LINES, fmt="text")
    assert "|" not in text and "66.7" in text and "text_hint" in text
    with pytest.raises(ValueError, match="fmt must be one of"):
        summary_table(LINES, fmt="html")
    with pytest.raises(ValueError, match="at least one result line"):
        summary_table([])


def test_comparison_table_formats_percent_points_and_p() -> None:
    a = [{"episode_id": f"e{i}", "success": 0.0, "spl": 0.0} for i in range(40)]
    b = [{"episode_id": f"e{i}", "success": 1.0, "spl": 0.5} for i in range(40)]
    table = comparison_table(paired_bootstrap(a, b, resamples=10_000, label_a="Text-Hint", label_b="SoftNav"))
    assert "| SR " in table and "B: SoftNav [95% CI]" in table and "+100.0 pp" in table and "<0.0001" in table
    assert "+50.0 pp" in table
    assert "only SoftNav 40" in table and "n = 40 paired episodes" in table
    assert format_p_value(0.02812) == "0.0281"


def test_topdown_figure_renders(tmp_path: Path) -> None:
    grid = MapGrid(-2.0, -1.0, 0.05, 60, 80)
    navigable = np.zeros(grid.shape, bool)
    navigable[5:55, 5:75] = True
    explored = np.zeros(grid.shape, bool)
    explored[5:30, 5:40] = True
    frontier = Frontier(
        0, np.array([0.0, 0.0, 0.5]), np.array([0.0, 0.0, 0.5]), 1.0, 1.0, np.array([[30, 10], [30, 11]])
    )
    out = plot_episode_topdown(
        navigable,
        grid,
        path=np.array([[0.0, 0.0, 0.0], [0.5, 0.0, 0.5], [1.0, 0.0, 1.0]]),
        start=np.array([0.0, 0.0, 0.0]),
        goals=np.array([[1.0, 0.0, 1.0]]),
        out_png=tmp_path / "figs" / "ep.png",
        explored=explored,
        frontiers=[frontier],
        targets=np.array([[0.5, 0.0, 0.5]]),
        title="episode",
        frontier_grid=grid,
    )
    with Image.open(out) as image:
        assert image.size[0] > 300 and image.size[1] > 200
    with pytest.raises(ValueError, match=r"navigable must have the grid's shape \(60, 80\)"):
        plot_episode_topdown(navigable[:10], grid, np.zeros((0, 3)), np.zeros(3), np.zeros((1, 3)), tmp_path / "x.png")
    with pytest.raises(ValueError, match=r"path must be world points of shape \(N, 3\)"):
        plot_episode_topdown(navigable, grid, np.zeros((4, 2)), np.zeros(3), np.zeros((1, 3)), tmp_path / "x.png")


def test_per_episode_spl_figure(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    a = [{"episode_id": f"e{i}", "success": float(i % 2), "spl": float(i % 2) * rng.random()} for i in range(30)]
    b = [
        {"episode_id": f"e{i}", "success": float(i % 3 > 0), "spl": float(i % 3 > 0) * rng.random()} for i in range(30)
    ]
    out = plot_per_episode_spl(a, b, tmp_path / "spl.png", "Text-Hint", "SoftNav")
    assert out.stat().st_size > 10_000
    with pytest.raises(PairingError, match="missing from SoftNav"):
        plot_per_episode_spl(a, b[1:], tmp_path / "bad.png", "Text-Hint", "SoftNav")


def test_summary_figure_draws_every_row_and_refuses_what_the_table_refuses(tmp_path: Path) -> None:
    out = plot_summary(LINES, tmp_path / "figs" / "summary.png", resamples=200)
    assert out.is_file() and Image.open(out).size[0] > 600
    with pytest.raises(ValueError, match="'e1' appears twice for agent 'softnav' on split 'val_unseen'"):
        plot_summary([*LINES, LINES[0]], tmp_path / "twice.png")
    with pytest.raises(ValueError, match="at least one result line"):
        plot_summary([], tmp_path / "empty.png")
    assert not (tmp_path / "twice.png").exists() and not (tmp_path / "empty.png").exists()
