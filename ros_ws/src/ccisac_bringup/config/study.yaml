# Defaults of the study of ccisac_bringup: the simulator of training tables (ccisac_simulate,
# ccisac_bringup.study.simulate, ccisac-simulate-data) and the paper's Sec. VI study (ccisac_paper,
# ccisac_bringup.study.paper, ccisac-paper). Read by ccisac_msgs_py.config.package_parameters("ccisac_bringup",
# <section>, "study.yaml"). The training recipe (ccisac_train: split, seeds) stays in ccisac_bs's config/models.yaml.
# Sources: paper Sec. VI and docs/reference.md section 2; the rest are documented choices (docs/models.md, docs/paper.md).
ccisac_simulate:
  ros__parameters:
    seed: 0                      # scene seed: 0 = the default scenario of scene_node.yaml
    flights: 288                 # flights 0..287 of that scenario (split by flight for training: 201 / 29 / 58)
    frame_stride: 3              # every 3rd camera frame is a sample: 10 Hz at 30 fps (DeepSense: ~6.5-8 Hz)
    snr_db: 0.0                  # transmit SNR label of the paper (0, -1, -2 dB), echo.snr_db of bs_node
ccisac_paper:
  ros__parameters:
    # ccisac-paper (ccisac_bringup/study/paper.py): the study of Sec. VI on the held-out flights. The flights are the
    # TEST part of the by-flight split of ccisac_train (split_fractions, seed) over the
    # ccisac_simulate.flights flights the shipped weights were trained on; frame_stride, the scene seed and
    # the base SNR come from ccisac_simulate too.
    seed: 0                      # study seed: echo losses and VSI/ESI offsets
    cases: [snr0, snr-1, snr-2, few_lost, many_lost, offset_delay, offset_random, offset_advance]
    levels: [2, 3, 4, 5, 6]      # codebook levels s (paper Tables 2-3)
    offset_max_frames: 0.5       # t of the offset cases in frame periods: half a frame (paper Sec. VI-B)
    quick_flights: 3             # --quick: the first test flights only
    workers: 2                   # processes for the simulation and the evaluation (the machine has 2 cores)
    complexity_runs: 300         # timed calls per model of the Table 1 analogue (ccisac-complexity's default)
    quick_complexity_runs: 30    # --quick (docs/reference.md section 2: >= 30)
    # The closed loop (docs/paper.md, "Two protocols"): every case, level and method through the engine on the
    # first flights of the study. A run of 80 slots costs ~0.4 s of CPU (mostly the physical dwells), so all
    # 58 flights would add ~50 min to the full study on this 2-core machine; 8 flights take ~7 min.
    closed_loop_flights: 8       # full study (--closed-loop-flights N)
    quick_closed_loop_flights: 1 # --quick: every case, level and method on the first quick flight (280 runs)
    closed_loop_latency_ms: 0.0  # bs_node latency_ms of the closed loop: beam j lit at capture + t_ssb(j)
