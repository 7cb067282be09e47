"""The two plotting CLIs render their PNGs."""

import re

from ccisac_bringup.figures import coherence, echo_plots


def test_echo_plots_renders_beam_pattern_range_doppler_and_music(tmp_path, capsys):
    assert echo_plots.main(["--out", str(tmp_path), "--range-m", "150", "--level", "3"]) == 0
    for name in ("beam_pattern.png", "range_doppler.png", "music_spectrum.png"):
        assert (tmp_path / name).stat().st_size > 10_000
    match = re.search(r"detected: range ([0-9.]+) m", capsys.readouterr().out)
    assert match and abs(float(match.group(1)) - 150.0) < 1.0


def test_coherence_draws_fig4_for_both_ranges(tmp_path, capsys):
    assert coherence.main(["--out", str(tmp_path)]) == 0
    assert (tmp_path / "coherence_d100.png").stat().st_size > 10_000
    assert (tmp_path / "coherence_d200.png").stat().st_size > 10_000
    out = capsys.readouterr().out
    assert "s=5: 52.1 ms" in out and "s=4: 208.4 ms" in out
