# The demo node graph (what `beacon demo` runs and launch/demo.launch.py describes for a full ROS 2 install).
#
# Two simulated radio systems measure the same robot:
#   * /rss    — the Schaff et al. interference model (8 shared channels) with the joint planner's layout, localized
#               by the trained network alone (pose_net) and inside a particle filter with the odometry
#               (pose_net_tracked), and by the Bayesian grid posterior inside a particle filter (pose_bayes);
#   * /ld/rss — a log-distance system following the same robot (it takes its pose from /ground_truth), delivered as a
#               BLE scanner does: one message per beacon reading at its own time, 90 % of them heard; localized by
#               sequence-based localization (pose_sbl) and least squares (pose_lse) from the last second of readings.
# The recorder writes everything into one bag; `beacon bag-eval` pairs each pose with its ground truth by stamp.
#
# Variables (set by the caller): ${floorplan} ${layout} ${model} ${ld_layout} ${bag} ${seed} ${duration}

nodes:
  - name: field
    executable: field_node
    parameters: [nodes/field_node.yaml]
    params: {floorplan: "${floorplan}", layout: "${layout}", propagation: nbp_metric, seed: "${seed}", rate: 10.0,
             odom_noise: 0.02}
  - name: localizer_net
    executable: localizer_node
    parameters: [nodes/localizer_node.yaml]
    params: {floorplan: "${floorplan}", layout: "${layout}", propagation: nbp_metric, method: net,
             model_path: "${model}"}
    remaps: {pose: pose_net}
  - name: localizer_net_tracked
    executable: localizer_node
    parameters: [nodes/localizer_node.yaml]
    params: {floorplan: "${floorplan}", layout: "${layout}", propagation: nbp_metric, method: net,
             model_path: "${model}", tracking: true, seed: "${seed}"}
    remaps: {pose: pose_net_tracked}
  - name: localizer_bayes
    executable: localizer_node
    parameters: [nodes/localizer_node.yaml]
    params: {floorplan: "${floorplan}", layout: "${layout}", propagation: nbp_metric, method: bayes, tracking: true,
             seed: "${seed}"}
    remaps: {pose: pose_bayes}
  - name: field
    namespace: ld
    executable: field_node
    parameters: [nodes/field_node.yaml]
    params: {floorplan: "${floorplan}", layout: "${ld_layout}", propagation: log_distance, seed: "${seed}",
             rate: 10.0, pose_topic: /ground_truth, pose_type: pose_stamped, publish_mode: per_beacon,
             detection: 0.9, scan_jitter: 0.05}
  - name: localizer_sbl
    namespace: ld
    executable: localizer_node
    parameters: [nodes/localizer_node.yaml]
    params: {floorplan: "${floorplan}", layout: "${ld_layout}", propagation: log_distance, method: sbl,
             window: 1.0, publish_rate: 10.0}
    remaps: {pose: pose_sbl}
  - name: localizer_lse
    namespace: ld
    executable: localizer_node
    parameters: [nodes/localizer_node.yaml]
    params: {floorplan: "${floorplan}", layout: "${ld_layout}", propagation: log_distance, method: lse,
             window: 1.0, publish_rate: 10.0}
    remaps: {pose: pose_lse}
  - name: recorder
    executable: recorder_node
    parameters: [nodes/recorder_node.yaml]
    params:
      output: "${bag}"
      topics: [/rss, /ground_truth, /odom, /pose_net, /pose_net_tracked, /pose_bayes, /ld/rss, /ld/ground_truth,
               /ld/pose_sbl, /ld/pose_lse]
    stop_last: true
