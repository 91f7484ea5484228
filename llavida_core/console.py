"""What llavida's long commands write to the terminal: their own progress and results, not the libraries'.

``quiet_libraries()`` turns off, while a block runs, the progress bars transformers draws for every load and
save ("Loading weights", "Writing model shards": SFT checkpoint selection loaded a model per checkpoint, each
with its bar) and drops the warnings of :data:`NOISY` (known, harmless, repeated each step or load). Any other
warning still shows.
"""

from __future__ import annotations

import logging
import re
import warnings
from contextlib import contextmanager

# (logger or warning) messages that say nothing to a user of llavida: known and harmless here.
NOISY = (
    r"`use_cache=True` is incompatible with gradient checkpointing",  # every SFT step on a GPU
    r"Caching is incompatible with gradient checkpointing",
    r".*TypedStorage is deprecated",
    r"mtime may not be reliable on this filesystem",  # the Trainer's checkpoint rotation, on some filesystems
)


class _DropNoisy(logging.Filter):
    def filter(self, record: logging.LogRecord) -> bool:
        message = record.getMessage()
        return not any(re.match(p, message) for p in NOISY)


@contextmanager
def quiet_libraries():
    """transformers' per-load / per-save progress bars off and :data:`NOISY` dropped while the block runs."""
    from transformers.utils import logging as hf_logging

    bars = hf_logging.is_progress_bar_enabled()
    hf_logging.disable_progress_bar()
    drop = _DropNoisy()
    handlers = logging.getLogger("transformers").handlers
    for handler in handlers:
        handler.addFilter(drop)
    try:
        with warnings.catch_warnings():
            for pattern in NOISY:
                warnings.filterwarnings("ignore", message=pattern)
            yield
    finally:
        for handler in handlers:
            handler.removeFilter(drop)
        if bars:
            hf_logging.enable_progress_bar()


def number(value):
    """A logged value as a JSON number with 4 significant digits (the Trainer printed ``'loss': '7.269'``)."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return value
    return float(f"{value:.4g}") if isinstance(value, float) else value
