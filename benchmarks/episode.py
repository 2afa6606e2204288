"""Worker-seconds per evaluation episode at a preset, for the default path and a baseline path.

A fixed set of episodes (the first `--episodes` that `softnav eval` plans on `--split`) is run for
nearest-frontier with the scene encoder's recognition and for the 3d-policy (`--checkpoint`: a
`softnav train encoder --out` directory), once with the default settings and once with the
baseline's overrides. Each path runs in its own fresh Python process that works as one worker of
`softnav eval --workers 2` does (one torch thread, one ray-casting thread, the same per-episode
function and seeding): each agent is built first, not timed, as a worker builds it once for a
whole evaluation; then every episode is timed, building its home included. Worker-seconds are wall
seconds inside episodes (CPU seconds beside them: on a machine shared with other jobs they move
less), per episode; SR and SPL are those of the same episodes, and `lines_sha256` tells whether
the two paths wrote the same result lines.

`--baseline` is the baseline's `--set` overrides (default: the ray-casting renderer and fp32).
An override whose setting the code does not have (yet) is left out of that path, and the output
says so. `--baseline-source DIR` runs the baseline path with the `softnav` package of another
checkout (PYTHONPATH=DIR), e.g. an unchanged copy of the code, to measure a change in the same run.

    python benchmarks/episode.py --checkpoint runs/encoder-tiny [--episodes 12] [--split val_seen]
        [--baseline "sim.renderer=embree runtime.precision=fp32"] [--baseline-source DIR] [--out FILE]

The last line of output is one JSON object with the figures.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import shlex
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

from _output import emit  # benchmarks/ is on sys.path when a script runs

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_BASELINE = "sim.renderer=embree runtime.precision=fp32"
# (name in the output, agent, its overrides): the two agents without an LM that the paper's tables compare
AGENTS = (
    ("nearest-frontier+encoder", "nearest-frontier", ("eval.recogniser=encoder",)),
    ("3d-policy", "3d-policy", ()),
)


def run_path(spec: dict[str, Any]) -> dict[str, Any]:
    """One path, in a child process that works as one evaluation worker: for each agent the job is
    built first (not timed), then its episodes run one after another, each timed as the runner
    times it (`evaluate.evaluation._run`, which `softnav eval`'s workers call)."""
    from softnav._configbase import ConfigError
    from softnav.config import load_config
    from softnav.evaluate import evaluation
    from softnav.evaluate.runner import episode_seed, seed_everything
    from softnav.sim.benchmark import ensure_benchmark, load_episodes

    preset, seed, data_dir = spec["preset"], spec["seed"], Path(spec["data_dir"])
    kept, missing = [], []
    for item in spec["overrides"]:
        try:
            load_config(preset, [item], seed=seed)
            kept.append(item)
        except ConfigError as err:
            missing.append({"override": item, "why": str(err).split(";")[0]})
    cfg = load_config(preset, kept, seed=seed)
    ensure_benchmark(data_dir, cfg)
    evaluation._init_worker(2)  # one torch thread, as in a pool of two or more workers
    ids = [e.episode_id for e in evaluation.select_episodes(load_episodes(data_dir, spec["split"]), spec["episodes"])]
    out: dict[str, Any] = {"overrides": kept, "missing_overrides": missing, "agents": {}}
    for name, agent, extra in AGENTS:
        overrides = (*kept, *extra)
        # workers=2 in the job: one ray-casting thread, as each worker of `softnav eval --workers 2` has
        job = evaluation.EvalJob(
            preset=preset, overrides=overrides, seed=seed, data_dir=str(data_dir), split=spec["split"], agent=agent,
            workers=2, checkpoint=spec["checkpoint"],
        )  # fmt: skip
        evaluation._job_state(job)
        wall = cpu = 0.0
        lines = []
        for episode_id in ids:
            seed_everything(episode_seed(episode_id, seed))
            began, began_cpu = time.perf_counter(), time.process_time()
            lines.append(evaluation._run(job, episode_id))
            wall += time.perf_counter() - began
            cpu += time.process_time() - began_cpu
        steps = sum(r["steps"] for r in lines)
        out["agents"][name] = {
            "episodes": len(lines),
            "steps": steps,
            "worker_seconds_per_episode": round(wall / len(lines), 3),
            "cpu_seconds_per_episode": round(cpu / len(lines), 3),
            "worker_ms_per_step": round(1000 * wall / max(steps, 1), 2),
            "sr": round(100 * sum(r["success"] for r in lines) / len(lines), 1),
            "spl": round(100 * sum(r["spl"] for r in lines) / len(lines), 1),
            "lines_sha256": hashlib.sha256(
                "\n".join(json.dumps(r, sort_keys=True) for r in lines).encode()
            ).hexdigest()[:16],
        }
    for key in ("worker_seconds_per_episode", "cpu_seconds_per_episode"):
        out[key] = round(sum(a[key] for a in out["agents"].values()) / len(AGENTS), 3)
    return out


def _child(spec: dict[str, Any], source: Path) -> dict[str, Any]:
    """Run one path in a fresh interpreter whose `softnav` is the one under `source`."""
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(source), str(ROOT / "benchmarks")]))
    command = [sys.executable, str(Path(__file__).resolve()), "--run-path", json.dumps(spec)]
    done = subprocess.run(command, cwd=ROOT, env=env, capture_output=True, text=True)
    if done.returncode != 0:
        tail = (done.stderr.strip().splitlines() or ["(no output)"])[-1]
        raise SystemExit(f"error: the path with overrides {spec['overrides']} (code in {source}) failed: {tail}")
    return json.loads(done.stdout.strip().splitlines()[-1])


def _describe(source: Path) -> str:
    """The code a path ran: its git commit (and whether it had changes), not a machine's path."""
    git = ["git", "-C", str(source)]
    try:
        commit = subprocess.run([*git, "rev-parse", "--short", "HEAD"], capture_output=True, text=True)
        dirty = subprocess.run([*git, "status", "--porcelain", "--untracked-files=no"], capture_output=True, text=True)
    except OSError:
        return "this checkout" if source == ROOT else "another checkout"
    if commit.returncode != 0:
        return "this checkout" if source == ROOT else "another checkout"
    return f"git {commit.stdout.strip()}" + (" with uncommitted changes" if dirty.stdout.strip() else "")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", type=Path, help="a `softnav train encoder --out` directory")
    parser.add_argument("--preset", default="tiny")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--split", default="val_seen")
    parser.add_argument("--episodes", type=int, default=12, help="episodes per agent (the first that eval plans)")
    parser.add_argument("--baseline", default=DEFAULT_BASELINE, help='the baseline\'s overrides, e.g. "a.b=1 c.d=x"')
    parser.add_argument("--baseline-source", type=Path, default=None, help="a checkout whose softnav runs the baseline")
    parser.add_argument("--data-dir", type=Path, default=None)
    parser.add_argument("--out", type=Path, default=None)
    parser.add_argument("--run-path", default=None, help=argparse.SUPPRESS)  # internal: one path, in a child
    args = parser.parse_args()
    if args.run_path is not None:
        print(json.dumps(run_path(json.loads(args.run_path))))
        return

    if args.checkpoint is None or not args.checkpoint.is_dir():
        raise SystemExit(f"error: --checkpoint {args.checkpoint}: expected a `softnav train encoder --out` directory")
    if args.episodes < 1:
        raise SystemExit(f"error: --episodes {args.episodes}: expected a number >= 1")
    baseline_source = (args.baseline_source or ROOT).resolve()
    if not (baseline_source / "softnav" / "__init__.py").is_file():
        raise SystemExit(f"error: --baseline-source {baseline_source}: no softnav package there")
    sys.path.insert(0, str(ROOT))
    from softnav.config import load_config
    from softnav.sim.benchmark import default_data_dir

    data_dir = (args.data_dir or default_data_dir(load_config(args.preset, [], seed=args.seed))).resolve()
    common = dict(
        preset=args.preset, seed=args.seed, split=args.split, episodes=args.episodes,
        data_dir=str(data_dir), checkpoint=str(args.checkpoint.resolve()),
    )  # fmt: skip
    result: dict[str, Any] = {
        "benchmark": "episode",
        "preset": args.preset,
        "split": args.split,
        "episodes_per_agent": args.episodes,
        "checkpoint": args.checkpoint.name,
        "cpu_count": os.cpu_count(),
        "load_average_1m_before": round(os.getloadavg()[0], 2),
    }
    paths = {
        "default": (dict(common, overrides=[]), ROOT),
        "baseline": (dict(common, overrides=shlex.split(args.baseline)), baseline_source),
    }
    for name, (spec, source) in paths.items():
        figures = _child(spec, source)
        for gone in figures["missing_overrides"]:
            print(f"note: {name} path: override {gone['override']} left out: {gone['why']}", file=sys.stderr)
        result[name] = {"source": _describe(source), **figures}
        print(f"{name}: {figures['worker_seconds_per_episode']} worker-s per episode", file=sys.stderr)
    result["load_average_1m_after"] = round(os.getloadavg()[0], 2)
    default, baseline = result["default"], result["baseline"]
    if default["overrides"] == baseline["overrides"] and baseline_source == ROOT.resolve():
        print("note: the baseline path is the default path (no override of it exists here)", file=sys.stderr)
    for key, label in (("worker_seconds_per_episode", "speedup"), ("cpu_seconds_per_episode", "speedup_cpu")):
        result[label] = round(baseline[key] / default[key], 2)
        result[f"{label}_per_agent"] = {
            name: round(baseline["agents"][name][key] / a[key], 2) for name, a in default["agents"].items()
        }
    result["same_lines"] = all(
        baseline["agents"][name]["lines_sha256"] == a["lines_sha256"] for name, a in default["agents"].items()
    )
    emit(result, args.out)


if __name__ == "__main__":
    main()
