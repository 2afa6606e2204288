"""The reproduction's transfer section: the GOAT and SG3D tables and SoftNav against each baseline,
recomputed from the result lines in `results/<agent>/<task>-<split>.jsonl`."""

from __future__ import annotations

import warnings

from softnav.config import load_config
from softnav.evaluate.results import append_result
from softnav.pipeline.layout import ReproductionSetup
from softnav.pipeline.report import _multigoal_section
from tests.test_multigoal_metrics import line, sub


def test_transfer_section_reads_the_task_results(tmp_path):
    cfg = load_config("micro", ["reproduce.tasks=[goat, sg3d]"], seed=0)
    rep = ReproductionSetup(cfg, "micro", [], tmp_path / "data", tmp_path, 2, 1, 1, progress=False)
    assert rep.results_file("softnav", "val", "sg3d") == tmp_path / "results" / "softnav" / "sg3d-val.jsonl"
    assert rep.results_file("softnav", "val_seen") == tmp_path / "results" / "softnav" / "val_seen.jsonl"
    assert _multigoal_section(rep) == []  # no task results yet: no section
    for agent, success in (("softnav", 1), ("3d-policy", 0)):
        for i in range(12):
            record = line(f"e{i}", "sg3d", [sub("description", success, 0.5), sub("description", 1, 0.5)], agent)
            append_result(rep.results_file(agent, "val", "sg3d"), record)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # lines without a run header
        text = "\n".join(_multigoal_section(rep))
    assert "s-SR" in text and "| sg3d | val | softnav vs 3d-policy | +0.500 |" in text
    assert "SG3D s-SR / t-SR / SPL 47.2 / 16.6 / 14.7" in text  # the paper's figures beside the rows
    row = next(r for r in text.splitlines() if r.startswith("| softnav "))
    assert [c.strip() for c in row.strip("|").split("|")] == ["softnav", "val", "12", "24", "100.0", "100.0", "50.0"]
