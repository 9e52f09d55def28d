"""The thread pools every ``lbdu`` command starts with, chosen by measurement.

The estimators multiply small matrices and training evaluates small networks. On an
idle 2-core box a second thread gains training 4-44 % of wall time for twice the
CPU; beside any other job the default pools (one spinning thread per core) lose
2-13x in training and up to 20x in the MSCKF (``lbdu bench train``; ``lbdu run
--estimator msckf`` on 30 s of V2_02: 0.8x real time with two threads, 10-17x with
one; README, Benchmarks). So every command runs with one thread unless the user set
one of :data:`THREAD_VARS` (an explicit setting always wins), and the experiment
executor's workers get one thread each (:func:`single_threaded_env`).
"""

from __future__ import annotations

import os
import sys
from contextlib import contextmanager
from typing import Iterator

THREAD_VARS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")
DEFAULT_THREADS = 1
# The thread variables as the user gave them, before configure_threads set the default.
_given: dict[str, str] | None = None


def user_threads() -> dict[str, str]:
    """The thread variables the user set (not the default this module applied)."""
    if _given is not None:
        return dict(_given)
    return {k: os.environ[k] for k in THREAD_VARS if k in os.environ}


def environment_as_given() -> dict[str, str]:
    """``os.environ`` without the default thread variables this process applied: the
    environment a child ``lbdu`` command would get from the user's own shell."""
    env = {k: v for k, v in os.environ.items() if k not in THREAD_VARS}
    env.update(user_threads())
    return env


def configure_threads() -> None:
    """Apply the default unless the user chose.

    Sets the variables (read by torch and GTSAM's OpenMP when they load, and by
    child processes) and limits the BLAS/OpenMP pools already loaded (numpy's
    OpenBLAS) through threadpoolctl."""
    global _given
    _given = user_threads()
    if _given:
        return
    os.environ.update({k: str(DEFAULT_THREADS) for k in THREAD_VARS})
    from threadpoolctl import threadpool_limits

    threadpool_limits(DEFAULT_THREADS)
    if "torch" in sys.modules:  # loaded before the variables were set
        import torch
        torch.set_num_threads(DEFAULT_THREADS)


@contextmanager
def single_threaded_env() -> Iterator[None]:
    """Set the thread variables to 1 for child processes started inside the block."""
    old = {k: os.environ.get(k) for k in THREAD_VARS}
    os.environ.update({k: "1" for k in THREAD_VARS})
    try:
        yield
    finally:
        for k, v in old.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
