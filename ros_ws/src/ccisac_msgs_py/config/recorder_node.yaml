recorder_node:
  ros__parameters:
    # MCAP file to write; the launcher passes <out>/graph.mcap.
    output: "graph.mcap"
    # Topics to record; [""] = every ccisac contract topic and /diagnostics.
    topics: [""]
    # 256 KiB chunks (~0.5 s of state topics at 30 fps without full frames): what SIGKILL can lose at most.
    chunk_size_bytes: 262144
    # ... and at most this much time of data [s].
    flush_period_s: 0.5
    compression: "zstd"
