"""Where the SFT teacher plays: the benchmark's own train episodes, or more of them on the same homes
(`reproduce.sft_episodes_per_home`); a collection without a cap plays every one, and one under a cap
draws on every home alike."""

from __future__ import annotations

import gzip
import json

import pytest
from _train_helpers import write_random_checkpoint
from conftest import MICRO_OVERRIDES

from softnav._configbase import ConfigError
from softnav.config import load_config
from softnav.sim.benchmark import ensure_benchmark, load_episodes
from softnav.teacher.collect import in_rounds
from softnav.teacher.collect_sft import collect_sft_samples, sft_benchmark
from softnav.teacher.sft_samples import completed_episodes, load_sft_samples


def _episodes(data_dir, split):
    return {e.episode_id: e for e in load_episodes(data_dir, split)}


def _read(path):
    with gzip.open(path, "rt") as handle:
        return json.load(handle)


def test_the_benchmarks_own_episodes_by_default(micro_benchmark):
    cfg, data_dir = micro_benchmark
    where = sft_benchmark(cfg, MICRO_OVERRIDES, data_dir, progress=False)
    assert where.data_dir == data_dir and where.cfg is cfg and where.overrides == MICRO_OVERRIDES
    # the benchmark's own count, named explicitly, is the same benchmark
    same = load_config("micro", [*MICRO_OVERRIDES, "reproduce.sft_episodes_per_home=3"], seed=0)
    assert sft_benchmark(same, MICRO_OVERRIDES, data_dir, progress=False).data_dir == data_dir


def test_more_episodes_per_home_extend_the_benchmark_beside_it_and_keep_its_own(micro_benchmark, tmp_path):
    _, data_dir = micro_benchmark
    overrides = [*MICRO_OVERRIDES, "reproduce.sft_episodes_per_home=4", "reproduce.sft_teacher=privileged"]
    cfg = load_config("micro", overrides, seed=0)
    where = sft_benchmark(cfg, overrides, data_dir, progress=False)
    assert where.data_dir.parent == data_dir.parent and where.data_dir != data_dir
    assert where.cfg.dataset.episodes_per_home == 4 and cfg.dataset.episodes_per_home == 3
    assert where.overrides[-1] == "dataset.episodes_per_home=4"
    # what a worker rebuilds from the overrides is the config that generated the benchmark
    assert load_config("micro", where.overrides, seed=0).dataset == where.cfg.dataset
    manifest = json.loads((where.data_dir / "MANIFEST.json").read_text())
    assert manifest["complete"] and manifest["identity"]["dataset"]["episodes_per_home"] == 4
    # the same homes, byte for byte; every episode of the benchmark is one of the larger one's, unchanged
    for home in sorted((data_dir / "homes").glob("*.json")):
        assert (where.data_dir / "homes" / home.name).read_bytes() == home.read_bytes()
    for split in ("train", "val_seen"):
        sources = sorted((data_dir / split / "content").glob("*.json.gz"))
        assert sources
        for source in sources:
            own, more = _read(source), _read(where.data_dir / split / "content" / source.name)
            assert len(more["episodes"]) > len(own["episodes"]) > 0
            assert more["episodes"][: len(own["episodes"])] == own["episodes"]
            assert more["goals_by_category"] == own["goals_by_category"]

    # with no cap, the teacher plays every train episode of the larger benchmark
    root = write_random_checkpoint(tmp_path / "ckpt", cfg)
    report = collect_sft_samples(where.cfg, "micro", where.overrides, where.data_dir, root / "encoder",
                                 tmp_path / "samples", target_samples=0, progress=False)  # fmt: skip
    assert set(completed_episodes(tmp_path / "samples")) == set(_episodes(where.data_dir, "train"))
    assert report.episodes_run == len(_episodes(where.data_dir, "train")) == 4


def test_a_capped_collection_plays_the_homes_in_rounds(tmp_path):
    overrides = ["dataset.homes={train: 3, val_seen: 1, val_seen_synonyms: 1, val_unseen: 1}",
                 "dataset.episodes_per_home=2", "reproduce.sft_teacher=privileged"]  # fmt: skip
    cfg = load_config("micro", overrides, seed=0)
    data_dir = ensure_benchmark(tmp_path / "benchmark", cfg, progress=False)
    train = load_episodes(data_dir, "train")
    rounds = [e.episode_id for e in in_rounds(train)]
    homes = sorted({e.scene_id for e in train})
    assert len(homes) == 3 and [e.scene_id for e in in_rounds(train)] == homes + homes
    root = write_random_checkpoint(tmp_path / "ckpt", cfg)
    out = tmp_path / "samples"
    first = collect_sft_samples(cfg, "micro", overrides, data_dir, root / "encoder", out, target_samples=1,
                                progress=False)  # fmt: skip
    assert first.samples >= 1
    # extending the cap by one sample plays the next episode of the rounds: another home's, not the
    # first home's second episode
    more = collect_sft_samples(cfg, "micro", overrides, data_dir, root / "encoder", out,
                               target_samples=first.samples + 1, progress=False)  # fmt: skip
    done = completed_episodes(out)  # in write order
    assert done == rounds[: len(done)] and len(done) >= 2 and more.episodes_run >= 1
    # loaded, the pool is home by home whatever the order of play: what trains on it depends only on
    # which episodes it holds
    loaded = [(s.scene_id, s.episode_id) for s in load_sft_samples(out)]
    assert loaded == sorted(loaded) and {e for _, e in loaded} <= set(done)
    with pytest.raises(ValueError, match="0 for no cap"):
        collect_sft_samples(cfg, "micro", overrides, data_dir, root / "encoder", out, target_samples=-1,
                            progress=False)  # fmt: skip


def test_more_episodes_of_a_released_dataset_are_refused(tmp_path):
    released = tmp_path / "ovon"
    (released / "val_seen" / "content").mkdir(parents=True)
    (released / "val_seen" / "content" / "scene.json.gz").write_bytes(gzip.compress(b"{}"))
    cfg = load_config("micro", ["reproduce.sft_episodes_per_home=64"], seed=0)
    with pytest.raises(ConfigError, match="released episodes"):
        sft_benchmark(cfg, [], released, progress=False)


@pytest.mark.parametrize("value", ["-1", "true", "2.5"])
def test_sft_counts_are_checked_when_the_config_is_read(value):
    for key in ("reproduce.sft_samples", "reproduce.sft_episodes_per_home"):
        with pytest.raises(ConfigError, match=key.replace(".", r"\.")):
            load_config("micro", [f"{key}={value}"])
    assert load_config("micro", ["reproduce.sft_samples=0"]).reproduce.sft_samples == 0
