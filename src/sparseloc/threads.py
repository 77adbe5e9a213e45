"""How many threads the numeric libraries may use: the CPUs this process may run on.

PyTorch, OpenCV and the BLAS behind NumPy each start a pool of threads sized to the machine, not
to the process. Two such processes on the same cores then fight over them (each many times
slower than alone). :func:`set_threads` sizes every pool to one number: the CPUs in this
process's affinity mask (``os.sched_getaffinity``), ``OMP_NUM_THREADS`` when it is set, or the
caller's choice (``--threads N``).
"""

from __future__ import annotations

import os


def available_cpus() -> int:
    """CPUs this process may run on (its affinity mask; ``os.cpu_count()`` where there is none)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return max(1, os.cpu_count() or 1)


def default_threads() -> int:
    """``OMP_NUM_THREADS`` when set to a positive integer, else :func:`available_cpus`."""
    env = os.environ.get("OMP_NUM_THREADS", "")
    if env.strip().isdigit() and int(env) > 0:
        return int(env)
    return available_cpus()


def set_threads(n: int | None = None) -> int:
    """Size the thread pools of torch (intra-op), OpenCV and BLAS to ``n`` (default
    :func:`default_threads`); returns ``n``. Torch is only touched when it is installed."""
    n = default_threads() if n is None else int(n)
    if n < 1:
        raise ValueError(f"threads must be at least 1, got {n}")
    import cv2

    cv2.setNumThreads(n)
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:   # pragma: no cover - threadpoolctl comes with scikit-learn and scipy stacks
        pass
    else:
        threadpool_limits(n)
    try:
        import torch
    except ImportError:   # pragma: no cover
        return n
    torch.set_num_threads(n)
    try:
        torch.set_num_interop_threads(n)
    except RuntimeError:  # only settable before the first parallel work; intra-op is what counts
        pass
    return n
