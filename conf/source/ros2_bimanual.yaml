# @package _global_
# ROS 2 bags of a bimanual leader-follower rig (two leader-follower pairs, e.g. ALPHA-alpha arms), one bag per
# episode saved as data/raw/<task>/<episode_id>.mcap. Keys: bihil/config/source.py; the reading rules:
# bihil/data/ros2.py. The dataset spells an arm with `/` -> `_`: columns `left_leader_position`...
# This example's motors report current: effort [A] x torque_constant per joint. 1.78 N m/A is a Dynamixel
# XM430-W350's stall torque over stall current in its datasheet (4.1 N m / 2.3 A), not a measurement: put
# your motors' constants here.
convert:
  source:
    kind: ros2
    ros2:
      arms:
        left/leader:
          topic: /left/leader/joint_states
          joint_names: [joint1, joint2, joint3, joint4, gripper]
          effort_unit: current
          torque_constant: [1.78, 1.78, 1.78, 1.78, 1.78]
        left/follower:
          topic: /left/follower/joint_states
          joint_names: [joint1, joint2, joint3, joint4, gripper]
          effort_unit: current
          torque_constant: [1.78, 1.78, 1.78, 1.78, 1.78]
        right/leader:
          topic: /right/leader/joint_states
          joint_names: [joint1, joint2, joint3, joint4, gripper]
          effort_unit: current
          torque_constant: [1.78, 1.78, 1.78, 1.78, 1.78]
        right/follower:
          topic: /right/follower/joint_states
          joint_names: [joint1, joint2, joint3, joint4, gripper]
          effort_unit: current
          torque_constant: [1.78, 1.78, 1.78, 1.78, 1.78]
      cameras:  # in the task's camera order (conf/task/<task>.yaml `cameras`)
        top: /camera/top/image_raw/compressed
        gripper: /camera/gripper/image_raw/compressed
      stamp: header
      joint_rate_hz: 1000.0  # the task's joint grid: 1 / sim.timestep
      camera_rate_hz: ${sim.camera.rate_hz}
data:
  annotate:
    sources: ["annotations/*.json", "*.annotations.csv"]
# Record, aggregate and evaluate run the simulator: they would write simulated episodes beside the bags and
# roll the policy out in the simulated scene, not on the rig.
pipeline:
  stages: {record: false, aggregate: false, evaluate: false}
