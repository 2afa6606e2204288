"""The episode runner's Ray backend: the same planned episodes, sharded over Ray actors.

`runner.run_batches(..., backend="ray")` hands its list of episodes still to run here instead of
to its process pool; everything else is the runner's: it writes every line, through the same
writer, as each episode's outcome comes back, so a kill at any moment loses at most the episodes
in flight and a rerun resumes exactly as with the process pool. Each actor is one worker: it runs
`worker_init` once and builds each agent on its first episode (`runner.init_process`), then runs
episodes one at a time with the runner's per-episode seeding (`runner.run_one`), so a line does
not depend on which actor ran it.

Ray is imported only when this backend is asked for (`pip install -e ".[ray]"`). With no address
a local Ray is started with exactly `workers` CPUs, no dashboard, no usage statistics and no
worker logs on the driver's terminal, and shut down after the run; with an address (`ray://...`
or `host:port` of a running cluster) `workers` one-CPU actors are placed on it and killed after
the run, and the cluster is left running.
"""

from __future__ import annotations

import contextlib
import logging
import os
import signal
import threading
from collections.abc import Callable, Hashable, Iterator
from typing import Any

from softnav.evaluate import runner

_INSTALL_HINT = 'pip install -e ".[ray]"'


class RayUnavailableError(ValueError):
    """`--backend ray` was asked for without the ray package, or Ray would not start at the address
    given (a ValueError, so the CLI reports it as one line like any other bad input)."""


def require_ray() -> Any:
    """The `ray` module, or a RayUnavailableError saying how to install it."""
    # read when ray is imported: no usage statistics; and no native failure-signal handler, which
    # would dump a stack and abort on the SIGTERM that stops a run instead of letting the runner stop
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    os.environ.setdefault("RAY_DISABLE_FAILURE_SIGNAL_HANDLER", "1")
    try:
        import ray
    except ImportError:
        raise RayUnavailableError(f"--backend ray needs the ray package, not installed here: {_INSTALL_HINT}") from None
    return ray


class _EpisodeActor:
    """One Ray worker: the runner's per-process state, built once, then episodes on request."""

    def __init__(self, worker: runner.BatchWorker, worker_init: Callable[[], Any] | None, seed: int) -> None:
        runner.init_process(worker, worker_init, seed)

    def run(self, batch: int, key: Hashable, episode_id: str) -> tuple:
        return runner.run_one(batch, key, episode_id)


class RaySession:
    """Ray actors for one `run_batches` call; `outcomes` yields as episodes finish, `stop` ends them."""

    def __init__(
        self,
        workers: int,
        worker: runner.BatchWorker,
        worker_init: Callable[[], Any] | None,
        seed: int,
        address: str = "",
    ) -> None:
        ray = require_ray()
        self._ray = ray
        self._started = False
        self._actors: list[Any] = []
        if not ray.is_initialized():
            options: dict[str, Any] = dict(
                include_dashboard=False, log_to_driver=False, logging_level=logging.ERROR, configure_logging=True
            )
            if not address:
                options["num_cpus"] = workers  # a local Ray bounded to the workers asked for
            in_main_thread = threading.current_thread() is threading.main_thread()
            sigterm = signal.getsignal(signal.SIGTERM) if in_main_thread else None
            try:
                ray.init(address=address or None, **options)
            except Exception as err:  # ConnectionError, RuntimeError, ValueError: all say why Ray did not start
                where = f"the Ray cluster at {address!r}" if address else "a local Ray"
                raise RayUnavailableError(f"could not start {where}: {str(err).splitlines()[0]}") from None
            self._started = True
            if in_main_thread and sigterm is not None:
                signal.signal(signal.SIGTERM, sigterm)  # ray.init replaced the runner's handler: put it back
        actor_class = ray.remote(num_cpus=1, max_restarts=0)(_EpisodeActor)
        self._actors = [actor_class.remote(worker, worker_init, seed) for _ in range(workers)]

    def outcomes(self, todo: list[tuple[int, Hashable, str]]) -> Iterator[tuple]:
        """The runner's outcome tuples as episodes finish; each actor has one episode in flight."""
        ray = self._ray
        queue = iter(todo)
        in_flight: dict[Any, tuple[Any, str]] = {}

        def submit(actor: Any) -> None:
            task = next(queue, None)
            if task is not None:
                in_flight[actor.run.remote(*task)] = (actor, task[2])

        for actor in self._actors:
            submit(actor)
        while in_flight:
            (ref,), _ = ray.wait(list(in_flight), num_returns=1)
            actor, episode_id = in_flight.pop(ref)
            try:
                outcome = ray.get(ref)
            except ray.exceptions.RayError as err:
                raise runner.EpisodeFailedError(
                    f"a Ray worker died while running episode {episode_id!r} (killed, out of memory, or a crash"
                    f" in native code: {type(err).__name__}); finished lines are kept, rerun to resume"
                ) from err
            submit(actor)  # before the driver writes the line, so the actor is never idle
            yield outcome

    def stop(self) -> None:
        """Kill the actors now (episodes in flight are lost and rerun on resume); a local Ray shuts down."""
        ray = self._ray
        for actor in self._actors:
            with contextlib.suppress(Exception):  # already dead or never placed: nothing left to stop
                ray.kill(actor, no_restart=True)
        self._actors = []
        if self._started:
            ray.shutdown()
            self._started = False
