#!/usr/bin/env python3
"""The import graph of the ccisac packages, read statically from the source (``ast``; nothing is imported).

Every ``ros_ws/src/<pkg>/<pkg>/`` directory with an ``__init__.py`` is a package; each ``.py`` file under it
(``__pycache__`` and non-identifier names skipped) is a module. Each module is parsed and every ``import`` /
``from ... import`` is recorded, at module level or inside functions, relative imports resolved, plus
``importlib.import_module("literal")`` calls (computed names cannot be seen). An import is *lazy* when importing
the module does not run it: inside a function or lambda, under ``if TYPE_CHECKING:`` or under
``if __name__ == "__main__":``. Class bodies run at import, so imports there are not lazy.

Usage::

    python tools/import_graph.py                               # print the generated Markdown block
    python tools/import_graph.py --write docs/architecture.md  # replace the block between the markers
    python tools/import_graph.py --check docs/architecture.md  # exit 1 if that block is out of date

The block is everything between ``<!-- import-graph:begin -->`` and ``<!-- import-graph:end -->``: a Mermaid
flowchart of the packages, a table of what each package imports (ours, ROS 2, other third-party), a Mermaid
flowchart of the cross-package imports between top modules and subpackages (``ccisac_bs.models``,
``ccisac_msgs_py.frames``, one ``subgraph`` per package) and a table of the imports inside each package at the
same level. Everything is sorted, so the output depends only on the source.

For tests: :func:`scan` (every import of every module), :func:`module_imports`, :func:`package_imports`,
:func:`external_imports`, :func:`modules`, :func:`render`.
"""

from __future__ import annotations

import argparse
import ast
import difflib
import sys
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path

#: The repository root (this file is ``tools/import_graph.py``).
ROOT = Path(__file__).resolve().parents[1]
BEGIN = "<!-- import-graph:begin -->"
END = "<!-- import-graph:end -->"
DEFAULT_DOC = Path("docs") / "architecture.md"
#: Top-level names that are ROS 2 (the rest of the non-stdlib names are "third-party"); plus the suffixes below.
ROS_NAMES = frozenset(
    {"rclpy", "ament_index_python", "launch", "launch_ros", "rosbag2_py", "rpyutils", "rosidl_runtime_py"}
)
ROS_SUFFIXES = ("_msgs", "_interfaces", "_srvs")


class GraphError(Exception):
    """A module that cannot be read or parsed (named in the message)."""


@dataclass(frozen=True, order=True)
class Import:
    """One imported name of one module: ``target`` is the dotted module (ours: resolved to a known module)."""

    source: str  #: the importing module, e.g. ``ccisac_bs.models.v2eda``
    target: str  #: e.g. ``ccisac_msgs_py.frames``, ``numpy``, ``rclpy.node``
    lineno: int
    lazy: bool  #: not executed when ``source`` is imported (function body, TYPE_CHECKING, __main__ guard)

    @property
    def top(self) -> str:
        """The top-level name of the target (``rclpy`` for ``rclpy.node``)."""
        return self.target.split(".", 1)[0]


# --------------------------------------------------------------------------------------------- discovery


def packages(root: Path = ROOT) -> dict[str, Path]:
    """Package name -> its directory: every ``ros_ws/src/<pkg>/<pkg>/__init__.py``."""
    src = Path(root) / "ros_ws" / "src"
    return {
        d.name: d / d.name
        for d in sorted(src.iterdir())
        if d.is_dir() and (d / d.name / "__init__.py").is_file() and d.name.isidentifier()
    }


def _package_dirs_ok(pkg_dir: Path, path: Path) -> bool:
    rel = path.relative_to(pkg_dir)
    # a module only counts when every directory between it and the package root is a (regular) package
    for i in range(1, len(rel.parts)):
        sub = pkg_dir.joinpath(*rel.parts[:i])
        if not sub.name.isidentifier() or not (sub / "__init__.py").is_file():
            return False
    return path.stem.isidentifier()


def modules(root: Path = ROOT) -> dict[str, Path]:
    """Dotted module name -> file, for every module of every package (``pkg.sub`` for ``pkg/sub/__init__.py``)."""
    out: dict[str, Path] = {}
    for pkg, pkg_dir in packages(root).items():
        for path in sorted(pkg_dir.rglob("*.py")):
            if "__pycache__" in path.parts or not _package_dirs_ok(pkg_dir, path):
                continue
            parts = [pkg, *path.relative_to(pkg_dir).with_suffix("").parts]
            if parts[-1] == "__init__":
                parts.pop()
            out[".".join(parts)] = path
    return dict(sorted(out.items()))


def is_package_module(name: str, mods: dict[str, Path]) -> bool:
    """Whether ``name`` is a package (its file is an ``__init__.py``)."""
    return name in mods and mods[name].name == "__init__.py"


# --------------------------------------------------------------------------------------------- parsing


def _is_type_checking(test: ast.expr) -> bool:
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING"
    )


def _is_main_guard(test: ast.expr) -> bool:
    if not (isinstance(test, ast.Compare) and len(test.ops) == 1 and isinstance(test.ops[0], ast.Eq)):
        return False
    sides = [test.left, *test.comparators]
    names = [s for s in sides if isinstance(s, ast.Name) and s.id == "__name__"]
    consts = [s for s in sides if isinstance(s, ast.Constant) and s.value == "__main__"]
    return bool(names and consts)


class _Collector(ast.NodeVisitor):
    """(lineno, lazy, kind, payload) of every import statement, with the lazy context tracked."""

    def __init__(self) -> None:
        self.found: list[tuple[int, bool, ast.AST]] = []
        self._lazy = 0

    def _in_lazy(self, nodes) -> None:
        self._lazy += 1
        for n in nodes:
            self.visit(n)
        self._lazy -= 1

    def visit_FunctionDef(self, node: ast.FunctionDef) -> None:  # noqa: N802 - ast.NodeVisitor API
        for n in [*node.decorator_list, *node.args.defaults, *node.args.kw_defaults]:
            if n is not None:
                self.visit(n)  # decorators and defaults run at definition time
        self._in_lazy(node.body)

    visit_AsyncFunctionDef = visit_FunctionDef  # noqa: N815

    def visit_Lambda(self, node: ast.Lambda) -> None:  # noqa: N802
        self._in_lazy([node.body])

    def visit_If(self, node: ast.If) -> None:  # noqa: N802
        if _is_type_checking(node.test) or _is_main_guard(node.test):
            self._in_lazy(node.body)
            for n in node.orelse:
                self.visit(n)
        else:
            self.generic_visit(node)

    def visit_Import(self, node: ast.Import) -> None:  # noqa: N802
        self.found.append((node.lineno, self._lazy > 0, node))

    visit_ImportFrom = visit_Import  # noqa: N815

    def visit_Call(self, node: ast.Call) -> None:  # noqa: N802
        f = node.func
        name = f.attr if isinstance(f, ast.Attribute) else f.id if isinstance(f, ast.Name) else None
        if (
            name == "import_module"
            and node.args
            and isinstance(node.args[0], ast.Constant)
            and isinstance(node.args[0].value, str)
            and not node.args[0].value.startswith(".")
        ):
            self.found.append((node.lineno, self._lazy > 0, node))
        self.generic_visit(node)


def _resolve_ours(name: str, mods: dict[str, Path]) -> str:
    """The longest known module that ``name`` starts with (``name`` itself when none is known)."""
    parts = name.split(".")
    for i in range(len(parts), 0, -1):
        cand = ".".join(parts[:i])
        if cand in mods:
            return cand
    return name


def _imports_of(name: str, path: Path, mods: dict[str, Path], ours: set[str]) -> list[Import]:
    try:
        tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    except (OSError, UnicodeDecodeError, SyntaxError) as exc:
        raise GraphError(f"cannot parse {path}: {exc}") from exc
    col = _Collector()
    col.visit(tree)
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    out: set[Import] = set()

    def add(target: str, lineno: int, lazy: bool) -> None:
        if target.split(".", 1)[0] in ours:
            target = _resolve_ours(target, mods)
        out.add(Import(name, target, lineno, lazy))

    for lineno, lazy, node in col.found:
        if isinstance(node, ast.Import):
            for alias in node.names:
                add(alias.name, lineno, lazy)
        elif isinstance(node, ast.Call):
            add(node.args[0].value, lineno, lazy)
        else:  # ImportFrom
            if node.level:
                base = package.split(".")
                if node.level - 1 >= len(base):
                    raise GraphError(f"{path}:{lineno}: relative import beyond the top-level package")
                base = base[: len(base) - (node.level - 1)]
                mod = ".".join([*base, node.module] if node.module else base)
            else:
                mod = node.module or ""
            if mod == "__future__":
                continue
            for alias in node.names:
                sub = f"{mod}.{alias.name}"
                add(sub if alias.name != "*" and sub in mods else mod, lineno, lazy)
    return sorted(out)


def scan(root: Path = ROOT) -> dict[str, list[Import]]:
    """Module -> every import it makes (sorted; one entry per target and line)."""
    mods = modules(root)
    ours = set(packages(root))
    return {name: _imports_of(name, path, mods, ours) for name, path in mods.items()}


# --------------------------------------------------------------------------------------------- queries


def package_of(module: str) -> str:
    return module.split(".", 1)[0]


def is_stdlib(top: str) -> bool:
    return top in sys.stdlib_module_names or top == "__future__"


def is_ros(top: str) -> bool:
    return top in ROS_NAMES or top.endswith(ROS_SUFFIXES) or top.startswith(("rcl", "rosidl", "rmw"))


# Each query takes ``imports``, a result of :func:`scan` for ``root``, to save parsing again.


def module_imports(
    root: Path = ROOT, *, include_lazy: bool = True, imports: dict[str, list[Import]] | None = None
) -> dict[str, set[str]]:
    """Module -> the modules of ours it imports (itself excluded); ``include_lazy=False``: at import time only."""
    ours = set(packages(root))
    return {
        m: {i.target for i in imps if i.top in ours and i.target != m and (include_lazy or not i.lazy)}
        for m, imps in (scan(root) if imports is None else imports).items()
    }


def package_imports(
    root: Path = ROOT, *, include_lazy: bool = True, imports: dict[str, list[Import]] | None = None
) -> dict[str, set[str]]:
    """Package -> the other packages of ours it imports."""
    out: dict[str, set[str]] = {p: set() for p in packages(root)}
    for m, targets in module_imports(root, include_lazy=include_lazy, imports=imports).items():
        out[package_of(m)] |= {package_of(t) for t in targets} - {package_of(m)}
    return out


def external_imports(
    root: Path = ROOT, *, include_lazy: bool = True, imports: dict[str, list[Import]] | None = None
) -> dict[str, set[str]]:
    """Package -> the top-level names it imports that are neither ours nor the standard library (ROS 2 included)."""
    ours = set(packages(root))
    out: dict[str, set[str]] = {p: set() for p in ours}
    for m, imps in (scan(root) if imports is None else imports).items():
        out[package_of(m)] |= {
            i.top for i in imps if i.top not in ours and not is_stdlib(i.top) and (include_lazy or not i.lazy)
        }
    return dict(sorted(out.items()))


def group_of(module: str) -> str:
    """The graph node of a module: its package's top module or subpackage (``pkg.__init__`` for the package)."""
    parts = module.split(".")
    return f"{parts[0]}.__init__" if len(parts) == 1 else ".".join(parts[:2])


@dataclass
class _Edge:
    pairs: set[tuple[str, str]]
    eager: bool  # some import runs at import time


def _edges(imps: dict[str, list[Import]], ours: set[str], key) -> dict[tuple[str, str], _Edge]:
    """Aggregated edges: (key(source), key(target)) -> distinct module pairs, eager if any import is."""
    edges: dict[tuple[str, str], _Edge] = {}
    for m, lst in imps.items():
        for i in lst:
            if i.top not in ours or i.target == m:
                continue
            k = (key(m), key(i.target))
            if k[0] == k[1]:
                continue
            e = edges.setdefault(k, _Edge(set(), False))
            e.pairs.add((m, i.target))
            e.eager |= not i.lazy
    return dict(sorted(edges.items()))


# --------------------------------------------------------------------------------------------- rendering


def _node_id(name: str) -> str:
    return name.replace(".", "__")


def _label(group: str, mods: dict[str, Path]) -> str:
    pkg, _, rest = group.partition(".")
    if rest == "__init__":
        return f"{pkg} (__init__)"
    return f"{rest}/" if is_package_module(group, mods) else rest


def _arrow(e: _Edge) -> str:
    n = len(e.pairs)
    arrow = "-->" if e.eager else "-.->"
    return f"{arrow}|{n}|" if n > 1 else arrow


def _counted(names: dict[str, list[Import]]) -> str:
    """``numpy (12), rclpy (3; 2 lazy)``: modules importing each name, and how many only lazily."""
    items = []
    for top in sorted(names):
        by_module: dict[str, bool] = defaultdict(lambda: True)
        for i in names[top]:
            by_module[i.source] &= i.lazy
        lazy = sum(by_module.values())
        items.append(f"{top} ({len(by_module)}{f'; {lazy} lazy' if lazy else ''})")
    return ", ".join(items) if items else "-"


def render(root: Path = ROOT) -> str:
    """The generated Markdown block (without the marker lines), ending with a newline."""
    mods = modules(root)
    imps = scan(root)
    ours = sorted(packages(root))
    ours_set = set(ours)
    lines = [
        "<!-- generated by `python tools/import_graph.py --write docs/architecture.md`: edit the script, not this"
        " block -->",
        "",
        f"{len(mods)} modules in {len(ours)} packages. Edge labels count distinct (importing module, imported module)"
        " pairs; a dotted edge is *lazy*: every import behind it is inside a function (or under `TYPE_CHECKING` /"
        ' `if __name__ == "__main__"`), so importing the importer does not load the imported module.',
        "",
        "### Packages",
        "",
        "```mermaid",
        "flowchart LR",
    ]
    for p in ours:
        lines.append(f"  {p}[{p}]")
    for (a, b), e in _edges(imps, ours_set, package_of).items():
        lines.append(f"  {a} {_arrow(e)} {b}")
    lines += ["```", ""]

    # package table
    lines += [
        "| package | modules | imports of ours (module pairs) | ROS 2 | third-party |",
        "|---|---|---|---|---|",
    ]
    pkg_edges = _edges(imps, ours_set, package_of)
    for p in ours:
        n_mods = sum(1 for m in mods if package_of(m) == p)
        mine = [f"{b} ({len(e.pairs)}{'' if e.eager else ', lazy'})" for (a, b), e in pkg_edges.items() if a == p]
        ros: dict[str, list[Import]] = defaultdict(list)
        third: dict[str, list[Import]] = defaultdict(list)
        for m, lst in imps.items():
            if package_of(m) != p:
                continue
            for i in lst:
                if i.top in ours_set or is_stdlib(i.top):
                    continue
                (ros if is_ros(i.top) else third)[i.top].append(i)
        lines.append(f"| {p} | {n_mods} | {', '.join(mine) or '-'} | {_counted(ros)} | {_counted(third)} |")
    lines += [
        "",
        "ROS 2 and third-party entries: `name (modules that import it; how many of them only lazily)`.",
        "",
        "### Cross-package imports by module",
        "",
        "One diagram per importing package. Nodes are the top modules and subpackages of each package (a"
        " subpackage ends in `/` and stands for all its modules); only those with a cross-package import are"
        " drawn; an unlabelled edge is one module pair.",
        "",
    ]
    edges = _edges(imps, ours_set, group_of)
    cross = {k: e for k, e in edges.items() if package_of(k[0]) != package_of(k[1])}
    for src in ours:
        mine = {k: e for k, e in cross.items() if package_of(k[0]) == src}
        if not mine:
            continue
        lines += [f"#### {src}", "", "```mermaid", "flowchart LR"]
        drawn = sorted({g for k in mine for g in k})
        for p in [src, *[q for q in ours if q != src]]:
            members = [g for g in drawn if package_of(g) == p]
            if not members:
                continue
            lines.append(f"  subgraph sg_{p}[{p}]")
            lines += [f'    {_node_id(g)}["{_label(g, mods)}"]' for g in members]
            lines.append("  end")
        lines += [f"  {_node_id(a)} {_arrow(e)} {_node_id(b)}" for (a, b), e in mine.items()]
        lines += ["```", ""]

    # intra-package table
    lines += [
        "### Inside each package",
        "",
        "Top module or subpackage -> the top modules and subpackages of the same package it imports"
        " (`(lazy)`: only inside functions).",
        "",
        "| package | module | imports |",
        "|---|---|---|",
    ]
    intra = {k: e for k, e in edges.items() if package_of(k[0]) == package_of(k[1])}
    by_src: dict[str, list[str]] = defaultdict(list)
    for (a, b), e in intra.items():
        by_src[a].append(_label(b, mods) + ("" if e.eager else " (lazy)"))
    for a in sorted(by_src):
        lines.append(f"| {package_of(a)} | {_label(a, mods)} | {', '.join(by_src[a])} |")
    lines.append("")
    return "\n".join(lines)


# --------------------------------------------------------------------------------------------- the document


def split_doc(text: str, path: Path) -> tuple[str, str, str]:
    """(before and including BEGIN line, block, END line and after); GraphError when the markers are not right."""
    if text.count(BEGIN) != 1 or text.count(END) != 1:
        raise GraphError(f"{path}: needs exactly one {BEGIN} and one {END} line")
    head, _, rest = text.partition(BEGIN)
    block, _, tail = rest.partition(END)
    if not block.startswith("\n"):
        raise GraphError(f"{path}: {BEGIN} must end its line")
    return head + BEGIN + "\n", block[1:], END + tail


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n", 1)[0])
    mode = parser.add_mutually_exclusive_group()
    mode.add_argument(
        "--write", metavar="DOC", type=Path, help="replace the generated block in DOC (relative: to --root)"
    )
    mode.add_argument(
        "--check", metavar="DOC", type=Path, nargs="?", const=DEFAULT_DOC, help="exit 1 if DOC's block is stale"
    )
    parser.add_argument("--root", type=Path, default=ROOT, help="repository root (default: %(default)s)")
    args = parser.parse_args(argv)
    try:
        block = render(args.root)
        if args.write is None and args.check is None:
            sys.stdout.write(block)
            return 0
        doc = args.write or args.check
        doc = doc if doc.is_absolute() else args.root / doc  # relative to the repository root, not the cwd
        head, old, tail = split_doc(doc.read_text(encoding="utf-8"), doc)
    except (GraphError, OSError) as exc:
        print(f"import_graph: {exc}", file=sys.stderr)
        return 2
    if args.write is not None:
        if old != block:
            doc.write_text(head + block + tail, encoding="utf-8")
        print(f"import_graph: {doc} {'updated' if old != block else 'already up to date'}")
        return 0
    if old != block:
        diff = difflib.unified_diff(
            old.splitlines(keepends=True), block.splitlines(keepends=True), f"{doc} (in the file)", "(from the code)"
        )
        sys.stderr.write("".join(diff))
        print(
            f"import_graph: the import graph in {doc} is out of date; regenerate it with"
            f" `python tools/import_graph.py --write {DEFAULT_DOC}`",
            file=sys.stderr,
        )
        return 1
    print(f"import_graph: {doc} is up to date")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
