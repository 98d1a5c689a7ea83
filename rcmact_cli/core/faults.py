"""Fault injection for tests: pause a stage at a named point so a test can SIGKILL it there.

With RCMACT_TEST_PAUSE_AT=POINT[:N] and RCMACT_TEST_PAUSE_FILE=PATH in the environment, the
N-th (default: first) arrival at `pause_point(POINT)` writes the process id into PATH and
sleeps until killed. Without them `pause_point` returns at once. Points: `file` (an atomic
write's temp file complete, not yet renamed), `written` (a file renamed into place),
`manifest` and `swap` (core/folders.py).
"""

from __future__ import annotations

import os
import time
from collections import Counter
from pathlib import Path

PAUSE_ENV, PAUSE_FILE_ENV = "RCMACT_TEST_PAUSE_AT", "RCMACT_TEST_PAUSE_FILE"
_arrivals: Counter = Counter()


def pause_point(point: str) -> None:
    """Pause here until killed if the environment names this point and arrival."""
    spec = os.environ.get(PAUSE_ENV)
    if not spec:
        return
    name, _, nth = spec.partition(":")
    if name != point:
        return
    _arrivals[point] += 1
    if _arrivals[point] != int(nth or 1):
        return
    Path(os.environ[PAUSE_FILE_ENV]).write_text(str(os.getpid()))
    while True:
        time.sleep(3600)
