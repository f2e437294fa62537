"""A benchmark's working folder: a temporary one, removed at the end, or ``--keep DIR``."""

from __future__ import annotations

import tempfile
from contextlib import contextmanager
from pathlib import Path


@contextmanager
def work_dir(keep: Path | None, prefix: str):
    """Yield ``keep`` (created if needed, left in place) or a temporary folder named
    ``prefix...`` that is removed when the block ends."""
    if keep is None:
        with tempfile.TemporaryDirectory(prefix=prefix) as tmp:
            yield Path(tmp)
    else:
        keep.mkdir(parents=True, exist_ok=True)
        yield keep
