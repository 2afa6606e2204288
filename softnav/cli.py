"""The `softnav` command. Thin: it parses, then calls a module that does the work."""

from __future__ import annotations

import json
import sys
import warnings
from pathlib import Path
from typing import Annotated, Any

import click
import typer
from typer.core import TyperGroup

from softnav._configbase import ConfigError
from softnav.checkpoint_parts import ENCODER_DIR, POLICY_DIR
from softnav.config import Config, load_config
from softnav.errors import SoftNavError

_DEBUG = "softnav.debug"  # key of `--debug` in the click context's meta, shared by every subcommand


def _one_line(err: BaseException) -> str:
    """The message of a project error or an OSError on one line, naming the path where there is one."""
    if isinstance(err, OSError) and err.strerror:
        paths = [str(p) for p in (err.filename, err.filename2) if p is not None]
        text = f"{' -> '.join(paths)}: {err.strerror}" if paths else err.strerror
    else:
        text = str(err) or type(err).__name__
    return " ".join(text.split())


def _show_warning(message: Any, category: Any, filename: str, lineno: int, file: Any = None, line: Any = None) -> None:
    typer.secho(f"warning: {message}", fg=typer.colors.YELLOW, err=True)


class _Commands(TyperGroup):
    """Every command's input errors (`SoftNavError`) and OSErrors print as one line and exit 2,
    and warnings as one line; `softnav --debug` lets errors through with their traceback."""

    def invoke(self, ctx: click.Context) -> Any:
        with warnings.catch_warnings():
            warnings.showwarning = _show_warning
            try:
                return super().invoke(ctx)
            except (SoftNavError, OSError) as err:
                if ctx.meta.get(_DEBUG):
                    raise
                typer.secho(f"error: {_one_line(err)}", fg=typer.colors.RED, err=True)
                raise typer.Exit(2) from None


app = typer.Typer(
    cls=_Commands, add_completion=False, no_args_is_help=True, help=__doc__, pretty_exceptions_enable=False
)


@app.callback()
def _options(
    ctx: typer.Context,
    debug: Annotated[bool, typer.Option("--debug", help="Show the traceback of an error instead of one line.")] = False,
) -> None:
    ctx.meta[_DEBUG] = debug


Preset = Annotated[str, typer.Option("--preset", help="Preset name (micro, tiny, paper) or a YAML file.")]
Seed = Annotated[int, typer.Option("--seed", help="Seed for scenes, episodes, sampling and numbers.")]
Sets = Annotated[list[str] | None, typer.Option("--set", help="Override a config value: --set sim.width=180.")]
DataDir = Annotated[
    Path | None,
    typer.Option(
        "--data-dir",
        help="Where the embedded benchmark lives; generated there on first use. "
        "Default: data/benchmark-seed<SEED>-<config digest> under the current directory.",
    ),
]
ScenesDir = Annotated[
    Path | None,
    typer.Option(
        "--scenes-dir",
        help="Where scanned scenes live (HM3D: the directory holding hm3d/<split>/<NNNNN-name>/), for "
        "episodes whose scene_id names a scene file, e.g. an HM3D-OVON split given as --data-dir.",
    ),
]


def _with_scenes_dir(sets: list[str] | None, scenes_dir: Path | None) -> list[str]:
    """The overrides, plus sim.scenes_dir when --scenes-dir was given (workers rebuild the config)."""
    if scenes_dir is None:
        return list(sets or [])
    if not scenes_dir.is_dir():
        _fail(f"--scenes-dir {scenes_dir}: not a directory")
    return [*(sets or []), f"sim.scenes_dir={json.dumps(str(scenes_dir.resolve()))}"]


def _config(preset: str, sets: list[str] | None, seed: int) -> Config:
    try:
        return load_config(preset, sets or [], seed=seed)
    except ConfigError as err:
        _fail(str(err))
        raise  # unreachable


Backend = Annotated[
    str | None,
    typer.Option("--backend", help="Where episodes run: process (a pool here) or ray. Sets eval.backend."),
]
RayAddress = Annotated[
    str | None,
    typer.Option("--ray-address", help="With --backend ray: a running cluster's address (default: a local Ray)."),
]


def _backend_sets(sets: list[str] | None, backend: str | None, ray_address: str | None) -> list[str]:
    """`--backend` and `--ray-address` as the `--set eval.*` overrides they stand for."""
    extra = [f"eval.backend={json.dumps(backend)}"] if backend is not None else []
    extra += [f"eval.ray_address={json.dumps(ray_address)}"] if ray_address is not None else []
    return [*(sets or []), *extra]


def _check_backend(cfg: Config) -> None:
    """Fail at once, in one line, when Ray is asked for and not installed."""
    if cfg.eval.backend == "ray":
        from softnav.evaluate.ray_runner import RayUnavailableError, require_ray

        try:
            require_ray()
        except RayUnavailableError as err:
            _fail(str(err))


def _fail(message: str) -> None:
    typer.secho(f"error: {message}", fg=typer.colors.RED, err=True)
    raise typer.Exit(2)


def _positive(option: str, value: int | None) -> None:
    """A count given on the command line must be positive: refused before any work starts."""
    if value is not None and value <= 0:
        _fail(f"{option} {value}: expected a positive integer")


def _data_dir(cfg: Config, data_dir: Path | None) -> Path:
    from softnav.sim.benchmark import default_data_dir

    return data_dir if data_dir is not None else default_data_dir(cfg)


TaskName = Annotated[
    str,
    typer.Option(
        "--task",
        help="ovon (object goals), goat (GOAT-Bench-style multi-modal lifelong) or sg3d (sequential steps).",
    ),
]


def _check_task(task: str) -> None:
    from softnav.sim.task import TASKS

    if task not in TASKS:
        _fail(f"--task {task!r}: expected one of {', '.join(TASKS)}")


def _ensure(root: Path, cfg: Config, task: str) -> Path:
    """The benchmark (and the task's episodes on its homes) at `root`, generated where missing."""
    from softnav.sim.benchmark import ensure_benchmark

    path = ensure_benchmark(root, cfg)
    if task != "ovon":
        from softnav.sim.multigoal import ensure_task_benchmark

        return ensure_task_benchmark(path, cfg, task)
    return path


@app.command()
def generate(
    preset: Preset = "tiny", seed: Seed = 0, sets: Sets = None, data_dir: DataDir = None, task: TaskName = "ovon"
) -> None:
    """Generate the embedded benchmark (homes and OVON-layout episodes for every split); with
    --task goat|sg3d, also that task's episodes on the same homes."""
    _check_task(task)
    cfg = _config(preset, sets, seed)
    path = _ensure(_data_dir(cfg, data_dir), cfg, task)
    typer.echo(f"{task} benchmark ready at {path}")


@app.command("eval")
def eval_command(
    agent: Annotated[str, typer.Option("--agent", help="Agent to evaluate (see `softnav agents`).")],
    split: Annotated[
        str, typer.Option("--split", help="train, val_seen, val_seen_synonyms or val_unseen.")
    ] = "val_seen",
    episodes: Annotated[
        int | None, typer.Option("--episodes", help="How many episodes (default: the preset's).")
    ] = None,
    out: Annotated[Path | None, typer.Option("--out", help="Results file (JSON lines); resumed if it exists.")] = None,
    workers: Annotated[int | None, typer.Option("--workers", help="Processes (default: the preset's).")] = None,
    checkpoint: Annotated[str | None, typer.Option("--checkpoint", help="Directory of a trained agent.")] = None,
    figures: Annotated[Path | None, typer.Option("--figures", help="Write top-down episode PNGs here.")] = None,
    n_figures: Annotated[int, typer.Option("--n-figures", help="How many episodes to draw.")] = 5,
    backend: Backend = None,
    ray_address: RayAddress = None,
    preset: Preset = "tiny",
    seed: Seed = 0,
    sets: Sets = None,
    data_dir: DataDir = None,
    scenes_dir: ScenesDir = None,
    episodes_of: Annotated[
        Path | None,
        typer.Option(
            "--episodes-of",
            help="Run exactly the episodes of --split that this results file holds "
            "(e.g. an imported MTU3D run), so that the two can be compared.",
        ),
    ] = None,
    task: TaskName = "ovon",
    scenes: Annotated[
        str | None,
        typer.Option(
            "--scenes",
            help="Run only the episodes in these homes, comma-separated (e.g. the learning study's held-out"
            " train homes, its study.json's held_out_homes); every one of them unless --episodes is given.",
        ),
    ] = None,
) -> None:
    """Evaluate an agent on a split; print SR / SPL / SoftSPL (and a multi-goal task's sub-task
    table). Killed and rerun, it resumes."""
    from softnav.evaluate.agents import AgentError, check_agent
    from softnav.evaluate.evaluation import evaluate, plan_eval
    from softnav.evaluate.results import ResultsFileError, read_results
    from softnav.evaluate.tables import summarize, summary_table

    _positive("--episodes", episodes)
    _positive("--workers", workers)
    _check_task(task)
    sets = _backend_sets(sets, backend, ray_address)
    sets = _with_scenes_dir(sets, scenes_dir)
    cfg = _config(preset, sets, seed)
    _check_backend(cfg)
    out = out or Path("runs") / f"{agent}-{'' if task == 'ovon' else task + '-'}{split}-seed{seed}.jsonl"
    if out.is_dir():
        _fail(f"--out {out}: is a directory; expected a results file (JSON lines)")
    root = _data_dir(cfg, data_dir)
    homes = None if scenes is None else [h.strip() for h in scenes.split(",") if h.strip()]
    if episodes is None:  # the preset's count, or with --scenes every episode of those homes
        episodes = None if homes is not None else cfg.eval.episodes_per_split
    try:
        ids = (
            None if episodes_of is None else [r["episode_id"] for r in read_results(episodes_of) if r["split"] == split]
        )
        if ids is not None and not ids:
            raise ValueError(f"--episodes-of {episodes_of}: no episodes of split '{split}' in it")
        check_agent(agent, checkpoint, cfg)  # before generating a benchmark: a bad agent fails at once
        _ensure(root, cfg, task)
        plan = plan_eval(
            cfg, preset, sets or [], root, split, agent,
            episodes, out,
            workers if workers is not None else cfg.eval.workers,
            checkpoint=checkpoint, figures_dir=figures, n_figures=n_figures if figures else 0, episode_ids=ids,
            task=task, scenes=homes,
        )  # fmt: skip
        report, lines = evaluate(plan)
    except (AgentError, ResultsFileError, ValueError, FileNotFoundError) as err:
        _fail(str(err))
        return
    if task != "ovon":
        from softnav.evaluate.multigoal_tables import multigoal_table

        typer.echo(multigoal_table(lines, fmt="text"))
    else:
        typer.echo(summary_table(summarize(lines), fmt="text"))
    typer.echo(f"{len(lines)} episodes in {out} ({report.already_done} resumed, {report.ran} run now)")


@app.command("config")
def config_command(
    preset: Preset = "tiny",
    seed: Seed = 0,
    sets: Sets = None,
    as_json: Annotated[bool, typer.Option("--json", help="Print JSON instead of YAML.")] = False,
) -> None:
    """Print the resolved configuration of a preset with its overrides (checked, as every command loads it)."""
    import yaml

    data = _config(preset, sets, seed).to_dict()
    typer.echo(json.dumps(data, indent=2) if as_json else yaml.safe_dump(data, sort_keys=False).rstrip())


@app.command()
def agents() -> None:
    """List the agents `softnav eval` knows."""
    from softnav.evaluate.variants import VARIANTS

    for v in VARIANTS:
        typer.echo(f"{v.name}{'  (needs --checkpoint)' if v.needs_checkpoint else ''}")


@app.command()
def info(
    preset: Preset = "tiny",
    seed: Seed = 0,
    sets: Sets = None,
    as_json: Annotated[
        bool, typer.Option("--json", help="Print JSON (keys projector, lora, trainable, total, ...).")
    ] = False,
) -> None:
    """Parameter counts per part of the SoftNav agent, built on the meta device (no weights needed)."""
    from softnav.policy.info import component_parameter_counts
    from softnav.policy.policy import ComponentError

    cfg = _config(preset, sets, seed)
    try:
        counts = component_parameter_counts(cfg)
    except (ComponentError, ValueError, OSError) as err:
        _fail(str(err))
        return
    if as_json:
        typer.echo(json.dumps(counts, indent=2))
        return
    width = max(len(k) for k in counts)
    typer.echo(f"SoftNav parameters, preset {preset}:")
    for key, value in counts.items():
        typer.echo(f"  {key:<{width}}  {value:>15,}  ({value / 1e6:.2f} M)")


@app.command()
def table(
    files: Annotated[list[Path], typer.Argument(help="Results files (JSON lines).")],
    markdown: Annotated[bool, typer.Option("--markdown", help="Markdown instead of plain text.")] = False,
    figure: Annotated[
        Path | None, typer.Option("--figure", help="Also draw SR and SPL with 95 % CIs per agent and split (PNG).")
    ] = None,
) -> None:
    """SR / SPL / SoftSPL per agent and split, recomputed from result lines (multi-goal lines: the
    GOAT and SG3D tables)."""
    from softnav.evaluate.results import ResultsFileError, read_results
    from softnav.evaluate.tables import summarize, summary_table

    try:
        lines = []
        for path in files:
            records = read_results(path)
            if not records:
                _fail(f"{path}: holds no result lines; expected a results file with at least one episode")
            lines.extend(records)
        is_multigoal = [(r.get("extra") or {}).get("task") in ("goat", "sg3d") for r in lines]
        multigoal = [r for r, m in zip(lines, is_multigoal, strict=True) if m]
        object_goal = [r for r, m in zip(lines, is_multigoal, strict=True) if not m]
        rows = summarize(object_goal)
        if multigoal:
            from softnav.evaluate.multigoal_tables import multigoal_table

            typer.echo(multigoal_table(multigoal, fmt="markdown" if markdown else "text"))
    except (ResultsFileError, FileNotFoundError, ValueError) as err:
        _fail(str(err))
        return
    if rows:
        typer.echo(summary_table(rows, fmt="markdown" if markdown else "text"))
    if figure is not None:
        if not rows:
            _fail("--figure draws object-goal result lines; these files hold only multi-goal ones")
        from softnav.evaluate.figures import plot_summary

        typer.echo(f"figure written to {plot_summary(object_goal, figure)}")


@app.command()
def compare(
    a: Annotated[Path, typer.Argument(help="Results of run A (JSON lines).")],
    b: Annotated[Path, typer.Argument(help="Results of run B (JSON lines).")],
    resamples: Annotated[int, typer.Option("--resamples", help="Bootstrap resamples.")] = 10_000,
    seed: Seed = 0,
    as_json: Annotated[bool, typer.Option("--json", help="Print JSON with keys sr and spl.")] = False,
    split: Annotated[
        str | None, typer.Option("--split", help="Compare only this split of files that pool several.")
    ] = None,
) -> None:
    """Paired bootstrap of B - A on SR and SPL, paired by episode_id (and split); multi-goal runs on
    partial success (s-SR), mean sub-task SPL and task success (t-SR), by episode."""
    from softnav.evaluate.multigoal_tables import MULTIGOAL_METRICS, episode_record, is_multigoal
    from softnav.evaluate.results import ResultsFileError, read_results
    from softnav.evaluate.stats import PairingError, compare_files
    from softnav.evaluate.tables import comparison_table

    try:
        if is_multigoal(read_results(a)):  # by episode: s-SR (partial success), mean SPL, task success
            comparison = compare_files(
                a, b, split=split, resamples=resamples, seed=seed, metrics=MULTIGOAL_METRICS, prepare=episode_record
            )
        else:
            comparison = compare_files(a, b, split=split, resamples=resamples, seed=seed)
    except (PairingError, ResultsFileError, FileNotFoundError, ValueError) as err:
        _fail(str(err))
        return
    if as_json:
        typer.echo(json.dumps(comparison.to_json(), indent=2))
    else:
        typer.echo(comparison_table(comparison, fmt="text"))


@app.command()
def reproduce(
    out: Annotated[Path, typer.Option("--out", help="Report directory (resumed if it exists).")] = Path("report"),
    episodes: Annotated[int | None, typer.Option("--episodes", help="Episodes per split and agent.")] = None,
    workers: Annotated[int | None, typer.Option("--workers", help="Processes (default: the preset's).")] = None,
    encoder: Annotated[
        Path | None,
        typer.Option(
            "--encoder",
            help="Start from a `softnav train encoder --out` dir (copied; parts made from other inputs are redone).",
        ),
    ] = None,
    backend: Backend = None,
    ray_address: RayAddress = None,
    preset: Preset = "tiny",
    seed: Seed = 0,
    sets: Sets = None,
    data_dir: DataDir = None,
    skip_tasks: Annotated[
        bool, typer.Option("--skip-tasks", help="Leave out the multi-goal transfer (GOAT, SG3D).")
    ] = False,
) -> None:
    """The paper's experiments end to end: benchmark, encoder, base LM, SFT, variants, evaluation, the
    multi-goal transfer (GOAT, SG3D), report."""
    from softnav.pipeline.reproduce import Reproduction

    _positive("--episodes", episodes)
    _positive("--workers", workers)
    sets = _backend_sets(sets, backend, ray_address)
    if skip_tasks:
        sets = [*sets, "reproduce.tasks=[]"]
    cfg = _config(preset, sets, seed)
    _check_backend(cfg)
    rep = Reproduction(
        cfg=cfg, preset=preset, overrides=sets or [], data_dir=_data_dir(cfg, data_dir), out=out,
        episodes=episodes if episodes is not None else cfg.eval.episodes_per_split,
        workers=workers if workers is not None else cfg.eval.workers, sft_samples=cfg.reproduce.sft_samples,
        reuse_encoder=encoder,
    )  # fmt: skip
    path = rep.run()
    typer.echo(f"report written to {path / 'README.md'}")


@app.command("show-home")
def show_home(
    out: Annotated[Path, typer.Option("--out", help="Directory for the pictures and the GLB.")] = Path("home"),
    split: Annotated[str, typer.Option("--split")] = "val_seen",
    index: Annotated[int, typer.Option("--index", help="Which episode of the split to show.")] = 0,
    preset: Preset = "tiny",
    seed: Seed = 0,
    sets: Sets = None,
    data_dir: DataDir = None,
) -> None:
    """Render an episode's first RGB frame, its depth, a top-down map and the home as GLB."""
    from softnav.sim.showcase import show_episode

    cfg = _config(preset, sets, seed)
    try:
        written = show_episode(cfg, _data_dir(cfg, data_dir), split, index, out)
    except (ValueError, FileNotFoundError) as err:
        _fail(str(err))
        return
    for path in written:
        typer.echo(str(path))


import_app = typer.Typer(no_args_is_help=True, help="Turn other systems' per-episode results into result lines.")
app.add_typer(import_app, name="import")


@import_app.command("mtu3d")
def import_mtu3d_command(
    file: Annotated[Path, typer.Argument(help="MTU3D's results JSON: {split: [{scan_id, episode_index, sr, spl}]}.")],
    out: Annotated[Path, typer.Option("--out", help="The results file to write (must not exist).")],
    split: Annotated[
        list[str] | None, typer.Option("--split", help="Import only this split of the file (repeatable; default all).")
    ] = None,
    agent: Annotated[str, typer.Option("--agent", help="The agent name the lines carry.")] = "mtu3d",
    data_dir: Annotated[
        Path | None,
        typer.Option(
            "--data-dir",
            help="The HM3D-OVON episodes MTU3D ran (<split>/content/): checks each "
            "episode's category and uses its id and scene instead of the index.",
        ),
    ] = None,
) -> None:
    """Import MTU3D's per-episode OVON results, keeping their SR and SPL (their success rule is noted in `extra`)."""
    from softnav.evaluate.importers import ImportFileError, mtu3d_lines, write_lines
    from softnav.evaluate.results import ResultsFileError
    from softnav.evaluate.tables import summarize, summary_table

    try:
        lines = mtu3d_lines(file, split, agent=agent, data_dir=data_dir)
        write_lines(out, lines)
    except (ImportFileError, ResultsFileError) as err:
        _fail(str(err))
        return
    typer.echo(summary_table(summarize(lines), fmt="text"))
    typer.echo(f"{len(lines)} episodes imported into {out}")


@app.command()
def probe(
    checkpoint: Annotated[Path, typer.Option("--checkpoint", help="A `softnav train encoder --out` directory.")],
    decisions: Annotated[
        Path | None, typer.Option("--decisions", help="Train decision lists (default: CHECKPOINT/decisions/train).")
    ] = None,
    projector: Annotated[
        Path | None,
        typer.Option("--projector", help="A trained projector or `train sft` checkpoint (default: fresh random)."),
    ] = None,
    out: Annotated[Path | None, typer.Option("--out", help="Write the figures here as JSON.")] = None,
    preset: Preset = "tiny",
    seed: Seed = 0,
    sets: Sets = None,
    data_dir: DataDir = None,
) -> None:
    """Ridge-probe scene and soft tokens for their entity's episode-frame coordinate on held-out train homes."""
    from softnav.pipeline.probe import format_report, run_probe, write_report

    cfg = _config(preset, sets, seed)
    try:
        result = run_probe(checkpoint, _data_dir(cfg, data_dir), cfg.projector, decisions, projector, seed)
    except (ValueError, FileNotFoundError) as err:
        _fail(str(err))
        return
    typer.echo(
        f"encoder {result['encoder']} (episode_position {result['episode_position']}); projector: {result['projector']}"
    )
    typer.echo(
        f"fit on {result['fit_decisions']} decisions of {len(result['fit_homes'])} homes, scored on"
        f" {result['held_out_decisions']} of {len(result['held_out_homes'])} held-out train homes:"
    )
    for line in format_report(result["probe"]):
        typer.echo(f"  {line}")
    if out is not None:
        write_report(out, result)
        typer.echo(f"written to {out}")


@app.command("choice-probe")
def choice_probe_command(
    samples: Annotated[Path, typer.Option("--samples", help="An SFT sample pool (train sft-samples --out).")],
    projector: Annotated[
        Path | None,
        typer.Option("--projector", help="Also probe the soft tokens of this trained projector or train checkpoint."),
    ] = None,
    out: Annotated[Path | None, typer.Option("--out", help="Write the figures here as JSON.")] = None,
    preset: Preset = "tiny",
    seed: Seed = 0,
    sets: Sets = None,
) -> None:
    """Probe whether the teacher's chosen entity can be read from a decision's tokens: a scorer over its
    entities fitted on the pool's training homes, top-1 agreement on its held-out train homes."""
    from softnav.pipeline.choice_probe import format_rows, run_choice_probe
    from softnav.pipeline.probe import write_report

    cfg = _config(preset, sets, seed)
    if not samples.is_dir():
        _fail(f"--samples {samples}: not a directory")
    try:
        result = run_choice_probe(samples, cfg.sft.val_fraction, cfg.seed, projector, log=typer.echo)
    except (ValueError, FileNotFoundError) as err:
        _fail(str(err))
        return
    typer.echo(
        f"fit on {result['fit_decisions']} decisions of {result['fit_homes']} homes, scored on"
        f" {result['held_out_decisions']} of the held-out train homes {', '.join(result['held_out_homes'])}"
        f" ({result['entities_per_decision']:.1f} entities each):"
    )
    for title, key in (("references", "references"), ("scene tokens", "scene_tokens"), ("soft tokens", "soft_tokens")):
        if key in result:
            typer.echo(f"{title}:")
            for line in format_rows(result[key]):
                typer.echo(f"  {line}")
    if out is not None:
        write_report(out, result)
        typer.echo(f"written to {out}")


train_app = typer.Typer(no_args_is_help=True, help="Train a part of SoftNav (and collect what it learns from).")
app.add_typer(train_app, name="train")
OutDir = Annotated[Path, typer.Option("--out", help="Output directory; rerun to resume, finished stages are skipped.")]


@train_app.command("encoder")
def train_encoder_command(
    out: OutDir,
    zero_shot: Annotated[
        bool, typer.Option("--zero-shot/--no-zero-shot", help="Also measure zero-shot grounding on val homes.")
    ] = False,
    preset: Preset = "tiny",
    seed: Seed = 0,
    sets: Sets = None,
    data_dir: DataDir = None,
    task: TaskName = "ovon",
) -> None:
    """Collect teacher decision lists on train homes (if missing), train the scene encoder, print
    accuracies. With --task goat|sg3d, on that task's train episodes (task-specific weights)."""
    from softnav.pipeline.encoder import ZERO_SHOT_SPLITS, format_metrics, run_encoder_pipeline
    from softnav.sim.task import task_named

    _check_task(task)
    cfg = _config(preset, sets, seed)
    splits = ZERO_SHOT_SPLITS if task == "ovon" else task_named(task).zero_shot_splits
    try:
        report = run_encoder_pipeline(
            cfg, preset, sets or [], _data_dir(cfg, data_dir), out, splits if zero_shot else (), task=task
        )
    except (ValueError, FileNotFoundError) as err:
        _fail(str(err))
        return
    for stage in report.skipped:
        typer.echo(f"skipped {stage} (already done)")
    for stage, seconds in report.seconds.items():
        typer.echo(f"{stage}: {seconds:.0f} s")
    typer.echo("validation (held-out train homes):")
    for line in format_metrics(report.val_metrics):
        typer.echo(f"  {line}")
    summary_path = out / ENCODER_DIR / "train_summary.json"
    calibration = json.loads(summary_path.read_text()).get("decision_calibration") if summary_path.is_file() else None
    if calibration:
        typer.echo(
            f"  decision threshold     {calibration['decision_threshold']:.3f}  (best F{calibration['beta']:g} "
            f"on held-out train homes: precision {calibration['precision']:.3f}, "
            f"{calibration['precision_at_0']:.3f} at 0)"
        )
    zero_shot_keys = ("novel_grounding_top1", "novel_open_vocab_top1", "novel_only_open_vocab_top1")
    held = {k.removeprefix("held_out_names_"): v for k, v in report.val_metrics.items() if k.startswith("held_out_")}
    if held:
        typer.echo(f"zero-shot on held-out train names ({int(held['novel_names'])} names, held-out train homes):")
        for line in format_metrics(held, zero_shot_keys):
            typer.echo(f"  {line}")
    for split, metrics in [("held-out train names", held), *report.zero_shot.items()]:
        if not metrics:
            continue
        if split != "held-out train names":
            typer.echo(f"zero-shot on {split} (names absent from training: {int(metrics['novel_names'])}):")
            for line in format_metrics(metrics, zero_shot_keys):
                typer.echo(f"  {line}")
        if "novel_open_vocab_top1_calibrated" in metrics:
            typer.echo(
                f"  generalised top-1, calibrated stacking (seen-name bias {metrics['seen_name_bias']:g}): "
                f"novel {metrics['novel_open_vocab_top1_calibrated']:.3f}, "
                f"seen {metrics.get('seen_open_vocab_top1_calibrated', float('nan')):.3f}"
            )
    typer.echo(f"encoder in {out / 'encoder'}; use it with `softnav eval --agent 3d-policy --checkpoint {out}`")


@train_app.command("image-goals")
def train_image_goals_command(
    encoder: Annotated[Path, typer.Option("--encoder", help="The scene encoder (a `train encoder --out` directory).")],
    out: Annotated[
        Path, typer.Option("--out", help="A new directory: the encoder copied, with its image-goal map (resumable).")
    ],
    preset: Preset = "tiny",
    seed: Seed = 0,
    sets: Sets = None,
    data_dir: DataDir = None,
) -> None:
    """Fit the map from GOAT image goals to the goal's name on the GOAT train split, so that an
    encoder agent can read an image goal from its image (`softnav eval --task goat --set
    eval.image_goals=visual --checkpoint OUT`)."""
    from softnav.sim.episode_files import EpisodeFileError
    from softnav.train.image_goals import fit_image_goals

    cfg = _config(preset, sets, seed)
    root = _data_dir(cfg, data_dir)
    try:
        _ensure(root, cfg, "goat")
        summary = fit_image_goals(cfg.image_goal, cfg.sim, cfg.visual, cfg.seed, root, encoder, out)
    except (ValueError, FileNotFoundError, EpisodeFileError) as err:
        _fail(str(err))
        return
    chosen = summary["held_out"][str(summary["chosen_ridge"])]
    typer.echo(
        f"{summary['goals']} image goals of {summary['homes']} train homes ({summary['names']} names);"
        f" ridge {summary['chosen_ridge']:g} chosen on {len(summary['held_out_homes'])} held-out train homes:"
        f" top-1 {chosen['top1']:.3f}, top-5 {chosen['top5']:.3f} (chance {summary['chance_top1']:.3f},"
        f" always the commonest name {summary['majority_top1']:.3f})"
    )
    typer.echo(f"encoder and its image-goal map in {out}: --set eval.image_goals=visual --checkpoint {out}")


@train_app.command("decisions")
def train_decisions_command(
    out: OutDir,
    split: Annotated[str, typer.Option("--split", help="train, or a val split (for measuring only).")] = "train",
    episodes: Annotated[int | None, typer.Option("--episodes", help="How many episodes (default: all).")] = None,
    workers: Annotated[int | None, typer.Option("--workers", help="Processes (default: the preset's).")] = None,
    preset: Preset = "tiny",
    seed: Seed = 0,
    sets: Sets = None,
    data_dir: DataDir = None,
) -> None:
    """Collect the privileged teacher's decision lists on a split (resumable)."""
    from softnav.sim.benchmark import ensure_benchmark
    from softnav.teacher.collect import collect_decision_lists

    _positive("--episodes", episodes)
    _positive("--workers", workers)
    cfg = _config(preset, sets, seed)
    path = _data_dir(cfg, data_dir)
    try:
        ensure_benchmark(path, cfg)
        report = collect_decision_lists(
            cfg, preset, sets or [], path, split, out, episodes,
            strategies=tuple(cfg.encoder_training.collect_strategies),
            workers=workers if workers is not None else cfg.encoder_training.collect_workers,
        )  # fmt: skip
    except (ValueError, FileNotFoundError) as err:
        _fail(str(err))
        return
    typer.echo(
        f"{report.requested} episodes in {out} ({report.already_done} resumed, {report.ran} run now,"
        f" {report.decisions} decisions written)"
    )


@train_app.command("sft")
def train_sft_command(
    agent: Annotated[
        str,
        typer.Option("--agent", help="softnav, text-hint-lora, softnav-select-32/96 or rich-text-lora."),
    ],
    samples: Annotated[Path, typer.Option("--samples", help="SFT samples (a reproduction's sft_samples/).")],
    encoder: Annotated[Path, typer.Option("--encoder", help="The frozen scene encoder (train encoder --out).")],
    out: OutDir,
    base_lm: Annotated[
        Path | None, typer.Option("--base-lm", help="The tiny preset's base LM (a reproduction's base_lm/).")
    ] = None,
    preset: Preset = "tiny",
    seed: Seed = 0,
    sets: Sets = None,
) -> None:
    """Train one variant on SFT samples into a checkpoint for `softnav eval --checkpoint OUT` (resumable)."""
    from softnav.evaluate.variants import trained_variants
    from softnav.policy.agents import resolve_encoder_dir
    from softnav.policy.policy import link_parts
    from softnav.train.alignment import train_with_alignment

    variants = {v.name: v for v in trained_variants()}
    if agent not in variants:
        _fail(f"--agent {agent!r}: expected one of {', '.join(variants)} (the others are not trained)")
    cfg = _config(preset, sets, seed)
    if cfg.lm.preset == "tiny" and base_lm is None:
        _fail("the tiny LM needs --base-lm DIR (the base stage's output, e.g. a reproduction's base_lm/)")
    for name, path in (("--samples", samples), ("--base-lm", base_lm)):
        if path is not None and not path.is_dir():
            _fail(f"{name} {path}: not a directory")
    try:
        encoder_dir = resolve_encoder_dir(encoder, "--encoder")
    except FileNotFoundError as err:
        _fail(str(err))
        return
    chosen = variants[agent]
    assert chosen.interface is not None
    base_dir = str(base_lm.resolve()) if base_lm else cfg.lm.path
    sft = cfg.sft_config(chosen.interface, selector_k=chosen.selector_k, base_lm_dir=base_dir)
    root = link_parts(out, encoder_dir.resolve(), base_lm.resolve() if base_lm else None)
    try:
        result, _ = train_with_alignment(samples, root / POLICY_DIR, sft)
    except (ValueError, FileNotFoundError) as err:
        _fail(str(err))
        return
    typer.echo(f"{result.steps} optimizer steps in {result.seconds:.0f} s, last loss {result.last_loss:.4f}")
    if not result.val.get("n"):
        typer.echo("no held-out SFT samples: every scene went to training (sft.val_fraction)")
    else:
        typer.echo("held-out SFT samples (train homes the trainer kept aside):")
        for key, value in result.val.items():
            typer.echo(f"  {key:26s} {_score_text(value)}")
    typer.echo(f"checkpoint {out}; evaluate with `softnav eval --agent {agent} --checkpoint {out}`")


def _score_text(value: object) -> str:
    """One held-out score as the SFT command prints it (a mapping, e.g. the loss by place, inline)."""
    if isinstance(value, dict):
        return ", ".join(f"{k} {_score_text(v)}" for k, v in value.items())
    return str(value) if value is None or isinstance(value, int) else f"{value:.4f}"


@train_app.command("base-lm")
def train_base_lm_command(
    out: OutDir,
    preset: Preset = "tiny",
    seed: Seed = 0,
    sets: Sets = None,
    data_dir: DataDir = None,
) -> None:
    """Pretrain the tiny preset's base LM on a corpus of the train homes (the reproduction's base_lm stage)."""
    from softnav.sim.benchmark import ensure_benchmark, load_home, scene_ids
    from softnav.train.base_lm import train_base_lm

    cfg = _config(preset, sets, seed)
    if cfg.lm.preset != "tiny":
        _fail(f"--preset {preset}: its LM is pretrained (lm.path); only the tiny LM is base-trained here")
    data = ensure_benchmark(_data_dir(cfg, data_dir), cfg)
    homes = [load_home(data, scene) for scene in scene_ids(cfg, "train")]
    result = train_base_lm(homes, out, cfg.base_lm_config(), cfg.seed)
    typer.echo(
        f"{cfg.base_lm.steps} steps in {result.seconds:.0f} s; held-out corpus loss {result.eval_loss_before:.3f}"
        f" -> {result.eval_loss_after:.3f}; written to {out}"
    )


@train_app.command("sft-samples")
def train_sft_samples_command(
    encoder: Annotated[Path, typer.Option("--encoder", help="The frozen scene encoder (train encoder --out).")],
    out: OutDir,
    samples: Annotated[
        int | None,
        typer.Option("--samples", help="Stop at this many samples (default: reproduce.sft_samples; 0 there: no cap)."),
    ] = None,
    episodes: Annotated[
        int | None,
        typer.Option("--episodes", help="Only this many train episodes, spread over every home (default: all)."),
    ] = None,
    workers: Annotated[int, typer.Option("--workers", help="Processes.")] = 1,
    preset: Preset = "tiny",
    seed: Seed = 0,
    sets: Sets = None,
    data_dir: DataDir = None,
) -> None:
    """Collect SFT samples: the teacher's decisions in its successful train episodes, on
    reproduce.sft_episodes_per_home of them per home where the preset sets it (resumable; a larger
    --episodes or --samples extends a collection)."""
    from softnav.policy.agents import resolve_encoder_dir
    from softnav.teacher.collect_sft import collect_sft_samples, sft_benchmark

    _positive("--samples", samples)
    _positive("--episodes", episodes)
    _positive("--workers", workers)
    cfg = _config(preset, sets, seed)
    try:
        encoder_dir = resolve_encoder_dir(encoder, "--encoder")
    except FileNotFoundError as err:
        _fail(str(err))
        return
    try:
        where = sft_benchmark(cfg, sets or [], _data_dir(cfg, data_dir))
        report = collect_sft_samples(
            where.cfg, preset, where.overrides, where.data_dir, encoder_dir, out,
            target_samples=samples or cfg.reproduce.sft_samples, workers=workers, episodes=episodes,
        )  # fmt: skip
    except ValueError as err:
        _fail(str(err))
        return
    typer.echo(
        f"{report.samples} samples in {out} ({report.episodes_run} episodes run now,"
        f" {report.successful_episodes} successful)"
    )


@train_app.command("study")
def train_study_command(
    agent: Annotated[str, typer.Option("--agent", help="A trained variant: softnav, text-hint-lora, ...")],
    samples: Annotated[Path, typer.Option("--samples", help="The SFT sample pool (train sft-samples --out).")],
    train_samples: Annotated[int, typer.Option("--train-samples", help="How many pool samples to train on.")],
    encoder: Annotated[Path, typer.Option("--encoder", help="The frozen scene encoder (train encoder --out).")],
    out: OutDir,
    base_lm: Annotated[
        Path | None, typer.Option("--base-lm", help="The tiny preset's base LM (train base-lm --out).")
    ] = None,
    held_out_from: Annotated[
        Path | None,
        typer.Option("--held-out-from", help="Score on this sample set's held-out homes (default: --samples)."),
    ] = None,
    rescore: Annotated[
        bool,
        typer.Option(
            "--rescore",
            help="Score a finished point again: newer readouts, its training samples, the preset's decision.tenths.",
        ),
    ] = False,
    preset: Preset = "tiny",
    seed: Seed = 0,
    sets: Sets = None,
) -> None:
    """One point of the learning study: SFT on N pool samples, scored on held-out train homes under
    free decoding and under the grammar (resumable after a kill; a finished point is not rerun)."""
    from softnav.pipeline.learning_study import DECODINGS, point_config, rescore_point, run_point
    from softnav.policy.agents import resolve_encoder_dir

    cfg = _config(preset, sets, seed)
    if cfg.lm.preset == "tiny" and base_lm is None:
        _fail("the tiny LM needs --base-lm DIR (train base-lm --out)")
    for name, path in (("--samples", samples), ("--base-lm", base_lm), ("--held-out-from", held_out_from)):
        if path is not None and not path.is_dir():
            _fail(f"{name} {path}: not a directory")
    try:
        encoder_dir = resolve_encoder_dir(encoder, "--encoder")
        sft = point_config(cfg, agent, base_lm)
        if rescore:
            record = rescore_point(out, samples, held_out_from, tenths=cfg.decision.tenths)
        else:
            record = run_point(sft, agent, samples, encoder_dir, base_lm, out, train_samples,
                               held_out_dir=held_out_from, overrides=sets or [])  # fmt: skip
    except (ValueError, FileNotFoundError) as err:
        _fail(str(err))
        return
    typer.echo(
        f"{record['agent']}: {record['n_train']} samples, {record['steps']} steps; {record['n_held_out']} held-out"
        f" decisions in {len(record['held_out_homes'])} train homes"
    )
    for decoding in DECODINGS:
        r = record[decoding]
        typer.echo(
            f"  {decoding:8s} parse {r['parse_rate']:.3f}  target = teacher's {r['nearest_entity_is_target']}"
            f"  median error {r['coordinate_error_median']}"
        )


@app.command("study-compare")
def study_compare_command(
    a: Annotated[Path, typer.Argument(help="A finished `softnav train study --out` point.")],
    b: Annotated[Path, typer.Argument(help="Another point on the same held-out decisions.")],
    resamples: Annotated[int, typer.Option("--resamples", help="Bootstrap resamples.")] = 10_000,
    seed: Seed = 0,
) -> None:
    """Paired bootstrap of point B against point A on their held-out decisions (free decoding): target =
    teacher's ("sr") and snapped entity in the teacher's top 3."""
    from softnav.evaluate.stats import PairingError
    from softnav.evaluate.tables import comparison_table
    from softnav.pipeline.learning_study import compare_point_errors, compare_points

    try:
        comparison = compare_points(a, b, resamples, seed)
        errors = compare_point_errors(a, b, resamples, seed)
    except (PairingError, FileNotFoundError, ValueError) as err:
        _fail(str(err))
        return
    typer.echo(comparison_table(comparison, fmt="text"))
    if errors is None:
        typer.echo("median error: not compared (a decision has no error: unparsed, or scored before lines had one)")
    else:
        low, high = errors.delta_ci
        typer.echo(
            f"median error (m): A {errors.median_a:.3f}, B {errors.median_b:.3f}, B-A {errors.delta:+.3f}"
            f" [{low:+.3f}, {high:+.3f}], p (B lower) {errors.p_b_lower:.4f}; paired bootstrap of the median"
        )


@app.command("study-table")
def study_table_command(
    points: Annotated[list[Path], typer.Argument(help="Finished `softnav train study --out` directories.")],
    figure: Annotated[
        Path | None, typer.Option("--figure", help="Also draw the data-scaling figure (PNG) of these points.")
    ] = None,
    chance: Annotated[
        list[str] | None,
        typer.Option(
            "--chance",
            help="A chance level drawn across the figure's agreement panel, LABEL=SHARE"
            " (e.g. 'random frontier=0.153', scripts/frontier_choice_baselines.py); repeatable.",
        ),
    ] = None,
    curves: Annotated[
        Path | None,
        typer.Option(
            "--curves",
            help="Also draw each point's training loss, gradient norm and learning rate against the"
            " step (PNG); needs the points' run directories.",
        ),
    ] = None,
) -> None:
    """The learning study's table (markdown) of finished points, and optionally its data-scaling
    figure and the points' training curves."""
    from softnav.pipeline.learning_study import (
        load_points,
        parse_reference,
        plot_scaling,
        plot_training_curves,
        replicate_groups,
        study_table,
        training_curve,
    )

    if chance and figure is None:
        _fail("--chance draws on the figure: give --figure PATH as well")
        return
    try:
        references = [parse_reference(text) for text in chance or []]
        loaded = load_points(points)
        if figure is not None:
            replicate_groups(loaded)  # a curve of one recipe per agent: refused before anything is written
        named_curves = [(point.name, training_curve(point)) for point in points] if curves is not None else []
    except (FileNotFoundError, ValueError) as err:
        _fail(str(err))
        return
    typer.echo("\n".join(study_table(loaded)))
    # on stderr: the table on stdout is what the docs redirect into a file
    if figure is not None:
        typer.echo(f"figure written to {plot_scaling(loaded, figure, references)}", err=True)
    if curves is not None:
        typer.echo(f"training curves written to {plot_training_curves(named_curves, curves)}", err=True)


def _token(cfg: Config, token_file: Path | None) -> str:
    """The bearer token from --token-file or the environment variable `serve.token_env` names."""
    import os

    if token_file is not None:
        if not token_file.is_file():
            _fail(f"--token-file {token_file}: no such file")
        token = token_file.read_text().strip()
    else:
        token = os.environ.get(cfg.serve.token_env, "").strip()
    if not token:
        _fail(f"no bearer token: set {cfg.serve.token_env} or pass --token-file FILE")
    return token


TokenFile = Annotated[
    Path | None, typer.Option("--token-file", help="File holding the bearer token (else $SOFTNAV_SERVE_TOKEN).")
]
Url = Annotated[str, typer.Option("--url", help="The server, e.g. http://127.0.0.1:8765.")]


@app.command()
def serve(
    agent: Annotated[str, typer.Option("--agent", help="Agent to serve (see `softnav agents`).")],
    checkpoint: Annotated[str | None, typer.Option("--checkpoint", help="Directory of a trained agent.")] = None,
    token_file: TokenFile = None,
    preset: Preset = "tiny",
    seed: Seed = 0,
    sets: Sets = None,
) -> None:
    """Serve an agent to robots over HTTP (sessions of frames in, waypoints out; docs/deployment.md)."""
    from softnav.evaluate.agents import AgentError
    from softnav.serve.sessions import build_manager

    cfg = _config(preset, sets, seed)
    token = _token(cfg, token_file)
    try:
        import uvicorn

        from softnav.serve.app import create_app
    except ImportError:
        _fail("softnav serve needs the serve extra: pip install -e '.[serve]'")
    try:
        manager = build_manager(cfg, agent, checkpoint, cfg.serve)
    except (AgentError, ValueError, FileNotFoundError) as err:
        _fail(str(err))
        return
    typer.echo(f"serving {agent} on http://{cfg.serve.host}:{cfg.serve.port} (schema v1)")
    uvicorn.run(create_app(manager, token), host=cfg.serve.host, port=cfg.serve.port, log_level="info")


client_app = typer.Typer(no_args_is_help=True, help="Drive a robot (or its stand-in) through `softnav serve`.")
app.add_typer(client_app, name="client")


@client_app.command("sim")
def client_sim(
    url: Url,
    split: Annotated[str, typer.Option("--split")] = "val_seen",
    episodes: Annotated[
        int | None, typer.Option("--episodes", help="How many episodes (default: the preset's).")
    ] = None,
    out: Annotated[Path, typer.Option("--out", help="Results file (JSON lines); resumed if it exists.")] = Path(
        "runs/client-sim.jsonl"
    ),
    instance_ids: Annotated[
        bool, typer.Option("--instance-ids", help="Also send the simulator's instance ids (ground-truth segmenter).")
    ] = False,
    record: Annotated[Path | None, typer.Option("--record", help="Write a recording of each episode here.")] = None,
    token_file: TokenFile = None,
    preset: Preset = "tiny",
    seed: Seed = 0,
    sets: Sets = None,
    data_dir: DataDir = None,
) -> None:
    """The simulator as a robot: send its frames, execute the waypoints with its follower, write result lines."""
    from softnav.evaluate.evaluation import select_episodes
    from softnav.evaluate.tables import summarize, summary_table
    from softnav.serve.client import ServeClient, ServeClientError, run_sim_client
    from softnav.sim.benchmark import ensure_benchmark, load_episodes
    from softnav.sim.env import make_env

    cfg = _config(preset, sets, seed)
    token = _token(cfg, token_file)
    root = _data_dir(cfg, data_dir)
    try:
        ensure_benchmark(root, cfg)
        chosen = select_episodes(load_episodes(root, split), episodes or cfg.eval.episodes_per_split)
        env = make_env(cfg.sim, root)
        about = {"preset": preset, "overrides": list(sets or []), "server": url}  # as eval's header, and where
        lines = run_sim_client(
            ServeClient(url, token), env, chosen, out, cfg, split, root, instance_ids, record_dir=record, about=about
        )
    except (ServeClientError, ValueError, FileNotFoundError, OSError) as err:
        _fail(str(err))
        return
    typer.echo(summary_table(summarize(lines), fmt="text"))
    typer.echo(f"{len(lines)} episodes in {out}")


@client_app.command("realsense")
def client_realsense(
    url: Url,
    replay: Annotated[Path | None, typer.Option("--replay", help="A recording directory to replay.")] = None,
    instruction: Annotated[str, typer.Option("--instruction", help="Goal category (live camera).")] = "",
    poses: Annotated[
        Path | None, typer.Option("--poses", help="JSON lines of camera_to_world from odometry (live camera).")
    ] = None,
    token_file: TokenFile = None,
    preset: Preset = "tiny",
    seed: Seed = 0,
    sets: Sets = None,
) -> None:
    """A D435i through `pyrealsense2` (untested hardware) or a recording; prints each command as JSON."""
    from softnav.serve.client import ServeClient, ServeClientError
    from softnav.serve.realsense import replay as replay_recording
    from softnav.serve.realsense import run_live
    from softnav.serve.recording import Recording, RecordingError

    cfg = _config(preset, sets, seed)
    client = ServeClient(url, _token(cfg, token_file))

    def emit(command: object) -> None:
        typer.echo(command.model_dump_json())  # type: ignore[attr-defined]

    try:
        if replay is not None:
            _, _, counters = replay_recording(client, Recording.open(replay), emit)
            typer.echo(json.dumps({"counters": counters}))
        elif instruction and poses is not None:
            run_live(client, instruction, poses, emit)
        else:
            _fail("give --replay DIR, or --instruction NAME and --poses FILE for the live camera")
    except (ServeClientError, RecordingError, RuntimeError, OSError) as err:
        _fail(str(err))


def main() -> None:  # pragma: no cover - console entry for `python -m softnav.cli`
    app(prog_name="softnav")


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
