# The real-time profile of the live graph (docs/perf.md section 8): `ccisac-launch --config` this file,
# with `--layout hosts --executor events` for the cheapest process layout measured (docs/graph.md,
# "Process layout and executors"). Not the default: the full detection merged frames later and the folded,
# exported tracked pass change detections (docs/camera.md, "The full detection off the critical path"), and the
# offline figures (docs/paper/report.md, docs/physics.md) are runs of the default, synchronous detector.
camera_node:
  ros__parameters:
    track.background: true       # full detections on a worker thread: no frame waits for one
    track.search_every: 3        # with no track held, a full detection at most every 3rd frame
    track.merge_after: 2         # merged at the start of the 2nd frame after its own
    track.fold_bn: true          # the tracked pass with batch norm folded
    runtime: onnxruntime         # the detector's networks exported to ONNX, run by onnxruntime (docs/camera.md)
