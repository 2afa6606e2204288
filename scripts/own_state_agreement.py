"""How often does a trained SoftNav point choose the teacher's frontier in the states its own episodes reach?

The learning study scores a point on the teacher's decisions: states the teacher's own
trajectories reach (`scripts/split_decisions.py` for a validation split). In its own episodes the
student reaches other states. This plays a split's episodes with the point (as `softnav eval`
plays them: same seeds, same loop) and, at every decision its LM takes, asks the teacher what it
would choose there: the 3d-policy's frontier choice (`ThreeDPolicyAgent.choose_frontier`) on the
encoder's heads, which the SoftNav agent computes anyway for its stop rule
(`SoftNavAgent.last_lm_readout`); "top 3" ranks the frontier head's logits. The teacher
is stateless between decisions, so asking it changes nothing the student does. It measures; it
chooses nothing.

Each share comes with a 95 % interval from a bootstrap over episodes (a decision's states are not
independent of its episode's others); `--summarise OUT.json` recomputes the figures of a saved run.

Usage: python scripts/own_state_agreement.py POINT SPLIT OUT.json [--episodes N] [--scenes a,b] [--set k=v ...]
       python scripts/own_state_agreement.py --summarise OUT.json
  e.g. python scripts/own_state_agreement.py runs/study/points/softnav-frontiers-n4800 val_seen \
       docs/results/learning-study/frontier-decision/val/own-states-val_seen-softnav-frontiers-n4800.json --episodes 120
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from softnav.config import load_config
from softnav.evaluate.agents import build_agent
from softnav.evaluate.evaluation import select_episodes
from softnav.evaluate.runner import episode_seed, seed_everything
from softnav.evaluate.stats import cluster_ratio_ci
from softnav.persistence import write_json
from softnav.policy.agents import ThreeDPolicyAgent, three_d_policy
from softnav.policy.decision import eligible_frontiers
from softnav.policy.protocol import AgentView, run_decision_agent
from softnav.sim.benchmark import default_data_dir, ensure_benchmark, load_episodes
from softnav.sim.env import make_env
from softnav.types import FRONTIER, Decision, EpisodeSpec, Frame


class AskingTeacher:
    """The student, unchanged, plus one line per LM decision: its frontier and the teacher's."""

    def __init__(self, student: Any, teacher: ThreeDPolicyAgent, ratio: float, ratio_floor: float) -> None:
        self.student = student
        self.teacher = teacher  # only its frontier choice is asked: it keeps no state between decisions
        self.name = student.name
        self.ratio, self.ratio_floor = ratio, ratio_floor
        self.lines: list[dict[str, Any]] = []
        self.episode_id = ""

    def reset(self, episode: EpisodeSpec) -> None:
        self.episode_id = episode.episode_id
        self.student.reset(episode)

    def observe(self, frame: Frame) -> None:
        self.student.observe(frame)

    def decide(self, view: AgentView) -> Decision:
        decision = self.student.decide(view)
        heads = self.student.last_lm_readout
        if heads is not None and decision.kind == FRONTIER and len(view.frontiers):
            logits = np.asarray(heads.frontier_logits)
            ids = [f.frontier_id for f in view.frontiers]
            teacher = self.teacher.choose_frontier(heads, view)
            eligible = eligible_frontiers(view.frontiers, view.position, self.ratio, self.ratio_floor)
            self.lines.append({
                "episode_id": f"{self.episode_id}@{view.step}",
                "success": ids[teacher] == decision.entity_id,
                "in_teacher_top3": float(decision.entity_id in {ids[i] for i in np.argsort(-logits)[:3]}),
                "teacher_eligible": bool(eligible[teacher]),
                "frontiers": len(ids),
                "eligible": int(eligible.sum()),
            })  # fmt: skip
        return decision


def episode_bootstrap(lines: list[dict[str, Any]], key: str) -> list[float]:
    """95 % interval of the share of `key` over decisions, resampling whole episodes."""
    by_episode: dict[str, list[float]] = {}
    for x in lines:
        by_episode.setdefault(x["episode_id"].rsplit("@", 1)[0], []).append(float(x[key]))
    hits = [sum(v) for v in by_episode.values()]
    return list(cluster_ratio_ci(hits, [len(v) for v in by_episode.values()]))


def summary(lines: list[dict[str, Any]]) -> dict[str, Any]:
    """The shares of a run's LM decisions, with their episode-bootstrap intervals."""
    allowed = [x for x in lines if x["teacher_eligible"]]
    out: dict[str, Any] = {"lm_decisions": len(lines)}
    for name, key, subset in [
        ("student_frontier_is_teachers", "success", lines),
        ("student_frontier_in_teachers_top3", "in_teacher_top3", lines),
        ("teachers_frontier_within_guardrail", "teacher_eligible", lines),
        ("student_frontier_is_teachers_where_allowed", "success", allowed),
    ]:
        out[name] = float(np.mean([x[key] for x in subset]))
        out[name + "_ci"] = episode_bootstrap(subset, key)
    out["random_eligible_frontier_is_teachers"] = float(
        np.mean([x["teacher_eligible"] / max(x["eligible"], 1) for x in lines])
    )
    out["random_eligible_frontier_is_teachers_where_allowed"] = float(np.mean([1 / x["eligible"] for x in allowed]))
    out["frontiers_per_decision_mean"] = float(np.mean([x["frontiers"] for x in lines]))
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    if len(sys.argv) == 3 and sys.argv[1] == "--summarise":
        path = Path(sys.argv[2])
        saved = json.loads(path.read_text())
        saved.update(summary(saved["decisions"]))
        write_json(path, saved)
        print({k: v for k, v in saved.items() if k not in ("episodes_success", "decisions")})
        return
    parser.add_argument("point", type=Path)
    parser.add_argument("split")
    parser.add_argument("out", type=Path)
    parser.add_argument("--episodes", type=int, default=None)
    parser.add_argument("--scenes", default="", help="only these homes (comma-separated), e.g. held-out train homes")
    parser.add_argument("--agent", default="softnav")
    parser.add_argument("--set", dest="sets", action="append", default=[])
    parser.add_argument("--preset", default="tiny")
    args = parser.parse_args()
    cfg = load_config(args.preset, args.sets, seed=0)
    data_dir = ensure_benchmark(default_data_dir(cfg), cfg)
    episodes = load_episodes(data_dir, args.split)
    if args.scenes:
        scenes = set(args.scenes.split(","))
        episodes = [e for e in episodes if e.scene_id in scenes]
    episodes = select_episodes(episodes, args.episodes)
    env = make_env(cfg.sim, data_dir)
    built = build_agent(args.agent, env, cfg, 0, str(args.point))
    teacher = three_d_policy(built.agent.scene_encoder, cfg.eval)  # the SFT teacher, as collect_sft builds it
    agent = AskingTeacher(built.agent, teacher, cfg.decision.ratio, cfg.decision.ratio_floor)
    successes = []
    for episode in tqdm(episodes, desc="episodes"):
        seed_everything(episode_seed(episode.episode_id, 0))
        run_decision_agent(env, agent, episode, cfg.protocol, cfg.mapping, cfg.sim.camera_height, cfg.perception)
        successes.append({"episode_id": episode.episode_id, "success": float(env.get_metrics()["success"])})
    lines = agent.lines
    if not lines:
        raise SystemExit("no LM decision in these episodes")
    result = {
        "point": args.point.name,
        "split": args.split,
        "episodes": len(episodes),
        "sr": float(np.mean([x["success"] for x in successes])),
        **summary(lines),
        "episodes_success": successes,
        "decisions": lines,
    }
    write_json(args.out, result)
    print({k: v for k, v in result.items() if k not in ("episodes_success", "decisions")})


if __name__ == "__main__":
    main()
