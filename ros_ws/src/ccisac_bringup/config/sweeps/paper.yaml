# ccisac-sweep (docs/sweeps.md): the study of ccisac-paper (config/study.yaml, section ccisac_paper; docs/paper.md)
# as a sweep file: the paper's protocol on every held-out flight, the closed loop on the first 8, every case
# (Sec. VI-B), codebook level (Tables 2-3) and method. Per flight rather than pooled over the flights (see
# docs/sweeps.md, "The paper's study as a sweep").
name: paper
description: >-
  The study of the paper's Sec. VI: the eight cases of config/study.yaml x codebook levels 2..6 x the five
  trackers and hierarchical-only; the paper's protocol on the 58 held-out flights, the closed loop (the study's
  camera part, 10 Hz samples, latency 0) on the first 8.
seed: 0
scenario:
  seed: 0
  flights: {held_out: all}
  camera: study                  # the closed loop on the study's samples and VSI, as ccisac-paper runs it
  closed_loop_flights: 8         # config/study.yaml closed_loop_flights
protocol: both
fixed:
  bs_node.sync_offset_max_s: 0.016666666666666666  # t = half a frame at 30 fps (offset_max_frames 0.5)
  bs_node.latency_ms: 0.0                          # config/study.yaml closed_loop_latency_ms
axes:
  case:                          # study.paper.parse_case / case_parameters
    snr0: {bs_node.echo.snr_db: 0.0}
    snr-1: {bs_node.echo.snr_db: -1.0}
    snr-2: {bs_node.echo.snr_db: -2.0}
    few_lost: {bs_node.echo_loss_rate: 0.2}
    many_lost: {bs_node.echo_loss_rate: 0.9}
    offset_delay: {bs_node.sync_offset_mode: delay}
    offset_random: {bs_node.sync_offset_mode: random}
    offset_advance: {bs_node.sync_offset_mode: advance}
  bs_node.codebook.level: [2, 3, 4, 5, 6]
  bs_node.method: [vision-only, echo-only, kf, mmfe, mmfe-nofuse, hierarchical-only]
# every level and method of a (case, flight) sees the same echo noise, losses and offsets, as in ccisac-paper;
# the paper protocol's evaluation of a (case, flight) is then computed once and shared by its 30 cells
common_random_numbers: [bs_node.codebook.level, bs_node.method]
metrics:
  - paper.rmse_az_deg
  - paper.rmse_el_deg
  - paper.track_beams
  - paper.search_beams
  - paper.hit_rate_I1
  - paper.esi_rmse_az_deg
  - closed_loop.track_beams
  - closed_loop.search_beams
  - closed_loop.track_fraction
  - closed_loop.rmse_deg_fov.az
  - closed_loop.reacquire_ms_p50
  - closed_loop.t_comm_ms
