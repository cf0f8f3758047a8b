"""Torch thread count for scripts, tests and workers (the library itself never changes it on import).

On a small machine, several torch threads next to a busy process slow DQN down many times; scripts call
:func:`set_torch_threads` once at start.
"""

from __future__ import annotations

import os

import torch as th

__all__ = ["set_torch_threads", "ENV_VAR"]

#: environment variable that overrides the default of one thread
ENV_VAR = "SB3_METASHAPE_TORCH_THREADS"


def set_torch_threads(n: int | None = None) -> int:
    """Set torch's intra-op threads to ``n`` (default: ``$SB3_METASHAPE_TORCH_THREADS`` or 1) and return it."""
    n = int(os.environ.get(ENV_VAR, "1")) if n is None else int(n)
    if n < 1:
        raise ValueError(f"torch threads must be >= 1, got {n}")
    th.set_num_threads(n)
    return n
