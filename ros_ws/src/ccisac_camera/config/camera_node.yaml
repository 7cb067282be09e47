# Camera and detector defaults (ccisac_camera.detector); the offline tools read this file too.
camera_node:
  ros__parameters:
    source: render               # render (the synthetic camera, a frame per truth instant) | folder | video | mcap (docs/camera.md, Frame sources)
    source.path: ""              # the folder of images / the video file or /dev/videoN / the MCAP file ('' with render)
    source.fps: 30.0             # frame rate of a folder, and of a video file that gives none [1/s] (DeepSense 6G: 30 fps)
    source.topic: /ccisac/camera/image/compressed  # image topic of an MCAP source (a ccisac-import-deepsense file has it)
    source.stamp: clock          # clock: a frame's stamp is its due time on the node's clock | file: the file's own capture time (MCAP header stamps)
    seed: 0                      # scenario seed of the world to render (= scene_node's seed)
    score_threshold: 0.5         # below: the explicit "no detection"
    top_k: 6                     # stage-1 cells refined per frame
    flips: true                  # re-centred pass on the patch + its 3 flips, averaged (docs/camera.md section 5)
    weights: ""                  # empty: the shipped weights (share/ccisac_camera/weights/detector.pt)
    backend: torch               # torch | onnx (detector/onnx_backend.py: any YOLO-format ONNX model via OpenCV DNN)
    onnx.model: ""               # ONNX file of the onnx backend (ccisac-train-detector export-onnx writes ours)
    onnx.layout: yolov5          # yolov5: (1, N, 5 + C) with objectness | yolov8: (1, 4 + C, N)
    onnx.input_h: 540            # model input size [px]; frames are letterboxed to it (ours: the 960x540 frame)
    onnx.input_w: 960
    onnx.class_index: 0          # the UAV's class in the model's output
    # detect-then-track (detector/infer.py TrackedDetector; docs/camera.md section 5, docs/perf.md)
    track.full_every: 10         # full detection at least every 10 frames (3 Hz at 30 fps); 1 = every frame
    track.passes: 1              # stage-2 passes of a tracked frame (the patch is already near the centre)
    track.max_gap_s: 0.2         # a track older than this (6 frames at 30 fps) is not followed
    # the real-time policy (docs/camera.md, "The full detection off the critical path"; off by default: the offline
    # figures keep the synchronous detector bit for bit; config/realtime.yaml of ccisac_bringup turns it on)
    track.background: false      # true: full detections on a worker thread, merged track.merge_after frames later: no frame waits for one
    track.search_every: 1        # with no track held, a full detection at most every n-th frame (realtime: 3)
    track.merge_after: 2         # a background full detection is merged at the start of the 2nd frame after its own (waits there if late)
    track.fold_bn: false         # true: the tracked pass with batch norm folded (faster; equal to float rounding only)
    runtime: torch               # onnxruntime: the detector's networks exported to ONNX, full and tracked pass (faster; float rounding)
    publish_image: compressed    # none | compressed | raw; JPEG keeps MCAP logs usable (~60 KB/frame)
    image_every_n: 1             # publish every n-th full frame
    jpeg_quality: 85             # of frames encoded here: recorded sources, occluded frames, image_camera_jpeg false
    image_camera_jpeg: true      # compressed frames: the simulated camera's own JPEG (the detector's input; no second encode)
    # training recipe of the shipped weights (ccisac-train-detector)
    train_seed: 0
    train_steps: 2400
    train_frames_per_step: 8
    train_lr: 0.002
    train_seed_first: 1000       # training scene seeds (evaluation uses 9000.. by default)
    train_seed_last: 1999
    # fine-tuning stages of the shipped weights (docs/camera.md section 5):
    #   ccisac-train-detector --out /tmp/stage1.pt                                  (the train_* keys)
    #   ccisac-train-detector --finetune --init /tmp/stage1.pt --out /tmp/stage2.pt (the finetune_* keys)
    #   ccisac-train-detector --finetune --init /tmp/stage2.pt --out /tmp/stage3.pt \
    #       --seed 2 --steps 1200 --lr 0.0005 --hard-share 0.7                      (finetune_* keys + these)
    finetune_seed: 1
    finetune_steps: 1800
    finetune_lr: 0.001
    finetune_warmup_steps: 50
    finetune_positives_per_frame: 3  # stage-2 positives per frame (peak + re-centred ones)
    finetune_hard_share: 0.5         # on-image frames drawn as the hardest of 4 (small, flat, cut, occluded)
    finetune_iou_loss_start: 0
    # stage-2-only runs of the shipped weights (dense box head; stage 1 frozen; docs/camera.md section 5):
    #   ccisac-train-detector --refine --init /tmp/stage3.pt --out /tmp/stage4.pt      (the refine_* keys)
    #   ccisac-train-detector --refine --init /tmp/stage4.pt --out /tmp/stage5.pt \
    #       --seed 4 --steps 600 --lr 0.0005 --hard-share 0.8
    #   ccisac-train-detector --refine --init /tmp/stage5.pt --out detector.pt \
    #       --seed 5 --steps 600 --lr 0.0003 --hard-share 0.8
    refine_seed: 3
    refine_steps: 800
    refine_lr: 0.001
    refine_warmup_steps: 100
    refine_positives_per_frame: 4    # stage-2 positives per frame (peak + re-centred ones)
    refine_hard_share: 0.5
    refine_iou_loss_start: 0
    eval_seed_first: 9000
    eval_seed_last: 9009
    eval_frames: 200
    max_frame_age_s: 0.1         # drop a frame whose turn comes later than this after capture [s] (0 = never)
    # --- fault injection (docs/reliability.md; all off). Windows "START:END,..." are seconds of
    # flight time since frame 0; every fault configured is recorded in /diagnostics (fault.* keys).
    fault.t0_ns: 0                        # stamp of frame 0 [ns]; 0 = the first truth seen (ccisac-launch sets it on respawn)
    fault.camera_blackout: ""             # camera blind: no render, explicit "no detection", no frame
    fault.camera_blackout_period_s: 0.0   # periodic blackout every period [s] (0 = off) ...
    fault.camera_blackout_duration_s: 0.0 # ... lasting this long [s]
    fault.occlusion: ""                   # the UAV's box painted over with the sky around it
    fault.detector_miss_rate: 0.0         # P(a detection is dropped)
