"""torch's intra-op thread count, set for a block of work and restored after it (the library never
changes process-wide state for good: a caller's own torch work keeps its setting)."""

from __future__ import annotations

import contextlib
from collections.abc import Iterator

import torch

__all__ = ["torch_threads"]


@contextlib.contextmanager
def torch_threads(n: int | None) -> Iterator[None]:
    """``with torch_threads(1): ...`` runs the block with ``n`` torch threads; None leaves it as is."""
    if n is None:
        yield
        return
    if isinstance(n, bool) or int(n) != n or n < 1:
        raise ValueError(f"threads must be an integer >= 1 or None, got {n!r}")
    before = torch.get_num_threads()
    torch.set_num_threads(int(n))
    try:
        yield
    finally:
        torch.set_num_threads(before)
