v2eda_node:
  ros__parameters:
    # Which V2EDA to run: the full model or one of the paper's ablations (Sec. VI-A).
    model: "v2eda"
    # Directory of the weights; "" = the ones shipped in share/ccisac_bs/weights.
    weights_dir: ""
    # Bounded wait for the crop of a detected frame [s] (the camera publishes both at once).
    crop_wait_s: 0.05
    buffer_frames: 64
