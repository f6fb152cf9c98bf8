"""The simulator's numba kernels as other plugins see them (FDA's compile notice: FDA's templates
and WIM's bases come from the simulator, so a cold FDA also compiles the simulator's time loop)."""

from __future__ import annotations

from typing import Any


def dispatchers() -> list[Any]:
    """The numba dispatchers of the simulator's time loop (``railrec.simulate._kernel``); empty
    without numba. Imports the kernel module (numba), compiles nothing."""
    try:
        from railrec.simulate import _kernel  # lazy: imports numba (~0.5 s), only for the notice
    except ImportError:
        return []
    return [v for v in vars(_kernel).values() if hasattr(v, "py_func") and hasattr(v, "_cache")]


__all__ = ["dispatchers"]
