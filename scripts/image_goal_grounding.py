"""How much of a goal's name an image goal gives the scene encoder, on held-out train homes.

The encoder's own held-out decisions (OVON decisions of the train split, in the homes that both
the encoder's training and the map's fit held out) are scored three ways, on the same decisions:

- `name`: the goal as the encoder was trained to read it (MiniLM's features of its name);
- `name, one token`: the name's mean token state as a one-token instruction, the form an image
  goal takes (`encoders/image_goal.py`): what the form alone costs, with a perfect map;
- `image`: the map's prediction from an image goal of that category in the same home (the first
  one GOAT's train split stores there), what `eval.image_goals=visual` gives the encoder.

Scores: grounding top-1 (decisions whose goal is in view: the best-grounded object is a goal
instance) and decision accuracy (object or frontier, every decision). Decisions whose category
has no stored image goal in their home are left out of every condition.

    python scripts/image_goal_grounding.py runs/encoder-tiny-350-names runs/encoder-tiny-350-names-image-goals \
        --data-dir data/benchmark-seed0-0ff40d50 --out docs/results/multigoal/image-goals/grounding.json
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch

from softnav.config import load_config
from softnav.encoders.features import collate
from softnav.encoders.image_goal import one_token_instructions
from softnav.evaluate.stats import paired_bootstrap
from softnav.policy.agents import load_frozen_encoder, load_image_goal_map
from softnav.sim.benchmark import load_home
from softnav.sim.env import build_scene
from softnav.sim.episode_files import read_split_image_goals
from softnav.sim.image_goals import render_image_goal
from softnav.sim.multigoal import task_root
from softnav.train.encoder import held_out_split
from softnav.train.image_goals import name_states


def _other_side(a: list[dict[str, object]], b: list[dict[str, object]], field: str) -> float:
    """The one-sided p that A is above B: the bootstrap with the runs swapped."""
    return paired_bootstrap(b, a, (field,)).metrics[field].p_value


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("run", type=Path, help="the encoder run (`softnav train encoder --out`)")
    parser.add_argument("image_goals", type=Path, help="an encoder directory with its image-goal map")
    parser.add_argument("--data-dir", type=Path, required=True)
    parser.add_argument("--out", type=Path, required=True)
    args = parser.parse_args()
    torch.set_num_threads(1)
    cfg = load_config("tiny")
    _, _, held = held_out_split(args.run)
    encoder = load_frozen_encoder(args.run)
    image_map = load_image_goal_map(args.image_goals)
    stored = {}
    for goal in read_split_image_goals(task_root(args.data_dir, "goat"), "train"):
        stored.setdefault((goal.scene_id, goal.category), goal)  # the first stored view of each name
    # homes held out from both fits: the encoder's and the image-goal map's
    fit_summary = json.loads((args.image_goals / "image_goal" / "fit_summary.json").read_text())
    unseen = set(fit_summary["held_out_homes"])
    records = [r for r in held if r.scene_id in unseen and (r.scene_id, r.category) in stored]
    images: dict[tuple[str, str], torch.Tensor] = {}
    for scene_id in sorted({r.scene_id for r in records}):
        scene = build_scene(load_home(args.data_dir, scene_id), cfg.sim, render_threads=1)
        for (home, category), goal in stored.items():
            if home == scene_id and any(r.category == category for r in records if r.scene_id == home):
                image = render_image_goal(scene.renderer, goal.goal, cfg.sim.width, cfg.sim.height)
                images[(home, category)] = image_map.embed(image)[0]
    text = encoder.text_encoder
    conditions = ("name", "name, one token", "image")
    lines: dict[str, list[dict[str, object]]] = {c: [] for c in conditions}  # one per decision
    with torch.no_grad():
        for start in range(0, len(records), 32):
            chunk = records[start : start + 32]
            batch = collate([r.features for r in chunk])
            instructions = [r.instruction for r in chunk]
            mean_states = torch.as_tensor(name_states(text, instructions), dtype=torch.float32)
            goals = {
                "name": text.encode_features(instructions),
                "name, one token": one_token_instructions(mean_states),
                "image": one_token_instructions(torch.stack([images[(r.scene_id, r.category)] for r in chunk])),
            }
            for condition, goal in goals.items():
                out = encoder(batch, goal)
                top = out.grounding_logits.argmax(1)
                for i, r in enumerate(chunk):
                    goal_ids = {j for j, c in enumerate(r.object_categories) if c == r.category}
                    if r.target_object >= 0:
                        goal_ids.add(r.target_object)
                    says_object = bool(out.decision_logits[i] > encoder.decision_threshold)
                    lines[condition].append({
                        "episode_id": f"{r.episode_id}@{r.step}", "split": "held-out",
                        "success": float(int(top[i]) in goal_ids) if goal_ids else None,
                        "decision_correct": float(says_object == r.is_object_decision),
                    })  # fmt: skip
    summary: dict[str, object] = {
        "decisions": len(records),
        "encoder_held_out_decisions": len(held),
        "homes": sorted({r.scene_id for r in records}),
        "goal_in_view": sum(line["success"] is not None for line in lines["name"]),
    }
    in_view = {c: [line for line in lines[c] if line["success"] is not None] for c in conditions}
    for condition in conditions:
        summary[condition] = {
            "grounding_top1": float(np.mean([line["success"] for line in in_view[condition]])),
            "decision_accuracy": float(np.mean([line["decision_correct"] for line in lines[condition]])),
        }
    for condition in conditions[1:]:  # paired over the same decisions, 10,000 resamples
        decided = {c: [{**line, "success": line["decision_correct"]} for line in lines[c]] for c in conditions}
        for metric, pool in (("grounding_top1", in_view), ("decision_accuracy", decided)):
            field = "sr"  # the scored outcome of each decision, as `success`
            result = paired_bootstrap(pool["name"], pool[condition], (field,), label_a="name", label_b=condition)
            m = result.metrics[field]
            summary[f"{condition} - name: {metric}"] = {
                "delta": m.delta, "ci95": list(m.delta_ci), "p (condition > name)": m.p_value,
                "p (name > condition)": _other_side(pool["name"], pool[condition], field),
            }  # fmt: skip
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(summary, indent=2) + "\n")
    print(json.dumps(summary, indent=2))


if __name__ == "__main__":
    main()
