# Defaults of the learning modules' offline tools (ccisac-train, ccisac-complexity) and of the
# simulated training data (ccisac_bs.training.simulate). Read by ccisac_bs.training.train.load_training_config().
# Sources: paper Sec. VI (Adam, lr 1e-3, 100 epochs, MSE on normalised angles) and REFERENCE.md section 2;
# the rest are documented choices (docs/models.md).
ccisac_train:
  ros__parameters:
    epochs: 100                  # paper Sec. VI-A/B
    learning_rate: 1.0e-3        # paper Sec. VI-A/B (Adam)
    batch_size: 64               # documented choice
    seed: 0
    split: "flight"              # "flight" (default) or "frame" (the authors' protocol, for comparison)
    split_fractions: [0.7, 0.1, 0.2]   # train / validation (checkpoint choice) / test
    augment: true                # V2EDA: illumination, blur and occlusion impairments (Sec. V-B)
    threads: 1                   # torch threads (the machine is shared)
ccisac_simulate:
  ros__parameters:
    seed: 0                      # scene seed: 0 = the default scenario of scene_node.yaml
    flights: 144                 # flights 0..143 of that scenario (split by flight for training)
    frame_stride: 3              # every 3rd camera frame is a sample: 10 Hz at 30 fps (DeepSense: ~6.5-8 Hz)
    snr_db: 0.0                  # transmit SNR label of the paper (0, -1, -2 dB), echo.snr_db of bs_node
