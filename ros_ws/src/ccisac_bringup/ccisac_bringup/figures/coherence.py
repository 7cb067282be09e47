"""``ccisac-coherence --out DIR``: the Fig. 4 heatmaps of Sec. III-D (coherence time).

For d = 100 m and 200 m (or ``--ranges``), the angular variation
``Delta alpha = arctan(v_perp Delta t / d)`` [deg] over (Delta t, v_perp), with the
misalignment bounds ``Delta alpha = 1 / 2^(s+1)`` of levels s = 2..6 drawn as dashed
contours; their intersections with a velocity give ``Delta T_s = tan(1/2^(s+1)) d / v_perp``.
Writes ``coherence_d100.png``, ``coherence_d200.png`` and prints the coherence times at
the paper's v_perp = 30 m/s.
"""

from __future__ import annotations

import argparse
import math
import sys

import numpy as np

from ccisac_msgs_py import cli


def build_parser() -> argparse.ArgumentParser:
    p = cli.ArgumentParser(prog="ccisac-coherence", description=__doc__.split("\n\n")[0])
    p.add_argument("--out", required=True, type=cli.output_dir, help="output directory (created)")
    p.add_argument("--ranges", type=cli.number(0.0, lo_open=True), nargs="+", default=[100.0, 200.0],
                   help="UAV ranges d [m]")
    p.add_argument("--max-dt-ms", type=cli.number(0.0, lo_open=True), default=300.0,
                   help="largest latency Delta t [ms]")
    p.add_argument("--max-speed", type=cli.number(0.5, lo_open=True), default=30.0,
                   help="largest tangential speed v_perp [m/s] (the plotted speeds start at 0.5)")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from ccisac_bs.resources import angular_variation_rad, coherence_time_s, misalignment_bound_rad

    args.out.mkdir(parents=True, exist_ok=True)
    dt = np.linspace(0.0, args.max_dt_ms, 301) * 1e-3
    v = np.linspace(0.5, args.max_speed, 240)
    levels = range(2, 7)
    for d in args.ranges:
        alpha = np.degrees(angular_variation_rad(dt[None, :], v[:, None], d))
        fig, ax = plt.subplots(figsize=(7, 5))
        im = ax.pcolormesh(dt * 1e3, v, alpha, shading="auto", cmap="viridis")
        fig.colorbar(im, ax=ax, label=r"$\Delta\alpha$ [deg]")
        bounds = np.degrees(misalignment_bound_rad(np.array(list(levels))))
        cs = ax.contour(dt * 1e3, v, alpha, levels=sorted(bounds), colors="w", linestyles="--", linewidths=1.0)
        ax.clabel(cs, fmt={b: f"s={s}" for s, b in zip(levels, bounds)}, fontsize=8)
        ax.set(xlabel=r"$\Delta t$ [ms]", ylabel=r"$v_\perp$ [m/s]",
               title=f"angular variation, d = {d:g} m (dashed: 1/2$^{{s+1}}$ rad)")
        path = args.out / f"coherence_d{d:g}.png"
        fig.savefig(path, dpi=110, bbox_inches="tight")
        plt.close(fig)
        times = ", ".join(f"s={s}: {1e3 * float(coherence_time_s(s, d, args.max_speed)):.1f} ms" for s in levels)
        print(f"{path}  Delta T_s at v_perp = {args.max_speed:g} m/s: {times}")
        if not math.isfinite(float(coherence_time_s(2, d, args.max_speed))):
            return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
