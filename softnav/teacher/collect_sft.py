"""Collect SFT samples as the paper does: the 3D-policy teacher's decisions in its successful episodes.

The teacher is the frozen scene encoder with MTU3D's rule (`ThreeDPolicyAgent`) — the system the
paper distils from — run on `train` homes through the one decision loop. `reproduce.sft_teacher`
swaps in another (`SFT_TEACHERS`, `sft_teacher`): the privileged geodesic teacher, for smoke tests
whose barely trained encoder never succeeds, or a privileged frontier choice held to SoftNav's
guardrail behind the 3d-policy's own stop rule (targets the student can take). At every decision the
recorder keeps what the SoftNav policy will see at that step: the encoder's `SceneTokens`
(frontiers first), the visual-memory tokens of the last K frames, the instruction and its text
embedding, the agent's pose and the episode frame; and the teacher's target as the label, with
its kind and its row among the entities. Episodes that fail are run to the end and their
decisions dropped (only successes teach), but they are marked done so a resumed collection does
not run them again. Collection stops once `target_samples` samples are written; under such a cap
the episodes are played in rounds over the homes (`in_rounds`), so the samples come from every train
home alike rather than from the homes that sort first (at the price of building a home per episode:
0.4-0.7 s for a tiny home; without a cap every episode is played, home by home).

Privileged only in that success is read from the simulator's metrics to filter episodes.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from softnav._configbase import ConfigError
from softnav.config import ADDED_LATER, Config
from softnav.encoders.scene import SceneEncoder
from softnav.encoders.visual import FrameMemory, VisualStream
from softnav.persistence import directory_digest
from softnav.policy.agents import EncoderRecogniser, load_frozen_encoder, stop_rule, three_d_policy
from softnav.policy.baselines import FrontierAgent
from softnav.policy.decision import frontier_guardrail
from softnav.policy.prompts import instruction_for
from softnav.policy.protocol import AgentView, NavigationEnv, run_decision_agent
from softnav.policy.scene_encoding import ViewEncoder, as_view_encoder
from softnav.sim.benchmark import default_data_dir, ensure_benchmark, is_released_dataset, load_episodes
from softnav.sim.env import make_env
from softnav.sim.renderers import choose_renderer
from softnav.teacher.collect import choose_episodes, in_rounds, ordered_in_workers, seed_episode
from softnav.teacher.privileged import TeacherAgent
from softnav.teacher.sft_samples import MANIFEST, SFTSample, SFTSampleWriter
from softnav.types import Decision, EpisodeSpec, Frame, Pose
from softnav.workers import WorkerJob


@dataclass(frozen=True)
class SFTCollectJob(WorkerJob):
    """An SFT-sample collection with one frozen encoder, as a worker process rebuilds it."""

    encoder_dir: str = ""
    workers: int = 1
    split: str = "train"  # another split's decisions score a policy; they never train one


class RecordingPolicy:
    """A teacher, plus one `SFTSample` per decision of the policy's own inputs."""

    def __init__(
        self, teacher: Any, encoder: ViewEncoder | SceneEncoder, visual: VisualStream, memory_frames: int, cfg: Config
    ) -> None:
        self.teacher = teacher
        self.encoder = as_view_encoder(encoder)
        self.name = teacher.name
        self.memory = FrameMemory(visual, memory_frames)
        self.cfg = cfg
        self.episode: EpisodeSpec | None = None
        self.samples: list[SFTSample] = []

    def reset(self, episode: EpisodeSpec) -> None:
        self.episode = episode
        self.samples = []
        self.memory.reset()
        self.teacher.reset(episode)

    def observe(self, frame: Frame) -> None:
        self.memory.add(frame.rgb)

    def decide(self, view: AgentView) -> Decision:
        assert self.episode is not None
        decision = self.teacher.decide(view)
        if decision.rescue:
            return decision
        tokens = self.encoder.encode_view(view).tokens
        visual = self.memory.tokens()
        match = np.flatnonzero((tokens.kinds == decision.kind) & (tokens.entity_ids == decision.entity_id))
        instruction = instruction_for(view.instruction, self.cfg.prompt)
        embeddings = tokens.embeddings
        tokens.embeddings = embeddings.detach().cpu().numpy() if torch.is_tensor(embeddings) else np.asarray(embeddings)
        self.samples.append(
            SFTSample(
                episode_id=self.episode.episode_id,
                scene_id=self.episode.scene_id,
                step=int(view.step),
                category=view.instruction,
                instruction=instruction,
                scene=tokens,
                agent=Pose(tuple(float(v) for v in view.position), float(view.yaw)),  # type: ignore[arg-type]
                frame=view.frame,
                target_position=np.asarray(decision.target, dtype=np.float64),
                target_kind=int(decision.kind),
                target_index=int(match[0]) if len(match) else -1,
                visual=None if visual is None else visual.detach().cpu().numpy(),
                instruction_embedding=self.encoder.text_encoder.encode([instruction])[0].cpu().numpy(),
                extra={"decision_index": int(view.decision_index)},
            )
        )
        return decision


# whose decisions are distilled (`reproduce.sft_teacher`); the first is the paper's
SFT_TEACHERS = ("3d-policy", "privileged", "best-eligible-frontier")


def check_sft_teacher(name: str) -> None:
    if name not in SFT_TEACHERS:
        raise ValueError(f"reproduce.sft_teacher {name!r}: expected one of {', '.join(SFT_TEACHERS)}")


def sft_teacher(cfg: Config, env: NavigationEnv, encoder: SceneEncoder, seed: int) -> Any:
    """The teacher `reproduce.sft_teacher` names.

    - `3d-policy`: MTU3D's rule on the frozen encoder, as evaluated (the paper's teacher);
    - `privileged`: the geodesic teacher that sees the goal instances (`TeacherAgent`, "best");
    - `best-eligible-frontier`: among the frontiers SoftNav's guardrail allows (`decision.ratio`),
      the one with the shortest geodesic path to the goal, behind the 3d-policy's stop rule (the
      encoder recogniser). Its frontier targets are privileged; every one is a frontier the
      student's answer may snap to, and its objects are the ones the encoder itself would stop at.
      The agent `softnav eval --agent best-frontier --set eval.recogniser=encoder --set
      eval.frontier_guardrail=true` plays the same.
    """
    check_sft_teacher(cfg.reproduce.sft_teacher)
    if cfg.reproduce.sft_teacher == "3d-policy":
        return three_d_policy(encoder, cfg.eval)
    if cfg.reproduce.sft_teacher == "privileged":
        return TeacherAgent(env, strategy="best", seed=seed)
    eligible = frontier_guardrail(cfg.decision.ratio, cfg.decision.ratio_floor)
    recogniser = EncoderRecogniser(encoder, stop_rule(cfg.eval))
    return FrontierAgent("best", recogniser, seed, env.privileged_geodesic, eligible)


def teacher_settings(cfg: Config) -> dict[str, Any]:
    """The settings the configured teacher's decisions depend on (a pool's provenance records them)."""
    check_sft_teacher(cfg.reproduce.sft_teacher)
    if cfg.reproduce.sft_teacher == "privileged":
        return {}
    stop = {f"stop_{key}": value for key, value in dataclasses.asdict(stop_rule(cfg.eval)).items()}  # as built
    if stop.get("stop_reserve_steps") == ADDED_LATER["eval.reserve_steps"]:  # as every pool before it: still matches
        stop.pop("stop_reserve_steps")
    if cfg.reproduce.sft_teacher == "3d-policy":
        return {**stop, "frontier_distance_weight": cfg.eval.frontier_distance_weight}
    return {**stop, "guardrail_ratio": cfg.decision.ratio, "guardrail_ratio_floor": cfg.decision.ratio_floor}


_STATE: dict[str, Any] = {}


def _init(job: SFTCollectJob) -> None:
    if job.workers > 1:
        torch.set_num_threads(1)
    cfg = job.config()
    threads = 1 if job.workers > 1 else None
    env = make_env(cfg.sim, job.data_dir, render_threads=threads)
    encoder = load_frozen_encoder(job.encoder_dir)
    teacher = sft_teacher(cfg, env, encoder, job.seed)
    _STATE.clear()
    _STATE.update(
        cfg=cfg,
        env=env,
        episodes={e.episode_id: e for e in load_episodes(Path(job.data_dir), job.split)},
        recorder=RecordingPolicy(teacher, encoder, VisualStream(cfg.visual).eval(), cfg.visual.memory_frames, cfg),
    )


def _run(job: SFTCollectJob, episode_id: str) -> tuple[str, list[SFTSample]]:
    if not _STATE:
        _init(job)
    cfg: Config = _STATE["cfg"]
    env: NavigationEnv = _STATE["env"]
    recorder: RecordingPolicy = _STATE["recorder"]
    seed_episode(episode_id, job.seed)
    episode = _STATE["episodes"][episode_id]
    run_decision_agent(env, recorder, episode, cfg.protocol, cfg.mapping, camera_height=cfg.sim.camera_height)
    return episode_id, recorder.samples if env.get_metrics()["success"] else []


def _results(job: SFTCollectJob, todo: list[str]) -> Iterator[tuple[str, list[SFTSample]]]:
    return ordered_in_workers(_init, _run, job, todo, job.workers, _STATE)


def samples_on_disk(out_dir: Path) -> int:
    """Samples listed complete in a sample directory's manifest (0 when there is none)."""
    path = Path(out_dir) / MANIFEST
    if not path.exists():
        return 0
    return sum(int(shard["n_samples"]) for shard in json.loads(path.read_text())["shards"])


@dataclass(frozen=True)
class SFTCollectReport:
    out_dir: Path
    samples: int  # in the directory after this call
    episodes_run: int
    successful_episodes: int


@dataclass(frozen=True)
class SFTBenchmark:
    """Where the SFT teacher plays: the config its workers rebuild (from `overrides`) and the benchmark."""

    cfg: Config
    overrides: list[str]
    data_dir: Path


def sft_benchmark(cfg: Config, overrides: Sequence[str], data_dir: Path, progress: bool = True) -> SFTBenchmark:
    """The benchmark whose train episodes the SFT teacher plays, generated if it is missing.

    With `reproduce.sft_episodes_per_home` 0 (or the benchmark's own count) it is `data_dir` itself.
    Otherwise it is the same benchmark with that many episodes per home, beside `data_dir` under the
    name `softnav generate --set dataset.episodes_per_home=N` gives it: the homes are the same, and
    the first `dataset.episodes_per_home` episodes of every home are `data_dir`'s, byte for byte
    (episodes are drawn in order from a per-home seed), so the teacher sees more starts in the homes
    the encoder was trained on and nothing of the evaluation splits changes. The learning study's
    4,800-sample point needed 64 episodes per home (docs/results-learning-study.md)."""
    per_home = cfg.reproduce.sft_episodes_per_home
    if per_home in (0, cfg.dataset.episodes_per_home):
        return SFTBenchmark(cfg, list(overrides), ensure_benchmark(Path(data_dir), cfg, progress=progress))
    if is_released_dataset(Path(data_dir)):
        raise ConfigError(
            f"reproduce.sft_episodes_per_home = {per_home}: adds episodes to a generated benchmark, but"
            f" {data_dir} holds released episodes; set it to 0 to collect from those"
        )
    more = dataclasses.replace(cfg, dataset=dataclasses.replace(cfg.dataset, episodes_per_home=per_home))
    beside = Path(data_dir).parent / default_data_dir(more).name
    sets = [*overrides, f"dataset.episodes_per_home={per_home}"]
    return SFTBenchmark(more, sets, ensure_benchmark(beside, more, progress=progress))


def collect_sft_samples(
    cfg: Config, preset: str, overrides: list[str], data_dir: Path, encoder_dir: Path, out_dir: Path,
    target_samples: int, workers: int = 1, progress: bool = True, episodes: int | None = None,
    split: str = "train",
) -> SFTCollectReport:  # fmt: skip
    """Collect (or resume) until `out_dir` holds at least `target_samples` samples (0: no cap, as in
    `reproduce.sft_samples`) or train runs out.

    `episodes` limits the run to that many train episodes spread over every home (`choose_episodes`),
    so that a collection that stops early still covers every home; a later call with more extends it.
    `split`: the teacher's decisions on another split's episodes (the same `episodes` that `softnav
    eval --episodes` plays), to measure how often a policy agrees with them there; never to train on.
    """
    if target_samples < 0:
        raise ValueError(f"target_samples {target_samples}: expected a positive number, or 0 for no cap")
    capped = target_samples > 0
    cap = target_samples if capped else float("inf")
    check_sft_teacher(cfg.reproduce.sft_teacher)  # here, not in a worker
    choose_renderer(cfg.sim.renderer)  # here, once, before any worker: says which; `gl` unavailable fails now
    provenance = {"teacher": cfg.reproduce.sft_teacher, "teacher_settings": teacher_settings(cfg), "split": split,
                  "encoder": directory_digest(encoder_dir)}  # fmt: skip
    writer = SFTSampleWriter(out_dir, provenance=provenance)
    have = samples_on_disk(Path(out_dir))
    chosen = choose_episodes(load_episodes(Path(data_dir), split), episodes)
    todo = [e.episode_id for e in (in_rounds(chosen) if capped else chosen) if not writer.is_complete(e.episode_id)]
    job = SFTCollectJob(preset=preset, overrides=tuple(overrides), seed=cfg.seed, data_dir=str(data_dir),
                        encoder_dir=str(encoder_dir), workers=workers, split=split)  # fmt: skip
    # without a cap the bar counts episodes: how many samples they will give is not known ahead
    bar = tqdm(
        total=target_samples if capped else len(todo), initial=min(have, target_samples) if capped else 0,
        desc="SFT samples" if capped else "SFT episodes", disable=not progress,
    )  # fmt: skip
    ran = successes = 0
    try:
        if have < cap and todo:
            for episode_id, samples in _results(job, todo):
                for sample in samples:
                    writer.add(sample)
                writer.end_episode(episode_id)
                ran += 1
                successes += int(bool(samples))
                have += len(samples)
                bar.update(min(len(samples), max(0, cap - bar.n)) if capped else 1)
                bar.set_postfix(episodes=ran, successful=successes, samples=have)
                if have >= cap:
                    break
    finally:
        writer.close()
        bar.close()
    return SFTCollectReport(Path(out_dir), have, ran, successes)
