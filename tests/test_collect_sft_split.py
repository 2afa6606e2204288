"""The teacher's decisions on another split: the episodes `softnav eval --episodes` plays, to score
a trained policy on (never to train on)."""

from __future__ import annotations

from _train_helpers import write_random_checkpoint
from conftest import MICRO_OVERRIDES

from softnav.config import load_config
from softnav.evaluate.evaluation import select_episodes
from softnav.sim.benchmark import load_episodes
from softnav.teacher.collect_sft import collect_sft_samples
from softnav.teacher.sft_samples import completed_episodes, load_sft_samples


def test_a_validation_split_collection_plays_the_evaluated_episodes(micro_benchmark, tmp_path):
    _, data_dir = micro_benchmark
    overrides = [*MICRO_OVERRIDES, "reproduce.sft_teacher=privileged"]  # a random encoder never succeeds
    cfg = load_config("micro", overrides, seed=0)
    root = write_random_checkpoint(tmp_path / "ckpt", cfg)
    out = tmp_path / "val_seen"
    report = collect_sft_samples(cfg, "micro", overrides, data_dir, root / "encoder", out, target_samples=10_000,
                                 progress=False, episodes=3, split="val_seen")  # fmt: skip
    val_seen = load_episodes(data_dir, "val_seen")
    evaluated = {e.episode_id for e in select_episodes(val_seen, 3)}
    assert set(completed_episodes(out)) == evaluated and report.episodes_run == 3
    samples = load_sft_samples(out)
    assert samples and {s.episode_id for s in samples} <= evaluated
    assert {s.scene_id for s in samples} <= {e.scene_id for e in val_seen}
    # the default is still the train split
    collect_sft_samples(cfg, "micro", overrides, data_dir, root / "encoder", tmp_path / "train",
                        target_samples=10_000, progress=False, episodes=1)  # fmt: skip
    train = {e.episode_id for e in load_episodes(data_dir, "train")}
    assert set(completed_episodes(tmp_path / "train")) <= train
