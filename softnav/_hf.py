"""Small helpers around transformers' own behaviour."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager


@contextmanager
def quiet_weight_loading() -> Iterator[None]:
    """No "Loading weights" bar while a small local model loads: every worker of a reproduction
    loads MiniLM and the tiny LM once per agent, and the bars buried the stage lines. Loading the
    paper's 3B LM keeps its bar (it is not wrapped)."""
    from transformers.utils import logging

    was_enabled = logging.is_progress_bar_enabled()
    logging.disable_progress_bar()
    try:
        yield
    finally:
        if was_enabled:
            logging.enable_progress_bar()
