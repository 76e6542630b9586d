# recorder_node parameters: recorder_node --ros-args --params-file config/nodes/recorder_node.yaml
# (with a namespace, keep the `/**:` key or write `/<ns>/recorder_node:`).
/**:
  ros__parameters:
    # Bag directory to create (must not exist). Empty: rosbag2_YYYY_MM_DD-HH_MM_SS in the working directory.
    output: ""
    # Topics to record; each is subscribed when a publisher appears, with that publisher's type and QoS.
    # Add every pose topic you run (e.g. pose_net, pose_bayes) to compare localizers with `beacon bag-eval`.
    topics: [rss, ground_truth, pose, layout, odom]
    # mcap (rosbag2's default) or sqlite3.
    storage: mcap
    # Everything received is made durable this often (MCAP chunk written + fsync; sqlite3 commit) and metadata.yaml
    # rewritten: a SIGKILL loses at most about this much (SIGINT/SIGTERM lose nothing).
    flush_seconds: 1.0
    # Splitting, as rosbag2's --max-bag-duration / --max-bag-size: 0 (the default, like `ros2 bag record`) keeps the
    # whole recording in one storage file; otherwise a new file starts after this much bag time / at this size.
    split_seconds: 0.0
    split_bytes: 0
    # How often the graph is polled for publishers of topics not yet recorded.
    poll_seconds: 0.5
