# @package _global_
# ROS 2 bags (MCAP, CDR) of a unimanual leader-follower rig (e.g. two OpenMANIPULATOR-X), one bag per
# episode saved as data/raw/<task>/<episode_id>.mcap. Keys: bihil/config/source.py; the reading rules:
# bihil/data/ros2.py. Override a topic on the command line, e.g.
#   convert.source.ros2.arms.leader.topic=/omx_leader/joint_states
convert:
  source:
    kind: ros2
    ros2:
      arms:
        leader:
          topic: /leader/joint_states
          joint_names: [joint1, joint2, joint3, joint4, gripper]
          effort_unit: torque
        follower:
          topic: /follower/joint_states
          joint_names: [joint1, joint2, joint3, joint4, gripper]
          effort_unit: torque
      cameras:  # in the task's camera order (conf/task/<task>.yaml `cameras`)
        top: /camera/top/image_raw/compressed
        gripper: /camera/gripper/image_raw/compressed
      stamp: header
      joint_rate_hz: 1000.0  # the task's joint grid: 1 / sim.timestep
      camera_rate_hz: ${sim.camera.rate_hz}
# Annotations: the labelling tool's JSON export (Label Studio, docs/annotations/README.md) saved under
# data/raw/<task>/annotations/, or CSVs beside the bags.
data:
  annotate:
    sources: ["annotations/*.json", "*.annotations.csv"]
# Record, aggregate and evaluate run the simulator: they would write simulated episodes beside the bags and
# roll the policy out in the simulated scene, not on the rig.
pipeline:
  stages: {record: false, aggregate: false, evaluate: false}
