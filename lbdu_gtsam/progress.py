"""Progress on a terminal: tqdm bars on stderr, silent when stderr is not a tty.

Every long loop of the toolkit goes through :func:`progress`, so CI logs and
redirected output stay free of bar redraws while an interactive user sees what
runs and how far it got. :func:`step` names the steps of a multi-step command.
"""

from __future__ import annotations

import multiprocessing
import sys
from collections.abc import Iterable

from tqdm import tqdm


def on_terminal() -> bool:
    """Whether stderr is an interactive terminal (False when closed or redirected), in the
    main process: a pool's workers share the terminal, and their bars would garble the
    parent's (``lbdu experiment`` shows its cells instead)."""
    if multiprocessing.parent_process() is not None:
        return False
    stream = sys.stderr
    try:
        return stream is not None and stream.isatty()
    except (AttributeError, ValueError):  # a replaced or closed stream
        return False


def progress(iterable: Iterable | None = None, desc: str = "", total: int | None = None, *,
             unit: str = "it", disable: bool = False) -> tqdm:
    """``tqdm(iterable)`` on stderr named ``desc``; a silent pass-through unless stderr is a
    tty (or with ``disable``). The bar disappears when done (``leave=False``): the command's
    own output stays the last thing on the screen."""
    return tqdm(iterable, desc=desc, total=total, unit=unit, leave=False, file=sys.stderr,
                dynamic_ncols=True, disable=disable or not on_terminal())


def step(k: int, n: int, name: str) -> None:
    """Announce step ``k`` of ``n`` on stderr, e.g. ``[2/5] train the learned IMU models``."""
    print(f"[{k}/{n}] {name}", file=sys.stderr, flush=True)
