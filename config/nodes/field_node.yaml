# Parameters of field_node (the simulated beacon field). Use with
#   field_node --ros-args --params-file config/nodes/field_node.yaml
# Values shown are the defaults. Parameters marked (read-only) are fixed at start-up.
/**:
  ros__parameters:
    # Scene (read-only). Each is a shipped name (see config/) or a file path.
    floorplan: ""          # empty: the layout's floor plan reference, else the shipped "office"
    floorplan_scale: 0.0   # NBP text maps only: coordinate scale (0: the format default 1/1000)
    layout: ""             # empty: a regular grid of about 2 beacons per channel on candidate sites, channels spread;
                           # later layouts arrive live on the "layout" topic
    propagation: ""        # empty: the layout's reference, else nbp_metric (metre plans) / nbp_paper (NBP units)

    # Measurements
    rate: 10.0             # Hz, 0.01 .. 1000 (may be changed at run time)
    seed: 0                # seeds the measurement noise, the trajectory and the odometry noise (read-only)

    # Frames (read-only)
    frame_id: map          # floor plan frame: ground_truth, map, markers
    sensor_frame: base_link  # receiver frame: rss header and odometry child frame
    odom_frame: odom       # odometry frame (coincides with frame_id at start)

    # Robot pose (read-only): from a topic, or the built-in trajectory when pose_topic is empty
    pose_topic: ""
    pose_type: odometry    # odometry | pose_stamped | pose_with_covariance
    speed: 0.0             # floor units/s (0: 1 m/s on metre plans, 1/30 of the larger extent per s otherwise)
    waypoints: 20          # random goals in free space, visited in a loop along wall-free legs
    clearance: 0.0         # distance kept from walls and obstacles (0: 0.5 % of the larger extent)
    odom_noise: 0.0        # std-dev of white noise on each odometry twist component (units/s, rad/s)

    map_resolution: 0.0    # OccupancyGrid cell size (0: 1/300 of the larger extent)
    receiver_z: -1.0       # receiver height above the floor (< 0: the profile's receiver_z); for beacons with a z

    # How a real scanner delivers the readings (read-only). The defaults: an ideal receiver, one vector per tick.
    publish_mode: vector   # vector: one message per tick | burst: one message per reading, all with the tick's
                           # stamp | per_beacon: one message per reading, each at its own time (like a BLE scanner)
    detection: 1.0         # probability that a reading is delivered (well above the sensitivity floor)
    detection_width_db: 0.0  # log-distance: delivery falls as Phi((mean RSS - floor) / width) towards the floor
    scan_jitter: 0.01      # per_beacon: readings spread over this many seconds before the tick
    dead_beacons: ""       # ids of beacons that never transmit, comma separated
    beacon_failure_rate: 0.0  # failures per beacon per second: beacons die during the run (seeded)
