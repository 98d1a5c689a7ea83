"""The `rcmact` command line: one thin command per stage.

A command turns options into the stage's frozen config, calls `run(config)` with a
progress callback, and renders the result (a rich table, or JSON with --json).
Exit status: 0 done, 2 bad input or usage, 1 internal error.
"""

from __future__ import annotations

import functools
import logging
import os
import sys
from pathlib import Path
from typing import Any, Callable, List, Optional

import typer

from rcmact_cli import __version__
from rcmact_cli.console import console, error, print_json, progress_bar, table, warn
from rcmact_cli.core.config import field_help as fh
from rcmact_cli.core.errors import RcmactError

app = typer.Typer(add_completion=False, no_args_is_help=True, pretty_exceptions_enable=False,
                  help="RCM-ACT: imitation learning with dynamic RCM calibration, "
                       "from raw recordings to a deployed, evaluated policy.")
simulate_app = typer.Typer(no_args_is_help=True, help="Simulate the eye-phantom rig: "
                           "expert demonstrations or closed-loop policy rollouts.")
app.add_typer(simulate_app, name="simulate")

JSON_OPT = typer.Option(False, "--json", help="Print the result as JSON (for scripts).")


def command(fn: Callable) -> Callable:
    """Map RcmactError to one red line and exit 2; anything else to exit 1, no traceback."""

    @functools.wraps(fn)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        try:
            return fn(*args, **kwargs)
        except RcmactError as e:
            error(str(e))
            raise typer.Exit(e.exit_code)
        except KeyboardInterrupt:
            error("interrupted; no partial output was kept")
            raise typer.Exit(130)
        except typer.Exit:
            raise
        except Exception as e:  # noqa: BLE001 - last line of defence
            logging.getLogger("rcmact").debug("internal error", exc_info=True)
            error(f"internal error: {type(e).__name__}: {e} (set RCMACT_DEBUG=1 for a traceback)")
            if os.environ.get("RCMACT_DEBUG"):
                raise
            raise typer.Exit(1)

    return wrapper


def version_callback(value: bool) -> None:
    if value:
        console.print(f"rcmact {__version__}")
        raise typer.Exit()


@app.callback()
def main_callback(
    version: bool = typer.Option(False, "--version", callback=version_callback, is_eager=True,
                                 help="Show the version and exit."),
    verbose: bool = typer.Option(False, "--verbose", "-v", help="Log diagnostics to stderr."),
) -> None:
    logging.basicConfig(level=logging.DEBUG if verbose else logging.WARNING,
                        format="%(levelname)s %(name)s: %(message)s")


def parse_size(text: Optional[str]) -> Optional[tuple[int, int]]:
    """'WxH' -> (W, H)."""
    if text is None:
        return None
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise typer.BadParameter(f"expected WxH such as 128x96, got {text!r}") from None
    if w <= 0 or h <= 0:
        raise typer.BadParameter(f"width and height must be positive, got {text!r}")
    return w, h


# ==== ingest / sync / calibrate ======================================================
# (data stages)

# ==== simulate =======================================================================
# (simulator commands)

# ==== train ==========================================================================
# (policy commands)

# ==== evaluate / failure-classify / report / demo ====================================
# (evaluation commands)


def main() -> None:
    """Console-script entry point."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    app()


if __name__ == "__main__":
    main()
