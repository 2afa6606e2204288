"""Can the tiny LM write the coordinate of one soft token? Projector alignment alone, scored on
single entities of the held-out train homes.

The alignment stage (`train.alignment`) shows the LM one scene token and asks for its
episode-frame coordinate. This script runs that stage alone on a learning-study pool at the tiny
recipe and scores it on single-entity examples of the held-out homes (every aligned study point
now records the same read-out as `align_held_out`). With `--position-code SCALE` it first adds to
every scene token a decimal Fourier code of its entity's episode-frame (x, y): the coordinate over
10 m and sines and cosines of wavelengths 20, 10, 5, 2, 1, 0.5 and 0.2 m, through a fixed random
orthonormal map into the token's width, times SCALE. It asks whether an explicit, digit-friendly
position code makes the coordinate easier to write; it is a diagnostic, not an option of the product.

Usage: python scripts/single_token_readout.py POOL BASE_LM OUT [--examples N] [--epochs E]
           [--position-code SCALE] [--set key=value ...] [--score POLICY]
(`--score POLICY` scores a policy directory that already exists, e.g. a study point's
policy/align/final, and trains nothing.)
Writes OUT/readout.json: the held-out and training read-outs (with the loss by place in the
answer), and the read-out's ceiling: how often a chooser that always picks the teacher's entity,
but writes its coordinate with the read-out's errors (each held-out decision's target plus 50 of
the single-entity errors, drawn at random), would snap to the teacher's target.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

import numpy as np

from softnav.config import load_config
from softnav.geometry import parse_coordinate
from softnav.persistence import write_json
from softnav.pipeline.learning_study import point_config, study_split
from softnav.teacher.sft_samples import SFTSample, load_sft_samples
from softnav.train.alignment import HELD_OUT_SINGLES, alignment_config, alignment_samples
from softnav.train.sft import build_policy, evaluate_policy, load_weights, train_sft

WAVELENGTHS = (20.0, 10.0, 5.0, 2.0, 1.0, 0.5, 0.2)


def position_code(xy: np.ndarray) -> np.ndarray:
    """(N, 2) episode-frame metres -> (N, 2 + 4K) features."""
    angles = (xy[..., None] * (2 * np.pi / np.asarray(WAVELENGTHS))).reshape(len(xy), -1)
    return np.concatenate([xy / 10.0, np.sin(angles), np.cos(angles)], axis=-1)


def with_position_code(samples: list[SFTSample], scale: float, seed: int = 123) -> list[SFTSample]:
    """Every sample's scene tokens plus `scale` x the code of their positions, through one fixed map."""
    width = np.asarray(samples[0].scene.embeddings).shape[1]
    features = 2 + 4 * len(WAVELENGTHS)
    basis, _ = np.linalg.qr(np.random.default_rng(seed).standard_normal((width, features)))
    out = []
    for s in samples:
        scene = s.scene
        if len(scene.kinds):
            code = position_code(s.frame.to_episode(np.asarray(scene.positions))) @ basis.T
            embeddings = np.asarray(scene.embeddings, dtype=np.float32) + (scale * code).astype(np.float32)
            s = dataclasses.replace(s, scene=dataclasses.replace(scene, embeddings=embeddings))
        out.append(s)
    return out


def readout_ceiling(
    singles: list[SFTSample], answers: list[str], decisions: list[SFTSample], draws: int = 50, seed: int = 0
) -> dict[str, float]:
    """Snap-hit rate of the teacher's own choice written with the single-token read-out's errors
    (as is, and halved), over the decisions that have a target among their entities."""
    errors = np.asarray(
        [np.asarray(parse_coordinate(a)) - np.asarray(s.target_xy) for s, a in zip(singles, answers, strict=True)]
    )
    rng = np.random.default_rng(seed)
    out = {}
    for name, scale in (("as_is", 1.0), ("halved", 0.5)):
        hits = []
        for d in decisions:
            if d.target_index < 0:
                continue
            xy = d.frame.to_episode(np.asarray(d.scene.positions))
            for e in errors[rng.choice(len(errors), draws)] * scale:
                hits.append(int(np.argmin(np.linalg.norm(xy - (xy[d.target_index] + e), axis=1)) == d.target_index))
        out[name] = float(np.mean(hits))
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("pool", type=Path)
    parser.add_argument("base_lm", type=Path)
    parser.add_argument("out", type=Path)
    parser.add_argument("--examples", type=int, default=4800)
    parser.add_argument("--epochs", type=int, default=1)
    parser.add_argument("--position-code", type=float, default=0.0, metavar="SCALE")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    parser.add_argument("--score", type=Path, default=None, metavar="POLICY", help="score this policy, train nothing")
    args = parser.parse_args()
    sft = point_config(load_config("tiny", args.set), "softnav", args.base_lm)
    pool = load_sft_samples(args.pool)
    if args.position_code:
        pool = with_position_code(pool, args.position_code)
    train, held_out = study_split(pool, sft.val_fraction, sft.seed)
    singles = alignment_samples(held_out, HELD_OUT_SINGLES, sft.seed + 1)
    if args.score is not None:  # an alignment stage that already ran (a study point's policy/align/final)
        module, _ = build_policy(sft, train)
        load_weights(module, args.score)
        records: list[dict] = []
        held = evaluate_policy(module, singles, sft.val_batch_size, records=records)
        answers = [x["answer"] for x in records]
        record = {"scored": str(args.score), "held_out": held}
    else:
        examples = alignment_samples(train, args.examples, sft.seed)
        result = train_sft(examples, args.out, dataclasses.replace(alignment_config(sft), epochs=args.epochs),
                           held_out=singles, score_training=HELD_OUT_SINGLES)  # fmt: skip
        scores = json.loads((result.final_dir / "eval.json").read_text())
        lines = (result.final_dir / "val_decisions-free.jsonl").read_text().splitlines()
        answers = [json.loads(x)["answer"] for x in lines]
        record = {"examples": args.examples, "epochs": args.epochs, "steps": result.steps,
                  "position_code": args.position_code, "overrides": args.set, "last_loss": result.last_loss,
                  "held_out": scores["val"], "training": scores.get("train_free")}  # fmt: skip
    record["ceiling"] = readout_ceiling(singles, answers, held_out)
    args.out.mkdir(parents=True, exist_ok=True)
    write_json(args.out / "readout.json", record)
    print(json.dumps(record, indent=1))


if __name__ == "__main__":
    main()
