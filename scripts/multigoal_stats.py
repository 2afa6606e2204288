"""What the multi-goal tasks' goals look like on a benchmark: how many goal instances have an
unambiguous description (per OVON split's homes), and, where a task's episodes exist, how many
episodes, sub-tasks per goal type, and image goals per instance (with their coverages).

Run: python scripts/multigoal_stats.py [--preset tiny] [--data-dir DIR]
"""

from __future__ import annotations

import argparse
from collections import Counter
from pathlib import Path

import numpy as np

from softnav.config import load_config
from softnav.sim.benchmark import default_data_dir, load_home, scene_ids
from softnav.sim.descriptions import describe_home
from softnav.sim.multigoal import HOME_SPLITS
from softnav.sim.task import task_named
from softnav.sim.vocabulary import goal_categories


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="tiny")
    parser.add_argument("--data-dir", type=Path, default=None)
    args = parser.parse_args()
    cfg = load_config(args.preset, [], seed=0)
    root = args.data_dir or default_data_dir(cfg)
    print("| homes of | homes | goal instances | described unambiguously |\n|---|---:|---:|---:|")
    for split in HOME_SPLITS["goat"]:
        total = described = 0
        for scene_id in scene_ids(cfg, split):
            spec = load_home(root, scene_id)
            descriptions = describe_home(spec, cfg.multigoal.near)
            goals = [o for o in spec.objects if o.category in set(goal_categories(split))]
            total += len(goals)
            described += sum(o.instance_id in descriptions for o in goals)
        print(f"| {split} | {len(scene_ids(cfg, split))} | {total} | {described} ({100 * described / total:.1f} %) |")
    for name, splits in HOME_SPLITS.items():
        if not (root / name).is_dir():
            continue
        print(f"\n{name}:\n")
        print("| split | episodes | sub-tasks | object | description | image | frame cov. | object cov. |")
        print("|---|---:|---:|---:|---:|---:|---:|---:|")
        for split in splits:
            episodes = task_named(name).episodes(root, split)
            types = Counter(s.goal_type for e in episodes for s in e.subtasks)
            images = [s.image for e in episodes for s in e.subtasks if s.image is not None]
            frame = np.median([i.frame_coverage for i in images]) if images else float("nan")
            share = np.median([i.object_coverage for i in images]) if images else float("nan")
            print(
                f"| {split} | {len(episodes)} | {sum(types.values())} | {types['object']} | {types['description']}"
                f" | {types['image']} | {frame:.3f} | {share:.3f} |"
            )


if __name__ == "__main__":
    main()
