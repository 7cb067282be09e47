"""``ccisac-echo-check [--snr-db X] [--range-m D] [--trials N] [--seed K] [--gate-sigma G] [--json]``.

A seeded Monte-Carlo of dwells on and off target (:func:`ccisac_bs.radar.echo_check`): detection
probability on target (``pd``), the fraction of valid ESIs (``valid_fraction``), false alarms off
target (``pfa``), MUSIC RMSE of the valid ESIs and the CRB (``music_rmse_deg``, ``crb_valid_deg``,
``rmse_over_crb``; ``music_rmse_all_deg`` over every detection), range and velocity RMSE and the
median cost of one dwell. ``--gate-sigma`` overrides ``music.max_focus_disagreement_sigma`` (the ESI
quality gate; ``inf`` = none), for the measurement of docs/physics.md section 6, "ESI quality".
"""

from __future__ import annotations

import json

from ccisac_msgs_py import cli

from .physics_config import load_physics_config, replace
from .radar import echo_check


def main(argv: list[str] | None = None) -> int:
    p = cli.ArgumentParser(prog="ccisac-echo-check", description="Seeded Monte-Carlo of dwells on and off target.")
    p.add_argument("--snr-db", type=cli.number(), default=None, help="transmit SNR label [dB] (default: echo.snr_db)")
    p.add_argument("--range-m", type=cli.number(0.0, lo_open=True), default=300.0, help="UAV range [m]")
    p.add_argument("--trials", type=cli.number(1, integer=True), default=200)
    p.add_argument("--seed", type=cli.number(0, integer=True), default=0)
    p.add_argument("--config", type=cli.input_file, default=None, help="bs_node.yaml (default: the installed one)")
    p.add_argument("--gate-sigma", type=float, default=None,
                   help="ESI quality gate music.max_focus_disagreement_sigma (inf = none; default: the config's)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    args = p.parse_args(argv)
    try:
        cfg = load_physics_config(args.config)
    except (ValueError, TypeError, OSError) as exc:  # not a bs_node parameter file, or a value it refuses
        p.error(f"--config {args.config or '(installed)'}: {exc}")
    if args.gate_sigma is not None:
        try:
            cfg = replace(cfg, music={"max_focus_disagreement_sigma": args.gate_sigma})
        except ValueError as exc:
            p.error(str(exc))
    try:
        out = echo_check(cfg, args.snr_db, args.range_m, args.trials, args.seed)
    except ValueError as exc:  # a value the Monte-Carlo refuses (it names it)
        p.error(str(exc))
    if args.json:
        print(json.dumps(out))
    else:
        for k, v in out.items():
            print(f"{k}: {v}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
