"""The one rich console: tables, progress bars, errors and --json output."""

from __future__ import annotations

import contextlib
import json
import os
import sys
from typing import Any, Iterable, Iterator, Sequence

from rich.console import Console
from rich.progress import (BarColumn, MofNCompleteColumn, Progress, TextColumn,
                           TimeElapsedColumn, TimeRemainingColumn)
from rich.table import Table

from rcmact_cli.core.config import ProgressFn, to_jsonable

# Piped or logged output (not a terminal, no COLUMNS) gets a wide page instead of rich's 80
# columns, which squeezes the report's tables until numbers break across lines or are cut.
LOG_WIDTH = 200


def _width(stream: Any) -> int | None:
    """None (rich detects the terminal, or reads COLUMNS) unless `stream` is a pipe or file."""
    if os.environ.get("COLUMNS") or getattr(stream, "isatty", lambda: False)():
        return None
    return LOG_WIDTH


console = Console(stderr=False, highlight=False, width=_width(sys.stdout))
err_console = Console(stderr=True, highlight=False, width=_width(sys.stderr))


def error(msg: str) -> None:
    """Print one error line to stderr."""
    err_console.print(f"[bold red]error:[/] {msg}", markup=True, soft_wrap=True)


def warn(msg: str) -> None:
    err_console.print(f"[yellow]warning:[/] {msg}", soft_wrap=True)


def print_json(obj: Any) -> None:
    """Print a result for scripts: plain JSON on stdout, nothing else."""
    sys.stdout.write(json.dumps(to_jsonable(obj), indent=2, sort_keys=True) + "\n")


@contextlib.contextmanager
def progress_bar(enabled: bool = True, extra: str = "") -> Iterator[ProgressFn]:
    """A rich progress bar as a stage progress callback; one bar per task name.

    `extra` is a format string over the keyword fields a stage passes via
    `progress.fields` (e.g. training loss); stages that do not set fields show none.
    """
    if not enabled:
        yield lambda task, done, total, **fields: None
        return
    columns = [TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(),
               TimeElapsedColumn(), TextColumn("eta"), TimeRemainingColumn()]
    if extra:
        columns.append(TextColumn(extra))
    with Progress(*columns, console=err_console, transient=True) as bar:
        tasks: dict[str, Any] = {}

        def update(task: str, done: int, total: int, **fields: Any) -> None:
            if task not in tasks:
                tasks[task] = bar.add_task(task, total=total, **fields)
            bar.update(tasks[task], completed=done, total=total, **fields)

        yield update


def table(title: str, columns: Sequence[str], rows: Iterable[Sequence[Any]]) -> Table:
    """A rich table with right-aligned numeric columns."""
    t = Table(title=title, title_justify="left")
    rows = [list(r) for r in rows]
    for i, c in enumerate(columns):
        numeric = bool(rows) and all(isinstance(r[i], (int, float)) or r[i] is None for r in rows)
        t.add_column(c, justify="right" if numeric else "left")
    for r in rows:
        t.add_row(*[fmt(v) for v in r])
    return t


def fmt(v: Any) -> str:
    if v is None:
        return "–"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        return f"{v:.4g}" if abs(v) < 1e-3 and v != 0 else f"{v:.3f}"
    return str(v)
