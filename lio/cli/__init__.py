"""The ``lio`` command line: thin wrappers over the library (parse arguments, call, print).

The commands live in :mod:`lio.cli.data`, :mod:`~lio.cli.training`, :mod:`~lio.cli.filtering` and
:mod:`~lio.cli.experiments`; this module holds the app, the entry point :func:`main` and its handling of
errors and signals. Heavy modules are imported inside each command, and a command is built (its options
read from its signature, the registries its choices come from imported: :mod:`lio.cli.choices`) only when
it runs or shows its help, so that ``lio --help`` stays fast.

Bad input raises :class:`~lio.errors.LioError`; :func:`main` prints it as one line on stderr and exits
with status 2. Any other exception is a bug and keeps its traceback.
"""

from __future__ import annotations

import functools
import inspect
import sys
from collections.abc import Callable
from typing import Any

import typer
from typer.core import TyperGroup

from lio.cli import data, experiments, filtering, training
from lio.errors import LioError

#: The commands in the order ``lio --help`` lists them: name -> function.
COMMANDS: dict[str, Callable[..., None]] = {
    "convert": data.convert,
    "simulate": data.simulate,
    "metrics": data.metrics,
    "train": training.train,
    "crossval": training.crossval,
    "export": training.export,
    "models": training.models,
    "configs": data.configs,
    "filter": filtering.filter_cmd,
    "run": filtering.run_cmd,
    "evaluate": filtering.evaluate,
    "calibrate": filtering.calibrate,
    "tune": experiments.tune,
    "ablate": experiments.ablate,
    "benchmark": experiments.benchmark,
    "allan": data.allan,
    "demo": experiments.demo,
}
#: The settings of the app and of each command built from it.
_SETTINGS: dict[str, Any] = dict(
    add_completion=False,
    pretty_exceptions_enable=False,
    rich_markup_mode=None,  # plain help: rich markup would swallow "[s]", "[default: ...]" in help texts
)


@functools.cache
def _command(name: str) -> Any:
    """The command ``name``, built by typer from its function (a click command)."""
    one = typer.Typer(**_SETTINGS)
    one.command(name=name)(COMMANDS[name])
    return typer.main.get_command(one)


class _Commands(TyperGroup):
    """``lio``'s group: it lists each command by its docstring alone (the app registers a placeholder with it)
    and runs, or shows the help of, the command built from its function (:func:`_command`)."""

    def resolve_command(self, ctx: Any, args: list[str]) -> tuple[str | None, Any, list[str]]:
        name, cmd, rest = super().resolve_command(ctx, args)
        return name, (_command(name) if name in COMMANDS else cmd), rest


app = typer.Typer(
    name="lio",
    help="Learned inertial odometry: IONext velocity + covariance, fused by an error-state EKF and a gtsam "
    "smoother. Data is converted once into canonical HDF5 sequences (one file per recording, plus splits.json).",
    no_args_is_help=True,
    cls=_Commands,
    **_SETTINGS,
)


def _listed() -> None:
    """A command's place in ``lio --help``; what runs is the command built from its function."""


for _name, _function in COMMANDS.items():
    app.command(name=_name, help=inspect.getdoc(_function))(_listed)


class _Signals:
    """While installed, SIGINT and SIGTERM raise one :class:`KeyboardInterrupt`, so that every ``with``
    block's cleanup (partial output folders, worker processes) runs; signals after it are ignored while
    it does. An interrupt raised inside a callback that cannot pass it on (a weakref's, a ``__del__``:
    Python reports it as unraisable) is delivered again, in ordinary code."""

    def __init__(self) -> None:
        self.received: int | None = None
        self._armed = True
        self._previous: dict[int, Any] = {}
        self._previous_hook: Any = None

    def __enter__(self) -> _Signals:
        import signal
        import threading

        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                self._previous[sig] = signal.signal(sig, self._handle)
            self._previous_hook, sys.unraisablehook = sys.unraisablehook, self._unraisable
        return self

    def __exit__(self, *exc: object) -> None:
        import signal

        for sig, handler in self._previous.items():
            if handler is not None:  # None: installed outside Python, cannot be put back
                signal.signal(sig, handler)
        if self._previous_hook is not None:
            sys.unraisablehook = self._previous_hook
        if self.received is not None:
            _clear_unhandled_interrupt()

    def _handle(self, signum: int, frame: object) -> None:
        if self.received is None:
            self.received = signum
        if self._armed:
            self._armed = False
            raise KeyboardInterrupt

    def _unraisable(self, unraisable: Any) -> None:
        if isinstance(unraisable.exc_value, KeyboardInterrupt) and self.received is not None:
            import os
            import threading

            self._armed = True
            threading.Timer(0.01, os.kill, (os.getpid(), self.received)).start()
            return
        self._previous_hook(unraisable)

    def exit_code(self) -> int:
        """128 + the signal's number: 130 for Ctrl-C, 143 for SIGTERM."""
        import signal

        return 128 + int(self.received if self.received is not None else signal.SIGINT)


def _clear_unhandled_interrupt() -> None:
    """A KeyboardInterrupt that passed through code run by ``PyRun_String`` (extension modules do) leaves
    CPython's "unhandled KeyboardInterrupt" flag set, and CPython then ends the process by SIGINT instead
    of with our exit status; running any string through that API clears the flag."""
    import ctypes

    try:
        ctypes.pythonapi.PyRun_SimpleStringFlags(b"pass", None)
    except (AttributeError, OSError):  # pragma: no cover - not CPython
        pass


def main(argv: list[str] | None = None) -> None:
    """Console entry point: one line on stderr and exit 2 for bad input (including command-line
    usage errors: a missing argument, an unknown option, a value of the wrong type) and for the
    operating system's refusals (a file that cannot be read or written, a full disk, no memory);
    ``lio: interrupted`` and exit 130 on Ctrl-C, ``lio: terminated`` and exit 143 on SIGTERM."""
    try:  # recent typer vendors click; older ones (pyproject allows typer >= 0.12) depend on it
        from typer._click import exceptions as click_exceptions
    except ImportError:  # pragma: no cover
        from click import exceptions as click_exceptions  # type: ignore[no-redef]
    ClickException, UsageError = click_exceptions.ClickException, click_exceptions.UsageError
    NoArgsIsHelpError = getattr(click_exceptions, "NoArgsIsHelpError", ())  # () catches nothing (click < 8.2)

    signals = _Signals()
    try:
        with signals:
            rc = app(args=argv, prog_name="lio", standalone_mode=False)
    except NoArgsIsHelpError as exc:  # a bare `lio` or `lio CMD`: its help, as click would
        print(exc.ctx.get_help() if exc.ctx is not None else exc.format_message())
        sys.exit(0 if exc.ctx is not None and exc.ctx.parent is None else 2)
    except UsageError as exc:
        cmd = exc.ctx.command_path if exc.ctx is not None else "lio"
        print(f"lio: error: {exc.format_message()} (see: {cmd} --help)", file=sys.stderr)
        sys.exit(2)
    except ClickException as exc:
        print(f"lio: error: {exc.format_message()}", file=sys.stderr)
        sys.exit(exc.exit_code)
    except LioError as exc:
        print(f"lio: error: {exc}", file=sys.stderr)
        sys.exit(2)
    except OSError as exc:
        from lio.outputs import os_error_text

        print(f"lio: error: {os_error_text(exc)}", file=sys.stderr)
        sys.exit(2)
    except MemoryError:
        print("lio: error: out of memory", file=sys.stderr)
        sys.exit(2)
    except (KeyboardInterrupt, typer.Abort):
        rc = 130
    except SystemExit:  # Lightning ends an interrupted fit with sys.exit(1)
        if signals.received is None:
            raise
    if signals.received is not None or rc == 130:  # typer returns 130 for a KeyboardInterrupt
        code = signals.exit_code()
        print("lio: terminated" if code == 143 else "lio: interrupted", file=sys.stderr)
        if argv is None:  # the lio process itself (not a caller's): end now
            _exit_now(code)
        sys.exit(code)
    sys.exit(rc if isinstance(rc, int) else 0)


def _exit_now(code: int) -> None:
    """End the process with ``code`` at once, once an interrupt's cleanup has run (every ``with`` block's:
    partial folders and temporary files removed, workers stopped): Python's own shutdown after torch (0.6 s)
    or Lightning (1.7 s) were imported takes seconds on a loaded machine, and a signal must end lio within 3 s."""
    import os

    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):
            pass
    os._exit(code)
