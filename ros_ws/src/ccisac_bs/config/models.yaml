# Defaults of the learning modules' offline tools (ccisac-train, ccisac-complexity). Read by
# ccisac_bs.training.train.load_training_config(). The simulated training data (ccisac_simulate) and the
# study (ccisac_paper) are in ccisac_bringup's config/study.yaml.
# Sources: paper Sec. VI (Adam, lr 1e-3, 100 epochs, MSE on normalised angles) and docs/reference.md section 2;
# the rest are documented choices (docs/models.md).
ccisac_train:
  ros__parameters:
    epochs: 100                  # paper Sec. VI-A/B
    learning_rate: 1.0e-3        # paper Sec. VI-A/B (Adam)
    batch_size: 64               # documented choice
    seed: 0                      # initialisation, batch order, augmentation (--seed)
    split_seed: 0                # the train/val/test split and the cross-fit folds (--split-seed)
    split: "flight"              # "flight" (default) or "frame" (the authors' protocol, for comparison)
    split_fractions: [0.7, 0.1, 0.2]   # train / validation (checkpoint choice) / test
    augment: true                # V2EDA: illumination, blur and occlusion impairments (Sec. V-B)
    threads: 1                   # torch threads (the machine is shared)
    echo_loss_augment: 0.5       # MMFE, MMFE w/o Fuse, Echo-only: P(one history echo dropped + imputed) per training window (Sec. V-B; docs/models.md)
