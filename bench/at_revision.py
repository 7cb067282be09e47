"""Modules of this repository as of another git revision, for the benchmarks' side-by-side ``--base REV`` runs
(render_bench, detector_bench): the old source is read with ``git show`` and run as a module of a package, so
that its relative imports resolve."""

from __future__ import annotations

import importlib.util
import subprocess
import sys
import types
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def git_show(rev: str, rel: str) -> str:
    """The text of ``rel`` (a path in the repository) at ``rev``; SystemExit naming both if git cannot show it."""
    try:
        return subprocess.run(["git", "-C", str(REPO), "show", f"{rev}:{rel}"], check=True, capture_output=True,
                              text=True).stdout
    except subprocess.CalledProcessError as exc:
        raise SystemExit(f"--base: git cannot show {rel} at {rev!r}: {exc.stderr.strip()}") from None


def module_at(rev: str, rel: str, name: str, package: str) -> types.ModuleType:
    """``rel`` at ``rev`` executed as module ``name`` of ``package`` (registered in ``sys.modules``)."""
    spec = importlib.util.spec_from_loader(name, loader=None)
    mod = importlib.util.module_from_spec(spec)
    mod.__package__ = package
    sys.modules[name] = mod
    exec(compile(git_show(rev, rel), f"{rev}:{rel}", "exec"), mod.__dict__)
    return mod
