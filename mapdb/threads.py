"""One thread budget for every compute pool mapdb uses (torch, OpenCV, faiss, OpenBLAS).

Each library keeps its own pool, sized to every core by default: on a 2-core companion
computer that is several threads per core, and beside one other busy process (the autopilot
bridge, the camera driver) torch's OpenMP workers spin at their barriers waiting for a thread
the kernel has descheduled: throughput fell ten-fold (0.2-0.3 frames/s instead of 2-3). mapdb
therefore (1) sizes every pool alike, by default to the cores it may use minus one (at least
one), leaving a core to the rest of the vehicle, and (2) makes idle OpenMP workers sleep
instead of spin (OMP_WAIT_POLICY=PASSIVE, set in `mapdb/__init__.py` before any OpenMP runtime
loads, unless the environment already says otherwise). `--threads N` overrides the count.
"""

from __future__ import annotations

import os
from typing import Optional

_IN_USE: Optional[int] = None


def available_cores() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return os.cpu_count() or 1


def cpu_model() -> str:
    """The processor's model name (for benchmark records), '' when the system does not say."""
    import platform

    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or ""


def default_threads() -> int:
    env = os.environ.get("MAPDB_THREADS")
    if env and env.isdigit() and int(env) > 0:
        return int(env)
    return max(1, available_cores() - 1)


def apply(n: Optional[int] = None) -> int:
    """Size torch's, OpenCV's, faiss' and OpenBLAS's pools to `n` threads (default:
    `default_threads()`); returns the count."""
    global _IN_USE
    n = default_threads() if n is None else int(n)
    import cv2
    import torch

    torch.set_num_threads(n)
    try:
        torch.set_num_interop_threads(1)  # only settable before the first parallel work
    except RuntimeError:
        pass
    cv2.setNumThreads(n)
    try:
        import faiss

        faiss.omp_set_num_threads(n)
    except ImportError:
        pass
    try:
        from threadpoolctl import threadpool_limits

        threadpool_limits(n)
    except ImportError:  # OpenBLAS then keeps OPENBLAS_NUM_THREADS (set in mapdb/__init__)
        pass
    _IN_USE = n
    return n


def in_use() -> Optional[int]:
    return _IN_USE
