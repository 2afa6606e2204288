"""HM3D and HM3D-OVON paths without HM3D: the project's homes exported in HM3D's layout (z up, with
HM3D's scene dataset config) and their episodes in OVON's released form, read back through the scan
loader and the OVON loader, give the same scenes and the same per-episode results as the embedded
path."""

from __future__ import annotations

import dataclasses
import gzip
import json
import struct

import numpy as np
import pytest

from softnav.config import load_config
from softnav.evaluate.evaluation import evaluate, plan_eval
from softnav.evaluate.results import read_results
from softnav.sim.benchmark import ensure_benchmark, load_episodes
from softnav.sim.env import SceneStore
from softnav.sim.hm3d import SceneFileError, read_semantic_txt, resolve_scene, stage_frame
from softnav.sim.hm3d_export import DATASET_CONFIG, dataset_config, export_scene, export_split
from softnav.sim.homes import HomeSpec

OVERRIDES = [
    "dataset.homes={train: 0, val_seen: 2, val_seen_synonyms: 0, val_unseen: 0}",
    "dataset.episodes_per_home=10",
]


@pytest.fixture(scope="module")
def exported(tmp_path_factory: pytest.TempPathFactory):
    """Two generated homes with ten episodes each, and the same split exported as HM3D + OVON."""
    cfg = load_config("micro", OVERRIDES, seed=0)
    root = tmp_path_factory.mktemp("roundtrip")
    data_dir = ensure_benchmark(root / "benchmark", cfg, progress=False)
    renamed = export_split(data_dir, "val_seen", root / "released")
    return cfg, data_dir, root / "released", renamed


def test_exported_scenes_load_to_the_same_mesh_grid_and_episodes(exported):
    cfg, data_dir, released, renamed = exported
    embedded = load_episodes(data_dir, "val_seen")
    loaded = {e.episode_id: e for e in load_episodes(released / "episodes", "val_seen")}
    assert len({e.scene_id for e in embedded}) == 2 and len(embedded) == len(loaded) == 20
    homes = SceneStore(data_dir / "homes", cfg.sim)
    scans = SceneStore(data_dir / "homes", dataclasses.replace(cfg.sim, scenes_dir=str(released / "scene_datasets")))
    for episode in embedded:
        twin = loaded[renamed[episode.episode_id]]
        assert twin.scene_id.endswith(".basis.glb")  # the release names the Basis file; the plain glb is read
        assert (twin.object_category, twin.start_position, twin.start_rotation) == (
            episode.object_category, episode.start_position, episode.start_rotation,
        )  # fmt: skip
        assert [g.object_id for g in twin.goals] == [g.object_id for g in episode.goals]
        np.testing.assert_array_equal(
            np.concatenate([g.view_points for g in twin.goals]), np.concatenate([g.view_points for g in episode.goals])
        )
        home, scan = homes.get(episode.scene_id), scans.get(twin.scene_id, twin.start_position[1])
        a, b = home.mesh, scan.mesh
        np.testing.assert_array_equal(a.vertices[a.faces], b.vertices[b.faces])
        np.testing.assert_array_equal(a.face_colors, b.face_colors)  # sampled from the texture
        np.testing.assert_array_equal(a.face_kind, b.face_kind)
        np.testing.assert_array_equal(a.face_instance, b.face_instance)  # semantic glb + txt
        np.testing.assert_array_equal(home.nav.navigable, scan.nav.navigable)
        assert scan.instance_categories == home.instance_categories


@pytest.mark.slow
def test_oracle_and_nearest_frontier_give_the_same_success_and_spl_per_episode(exported, tmp_path):
    _, data_dir, released, renamed = exported
    scenes = f"sim.scenes_dir={json.dumps(str(released / 'scene_datasets'))}"
    small = [*OVERRIDES, "sim.width=45", "sim.height=80"]  # half the micro sensors: same benchmark, cheaper frames
    for agent in ("oracle", "nearest-frontier"):
        runs = []
        for root, overrides in ((data_dir, small), (released / "episodes", [*small, scenes])):
            plan = plan_eval(
                load_config("micro", overrides, seed=0), "micro", overrides, root, "val_seen", agent, None,
                tmp_path / f"{agent}-{len(runs)}.jsonl", workers=1,
            )  # fmt: skip
            runs.append({line["episode_id"]: line for line in evaluate(plan, progress=False)[1]})
        embedded, scanned = runs
        assert len(embedded) == 20 and set(scanned) == {renamed[i] for i in embedded}
        for episode_id, line in embedded.items():
            twin = scanned[renamed[episode_id]]
            assert (twin["success"], twin["spl"]) == (line["success"], line["spl"]), (agent, episode_id)
            assert twin["steps"] == line["steps"] and twin["path_length"] == line["path_length"]
        assert sum(line["success"] for line in embedded.values()) > 0, agent


def test_basis_textures_are_refused_with_the_plain_glb_pointer(tmp_path):
    folder = tmp_path / "hm3d" / "val" / "00800-TEEsavR23oF"
    folder.mkdir(parents=True)
    chunk = json.dumps({"asset": {"version": "2.0"}, "extensionsUsed": ["KHR_texture_basisu"]}).encode()
    chunk += b" " * (-len(chunk) % 4)
    (folder / "TEEsavR23oF.basis.glb").write_bytes(
        b"glTF" + struct.pack("<II", 2, 20 + len(chunk)) + struct.pack("<I4s", len(chunk), b"JSON") + chunk
    )
    (folder / "TEEsavR23oF.semantic.glb").write_bytes(b"")
    (folder / "TEEsavR23oF.semantic.txt").write_text('HM3D Semantic Annotations\n1,FF0000,"couch",0\n')
    sim = dataclasses.replace(load_config("micro").sim, scenes_dir=str(tmp_path))
    with pytest.raises(SceneFileError, match=r"Basis Universal .* plain-glb release .* TEEsavR23oF\.glb beside it"):
        SceneStore(tmp_path, sim).get("hm3d/val/00800-TEEsavR23oF/TEEsavR23oF.basis.glb")
    (folder / "TEEsavR23oF.semantic.txt").unlink()
    with pytest.raises(SceneFileError, match=r"semantic\.txt is missing"):
        resolve_scene(tmp_path, "data/scene_datasets/hm3d/val/00800-TEEsavR23oF/TEEsavR23oF.basis.glb")
    with pytest.raises(FileNotFoundError, match="--scenes-dir"):
        SceneStore(tmp_path, load_config("micro").sim).get("hm3d/val/00800-TEEsavR23oF/TEEsavR23oF.basis.glb")


def test_semantic_txt_is_read_as_hm3d_writes_it_and_bad_lines_are_named(tmp_path):
    path = tmp_path / "x.semantic.txt"
    path.write_text(
        'HM3D Semantic Annotations\n1,5f517d,"wall",0\n2,A500B5,"Kitchen Cabinet, Lower",3\n41,0x00FF00,"couch",-1\n'
    )
    table = read_semantic_txt(path)
    assert table.categories == {1: "wall", 2: "Kitchen Cabinet, Lower", 41: "couch"}
    assert table.color_to_id == {0x5F517D: 1, 0xA500B5: 2, 0x00FF00: 41}
    path.write_text('HM3D Semantic Annotations\n1,5f517d,"wall",0\n1,000001,"couch",2\n')
    with pytest.raises(SceneFileError, match=r"x.semantic.txt line 3: instance id 1"):
        read_semantic_txt(path)
    path.write_text("something else\n")
    with pytest.raises(SceneFileError, match="line 1 is not the header"):
        read_semantic_txt(path)


def test_vertex_coloured_semantic_meshes_load_too(exported, tmp_path):
    """HM3D-style semantic meshes painted per vertex (rather than textured) give the same instances."""
    import trimesh

    cfg, _, released, _ = exported
    source = next((released / "scene_datasets" / "hm3d" / "val").iterdir())
    folder = tmp_path / "hm3d" / "val" / source.name
    folder.mkdir(parents=True)
    name = source.name.split("-", 1)[1]
    for suffix in (".glb", ".semantic.txt"):
        (folder / f"{name}{suffix}").write_bytes((source / f"{name}{suffix}").read_bytes())
    textured = trimesh.load(str(source / f"{name}.semantic.glb"), force="mesh", process=False)
    painted = trimesh.Trimesh(
        textured.vertices, textured.faces, vertex_colors=textured.visual.to_color().vertex_colors, process=False
    )
    (folder / f"{name}.semantic.glb").write_bytes(trimesh.Scene(painted).export(file_type="glb"))
    scene_id = f"hm3d/val/{source.name}/{name}.basis.glb"
    with gzip.open(next((released / "episodes" / "val_seen" / "content").glob(f"{name}.json.gz")), "rt") as handle:
        assert json.load(handle)["episodes"][0]["scene_id"] == scene_id
    sim = dataclasses.replace(cfg.sim, scenes_dir=str(tmp_path))
    reference = dataclasses.replace(cfg.sim, scenes_dir=str(released / "scene_datasets"))
    a = SceneStore(tmp_path, reference).get(scene_id).mesh
    b = SceneStore(tmp_path, sim).get(scene_id).mesh
    np.testing.assert_array_equal(a.face_instance, b.face_instance)


def test_eval_cli_runs_a_released_split_under_scenes_dir_and_names_a_missing_one(exported, tmp_path):
    from typer.testing import CliRunner

    from softnav.cli import app

    _, _, released, renamed = exported
    sets = [arg for item in [*OVERRIDES, "sim.width=45", "sim.height=80"] for arg in ("--set", item)]
    command = ["eval", "--agent", "random", "--preset", "micro", *sets, "--data-dir", str(released / "episodes")]
    command += ["--split", "val_seen", "--episodes", "1", "--workers", "1", "--out", str(tmp_path / "r.jsonl")]
    missing = CliRunner().invoke(app, command)
    assert missing.exit_code == 2 and "--scenes-dir" in missing.output and missing.output.count("\n") == 1
    result = CliRunner().invoke(app, [*command, "--scenes-dir", str(released / "scene_datasets")])
    assert result.exit_code == 0, result.output
    (line,) = read_results(tmp_path / "r.jsonl")
    assert line["episode_id"] in renamed.values() and line["scene_id"].endswith(".basis.glb")
    assert not (released / "episodes" / "MANIFEST.json").exists()  # a released split is used, never generated into
    # OVON's ids repeat across splits, so a file of another split's lines is refused, not resumed from
    other = tmp_path / "other.jsonl"
    other.write_text(json.dumps({**line, "split": "val_unseen"}) + "\n")
    refused = CliRunner().invoke(app, [*command[:-1], str(other), "--scenes-dir", str(released / "scene_datasets")])
    assert refused.exit_code == 2 and "holds lines of split(s) ['val_unseen']" in refused.output, refused.output


def test_an_imported_mtu3d_run_and_an_eval_of_its_episodes_compare(exported, tmp_path):
    """The whole user story on the exported split: import MTU3D's file against the episode files,
    evaluate exactly its episodes in the scanned scenes, compare the two."""
    from typer.testing import CliRunner

    from softnav.cli import app

    _, _, released, _ = exported
    scans = sorted(p.name for p in (released / "scene_datasets" / "hm3d" / "val").iterdir())
    mtu3d = {"val_seen": [
        {"scan_id": scans[0], "episode_index": 2, "sr": True, "spl": 0.4, "object_category": None},
        {"scan_id": scans[1], "episode_index": 0, "sr": 1, "spl": 1, "object_category": None},
    ]}  # fmt: skip
    for item in mtu3d["val_seen"]:
        name = item["scan_id"].split("-", 1)[1]
        with gzip.open(released / "episodes" / "val_seen" / "content" / f"{name}.json.gz", "rt") as handle:
            item["object_category"] = json.load(handle)["episodes"][item["episode_index"]]["object_category"]
    (tmp_path / "mtu3d.json").write_text(json.dumps(mtu3d))
    runner = CliRunner()
    imported = runner.invoke(app, ["import", "mtu3d", str(tmp_path / "mtu3d.json"), "--out", str(tmp_path / "m.jsonl"),
                                   "--data-dir", str(released / "episodes")])  # fmt: skip
    assert imported.exit_code == 0, imported.output
    sets = [arg for item in [*OVERRIDES, "sim.width=45", "sim.height=80"] for arg in ("--set", item)]
    evaluated = runner.invoke(app, [
        "eval", "--agent", "random", "--preset", "micro", *sets, "--data-dir", str(released / "episodes"),
        "--scenes-dir", str(released / "scene_datasets"), "--split", "val_seen", "--workers", "1",
        "--episodes-of", str(tmp_path / "m.jsonl"), "--out", str(tmp_path / "r.jsonl"),
    ])  # fmt: skip
    assert evaluated.exit_code == 0, evaluated.output
    ids = {line["episode_id"] for line in read_results(tmp_path / "r.jsonl")}
    assert ids == {f"{scans[0].split('-', 1)[1]}:2", f"{scans[1].split('-', 1)[1]}:0"}
    compared = runner.invoke(app, ["compare", str(tmp_path / "m.jsonl"), str(tmp_path / "r.jsonl"), "--split",
                                   "val_seen", "--json", "--resamples", "200"])  # fmt: skip
    assert compared.exit_code == 0, compared.output
    assert json.loads(compared.stdout)["n"] == 2 and json.loads(compared.stdout)["sr"]["mean_a"] == 1.0


def test_the_export_is_in_hm3d_s_z_up_frame_and_its_dataset_config_declares_it(exported):
    """HM3D's glbs hold z-up vertices, and hm3d_annotated_basis.scene_dataset_config.json says
    `"up": [0, 0, 1], "front": [0, 1, 0]`; the export writes both so, and the loader turns it upright."""
    import trimesh

    _, data_dir, released, _ = exported
    config = json.loads((released / "scene_datasets" / "hm3d" / DATASET_CONFIG).read_text())
    attributes = config["stages"]["default_attributes"]
    assert (attributes["up"], attributes["front"]) == ([0.0, 0.0, 1.0], [0.0, 1.0, 0.0])
    folder = next((released / "scene_datasets" / "hm3d" / "val").iterdir())
    name = folder.name.split("-", 1)[1]
    raw = trimesh.load(str(folder / f"{name}.glb"), force="mesh", process=False).vertices
    home = SceneStore(data_dir / "homes", load_config("micro").sim).get(
        next(iter(load_episodes(data_dir, "val_seen"))).scene_id
    )
    embedded = home.mesh.vertices
    assert raw[:, 2].max() == pytest.approx(embedded[:, 1].max())  # the file's height is its z
    assert raw[:, 1].min() == pytest.approx(-embedded[:, 2].max())  # world -z (front) is the file's +y


def _one_home(data_dir, folder, up, front, config: bool):
    """One embedded home exported by hand into `folder` in the frame up/front, with or without its
    dataset config; returns (scenes_dir, scene_id, the embedded home's id)."""
    embedded_id = sorted(p.stem for p in (data_dir / "homes").glob("*.json"))[0]
    name = embedded_id.replace("-", "")
    export_scene(HomeSpec.from_json((data_dir / "homes" / f"{embedded_id}.json").read_text()),
                 folder / "hm3d" / "val" / f"00000-{name}", name, up, front)  # fmt: skip
    if config:
        (folder / "hm3d" / DATASET_CONFIG).write_text(json.dumps(dataset_config("val", up, front)))
    return folder, f"hm3d/val/00000-{name}/{name}.basis.glb", embedded_id


def test_a_y_up_dataset_loads_by_its_config_or_by_the_sim_override(exported, tmp_path):
    cfg, data_dir, _, _ = exported
    y_up, y_front = (0.0, 1.0, 0.0), (0.0, 0.0, -1.0)
    scenes, scene_id, embedded_id = _one_home(data_dir, tmp_path / "with", y_up, y_front, config=True)
    home = SceneStore(data_dir / "homes", cfg.sim).get(embedded_id).mesh
    reference = home.vertices[home.faces]

    def loaded(scenes_dir, **sim):
        sim = dataclasses.replace(cfg.sim, scenes_dir=str(scenes_dir), **sim)
        mesh = SceneStore(data_dir / "homes", sim).get(scene_id).mesh
        return mesh.vertices[mesh.faces]

    np.testing.assert_array_equal(loaded(scenes), reference)  # the config's frame
    (scenes / "hm3d" / DATASET_CONFIG).unlink()  # no config: Habitat-Sim's .glb default (z up) is wrong here
    assert not np.allclose(loaded(scenes), reference)
    np.testing.assert_array_equal(loaded(scenes, scan_up=y_up, scan_front=y_front), reference)
    # and the override wins over a config
    (scenes / "hm3d" / DATASET_CONFIG).write_text(json.dumps(dataset_config("val", (0, 0, 1), (0, 1, 0))))
    np.testing.assert_array_equal(loaded(scenes, scan_up=y_up, scan_front=y_front), reference)


def test_a_scene_dataset_config_that_does_not_declare_one_clear_frame_is_refused(tmp_path):
    scene = tmp_path / "hm3d" / "val" / "00000-x" / "x.basis.glb"
    scene.parent.mkdir(parents=True)
    config = tmp_path / "hm3d" / "a.scene_dataset_config.json"
    assert stage_frame(tmp_path, scene).source == "Habitat-Sim's default for a .glb stage"
    config.write_text(json.dumps({"stages": {"default_attributes": {"up": [0, 0, 1], "front": [0, 1, 1]}}}))
    with pytest.raises(
        SceneFileError, match=r"a\.scene_dataset_config\.json: stages\.default_attributes: .*perpendicular"
    ):
        stage_frame(tmp_path, scene)
    config.write_text(json.dumps({"stages": {"default_attributes": {"up": [0, 0, 1]}}}))
    with pytest.raises(SceneFileError, match="only one of 'up' and 'front'"):
        stage_frame(tmp_path, scene)
    config.write_text(json.dumps({"stages": {"default_attributes": {"up": "z", "front": [0, 1, 0]}}}))
    with pytest.raises(SceneFileError, match=r"default_attributes\.up: expected 3 numbers"):
        stage_frame(tmp_path, scene)
    config.write_text(json.dumps({"stages": {"default_attributes": {"origin": [0, 1, 0]}}}))
    with pytest.raises(SceneFileError, match=r"origin: \[0\.0, 1\.0, 0\.0\]; only \[0, 0, 0\]"):
        stage_frame(tmp_path, scene)
    config.write_text(json.dumps({"stages": {"default_attributes": {"up": [0, 0, 1], "front": [0, 1, 0]}}}))
    (tmp_path / "hm3d" / "b.scene_dataset_config.json").write_text(
        json.dumps(dataset_config("val", (0, 1, 0), (0, 0, -1)))
    )
    with pytest.raises(
        SceneFileError, match=r"b\.scene_dataset_config\.json declares .* but .*a\.scene_dataset_config"
    ):
        stage_frame(tmp_path, scene)
    # the nearest folder's configs are the ones read: a split's own config hides the dataset's
    split_frame = {"up": [0, 1, 0], "front": [0, 0, -1], "semantic_up": [0, 0, 1], "semantic_front": [0, 1, 0]}
    (tmp_path / "hm3d" / "val" / "c.scene_dataset_config.json").write_text(
        json.dumps({"stages": {"default_attributes": split_frame}})
    )
    frame = stage_frame(tmp_path, scene)
    assert (frame.up, frame.semantic_up) == ((0.0, 1.0, 0.0), (0.0, 0.0, 1.0))
    assert frame.source.endswith("c.scene_dataset_config.json")
