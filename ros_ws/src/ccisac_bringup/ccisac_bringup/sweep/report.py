"""A sweep's tidy table, main effects and report (docs/sweeps.md, "Outputs").

* ``DIR/table.csv``: one row per finished (cell, flight) task in the grid's order (cell, then flight): ``cell``
  (its index), ``cell_id``, one column per axis (the value, or the label of a labelled axis), ``flight``,
  ``seed`` (the task's), then one column per metric (empty: no value). Floats are written with ``repr`` (they
  read back bitwise), so two runs of a sweep compare as files. Nothing in it depends on the worker or the time.
* main effects: per metric and axis, the mean of the metric over the rows at each value of the axis (every other
  axis and every flight pooled: a balanced grid, so the other axes average out), with the standard error of that
  mean over the rows; ``DIR/figures/main_<metric>.png`` has one panel per axis.
* ``DIR/report.md``: the sweep, the run (tasks, workers, wall time, throughput), per metric the figure and a table
  of the main effects.
"""

from __future__ import annotations

import csv
import io
import json
import math
import re
from pathlib import Path

FIXED_COLUMNS = ("cell", "cell_id")


def rows(sweep, tasks: list[dict], done: dict) -> list[dict]:
    """The table's rows (module docstring), in the grid's order."""
    out = []
    for t in tasks:
        p = done.get(t["id"])
        if p is None:
            continue
        r = {"cell": t["cell"], "cell_id": t["cell_id"], **{a.name: t["labels"][a.name] for a in sweep.axes},
             "flight": t["flight"], "seed": t["seed"]}
        r.update({m: p["row"].get(m) for m in sweep.metrics})
        out.append(r)
    return out


def _cell(v) -> str:
    if v is None:
        return ""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return repr(v)
    if isinstance(v, (list, dict)):
        return json.dumps(v, sort_keys=True)
    return str(v)


def table_csv(sweep, table: list[dict]) -> str:
    cols = [*FIXED_COLUMNS, *(a.name for a in sweep.axes), "flight", "seed", *sweep.metrics]
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(cols)
    for r in table:
        w.writerow([_cell(r.get(c)) for c in cols])
    return buf.getvalue()


def main_effects(sweep, table: list[dict]) -> dict:
    """metric -> axis -> [{"value", "mean", "sem", "n"}] in the axis's order (mean / sem None without values)."""
    out: dict = {}
    for m in sweep.metrics:
        out[m] = {}
        for a in sweep.axes:
            entries = []
            for label in a.labels:
                vals = [float(r[m]) for r in table if r[a.name] == label and isinstance(r[m], (int, float))
                        and not isinstance(r[m], bool) and math.isfinite(float(r[m]))]
                n = len(vals)
                mean = sum(vals) / n if n else None
                sem = (math.sqrt(sum((v - mean) ** 2 for v in vals) / (n - 1)) / math.sqrt(n)) if n > 1 else None
                entries.append({"value": label, "mean": mean, "sem": sem, "n": n})
            out[m][a.name] = entries
    return out


def _slug(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", name)


def write_figures(sweep, effects: dict, directory: Path) -> dict[str, str]:
    """``main_<metric>.png`` per metric, one panel per axis (mean +- sem against the value); metric -> file name."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    directory.mkdir(parents=True, exist_ok=True)
    names = {}
    for m, by_axis in effects.items():
        n = len(sweep.axes)
        fig, axes = plt.subplots(1, n, figsize=(3.6 * n, 3.0), squeeze=False, sharey=True)
        for ax, a in zip(axes[0], sweep.axes):
            e = by_axis[a.name]
            x = list(a.labels) if a.numeric else list(range(len(a.labels)))
            y = [math.nan if v["mean"] is None else v["mean"] for v in e]
            err = [0.0 if v["sem"] is None else v["sem"] for v in e]
            ax.errorbar(x, y, yerr=err, marker="o", capsize=3)
            if not a.numeric:
                ax.set_xticks(x, [str(v) for v in a.labels], rotation=30 if len(x) > 3 else 0, fontsize=8)
            ax.set_xlabel(a.name, fontsize=8)
            ax.grid(alpha=0.3)
        axes[0][0].set_ylabel(m, fontsize=8)
        fig.suptitle(f"{sweep.name}: main effects on {m} (mean +- s.e. over the other axes and the flights)",
                     fontsize=9)
        fig.tight_layout()
        name = f"main_{_slug(m)}.png"
        fig.savefig(directory / name, dpi=90)
        plt.close(fig)
        names[m] = name
    return names


def _num(v, digits: int = 4) -> str:
    if v is None:
        return "-"
    return f"{v:.{digits}g}" if isinstance(v, float) else str(v)


def report_md(sweep, info: dict, effects: dict, figures: dict[str, str], n_rows: int) -> str:
    flights = list(sweep.flights)
    fl = ", ".join(map(str, flights[:12])) + (f", ... ({len(flights)})" if len(flights) > 12 else "")
    L = [f"# Sweep `{sweep.name}` (ccisac-sweep)", ""]
    if sweep.description:
        L += [sweep.description.strip(), ""]
    state = ("complete" if info.get("complete") else
             f"**incomplete: {n_rows} of {info['tasks']} tasks** (`ccisac-sweep ... --resume` goes on)")
    L += [f"Protocols: {', '.join(sweep.protocols)}; scenario seed {sweep.scene_seed}, flights {fl}"
          + (f" (closed loop on the first {sweep.closed_loop_flights})" if sweep.closed_loop_flights else "")
          + f"; camera part: {sweep.camera}"
          + (f"; {sweep.duration_s:g} s per flight" if sweep.duration_s else "; whole flights")
          + f"; sweep seed {sweep.seed}"
          + (f", common random numbers over {', '.join(sweep.common_random_numbers)}"
             if sweep.common_random_numbers else "") + ".", "",
          "Axes: " + "; ".join(f"`{a.name}` = {', '.join(str(v) for v in a.labels)}" for a in sweep.axes)
          + (". Fixed: " + ", ".join(f"`{k}` = {v}" for k, v in sweep.fixed.items()) if sweep.fixed else "") + ".", "",
          f"{info['cells']} cells x {info['flights']} flights = {info['tasks']} tasks, {state}. This session: "
          f"{info['done_now']} tasks on {info.get('workers', 0)} worker{'' if info.get('workers') == 1 else 's'} in "
          f"{info['wall_s']:.0f} s"
          + (f" ({info['tasks_per_min']:.1f} cell x flight tasks per minute after a start-up of "
             f"{info.get('startup_s', 0):.0f} s; {info['cpu_s']:.0f} s of task CPU time)" if info.get("tasks_per_min")
             else "")
          + f"; {len(info['failed'])} failed.", "",
          "Table: `table.csv` (one row per cell and flight). Main effects: the mean over the rows at each value "
          "of an axis (the other axes and the flights pooled), +- its standard error, n rows with a value.", ""]
    for m, by_axis in effects.items():
        L += [f"## `{m}`", ""]
        if m in figures:
            L += [f"![{m}](figures/{figures[m]})", ""]
        for a in sweep.axes:
            e = by_axis[a.name]
            L += [f"| `{a.name}` | " + " | ".join(str(v["value"]) for v in e) + " |",
                  "|---" * (len(e) + 1) + "|",
                  "| mean | " + " | ".join(_num(v["mean"]) for v in e) + " |",
                  "| s.e. | " + " | ".join(_num(v["sem"], 2) for v in e) + " |",
                  "| n | " + " | ".join(str(v["n"]) for v in e) + " |", ""]
    return "\n".join(L) + "\n"


def write_outputs(sweep, tasks: list[dict], done: dict, out: Path, info: dict) -> list[dict]:
    """``table.csv``, the figures and ``report.md`` into ``out`` (module docstring); the table's rows."""
    from .tasks import _write_text

    table = rows(sweep, tasks, done)
    _write_text(out / "table.csv", table_csv(sweep, table))
    effects = main_effects(sweep, table)
    figures = write_figures(sweep, effects, out / "figures") if table else {}
    _write_text(out / "report.md", report_md(sweep, info, effects, figures, len(table)))
    return table


def read_table(path: str | Path) -> list[dict]:
    """``table.csv`` as dicts of strings (tests and notebooks)."""
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))
