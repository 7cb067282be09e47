"""What every ccisac command line shares: bad input is one line on stderr and exit code 2.

* :class:`ArgumentParser`: ``argparse`` whose errors are one line, ``PROG: MESSAGE (see PROG --help)``, exit
  :data:`EXIT_BAD_INPUT` (argparse prints the whole usage block before its message).
* Argument types for ``type=``, which turn a bad value into such a line naming the flag:
  :func:`input_file` (an existing file), :func:`input_dir`, :func:`output_dir` / :func:`output_file` (a place
  that can be written), :func:`number` (finite, within bounds, optionally an integer).
* :func:`fail`: the same line for a problem found after parsing (a file that does not parse, a value a
  core refuses), from a ``main`` that catches the exceptions of its inputs.

A core, not a node: it imports only the standard library.
"""

from __future__ import annotations

import argparse
import math
import sys
from collections.abc import Callable
from pathlib import Path
from typing import NoReturn

#: Exit code of every CLI for bad arguments and unusable input files (argparse's own).
EXIT_BAD_INPUT = 2


class BadInput(SystemExit):
    """The exit of a CLI on bad input: exit code :data:`EXIT_BAD_INPUT`, ``str()`` the message (already on
    stderr), so a caller in the same process (a test) can read why."""

    def __init__(self, message: str):
        super().__init__(EXIT_BAD_INPUT)
        self.message = message

    def __str__(self) -> str:
        return self.message


class ArgumentParser(argparse.ArgumentParser):
    """``argparse.ArgumentParser`` with one-line errors (module docstring); subparsers are of this class too.
    :meth:`error` writes ``PROG: MESSAGE (see PROG --help)`` and raises :class:`BadInput`."""

    def error(self, message: str) -> NoReturn:
        line = f"{self.prog}: {' '.join(str(message).split())} (see {self.prog} --help)"
        print(line, file=sys.stderr)
        raise BadInput(line)


def fail(prog: str, message: object) -> int:
    """Write ``PROG: MESSAGE`` (one line: newlines folded) on stderr; return :data:`EXIT_BAD_INPUT`."""
    text = " ".join(str(message).split())
    print(f"{prog}: {text}", file=sys.stderr)
    return EXIT_BAD_INPUT


def input_file(text: str) -> Path:
    """``type=`` of a file that must exist."""
    path = Path(text)
    if not path.is_file():
        raise argparse.ArgumentTypeError(f"{text}: " + ("is a directory, expected a file" if path.is_dir()
                                                         else "no such file"))
    return path


def input_dir(text: str) -> Path:
    """``type=`` of a directory that must exist."""
    path = Path(text)
    if not path.is_dir():
        raise argparse.ArgumentTypeError(f"{text}: " + ("is a file, expected a directory" if path.exists()
                                                         else "no such directory"))
    return path


def _writable_place(text: str, path: Path) -> None:
    """No file in the way of ``path``'s folders (the nearest existing ancestor is a directory)."""
    for parent in path.parents:
        if parent.exists():
            if not parent.is_dir():
                raise argparse.ArgumentTypeError(f"{text}: {parent} is a file, not a directory")
            return


def output_dir(text: str) -> Path:
    """``type=`` of a directory to write into (created later by the CLI, with its parents): not an existing
    file, and no file in the way of it."""
    path = Path(text)
    if path.exists() and not path.is_dir():
        raise argparse.ArgumentTypeError(f"{text}: exists and is not a directory")
    _writable_place(text, path)
    return path


def output_file(text: str) -> Path:
    """``type=`` of a file to write (its folder created later by the CLI): not a directory, and no file in the
    way of its folder."""
    path = Path(text)
    if path.is_dir():
        raise argparse.ArgumentTypeError(f"{text}: is a directory, expected a file to write")
    _writable_place(text, path)
    return path


def number(lo: float | None = None, hi: float | None = None, *, integer: bool = False,
           lo_open: bool = False) -> Callable[[str], float | int]:
    """``type=`` of a finite number in ``[lo, hi]`` (``(lo, hi]`` with ``lo_open``; None: unbounded), an int
    with ``integer``; the error names the range."""
    kind = "an integer" if integer else "a number"
    bounds = []
    if lo is not None:
        bounds.append(f"{'>' if lo_open else '>='} {lo:g}")
    if hi is not None:
        bounds.append(f"<= {hi:g}")
    want = f"{kind}{' ' + ' and '.join(bounds) if bounds else ''}"

    def parse(text: str):
        try:
            value = int(text) if integer else float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {want}, got {text!r}") from None
        if (not math.isfinite(value) or (lo is not None and (value <= lo if lo_open else value < lo))
                or (hi is not None and value > hi)):
            raise argparse.ArgumentTypeError(f"expected {want}, got {text!r}")
        return value

    parse.__name__ = "integer" if integer else "number"  # argparse names the type in some messages
    return parse
