"""Keep Python's cyclic garbage collector out of the control and physics loops."""

from __future__ import annotations

import gc


def freeze_heap() -> None:
    """Collect once, then move every object alive now (modules, solver, plant) out of the
    collector's reach: its full collections then scan only what the run allocates since, which
    takes microseconds instead of the ~20 ms (100 ms on a loaded host) that stalled ticks."""
    gc.collect()
    gc.freeze()
