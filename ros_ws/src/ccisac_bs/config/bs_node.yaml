# Defaults of the CC-ISAC base station (bs_node). The physics cores (ccisac_bs.echo, radar,
# music, codebook, scanning, resources) and the offline tools read the same file through
# ccisac_bs.physics_config.load_physics_config(). Units are in the names; derivations of
# every number are in docs/physics.md.
bs_node:
  ros__parameters:
    # --- eq. (1) echo synthesis and the FMCW waveform -------------------------------------
    echo.carrier_hz: 28.0e+9              # f_c (paper Table "Simulation Parameters")
    echo.bandwidth_hz: 128.0e+6           # swept during the ADC window: range bin c/(2B) = 1.171 m
    echo.sample_rate_hz: 20.0e+6          # complex IF sampling; unambiguous range N_s c/(2B) = 1199 m
    echo.samples_per_chirp: 1024         # N_s fast-time samples (ADC window N_s/f_s = 51.2 us)
    echo.chirps_per_dwell: 128           # N_c slow-time samples
    echo.chirp_period_s: 55.2e-6         # T_c: ADC window + 4 us (round trip at 600 m); 0.7576 m/s bins
    echo.rcs_coefficient: 10.0           # epsilon of beta = epsilon (2 d)^-2 (paper)
    echo.tx_elements_h: 8                # N_t = 8x8 in kappa = sqrt(N_r N_t) (paper table)
    echo.tx_elements_v: 8
    echo.rx_elements_h: 8                # N_r = 8x8 receive UPA (range-Doppler, MUSIC)
    echo.rx_elements_v: 8
    echo.snr_db: 0.0                     # transmit SNR label p/sigma^2 of the paper: 0, -1, -2 dB
    echo.link_gain_db: 20.0              # calibration of p against eq. (1)'s beta: the authors' "p100" (docs/physics.md, link budget)
    echo.fast_path: true                 # synthesise only what the detector consumes (tested equivalent)
    # --- range-Doppler processing and CFAR ------------------------------------------------
    radar.cfar: "ca"                     # "ca" (cell averaging) or "os" (ordered statistic)
    radar.cfar_pfa: 1.0e-7               # per-cell false-alarm probability
    radar.cfar_guard_range: 2            # guard cells each side (range)
    radar.cfar_train_range: 8            # training cells each side (range)
    radar.cfar_guard_doppler: 2          # guard cells each side (Doppler)
    radar.cfar_train_doppler: 4          # training cells each side (Doppler)
    radar.os_rank_fraction: 0.75         # OS-CFAR: k = fraction * number of training cells
    radar.min_range_m: 10.0              # CFAR search gate
    radar.max_range_m: 1100.0
    radar.subbin: true                   # parabolic sub-bin interpolation of the peak
    # --- 2-D MUSIC -------------------------------------------------------------------------
    music.grid_points: 64                # coarse grid per axis over psi in [-pi, pi)
    music.power_iterations: 8            # dominant eigenvector of R by power iteration
    music.newton_iterations: 3           # local refinement of the spectrum peak (quadratic convergence)
    music.max_focus_disagreement_sigma: 1.75 # ESI valid only if MUSIC is within this many CRB sigmas (at the ESI's SNR) of the
                                         # Doppler-focused ML direction; .inf = no gate (docs/physics.md section 6, ESI quality: Monte-Carlo)
    # --- codebook and beam scanning ---------------------------------------------------------
    codebook.level: 4                    # s in 2..6
    scan.hit_criterion: "physical"       # "physical" (CFAR + angle gate) or "geometric" (Fig. 10)
    scan.angle_gate_cells: 0.5           # MUSIC angle must lie in the beam cell dilated by this many cells
    scan.hierarchical_cost: "expected"   # "expected" (2.5 per level, Table 2) or "log2k" (2 s)
    # --- the node (bs_node.py): tracking, timing, fault injection -------------------------
    method: "mmfe"                       # mmfe | echo-only | kf | mmfe-nofuse | vision-only (paper Sec. VI-B)
    vsi_wait_s: 0.1                      # bounded wait for a frame's VSI after its truth [s] (camera + V2EDA latency)
    late_vsi_max_age_s: 0.2              # a VSI that missed its slot may still steer a search this long after it [s] (bs_node docstring)
    sync_offset_mode: "none"             # none | delay [-t,0] | random [-t,t] | advance [0,t] (Sec. VI-B)
    sync_offset_max_s: 0.0166667         # t = half a frame period at 30 fps
    echo_loss_rate: 0.0                  # P(slot's echo lost): few = 0.2, many = 0.9 (Sec. VI-B)
    latency_ms: -1.0                     # capture -> slot start L [ms]: each beam's echo comes from the truth at capture + L + its SSB start
                                         # (docs/physics.md section 12); -1 = measured (node clock now - stamp: wall mode), >= 0 = fixed (lockstep, offline)
    beam_timing: "paper"                 # paper (4 symbols of 1/15 ms per beam, Sec. III-E) | fr2 (SSB case D positions) | none (all at the slot start)
    min_vision_score: 0.5                # detection score below which the VSI is "unreliable" (Sec. V-B)
    scan_mode: "diffusive"               # diffusive (eq. (13) I1 -> I4 then hierarchical: the paper's) | posterior (beyond the paper:
                                         # beams in the order of a posterior's mass per cell, weights/vsi_posterior*.json; docs/models.md)
    seed: 0                              # echo noise and fault injection
    weights_dir: ""                      # "" = the shipped weights (share/ccisac_bs/weights)
    truth_buffer: 64                     # frames of truth kept while waiting for their VSI
    # --- fault injection (docs/reliability.md; all off). Windows "START:END,..." and steps
    # "T:VALUE,..." are seconds of flight time since frame 0; recorded in /diagnostics (fault.* keys).
    fault.t0_ns: 0                       # stamp of frame 0 [ns]; 0 = the first truth seen (ccisac-launch sets it on respawn)
    fault.echo_loss_bursts: ""           # every slot's echo lost inside these windows (as echo_loss_rate = 1)
    fault.snr_steps: ""                  # transmit SNR [dB] from T on, e.g. "4:-60,6:0" (before: echo.snr_db)
    fault.clock_jitter_s: 0.0            # std of a Gaussian jitter added to the VSI/ESI offset [s]
