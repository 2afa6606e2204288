"""`softnav import mtu3d` on a file in MTU3D's published layout, then `table` and `compare --split`."""

from __future__ import annotations

import gzip
import json

import numpy as np
import pytest
from typer.testing import CliRunner

from softnav.cli import app
from softnav.evaluate.importers import ImportFileError, mtu3d_lines
from softnav.evaluate.results import append_result, read_results
from softnav.evaluate.tables import summarize, summary_table

SCANS = ("00800-TEEsavR23oF", "00802-wcojb4TFT35", "00808-y9hTuugGdiq")


def mtu3d_file(path, seed: int = 0) -> dict:
    """A results file as MTU3D's ovon-nav.py writes it: sr a bool (or 1 for an unreachable start,
    scored with spl 1), spl a float, indices into each scene's episode list; the same scene and
    index may appear in two splits."""
    rng = np.random.default_rng(seed)
    data = {}
    for split in ("val_seen", "val_seen_synonyms", "val_unseen"):
        items = []
        for k in range(12):
            success = bool(rng.random() < 0.4)
            items.append({
                "scan_id": SCANS[k % 3], "episode_index": int(k // 3 * 7 + 1), "sr": success,
                "spl": float(rng.uniform(0.05, 0.9)) if success else 0.0,
                "object_category": ["bed", "sink", "tv"][k % 3],
            })  # fmt: skip
        items.append({"scan_id": SCANS[0], "episode_index": 99, "sr": 1, "spl": 1, "object_category": "cloth"})
        data[split] = items
    path.write_text(json.dumps(data))
    return data


def test_import_keeps_their_numbers_per_split_and_the_table_shows_unknown_soft_spl(tmp_path):
    source, out = tmp_path / "ovon-full-finetune-num-1.json", tmp_path / "mtu3d.jsonl"
    data = mtu3d_file(source)
    result = CliRunner().invoke(app, ["import", "mtu3d", str(source), "--out", str(out)])
    assert result.exit_code == 0, result.output
    lines = read_results(out)
    assert len(lines) == 39
    for row in summarize(lines):
        items = data[row.split]
        assert row.sr == pytest.approx(np.mean([float(i["sr"]) for i in items]))
        assert row.spl == pytest.approx(np.mean([i["spl"] for i in items]))
        assert row.soft_spl is None and row.episodes == len(items)
    line = next(r for r in lines if r["split"] == "val_unseen" and r["extra"]["episode_index"] == 99)
    assert line["episode_id"] == "TEEsavR23oF:99" and line["success"] == 1.0 and line["spl"] == 1.0
    assert line["soft_spl"] is None and line["path_length"] is None and line["steps"] is None
    assert "STOP not required" in line["extra"]["success_rule"] and "unreachable" in line["extra"]["success_rule"]

    table = CliRunner().invoke(app, ["table", str(out)])
    assert table.exit_code == 0, table.output
    rows = [r for r in table.output.splitlines() if r.startswith("mtu3d")]
    assert len(rows) == 3 and all(r.rstrip().endswith("—") for r in rows)
    assert "—" not in summary_table([{**lines[0], "soft_spl": 0.5}])  # a known metric prints as a number


def test_compare_split_pairs_one_split_of_pooled_files(tmp_path):
    a_src, b_src = tmp_path / "a.json", tmp_path / "b.json"
    mtu3d_file(a_src, seed=0)
    mtu3d_file(b_src, seed=1)
    for name, src in (("a", a_src), ("b", b_src)):
        result = CliRunner().invoke(app, ["import", "mtu3d", str(src), "--out", str(tmp_path / f"{name}.jsonl")])
        assert result.exit_code == 0, result.output
    a, b = str(tmp_path / "a.jsonl"), str(tmp_path / "b.jsonl")
    one = CliRunner().invoke(app, ["compare", a, b, "--split", "val_unseen", "--json", "--resamples", "500"])
    assert one.exit_code == 0, one.output
    data = json.loads(one.stdout)
    assert data["n"] == 13
    a_lines = [r for r in read_results(a) if r["split"] == "val_unseen"]
    assert data["sr"]["mean_a"] == pytest.approx(np.mean([r["success"] for r in a_lines]))
    pooled = CliRunner().invoke(app, ["compare", a, b, "--json", "--resamples", "500"])  # all splits, paired by split
    assert pooled.exit_code == 0, pooled.output
    assert json.loads(pooled.stdout)["n"] == 39
    soft = CliRunner().invoke(app, ["compare", a, b, "--split", "val_seen"])
    assert soft.exit_code == 0  # SR and SPL are known; soft_spl is not compared


def test_a_split_filter_and_the_episode_files_give_ids_and_scenes(tmp_path):
    source = tmp_path / "r.json"
    mtu3d_file(source)
    content = tmp_path / "ovon" / "val_seen" / "content"
    content.mkdir(parents=True)
    for scan in SCANS:
        name = scan.split("-", 1)[1]
        episodes = [
            {"episode_id": str(100 + i), "scene_id": f"hm3d/val/{scan}/{name}.basis.glb",
             "object_category": ["bed", "sink", "tv"][SCANS.index(scan)], "info": {"geodesic_distance": 3.0 + i}}
            for i in range(100)
        ]  # fmt: skip
        episodes[99]["object_category"] = "cloth"
        with gzip.open(content / f"{name}.json.gz", "wt") as handle:
            json.dump({"episodes": episodes, "goals_by_category": {}}, handle)
    lines = mtu3d_lines(source, ["val_seen"], data_dir=tmp_path / "ovon")
    assert {r["split"] for r in lines} == {"val_seen"} and len(lines) == 13
    first = lines[0]
    assert first["episode_id"] == "TEEsavR23oF:101" and first["scene_id"].endswith("TEEsavR23oF.basis.glb")
    assert first["geodesic_distance"] == 4.0
    # a results file made from other episode files is refused, naming the record and the episode
    data = json.loads(source.read_text())
    data["val_seen"][1]["object_category"] = "sofa"
    source.write_text(json.dumps(data))
    with pytest.raises(
        ImportFileError, match=r"val_seen\[1\]: object_category 'sofa', but episode 1 of wcojb4TFT35 is 'sink'"
    ):
        mtu3d_lines(source, ["val_seen"], data_dir=tmp_path / "ovon")


@pytest.mark.parametrize(
    "mutate,message",
    [
        (lambda d: d["val_seen"][2].pop("spl"), r"val_seen\[2\]: lacks key\(s\) \['spl'\]"),
        (lambda d: d["val_seen"][0].update(episode_index="3"), r"val_seen\[0\]: episode_index is '3'"),
        (lambda d: d["val_unseen"][1].update(sr=0.5), r"val_unseen\[1\]: sr is 0.5"),
        (lambda d: d["val_unseen"][1].update(spl=1.5), r"val_unseen\[1\]: spl is 1.5"),
        (lambda d: d["val_seen"].append(dict(d["val_seen"][0])), r"val_seen\[13\]: episode 'TEEsavR23oF:1' already"),
    ],
)
def test_malformed_files_fail_with_one_line(tmp_path, mutate, message):
    source = tmp_path / "bad.json"
    data = mtu3d_file(source)
    mutate(data)
    source.write_text(json.dumps(data))
    result = CliRunner().invoke(app, ["import", "mtu3d", str(source), "--out", str(tmp_path / "o.jsonl")])
    assert result.exit_code == 2
    assert result.output.count("\n") == 1 and "bad.json" in result.output, result.output
    with pytest.raises(ImportFileError, match=message):
        mtu3d_lines(source)
    assert not (tmp_path / "o.jsonl").exists()
    missing = CliRunner().invoke(app, ["import", "mtu3d", str(source), "--split", "test", "--out", str(tmp_path / "o")])
    assert missing.exit_code == 2 and "no split(s) ['test']" in missing.output


def test_an_existing_results_file_is_not_overwritten(tmp_path):
    source, out = tmp_path / "r.json", tmp_path / "o.jsonl"
    mtu3d_file(source)
    append_result(out, {**mtu3d_lines(source)[0]})
    result = CliRunner().invoke(app, ["import", "mtu3d", str(source), "--out", str(out)])
    assert result.exit_code == 2 and "already exists" in result.output
    assert len(read_results(out)) == 1
