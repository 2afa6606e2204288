"""Helper for tests/test_eval_kill_random.py: `softnav eval` runs SIGKILLed at random moments, each
then resumed to the end.

Each run is a forked child of this process that calls the `softnav` command (`softnav.cli.app`)
with the given arguments, so twenty runs pay for Python's start and the project's imports once,
not forty times; what is killed is a whole `softnav eval` from option parsing to its last line.
Usage: python tests/eval_kill_random_script.py SPEC_JSON, with SPEC_JSON's keys
"args" (eval's arguments without --out), "dir" (where the files go), "trials", "seed".
Prints one JSON object: the reference run's seconds and line times, and per trial the kill
moment, the lines the file held after the kill, and the exit codes.
"""

from __future__ import annotations

import itertools
import json
import os
import random
import signal
import sys
import time
from pathlib import Path

import softnav.cli
import softnav.evaluate.evaluation
import softnav.evaluate.tables


def _launch(args: list[str]) -> int:
    pid = os.fork()
    if pid == 0:  # the child: one `softnav eval`, its output discarded
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, 1)
        os.dup2(devnull, 2)
        code = 0
        try:
            softnav.cli.app(args=args, prog_name="softnav")
        except SystemExit as stop:
            code = stop.code if isinstance(stop.code, int) else 1
        except BaseException:
            code = 1
        os._exit(code)
    return pid


def _wait(pid: int, block: bool = True) -> int | None:
    """The child's exit code (minus the signal that killed it), or None if it still runs."""
    done, status = os.waitpid(pid, 0 if block else os.WNOHANG)
    if done == 0:
        return None
    return -os.WTERMSIG(status) if os.WIFSIGNALED(status) else os.WEXITSTATUS(status)


def _lines(path: Path) -> int:  # whole lines so far: the header counts as one
    return path.read_bytes().count(b"\n") if path.exists() else 0


def main() -> None:
    spec = json.loads(sys.argv[1])
    args, out_dir, rng = list(spec["args"]), Path(spec["dir"]), random.Random(spec["seed"])
    reference = out_dir / "reference.jsonl"
    began = time.monotonic()
    pid = _launch([*args, "--out", str(reference)])
    line_times: list[float] = []
    while _wait(pid, block=False) is None:
        lines, now = _lines(reference), time.monotonic() - began
        line_times += [now] * (lines - len(line_times))  # lines that came within one poll share its time
        time.sleep(0.001)
    total = time.monotonic() - began
    line_times += [total] * (_lines(reference) - len(line_times))
    # how far apart result lines come: a kill "while lines are written" must land within one gap,
    # however fast episodes run on this machine
    gaps = sorted(b - a for a, b in itertools.pairwise(line_times[1:]))
    gap = gaps[len(gaps) // 2] if gaps else 0.03
    trials = []
    for trial in range(spec["trials"]):
        out = out_dir / f"trial{trial:02d}.jsonl"
        pid = _launch([*args, "--out", str(out)])
        started = time.monotonic()
        code = None
        if trial % 2 == 0:  # anywhere in a run, startup included
            time.sleep(rng.uniform(0.0, total))
        else:  # while result lines are written: a random moment after the header and 1 to N-1 of them
            after = rng.randint(2, len(line_times) - 1)
            while code is None and _lines(out) < after:
                time.sleep(0.002)
                code = _wait(pid, block=False)
            time.sleep(rng.uniform(0.0, gap))
        moment = time.monotonic() - started
        code = code if code is not None else _wait(pid, block=False)
        if code is None:  # still running: kill it now
            os.kill(pid, signal.SIGKILL)
            code = _wait(pid)
        killed_code = code
        at_kill = _lines(out)
        resumed_code = _wait(_launch([*args, "--out", str(out)]))
        trials.append(
            {"out": str(out), "moment": moment, "killed_code": killed_code, "lines_at_kill": at_kill,
             "resumed_code": resumed_code}
        )  # fmt: skip
    print(json.dumps({"reference": str(reference), "seconds": total, "line_times": line_times, "trials": trials}))


if __name__ == "__main__":
    main()
