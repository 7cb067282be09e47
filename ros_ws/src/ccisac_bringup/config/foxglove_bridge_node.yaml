# Foxglove WebSocket bridge (ccisac_bringup.foxglove_bridge_node; docs/graph.md, "Foxglove").
foxglove_bridge_node:
  ros__parameters:
    host: "127.0.0.1"        # this host only; 0.0.0.0 serves every interface (no authentication: trusted networks)
    port: 8765               # the Foxglove app's default; 0 = any free port (logged)
    topics: [""]             # [""] = every ccisac contract topic (ccisac-topics)
    server_name: "ccisac"
    message_backlog: 1024    # per client; the SDK's default (the oldest message is dropped beyond)
