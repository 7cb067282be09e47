# Scenario of the synthetic airspace (ccisac_camera.scene.SceneConfig); the offline tools read this file too.
scene_node:
  ros__parameters:
    seed: 0                      # scenario seed; flight f is drawn from default_rng((seed, f))
    fps: 30.0                    # camera frame rate [1/s] (DeepSense 6G: 30 fps)
    frames_per_flight: 240       # 8 s flights
    family_names: [hover, straight, orbit, waypoints, evasive, climb]
    family_weights: [1.0, 1.0, 1.0, 1.0, 1.0, 1.0]
    min_altitude_m: 20.0         # altitude envelope [m]; the paper's 30..400 m is an option (UAV shrinks to a few px)
    max_altitude_m: 90.0
    max_speed_mps: 27.0          # paper: 0..27 m/s
    max_accel_mps2: 8.0
    max_jerk_mps3: 25.0
    exit_rate: 0.25              # P(a non-straight flight dashes out of the view)
    occlusion_rate: 0.25         # P(a flight has a foreground object across the UAV's image path)
    bird_rate: 0.6               # mean number of birds per flight (Poisson)
    uav_spans_m: [0.9]           # motor-to-motor diagonal(s) [m]: one 0.9 m airframe (Matrice-300 class; DeepSense 23 flies one drone); several sizes make monocular range ambiguous (docs/models.md)
    reference_altitude_m: 60.0   # altitude at which the camera view spans the BS window in theta (world.py)
    # --- node (scene_node.py) ---
    duration_s: 0.0              # publish this long [s], then exit 0 = "flight over" (0 = until stopped)
    start_frame: 0               # first global frame of the scenario
    wait_for_subscribers: 0      # start the flight once this many nodes subscribe to /ccisac/truth (launcher sets it)
    wait_timeout_s: 10.0         # ... or after this long [s]
    clock: "wall"                # wall: frames at fps on the node's clock | lockstep: publishes /clock, a frame per BS decision (docs/graph.md, Clocks)
    lockstep.watchdog_s: 10.0    # lockstep: longest wait [s of host time] for a frame's decision before the clock advances without it
