# Parameters of localizer_node (RSS -> pose with covariance). Use with
#   localizer_node --ros-args --params-file config/nodes/localizer_node.yaml
# Values shown are the defaults. Parameters marked (read-only) are fixed at start-up; the others may be changed at
# run time (the estimator is rebuilt on a worker thread while the old one keeps serving).
/**:
  ros__parameters:
    # Scene (read-only). Each is a shipped name (see config/) or a file path.
    floorplan: ""          # empty: the layout's floor plan reference, else the shipped "office"
    floorplan_scale: 0.0   # NBP text maps only: coordinate scale (0: the format default 1/1000)
    layout: ""             # empty: wait for a layout on the "layout" topic (later layouts always come that way)
    propagation: ""        # empty: the layout's reference, else nbp_metric (metre plans) / nbp_paper (NBP units)
    receiver_z: -1.0       # receiver height above the floor (< 0: the profile's receiver_z); for beacons with a z

    # Estimator
    method: bayes          # net | sbl | lse | knn | bayes  (lse: log_distance profiles only; net: needs model.pt)
    tracking: false        # wrap the estimator in a tracker: every reading updates it at its own stamp
                           # (bayes by its likelihood, the others by their pose and covariance)
    tracker: particles     # particles (the particle filter; uses odom if published) | grid (exact Bayes filter on
                           # the estimator's grid, random-walk motion, no odometry)
    window: 1.0            # seconds: an estimate uses the latest reading of each beacon within this long of the
                           # newest (0: only the newest stamp's readings); with tracking: what a pose measurement of
                           # net/lse/sbl/knn is made from
    publish_rate: 0.0      # poses per second of stamp time at most (0: one per message, or per filter update)
    k: 4                   # knn: neighbours
    locality: auto         # bayes, lse: tables of the pairs that matter on large floors (auto, true, false)
    grid_step: 0.0         # sbl face-map cell / lse, bayes grid / knn survey spacing, floor units
                           # (0: the method's default, 1/100 of the longer side, for lse and bayes at most
                           # 0.5 m on a metre plan; sbl 1/200)
    detect_failures: false # interference, any method (a net: bayes on the survivors): find dead beacons from
                           # the readings, serve the layout without them until they transmit again
    silence_s: 10.0        # log-distance with a sensitivity floor: a beacon unheard this long where the poses
                           # say it should be heard is named in /diagnostics (silent_beacons; 0: never)
    particles: 2000        # tracking: particles
    max_speed: 0.0         # tracking without odometry: top speed, floor units/s (0: 2 m/s on metre plans,
                           # 1/15 of the larger extent per second otherwise)
    model_path: ""         # net: model.pt (empty: the layout's model field)
    device: cpu            # bayes, net: torch device
    seed: 0                # sbl/knn covariance calibration and particle filter

    # Output and processing (read-only)
    frame_id: map          # frame of the poses
    queue_size: 1000       # pending RSS messages; when full the oldest is dropped (counted in diagnostics)
    diagnostics_period: 1.0  # seconds between /diagnostics messages
