"""The ``torch-ifd`` application: the parser of every sub-command, the signals that end a run as
Ctrl-C does, and :func:`main`.
"""
from __future__ import annotations

import os
import sys
from contextlib import contextmanager
from typing import Optional, Sequence

from . import denoise, shade, warmup
from ._common import EXIT_FAILED, EXIT_USAGE, PROG, CLIError, Parser, print_error

__all__ = ["build_parser", "main", "Terminated"]


def build_parser():
    """The argument parser of ``torch-ifd`` (exposed for the docs and tests)."""
    from .._version import __version__

    parser = Parser(prog=PROG, description="Fast anisotropic filtering by Isotropic Filter Decomposition.")
    parser.add_argument("--version", action="version", version=f"{PROG} {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=Parser)
    denoise.add_parser(sub)
    shade.add_parser(sub)
    warmup.add_parser(sub)
    return parser


def _sleeping_threads() -> None:
    """Idle OpenMP threads (torch's and numba's) sleep instead of spinning, unless the user chose.

    By default GNU OpenMP threads spin at every barrier. When the cores are shared with other
    processes, a spinning thread takes the time slice a working one needs: beside other load two
    threads took 6.2 s for a photo where one took 3.8 s, and with ``OMP_WAIT_POLICY=PASSIVE`` both
    took 3.1 s. Only effective before torch is imported, which the command does lazily.
    """
    if "torch" not in sys.modules:
        os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")


class Terminated(KeyboardInterrupt):
    """SIGTERM or SIGHUP, raised in the main thread like SIGINT's ``KeyboardInterrupt``."""

    def __init__(self, signum: int):
        super().__init__(signum)
        self.signum = signum


#: signals that end a run as Ctrl-C does; the default action of SIGTERM and SIGHUP kills the process
#: at once, leaving the temporary file of an image being written in the output folder
_TERMINATING = ("SIGTERM", "SIGHUP")


@contextmanager
def _signals_interrupt():
    """Turn SIGTERM and SIGHUP into :class:`Terminated` for the duration of a run, then restore them.

    The exception unwinds like ``KeyboardInterrupt``: the atomic writes remove their temporary
    files and the writing thread finishes (or cleans up) the image it holds before the exit.
    Handlers set by an embedding program (anything but the default) are left alone.
    """
    import signal
    import threading

    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def raise_terminated(signum, frame):
        raise Terminated(signum)

    saved = {}
    for name in _TERMINATING:
        signum = getattr(signal, name, None)
        if signum is not None and signal.getsignal(signum) == signal.SIG_DFL:
            saved[signum] = signal.signal(signum, raise_terminated)
    try:
        yield
    finally:
        for signum, handler in saved.items():
            signal.signal(signum, handler)


def main(argv: Optional[Sequence[str]] = None) -> int:
    """Run the command line; returns the exit status (0 ok, 1 processing failed, 2 usage error,
    130 Ctrl-C, 128 + the signal's number for SIGTERM (143) and SIGHUP (129))."""
    _sleeping_threads()
    parser = build_parser()
    try:
        with _signals_interrupt():
            args = parser.parse_args(argv)
            if getattr(args, "run", None) is None:
                parser.print_help()
                return EXIT_USAGE
            return args.run(args)
    except CLIError as e:
        print_error(str(e))
        return e.code
    except SystemExit as e:  # --help / --version
        return int(e.code or 0)
    except Terminated as e:
        import signal

        print_error(f"terminated ({signal.Signals(e.signum).name})")
        return 128 + e.signum
    except KeyboardInterrupt:
        print_error("interrupted")
        return 130
    except (ValueError, OSError) as e:
        print_error(str(e))
        return EXIT_FAILED
