"""``ccisac-echo-plots --out DIR``: one dwell of eq. (1), drawn.

Writes three PNGs for one illuminated beam toward one UAV (defaults from bs_node.yaml):

* ``beam_pattern.png`` - transmit gain |a^H f|^2 [dB] of the beam over (psi_h, psi_v) of the
  codebook domain, with the beam's cell, the level's cell grid and the UAV;
* ``range_doppler.png`` - |X|^2 [dB] of the combined channel (full time-domain path), with
  the CFAR detection;
* ``music_spectrum.png`` - the MUSIC pseudo-spectrum 1 / (1 - |a^H u|^2) [dB] over the
  visible (psi_h, psi_v) disk, with the estimate and the truth.
"""

from __future__ import annotations

import argparse
import math
import sys

import numpy as np

from ccisac_msgs_py import cli
from ccisac_msgs_py.types import LEVEL_MAX, LEVEL_MIN


def build_parser() -> argparse.ArgumentParser:
    p = cli.ArgumentParser(prog="ccisac-echo-plots", description=__doc__.split("\n\n")[0])
    p.add_argument("--out", required=True, type=cli.output_dir, help="output directory (created)")
    p.add_argument("--config", type=cli.input_file, default=None, help="bs_node.yaml (default: the installed one)")
    p.add_argument("--theta-deg", type=cli.number(0.0, 360.0), default=130.0, help="UAV azimuth at the BS [deg]")
    p.add_argument("--phi-deg", type=cli.number(-90.0, 90.0), default=45.0, help="UAV elevation at the BS [deg]")
    p.add_argument("--range-m", type=cli.number(0.0, lo_open=True), default=200.0, help="UAV range [m]")
    p.add_argument("--velocity-mps", type=cli.number(), default=6.0, help="UAV radial velocity [m/s], + receding")
    p.add_argument("--level", type=cli.number(LEVEL_MIN, LEVEL_MAX, integer=True), default=None,
                   help="codebook level s (default: codebook.level)")
    p.add_argument("--snr-db", type=cli.number(), default=None,
                   help="transmit SNR label [dB] (default: echo.snr_db)")
    p.add_argument("--seed", type=cli.number(0, integer=True), default=0)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from ccisac_bs.codebook import Beam, beamwidth
    from ccisac_bs.echo import EchoTarget, FmcwParams
    from ccisac_bs.physics_config import load_physics_config, replace
    from ccisac_bs.radar import EchoSimulator, cfar_detect

    try:
        cfg = load_physics_config(args.config)
        if args.snr_db is not None:
            cfg = replace(cfg, echo={"snr_db": args.snr_db})
    except (ValueError, TypeError, OSError) as exc:  # not a bs_node parameter file, or a value it refuses
        return cli.fail("ccisac-echo-plots", f"--config {args.config or '(installed)'}: {exc}")
    level = args.level if args.level is not None else cfg.codebook.level
    target = EchoTarget.from_angles(math.radians(args.theta_deg), math.radians(args.phi_deg), args.range_m,
                                    args.velocity_mps)
    beam = Beam.from_psi(target.psi_h_rad, target.psi_v_rad, level)
    sim = EchoSimulator(cfg)
    rng = np.random.default_rng(args.seed)
    rd = sim.rd_data(target, beam, rng, fast=False)
    peak = cfar_detect(rd, cfg)
    args.out.mkdir(parents=True, exist_ok=True)
    fm = FmcwParams(cfg.echo)
    written = []

    # 1. beam pattern
    g = np.linspace(0.0, np.pi, 401)
    pat = np.abs(beam.gain(g[:, None], g[None, :])) ** 2
    fig, ax = plt.subplots(figsize=(6, 5))
    im = ax.imshow(10 * np.log10(np.maximum(pat.T, 1e-6)), origin="lower", extent=(0, 1, 0, 1), vmin=-40, vmax=0,
                   cmap="viridis", aspect="equal")
    w = beamwidth(level) / np.pi
    for k in range(2**level + 1):
        ax.axhline(k * w, color="w", lw=0.3, alpha=0.4)
        ax.axvline(k * w, color="w", lw=0.3, alpha=0.4)
    ch, cv = (c / np.pi for c in beam.center_psi)
    ax.add_patch(plt.Rectangle((ch - w / 2, cv - w / 2), w, w, fill=False, ec="r", lw=1.2))
    ax.plot(target.psi_h_rad / np.pi, target.psi_v_rad / np.pi, "r+", ms=12, label="UAV")
    ax.set(xlabel=r"$\psi_h/\pi$", ylabel=r"$\psi_v/\pi$",
           title=f"beam s={level} (m_h, m_v)=({beam.m_h}, {beam.m_v}): |a$^H$f|$^2$ [dB]")
    fig.colorbar(im, ax=ax)
    ax.legend(loc="lower left")
    written.append(args.out / "beam_pattern.png")
    fig.savefig(written[-1], dpi=110, bbox_inches="tight")
    plt.close(fig)

    # 2. range-Doppler map
    power_db = 10 * np.log10(np.maximum(np.abs(rd.cells) ** 2, 1e-30))
    n_c = cfg.echo.chirps_per_dwell
    v_axis = fm.radial_velocity_mps(fm.doppler_from_bin(np.arange(n_c) - n_c // 2))
    fig, ax = plt.subplots(figsize=(7, 5))
    floor = float(np.median(power_db))
    # columns ascend in Doppler mu = -2 v / lambda: flip so that velocity ascends left to right
    dv = fm.velocity_bin_mps
    im = ax.imshow(power_db[:, ::-1], origin="lower", aspect="auto", cmap="magma", vmin=floor - 5,
                   vmax=power_db.max(), extent=(v_axis[-1] - dv / 2, v_axis[0] + dv / 2, -fm.range_bin_m / 2,
                                                (cfg.echo.samples_per_chirp - 0.5) * fm.range_bin_m))
    if peak is not None:
        v_hat = float(fm.radial_velocity_mps(fm.doppler_from_bin(peak.col - n_c // 2)))
        ax.plot(v_hat, peak.k * fm.range_bin_m, "c+", ms=14, label="CFAR detection")
        ax.set_ylim(max(0.0, peak.k * fm.range_bin_m - 60.0), peak.k * fm.range_bin_m + 60.0)
        ax.legend(loc="upper right")
    ax.set(xlabel="radial velocity [m/s] (+ receding)", ylabel="range [m]",
           title=f"range-Doppler |X|$^2$ [dB], d={args.range_m} m, v={args.velocity_mps} m/s, SNR {cfg.echo.snr_db} dB")
    fig.colorbar(im, ax=ax)
    written.append(args.out / "range_doppler.png")
    fig.savefig(written[-1], dpi=110, bbox_inches="tight")
    plt.close(fig)

    # 3. MUSIC spectrum
    if peak is not None:
        from ccisac_bs.music import dominant_eigenvector

        y = rd.snapshots(peak.k).reshape(n_c, -1)
        u, _ = dominant_eigenvector(y, cfg.music.power_iterations)
        res = sim.music.estimate(rd.snapshots(peak.k), init_psi=beam.center_psi)
        grid = np.linspace(-np.pi, np.pi, 361)
        spec = 10 * np.log10(sim.music.spectrum(u, grid, grid)).T
        spec[(grid[:, None] / np.pi) ** 2 + (grid[None, :] / np.pi) ** 2 > 1] = np.nan
        fig, ax = plt.subplots(figsize=(6, 5))
        im = ax.imshow(spec, origin="lower", extent=(-1, 1, -1, 1), cmap="viridis", aspect="equal")
        ax.plot(target.psi_h_rad / np.pi, target.psi_v_rad / np.pi, "r+", ms=12, label="truth")
        ax.plot(res.psi_h_rad / np.pi, res.psi_v_rad / np.pi, "wx", ms=8, label="MUSIC")
        ax.set(xlabel=r"$\psi_h/\pi$", ylabel=r"$\psi_v/\pi$", title="MUSIC 1/(1-|a$^H$u|$^2$) [dB], 8x8 receive UPA")
        ax.legend(loc="lower left")
        fig.colorbar(im, ax=ax)
        written.append(args.out / "music_spectrum.png")
        fig.savefig(written[-1], dpi=110, bbox_inches="tight")
        plt.close(fig)
        print(f"detected: range {peak.k * fm.range_bin_m:.2f} m, MUSIC theta {math.degrees(res.theta_rad):.3f} deg "
              f"phi {math.degrees(res.phi_rad):.3f} deg")
    else:
        print("no CFAR detection in this dwell: no MUSIC spectrum", file=sys.stderr)
    for p in written:
        print(p)
    return 0 if peak is not None else 1


if __name__ == "__main__":
    sys.exit(main())
