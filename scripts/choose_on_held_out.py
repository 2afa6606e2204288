"""Choose an encoder agent's setting on held-out *train* homes, never on a validation split.

Runs the 3d-policy on train-split episodes of the homes the encoder was validated on (its
train_summary.json names them: the encoder never trained on any decision there), once per
candidate value of one setting (`eval.*` or `protocol.*`), and, with `--baseline`, nearest-frontier with the same
encoder's recogniser on the same episodes (once per candidate when the setting is part of the
stop rule both agents share). Prints SR / SPL per run; the result lines go to
OUT/<setting>-<value>.jsonl and OUT/nearest-frontier[-<setting>-<value>].jsonl (resumable, like
every evaluation).

Usage: python scripts/choose_on_held_out.py ENCODER_DIR OUT [--setting eval.naming_threshold]
       [--candidates 0,0.5] [--per-home N] [--baseline]
       (ENCODER_DIR as given to `softnav train encoder --out`; the tiny preset's default benchmark)
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from softnav._configbase import ConfigError
from softnav.config import load_config
from softnav.evaluate.evaluation import EvalJob, PlannedEval, evaluate_jobs
from softnav.evaluate.identity import run_identity
from softnav.evaluate.results import read_results
from softnav.evaluate.tables import summarize
from softnav.sim.benchmark import default_data_dir, ensure_benchmark, load_episodes

SHARED_STOP_RULE = ("eval.recogniser_threshold", "eval.naming_threshold")  # how both encoder agents stop


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("encoder_dir", type=Path)
    parser.add_argument("out", type=Path)
    parser.add_argument("--setting", default="eval.naming_threshold")
    parser.add_argument("--candidates", default="0,0.5")
    parser.add_argument("--per-home", type=int, default=5)
    parser.add_argument("--baseline", action="store_true", help="also nearest-frontier (encoder recogniser)")
    parser.add_argument("--workers", type=int, default=2)
    args = parser.parse_args()
    if not args.setting.startswith(("eval.", "protocol.")):
        parser.error(f"--setting {args.setting!r}: expected an eval.* or protocol.* setting of the encoder agents")
    summary_path = args.encoder_dir / "encoder" / "train_summary.json"
    if not summary_path.is_file():
        parser.error(f"{args.encoder_dir}: no encoder/train_summary.json (a `softnav train encoder --out` directory?)")
    held_out = set(json.loads(summary_path.read_text())["val_scenes"])
    values = args.candidates.split(",")
    try:
        for v in values:  # a bad value fails here, not inside a worker process
            load_config("tiny", [f"{args.setting}={v}"])
    except ConfigError as err:
        parser.error(str(err))
    cfg = load_config("tiny")
    data_dir = default_data_dir(cfg).resolve()
    ensure_benchmark(data_dir, cfg)
    per_home: dict[str, list[str]] = {}
    for episode in load_episodes(data_dir, "train"):
        if episode.scene_id in held_out:
            per_home.setdefault(episode.scene_id, []).append(episode.episode_id)
    ids = tuple(eid for scene in sorted(per_home) for eid in per_home[scene][: args.per_home])
    encoder = str(args.encoder_dir.resolve())
    digests: dict = {}

    def plan(agent: str, overrides: tuple[str, ...], name: str) -> PlannedEval:
        job = EvalJob("tiny", overrides, str(data_dir), "train", agent, cfg.seed, args.workers, encoder)
        identity = run_identity(job.config(), agent, "train", data_dir, encoder, digests)  # the files' header
        return PlannedEval(job, ids, args.out / f"{name}.jsonl", identity)

    key = args.setting.split(".", 1)[1]
    plans = [plan("3d-policy", (f"{args.setting}={v}",), f"{key}-{v}") for v in values]
    if args.baseline and args.setting in SHARED_STOP_RULE:
        for v in values:
            overrides = ("eval.recogniser=encoder", f"{args.setting}={v}")
            plans.append(plan("nearest-frontier", overrides, f"nearest-frontier-{key}-{v}"))
    elif args.baseline:
        plans.append(plan("nearest-frontier", ("eval.recogniser=encoder",), "nearest-frontier"))
    evaluate_jobs(plans)
    for each in plans:
        row = summarize(read_results(each.out), by=())[0]
        setting = ", ".join(each.job.overrides)
        print(f"{each.job.agent} {setting}: SR {100 * row.sr:.1f}  SPL {100 * row.spl:.1f}  ({len(ids)} episodes)")


if __name__ == "__main__":
    main()
