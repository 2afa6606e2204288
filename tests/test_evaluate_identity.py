"""The run identity of a results header: digests of content, blind to what cannot change a line."""

from __future__ import annotations

import shutil
from pathlib import Path

from softnav.config import load_config
from softnav.evaluate.identity import benchmark_digest, checkpoint_digest, config_digest
from softnav.persistence import directory_digest


def test_a_directory_digest_follows_content_not_place(tmp_path: Path) -> None:
    root = tmp_path / "ckpt"
    (root / "policy").mkdir(parents=True)
    (root / "policy" / "weights.bin").write_bytes(b"\1" * 1000)
    (tmp_path / "shared").mkdir()
    (tmp_path / "shared" / "config.json").write_text("{}")
    (root / "encoder").symlink_to("../shared")  # as `checkpoints.link_parts` links shared parts
    digest = directory_digest(root)
    copy = tmp_path / "elsewhere"
    shutil.copytree(root, copy, symlinks=False)
    assert directory_digest(copy) == digest
    (copy / "encoder" / "config.json").write_text('{"width": 2}')
    assert directory_digest(copy) != digest
    assert checkpoint_digest("oracle", None) is None


def test_the_config_digest_leaves_out_counts_and_keeps_what_changes_an_episode() -> None:
    base = config_digest(load_config("micro"))
    assert config_digest(load_config("micro", ["eval.workers=1", "eval.episodes_per_split=7"])) == base
    assert config_digest(load_config("micro", ["reproduce.sft_samples=3"])) == base
    # how SFT trains: what it trained is in the checkpoint's digest
    assert config_digest(load_config("micro", ["sft.lora_lr=0.001", "sft.epochs=2"])) == base
    assert config_digest(load_config("micro", ["sim.max_steps=299"])) != base
    assert config_digest(load_config("micro", ["eval.recogniser_threshold=0.6"])) != base
    assert config_digest(load_config("micro", seed=1)) == base  # the seed is a field of its own


def test_the_benchmark_digest_covers_episodes_and_homes(micro_benchmark, tmp_path: Path) -> None:
    _, data_dir = micro_benchmark
    digest = benchmark_digest(data_dir, "val_seen")
    assert benchmark_digest(data_dir, "val_unseen") != digest
    copy = tmp_path / "copy"
    shutil.copytree(data_dir, copy)
    assert benchmark_digest(copy, "val_seen") == digest
    home = copy / "homes" / "seen-000.json"
    home.write_text(home.read_text().replace("0", "1", 1))
    assert benchmark_digest(copy, "val_seen") != digest
