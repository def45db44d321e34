"""Role names for the service's processes, as ``ps``, ``top`` and ``/proc/<pid>/comm`` show them.

Every process of a multi-process server is the same ``python`` command line (the ``spawn`` start
method), so without a name an operator cannot tell an HTTP worker from a pipeline worker, and the
load generator cannot say which of them used the host's cores (``loadtest.py``'s ``http cores`` and
``pipeline cores``).
"""

from __future__ import annotations

import ctypes
import sys

PREFIX = "puzzles-"
"""Start of every name given here (Linux keeps 15 bytes of a name)."""

_PR_SET_NAME = 15


def name_process(role: str) -> bool:
    """Name the calling thread, and so the process when called from its main thread, and every
    thread it starts afterwards, ``puzzles-<role>`` (cut to Linux's 15 bytes).

    Returns:
        Whether the name was set (only on Linux; elsewhere, or if ``prctl`` fails, nothing changes).
    """
    if not sys.platform.startswith("linux"):
        return False
    name = (PREFIX + role).encode()[:15]
    try:
        libc = ctypes.CDLL(None, use_errno=True)  # (the running process's C library, no ldconfig search)
        return libc.prctl(_PR_SET_NAME, ctypes.c_char_p(name), 0, 0, 0) == 0
    except (OSError, AttributeError):
        return False
