topic_echo_node:
  ros__parameters:
    # Contract topics to watch; empty = every ccisac topic (not /diagnostics).
    topics: [""]
    # Print every message (true) or a one-line summary per second (false).
    verbose: false
    # Exit after this many valid messages in total (0 = run until stopped).
    max_messages: 0
