replay:
  ros__parameters:
    # Playback speed factor (1.0 = recorded timing).
    rate: 1.0
    # Topics to republish; [""] = every contract topic in the file except /diagnostics.
    topics: [""]
    # Start over at the end of the file.
    loop: false
    # Wait this long [s] for subscribers to match before the first message; with wait_for_subscribers > 0
    # the longest wait, ended as soon as every replayed topic has that many subscribers.
    discovery_wait_s: 1.0
    wait_for_subscribers: 0
    # Publish /clock from the log times at this rate [Hz] and before each message (0 = no /clock;
    # --clock [HZ] sets it, 40 Hz without a value, as ros2 bag play --clock).
    clock_hz: 0.0
