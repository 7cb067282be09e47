replay:
  ros__parameters:
    # Playback speed factor (1.0 = recorded timing).
    rate: 1.0
    # Topics to republish; [""] = every contract topic in the file except /diagnostics.
    topics: [""]
    # Start over at the end of the file.
    loop: false
    # Wait this long [s] for subscribers to match before the first message.
    discovery_wait_s: 1.0
