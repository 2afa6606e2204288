"""Lifelong episodes in the one agent loop: STOP ends a sub-task, not the episode; the map, object
bank and agent carry over; the instruction changes; the step budget is per sub-task; result lines
carry each sub-task's metrics and resume like every other results file."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from softnav.config import load_config
from softnav.evaluate.agents import build_agent
from softnav.evaluate.evaluation import evaluate, plan_eval
from softnav.evaluate.multigoal_tables import multigoal_rows
from softnav.policy.protocol import AgentView, run_decision_agent, run_step_agent
from softnav.sim.env import make_env
from softnav.sim.task import GOAT, SG3D
from tests.conftest import MICRO_OVERRIDES, TASK_OVERRIDES


@pytest.mark.parametrize(("task", "split"), [(GOAT, "val_seen"), (SG3D, "val")])
def test_oracle_succeeds_at_every_subtask_and_spl_restarts(micro_tasks, task, split):
    cfg, data_dir = micro_tasks
    env = make_env(dataclasses.replace(cfg.sim, renderer="embree"), data_dir, task=task)
    oracle = build_agent("oracle", env, cfg, seed=0).agent
    for episode in task.episodes(data_dir, split)[:2]:
        _, trace = run_step_agent(env, oracle, episode)
        records = env.subtask_metrics()
        assert len(records) == len(episode.subtasks) and env.episode_over
        assert all(r["success"] == 1.0 for r in records)
        # each sub-task's L is its own goal's geodesic from where the previous one stopped
        positions = [np.asarray(episode.start_position)] + [p for p in trace.positions]
        ends = np.cumsum([r["steps"] for r in records])
        starts = [positions[0]] + [positions[e] for e in ends[:-1]]
        for record, start, goal in zip(records, starts, task.subgoals(episode), strict=True):
            floor = np.array([start[0], 0.0, start[2]])
            assert record["start_distance"] == pytest.approx(env.privileged_geodesic(floor, goal.points), abs=1e-6)
            assert 0.0 < record["spl"] <= 1.0
        assert sum(r["path_length"] for r in records) == pytest.approx(env.get_metrics()["path_length"])
        assert env.get_metrics()["success"] == 1.0


def test_step_budget_is_per_subtask(micro_tasks):
    cfg, data_dir = micro_tasks
    sim = dataclasses.replace(cfg.sim, renderer="embree", max_steps=7)
    env = make_env(sim, data_dir, task=GOAT)
    agent = build_agent("random", env, cfg, seed=0).agent
    episode = GOAT.episodes(data_dir, "val_seen")[0]
    run_step_agent(env, agent, episode)
    records = env.subtask_metrics()
    assert len(records) == len(episode.subtasks)  # every sub-task ran, each ended by STOP or its 7 steps
    assert all(1 <= r["steps"] <= 7 for r in records) and env.steps == sum(r["steps"] for r in records)


class RecordingAgent:
    """An agent, recording what every decision saw."""

    def __init__(self, inner) -> None:
        self.inner = inner
        self.name = "recording"
        self.views: list[tuple[int, str, int, bool]] = []
        self.resets = 0

    def reset(self, episode) -> None:
        self.resets += 1
        self.inner.reset(episode)

    def observe(self, frame) -> None:
        self.inner.observe(frame)

    def decide(self, view: AgentView):
        self.views.append((view.subtask, view.instruction, len(view.objects), view.goal_image is not None))
        return self.inner.decide(view)


def test_the_map_and_object_bank_carry_over_and_the_instruction_changes(micro_tasks):
    cfg, data_dir = micro_tasks
    env = make_env(dataclasses.replace(cfg.sim, renderer="embree"), data_dir, task=SG3D)
    agent = RecordingAgent(build_agent("nearest-frontier", env, cfg, seed=0).agent)
    episode = SG3D.episodes(data_dir, "val")[0]
    run_decision_agent(env, agent, episode, cfg.protocol, cfg.mapping, cfg.sim.camera_height, cfg.perception)
    assert agent.resets == 1  # one episode, however many sub-tasks
    subtasks = [v[0] for v in agent.views]
    assert subtasks == sorted(subtasks) and len(set(subtasks)) >= 2
    goals = SG3D.subgoals(episode)
    for index, instruction, _, _ in agent.views:
        assert instruction == goals[index].instruction  # the accumulated step sentences
    assert goals[1].instruction.startswith(goals[0].instruction)
    # the bank never starts again: the first view of a later sub-task sees at least what the last
    # view of the earlier one saw
    banks = [v[2] for v in agent.views]
    assert banks == sorted(banks)
    assert len(env.subtask_metrics()) == len(episode.subtasks)


def test_image_subtasks_give_the_goal_image(micro_tasks):
    cfg, data_dir = micro_tasks
    env = make_env(dataclasses.replace(cfg.sim, renderer="embree"), data_dir, task=GOAT)
    for episode in GOAT.episodes(data_dir, "val_seen"):
        for index, goal in enumerate(GOAT.subgoals(episode)):
            if goal.image is None:
                continue
            obs = env.reset(episode, observe=False)
            while obs["subtask"] < index:
                obs = env.step(0, observe=False)  # STOP: on to the next sub-task
            image = obs["instance_imagegoal"]
            assert image.shape == (cfg.sim.height, cfg.sim.width, 3) and image.dtype == np.uint8
            assert obs["objectgoal"] == goal.category
            return
    pytest.skip("no image sub-task in these episodes")


def test_eval_lines_carry_subtasks_and_resume(micro_tasks, tmp_path):
    cfg, data_dir = micro_tasks
    out = tmp_path / "oracle-goat.jsonl"
    cfg = load_config("micro", MICRO_OVERRIDES + TASK_OVERRIDES + ["sim.renderer=embree"], seed=0)
    sets = MICRO_OVERRIDES + TASK_OVERRIDES + ["sim.renderer=embree"]
    plan = plan_eval(cfg, "micro", sets, data_dir, "val_seen", "oracle", 2, out, 1, task="goat")
    _, lines = evaluate(plan, progress=False)
    assert len(lines) == 2 and all(line["extra"]["task"] == "goat" for line in lines)
    (row,) = multigoal_rows(lines)
    assert row.sr == 1.0 and row.task_sr == 1.0
    before = out.read_bytes()
    report, again = evaluate(plan_eval(cfg, "micro", sets, data_dir, "val_seen", "oracle", 2, out, 1, task="goat"))
    assert report.ran == 0 and out.read_bytes() == before and again == lines
    # the OVON run of the same split is another benchmark: its file refuses these lines
    other = plan_eval(cfg, "micro", sets, data_dir, "val_seen", "oracle", 1, out, 1)
    with pytest.raises(Exception, match="benchmark"):
        evaluate(other, progress=False)


@pytest.mark.slow
def test_oracle_reaches_at_least_98_percent_and_random_at_most_5(micro_tasks):
    """The metric's sanity bounds on every evaluation episode of the fixture (both tasks)."""
    cfg, data_dir = micro_tasks
    for task, splits in ((GOAT, ("val_seen", "val_seen_synonyms", "val_unseen")), (SG3D, ("val",))):
        env = make_env(dataclasses.replace(cfg.sim, renderer="embree"), data_dir, task=task)
        for name in ("oracle", "random"):
            agent = build_agent(name, env, cfg, seed=0).agent
            outcomes = []
            for split in splits:
                for episode in task.episodes(data_dir, split):
                    run_step_agent(env, agent, episode)
                    outcomes += [r["success"] for r in env.subtask_metrics()]
            assert len(outcomes) >= 10
            rate = float(np.mean(outcomes))
            assert rate >= 0.98 if name == "oracle" else rate <= 0.05, (task.name, name, rate, len(outcomes))


def test_privileged_agents_follow_the_running_subtask(micro_tasks):
    """The teacher and the ground-truth recogniser know the running sub-task's instances: the
    teacher's lifelong episode succeeds at every sub-task it reaches in time."""
    cfg, data_dir = micro_tasks
    env = make_env(dataclasses.replace(cfg.sim, renderer="embree"), data_dir, task=SG3D)
    teacher = build_agent("teacher", env, cfg, seed=0).agent
    episode = SG3D.episodes(data_dir, "val")[0]
    run_decision_agent(env, teacher, episode, cfg.protocol, cfg.mapping, cfg.sim.camera_height, cfg.perception)
    records = env.subtask_metrics()
    assert len(records) == len(episode.subtasks)
    assert np.mean([r["success"] for r in records]) >= 0.5, records


def test_decision_lists_of_a_task_carry_each_subtask_instruction(micro_tasks, tmp_path):
    """What task-specific encoder weights train on: the teacher's decisions on the task's train
    episodes, each with the instruction and category of the sub-task it was made for."""
    from softnav.teacher.collect import collect_decision_lists, is_collected
    from softnav.teacher.decision_lists import load_decision_lists

    cfg, data_dir = micro_tasks
    cfg = load_config("micro", MICRO_OVERRIDES + TASK_OVERRIDES + ["sim.renderer=embree"], seed=0)
    sets = MICRO_OVERRIDES + TASK_OVERRIDES + ["sim.renderer=embree"]
    out = tmp_path / "decisions"
    collect_decision_lists(cfg, "micro", sets, data_dir, "train", out, 1, progress=False, task="sg3d")
    assert is_collected(out, "train", data_dir, 1, task="sg3d")
    records = load_decision_lists(out).records
    episode = SG3D.episodes(data_dir, "train")[0]
    goals = {g.instruction: g.category for g in SG3D.subgoals(episode)}
    assert {r.instruction for r in records} <= set(goals) and len({r.instruction for r in records}) >= 2
    assert all(r.category == goals[r.instruction] for r in records)


def test_the_3d_policy_reads_each_subtask_instruction_through_its_text_encoder(micro_tasks, tmp_path):
    """A description (and SG3D's accumulated steps) reaches the scene encoder as its instruction."""
    from test_encoders_synthetic import SMALL_FEATURES

    from softnav.encoders.config import SceneEncoderConfig
    from softnav.encoders.scene import SceneEncoder
    from softnav.encoders.text import TextEncoder

    cfg, data_dir = micro_tasks
    small = SceneEncoderConfig(embed_dim=32, num_layers=1, num_heads=2, point_hidden=16, crop_hidden=8,
                               features=SMALL_FEATURES)  # fmt: skip
    SceneEncoder(small, TextEncoder()).save_pretrained(tmp_path / "run" / "encoder")
    env = make_env(dataclasses.replace(cfg.sim, renderer="embree", max_steps=60), data_dir, task=SG3D)
    policy = RecordingAgent(build_agent("3d-policy", env, cfg, seed=0, checkpoint=str(tmp_path / "run")).agent)
    episode = SG3D.episodes(data_dir, "val")[0]
    run_decision_agent(env, policy, episode, cfg.protocol, cfg.mapping, cfg.sim.camera_height, cfg.perception)
    assert len(env.subtask_metrics()) == len(episode.subtasks)
    goals = [g.instruction for g in SG3D.subgoals(episode)]
    seen = [instruction for _, instruction, _, _ in policy.views]  # what the encoder was asked
    assert seen and set(seen) <= set(goals) and len(set(seen)) >= 2


def test_an_agent_that_gives_up_fails_the_subtasks_it_never_finished(micro_tasks):
    cfg, data_dir = micro_tasks
    env = make_env(dataclasses.replace(cfg.sim, renderer="embree"), data_dir, task=SG3D)
    agent = build_agent("nearest-frontier", env, cfg, seed=0).agent
    episode = SG3D.episodes(data_dir, "val")[0]
    protocol = dataclasses.replace(cfg.protocol, max_decisions=1)  # one decision, then the loop ends
    run_decision_agent(env, agent, episode, protocol, cfg.mapping, cfg.sim.camera_height, cfg.perception)
    assert not env.episode_over
    records = env.subtask_metrics()
    assert len(records) == len(episode.subtasks) and all(r["success"] == 0.0 for r in records[1:])
    assert records[-1]["steps"] == 0 and records[-1]["start_distance"] > 0
    assert env.get_metrics()["success"] == 0.0


def test_a_task_encoder_collects_at_most_its_train_split(micro_tasks):
    from softnav.pipeline.encoder import train_episode_count
    from softnav.sim.task import task_named

    _, data_dir = micro_tasks
    for task in ("goat", "sg3d"):
        available = len(task_named(task).episodes(data_dir, "train"))
        assert train_episode_count(10**6, task, data_dir) == available
        assert train_episode_count(1, task, data_dir) == 1
    assert train_episode_count(10**6, "ovon", data_dir) == 10**6  # OVON keeps the one-line error


class UnsureGoalEncoder:
    """A stand-in for a trained encoder that has seen the running sub-task's goal but is never sure
    enough to stop there: the decision head says "object", the goal (known by the simulator's
    instance ids, as the ground-truth recogniser knows it) is grounded 0.4, below the stop rule's
    0.5, every other object 0.1, every frontier alike."""

    decision_threshold = 0.0
    novel_name_stop = None
    text_encoder = None

    def __init__(self, episode) -> None:
        from softnav.teacher.privileged import GroundTruthRecogniser

        self.vocabulary: list[str] = []
        self.truth = GroundTruthRecogniser()
        self.truth.reset(episode)

    def goal(self, view: AgentView):
        return self.truth.find_goal(view)

    def encode_view(self, view: AgentView, naming: bool = False):
        from softnav.policy.scene_encoding import EncodedView, HeadReadout

        goal = self.goal(view)
        probs = [0.4 if goal is not None and obj.instance_key == goal.instance_key else 0.1 for obj in view.objects]
        return EncodedView(None, HeadReadout(1.0, np.zeros(len(view.frontiers)), np.asarray(probs)))


class GoalRecordingAgent:
    """An agent, recording each decision with its sub-task, frontier count and the goal in the bank."""

    def __init__(self, inner, encoder: UnsureGoalEncoder) -> None:
        self.inner, self.encoder, self.name = inner, encoder, inner.name
        self.decisions: list[tuple] = []

    def reset(self, episode) -> None:
        self.inner.reset(episode)

    def observe(self, frame) -> None:
        self.inner.observe(frame)

    def decide(self, view: AgentView):
        decision = self.inner.decide(view)
        self.decisions.append((view.subtask, len(view.frontiers), self.encoder.goal(view), decision))
        return decision


def test_after_a_stop_a_goal_seen_below_the_stop_rule_is_reached_not_given_up(micro_tasks):
    """In an explored home (no frontier left) a later sub-task whose goal the bank holds, grounded
    below the stop rule, goes to that object and stops there (best-object); under the paper's rescue
    it rescues twice and stops in place: 25 steps, 0 m."""
    from softnav.policy.agents import StopRule, ThreeDPolicyAgent
    from softnav.types import OBJECT

    cfg, data_dir = micro_tasks
    env = make_env(dataclasses.replace(cfg.sim, renderer="embree"), data_dir, task=GOAT)
    episode = GOAT.episodes(data_dir, "val_seen")[1]
    runs = {}
    for exhausted in ("best-object", "rescue"):
        encoder = UnsureGoalEncoder(episode)
        agent = GoalRecordingAgent(ThreeDPolicyAgent(encoder, StopRule(0.5, 0.0, exhausted)), encoder)
        run_decision_agent(env, agent, episode, cfg.protocol, cfg.mapping, cfg.sim.camera_height, cfg.perception)
        runs[exhausted] = (env.subtask_metrics(), agent.decisions)
    records, decisions = runs["best-object"]
    assert records[0]["steps"] < cfg.sim.max_steps  # the first sub-task ended with a STOP
    frontiers, goal, decision = next(d[1:] for d in decisions if d[0] == 1)  # the next one's first decision
    assert frontiers == 0 and goal is not None  # nothing left to explore; its goal is in the bank
    assert decision.kind == OBJECT and decision.stop_at_target and decision.entity_id == goal.object_id
    assert records[1]["path_length"] > 0 and records[1]["success"] == 1.0  # it went there, and reached it
    rescued, rescue_decisions = runs["rescue"]
    assert rescued[0]["steps"] < cfg.sim.max_steps  # its first sub-task also ended with a STOP
    assert [d[3].rescue for d in rescue_decisions if d[0] == 1] == [True, True]
    assert rescued[1]["steps"] == 2 * cfg.protocol.look_around_turns + 1 and rescued[1]["path_length"] == 0.0
    assert rescued[1]["success"] == 0.0
    assert sum(r["success"] for r in records[1:]) > sum(r["success"] for r in rescued[1:])
