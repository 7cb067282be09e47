"""The V2EDA learning-curve figure (docs/models.md, "Learning curve") from ``learning_curve.json`` of
``python -m ccisac_bs.training.learning_curve``.

CLI: ``python -m ccisac_bringup.figures.learning_curve runs/lc/curve/learning_curve.json --out FIG.png``.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

#: Relative camera-range error whose angle shift the figure draws beside the test error (an illustration, not a fit).
ILLUSTRATIVE_RANGE_ERROR = 0.05


def plot(summary: dict, path: Path) -> None:
    """Left: test (solid) / train (dotted) RMSE against training flights (log x). Right: test RMSE per height
    bin of the two largest pools, and the angle shift of an illustrative camera-range error (the parallax lever)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = summary["table"]
    n = [r["n_flights"] for r in t]
    fig, (ax, bx) = plt.subplots(1, 2, figsize=(9.5, 3.6))
    for key, colour, label in (("az", "C0", "azimuth"), ("el", "C3", "elevation")):
        ax.plot(n, [r[f"test_{key}_deg"] for r in t], "o-", color=colour, label=f"{label}, test")
        ax.plot(n, [r[f"train_{key}_deg"] for r in t], "s:", color=colour, alpha=0.7, label=f"{label}, train")
    ax.set_xscale("log")
    ax.set_xticks(n, [str(x) for x in n])
    ax.minorticks_off()
    ax.set_xlabel("training flights")
    ax.set_ylabel("V2EDA RMSE [deg]")
    ax.set_title("learning curve", fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    sizes = sorted(summary["test_by_height"], key=int)[-2:]  # the two largest pools
    for i, s in enumerate(sizes):
        rows = [r for r in summary["test_by_height"][s] if r["n"]]
        mid = [0.5 * sum(r["height_m"]) for r in rows]
        style = "o-" if i == len(sizes) - 1 else "s:"
        bx.plot(mid, [r["elevation_rmse_deg"] for r in rows], style, color="C3", label=f"el, {s} flights")
        bx.plot(mid, [r["azimuth_rmse_deg"] for r in rows], style, color="C0", label=f"az, {s} flights")
    rows = [r for r in summary["test_by_height"][sizes[-1]] if r["n"]]
    mid = [0.5 * sum(r["height_m"]) for r in rows]
    for key, colour, label in (("el", "k", "el"), ("az", "grey", "az")):
        bx.plot(mid, [ILLUSTRATIVE_RANGE_ERROR * r[f"lever_{key}_deg"] for r in rows], "--", color=colour,
                label=f"{label} shift of a {ILLUSTRATIVE_RANGE_ERROR:.0%} camera-range error")
    bx.set_ylim(0, None)
    bx.set_xlabel("height above the BS, d sin(phi) [m]")
    bx.set_ylabel("test RMSE [deg]")
    bx.set_title("test error by height (parallax lever dashed)", fontsize=9)
    bx.grid(alpha=0.3)
    bx.legend(fontsize=7, loc="upper left")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m ccisac_bringup.figures.learning_curve",
                                 description=__doc__.split("\n\n")[0])
    ap.add_argument("summary", type=Path, help="learning_curve.json of ccisac_bs.training.learning_curve")
    ap.add_argument("--out", type=Path, required=True, help="figure file (.png)")
    args = ap.parse_args(argv)
    try:
        summary = json.loads(args.summary.read_text())
        missing = {"table", "test_by_height"} - set(summary)
        if missing:
            raise KeyError(f"no {sorted(missing)}")
    except (OSError, ValueError, KeyError, TypeError) as exc:
        ap.error(f"{args.summary}: expected the learning_curve.json of ccisac_bs.training.learning_curve: {exc!r}")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    plot(summary, args.out)
    print(f"-> {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
