# ccisac-sweep (docs/sweeps.md): the closed loop's hit rate and tracking overhead against the processing latency L
# per codebook level s, for MMFE and Vision-only, on the first 4 held-out flights of the study: the grid of
# `ccisac-closed-loop --sweep-latency` (engine/latency_sweep.py, docs/physics.md section 12) as a sweep file.
name: latency_level
description: >-
  Closed loop against the processing latency L (bs_node latency_ms) per codebook level s and tracker, whole
  8 s flights at 30 fps through the offline engine (camera part cached per flight, shared by every cell).
seed: 0
scenario:
  seed: 0                        # the default scenario (scene_node.yaml)
  flights: {held_out: 4}         # the first 4 test flights of the study's by-flight split
  camera: engine
protocol: closed_loop
fixed:
  bs_node.beam_timing: paper     # beam j lit at capture + L + t_ssb(j) (Sec. III-E)
axes:
  bs_node.latency_ms: [0.0, 10.0, 33.0, 66.0, 100.0, 200.0]
  bs_node.codebook.level: {range: [2, 7]}
  bs_node.method: [mmfe, vision-only]
# the cells of one flight and method share the BS's random streams across L and s (common random numbers)
common_random_numbers: [bs_node.latency_ms, bs_node.codebook.level]
metrics:
  - closed_loop.track_hit_rate
  - closed_loop.track_beams
  - closed_loop.search_beams
  - closed_loop.track_fraction
  - closed_loop.hit_fraction
  - closed_loop.losses_per_min
  - closed_loop.reacquire_ms_p50
