#!/usr/bin/env python3
"""Complete the ament layout of an editable (``pip install -e``) install in a venv prefix.

``pip install -e`` gives importable packages and console scripts in ``<prefix>/bin``, but
neither installs ``data_files`` (the ament index marker, package.xml, config YAML,
weights) nor puts executables in ``<prefix>/lib/<pkg>/`` where ``ros2 run`` looks.
colcon does both with ``--symlink-install``; this script does the same for the venv,
so that with ``AMENT_PREFIX_PATH=<prefix>`` the venv is an ament prefix:

* each ``data_files`` entry of the package's setup.py -> a symlink under ``<prefix>``
  (symlinks, so edits to config files are live, like colcon's symlink install);
* each console script -> an executable copy at ``<prefix>/lib/<pkg>/<name>``.

The data_files and entry points are read by running each setup.py with
``setuptools.setup`` replaced by a recorder, so setup.py stays the one source.

Usage: ament_develop.py PREFIX PKG_DIR [PKG_DIR ...]
"""

from __future__ import annotations

import os
import runpy
import shutil
import stat
import sys
from pathlib import Path
from unittest import mock


def read_setup(pkg_dir: Path) -> dict:
    """Run ``pkg_dir/setup.py`` and return the keyword arguments it passes to setup()."""
    captured: dict = {}
    cwd = os.getcwd()
    os.chdir(pkg_dir)
    try:
        with mock.patch("setuptools.setup", side_effect=lambda **kw: captured.update(kw)):
            runpy.run_path(str(pkg_dir / "setup.py"), run_name="__main__")
    finally:
        os.chdir(cwd)
    if "name" not in captured:
        raise SystemExit(f"{pkg_dir}/setup.py: setup() was not called")
    return captured


def link_data_files(prefix: Path, pkg_dir: Path, data_files) -> int:
    n = 0
    for dest_dir, files in data_files:
        target_dir = prefix / dest_dir
        target_dir.mkdir(parents=True, exist_ok=True)
        for rel in files:
            src = (pkg_dir / rel).resolve()
            dst = target_dir / Path(rel).name
            if dst.is_symlink() or dst.exists():
                dst.unlink()
            dst.symlink_to(src)
            n += 1
    return n


def install_scripts(prefix: Path, name: str, entry_points: dict) -> list[str]:
    """Copy each console script from <prefix>/bin to <prefix>/lib/<pkg>/ (ros2 run's place)."""
    out = []
    lib_dir = prefix / "lib" / name
    lib_dir.mkdir(parents=True, exist_ok=True)
    for spec in entry_points.get("console_scripts", []):
        exe = spec.split("=", 1)[0].strip()
        src = prefix / "bin" / exe
        if not src.exists():
            raise SystemExit(f"{src}: missing; run 'pip install -e' for {name} first")
        dst = lib_dir / exe
        shutil.copyfile(src, dst)
        dst.chmod(dst.stat().st_mode | stat.S_IXUSR | stat.S_IXGRP | stat.S_IXOTH)
        out.append(exe)
    return out


def main(argv: list[str]) -> int:
    if len(argv) < 2:
        print(__doc__, file=sys.stderr)
        return 2
    prefix = Path(argv[0]).resolve()
    for pkg in argv[1:]:
        pkg_dir = Path(pkg).resolve()
        kw = read_setup(pkg_dir)
        n = link_data_files(prefix, pkg_dir, kw.get("data_files", []))
        exes = install_scripts(prefix, kw["name"], kw.get("entry_points", {}))
        print(f"ament layout: {kw['name']}: {n} data files, executables {exes or '-'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
