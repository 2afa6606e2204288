"""The whole `softnav reproduce` pipeline on a very small preset: every stage runs, the report is
filled from real result lines, and a second run resumes with nothing left to do."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest
from typer.testing import CliRunner

from softnav.cli import app
from softnav.config import load_config
from softnav.evaluate.checkpoints import build_softnav_agent
from softnav.evaluate.variants import reproduced_agents, reproduced_trained
from softnav.pipeline.reproduce import SPLITS, Reproduction
from softnav.sim.benchmark import scene_ids
from softnav.teacher.sft_samples import load_sft_samples

EVAL_AGENTS = reproduced_agents()

# Every stage at a size that only checks the plumbing: the numbers mean nothing. The privileged
# teacher stands in for the 3d-policy when collecting SFT samples, as a barely trained encoder
# succeeds in no episode.
OVERRIDES = [
    "dataset.homes={train: 2, val_seen: 1, val_seen_synonyms: 1, val_unseen: 1}",
    "dataset.episodes_per_home=2",
    "sim.width=90",
    "sim.height=160",
    "encoder_training.collect_episodes=2",
    "encoder_training.zero_shot_episodes=1",
    "encoder_training.epochs=1",
    "base_lm.steps=2",
    "reproduce.sft_samples=4",
    "reproduce.sft_episodes_per_home=3",  # the SFT teacher plays a larger benchmark on the same homes
    "reproduce.sft_teacher=privileged",
    "protocol.max_decisions=4",
    "protocol.max_steps_per_target=25",
    "prompt.max_entities=12",
]


@pytest.mark.slow
def test_reproduce_runs_every_stage_and_resumes(tmp_path, capsys):
    cfg = load_config("micro", OVERRIDES, seed=0)
    rep = Reproduction(
        cfg=cfg, preset="micro", overrides=OVERRIDES, data_dir=tmp_path / "data", out=tmp_path / "report",
        episodes=1, workers=1, sft_samples=cfg.reproduce.sft_samples, progress=True,
    )  # fmt: skip
    rep.run()
    stages = json.loads((rep.out / "stages.json").read_text())
    expected = {"benchmark", "encoder", "base_lm", "sft_samples", "eval", "report"}
    expected |= {f"train:{v.name}" for v in reproduced_trained()}
    assert expected <= set(stages) and all(stage["complete"] for stage in stages.values())
    assert set(stages["eval"]["detail"]) == {f"{agent}:{split}" for agent in EVAL_AGENTS for split in SPLITS}
    sft_data = Path(stages["sft_samples"]["detail"]["benchmark"])
    assert sft_data.parent == tmp_path and sft_data != tmp_path / "data"
    assert json.loads((sft_data / "MANIFEST.json").read_text())["identity"]["dataset"]["episodes_per_home"] == 3
    assert {s.scene_id for s in load_sft_samples(rep.out / "sft_samples")} <= set(scene_ids(cfg, "train"))
    for agent in EVAL_AGENTS:
        for split in SPLITS:
            header, *lines = (rep.out / "results" / agent / f"{split}.jsonl").read_text().splitlines()
            assert len(lines) == 1 and json.loads(lines[0])["agent"] == agent
            assert json.loads(header)["run"]["agent"] == agent and json.loads(header)["run"]["split"] == split
    report = (rep.out / "README.md").read_text()
    for heading in ("OVON table", "Representation-gap ablation", "Significance", "Token selection", "Decisions on"):
        assert heading in report
    for versus in ("Text-Hint + LoRA (A) vs SoftNav (B)", "Rich-Text (A) vs SoftNav (B)", "3d-policy, the teacher (A)"):
        table = report.split(versus, 1)[1].split("\n\n", 2)[1]  # the paired bootstrap's rows after the title
        assert table.count("| Val Seen | Δ") == 2, versus  # ΔSR and ΔSPL
    assert (rep.out / "umap_embeddings.png").exists() and (rep.out / "latency.png").exists()
    number = r"\*\*-?[01]\.\d{3}\*\*"  # C5: cluster agreement with the raw tokens, beside the UMAP figure
    assert re.search(rf"projected \(SoftNav\) {number}, text-serialised \(Text-Hint\) {number}", report)
    assert list((rep.out / "trajectories").glob("*.png")), "SoftNav's val_unseen episode is drawn during eval"
    capsys.readouterr()
    rep.run()  # resumes: every stage is skipped
    assert capsys.readouterr().out.count("done already") == len(stages)

    # `softnav train sft` trains one variant from the same parts into a checkpoint `softnav eval` loads
    sets = [arg for item in OVERRIDES for arg in ("--set", item)]
    parts = ["--samples", str(rep.out / "sft_samples"), "--encoder", str(rep.out / "encoder")]
    out = tmp_path / "cli-softnav"
    args = ["train", "sft", "--agent", "softnav", *parts, "--base-lm", str(rep.out / "base_lm"), "--out", str(out)]
    trained = CliRunner().invoke(app, [*args, "--preset", "micro", *sets])
    assert trained.exit_code == 0, trained.output
    assert "optimizer steps" in trained.output and "held-out SFT samples" in trained.output
    agent = build_softnav_agent("softnav", cfg, str(out))
    assert agent.name == "softnav" and (out / "encoder").is_symlink()
    no_base = CliRunner().invoke(app, ["train", "sft", "--agent", "softnav", *parts, "--out", str(out), *sets])
    assert no_base.exit_code == 2 and "needs --base-lm" in no_base.output


def test_train_sft_names_a_bad_agent_or_directory(tmp_path):
    def run(*args: str) -> str:
        result = CliRunner().invoke(app, ["train", "sft", *args, "--out", str(tmp_path / "out")])
        assert result.exit_code == 2 and "Traceback" not in result.output
        return result.output

    common = ["--samples", str(tmp_path), "--encoder", str(tmp_path), "--base-lm", str(tmp_path)]
    assert "expected one of softnav, text-hint-lora" in run("--agent", "text-hint", *common)
    assert "no scene encoder there" in run("--agent", "softnav", *common)
    missing = ["--samples", str(tmp_path / "nowhere"), "--encoder", str(tmp_path), "--base-lm", str(tmp_path)]
    message = run("--agent", "softnav", *missing)
    assert "--samples" in message and "not a directory" in message


def test_reuse_encoder_needs_a_train_encoder_directory(tmp_path):
    cfg = load_config("micro", OVERRIDES, seed=0)
    rep = Reproduction(
        cfg=cfg, preset="micro", overrides=OVERRIDES, data_dir=tmp_path / "data", out=tmp_path / "report",
        episodes=1, workers=1, sft_samples=4, progress=False, reuse_encoder=tmp_path / "not-an-encoder",
    )  # fmt: skip
    with pytest.raises(FileNotFoundError, match=r"no pipeline\.json; expected a `softnav train encoder --out` dir"):
        rep.encoder()
    assert not (rep.out / "encoder").exists()


@pytest.mark.parametrize("task_encoders", [False, True])
def test_task_rows_read_the_tasks_own_encoder_when_asked(tmp_path, monkeypatch, task_encoders):
    """`reproduce.task_encoders`: each task's encoder is trained on that task (its stage writes
    OUT/encoder-<task>), the 3d-policy and nearest-frontier read it as their checkpoint and SoftNav
    under its own checkpoint's projector and LM; OVON's rows, and every row without it, read OVON's."""
    import softnav.pipeline.encoder as encoder_pipeline
    import softnav.pipeline.reproduce as reproduce

    overrides = [*OVERRIDES, "reproduce.tasks=[goat, sg3d]", f"reproduce.task_encoders={str(task_encoders).lower()}"]
    cfg = load_config("micro", overrides, seed=0)
    rep = Reproduction(
        cfg=cfg, preset="micro", overrides=overrides, data_dir=tmp_path / "data", out=tmp_path / "report",
        episodes=1, workers=1, sft_samples=4, progress=False,
    )  # fmt: skip
    planned: dict[tuple[str, str], tuple[str, str]] = {}

    def plan_eval(cfg, preset, overrides, data_dir, split, agent, episodes, out, workers, checkpoint=None, **kw):
        planned[agent, kw.get("task", "ovon")] = (checkpoint, cfg.eval.scene_encoder)

    monkeypatch.setattr(reproduce, "plan_eval", plan_eval)
    for task, split in (("ovon", "val_seen"), ("goat", "val_unseen"), ("sg3d", "val")):
        for agent in reproduce.TASK_AGENTS:
            rep.plan(agent, split, task)
    ovon = str(rep.out / "encoder")
    for agent in ("3d-policy", "nearest-frontier"):
        assert planned[agent, "ovon"] == (ovon, "")
    assert planned["softnav", "ovon"] == (str(rep.checkpoint("softnav")), "")
    for task in ("goat", "sg3d"):
        own = str(rep.task_encoder(task)) if task_encoders else ovon
        assert planned["3d-policy", task] == planned["nearest-frontier", task] == (own, "")
        assert planned["softnav", task] == (str(rep.checkpoint("softnav")), own if task_encoders else "")

    trained: list[tuple[str, object]] = []

    def run_encoder_pipeline(cfg, preset, overrides, data_dir, out_dir, progress=True, task="ovon"):
        trained.append((task, out_dir))
        return encoder_pipeline.PipelineReport(out_dir)

    monkeypatch.setattr(encoder_pipeline, "run_encoder_pipeline", run_encoder_pipeline)
    rep.train_task_encoder("sg3d")
    assert trained == [("sg3d", rep.task_encoder("sg3d"))]
