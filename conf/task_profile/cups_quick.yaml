# @package _global_
# task=cups, profile=quick (conf/config.yaml composes it after both). As conf/task_profile/pegs_quick.yaml: one
# configuration, so 20 trials of it, and no aggregation rounds (the time goes to the four-camera trainings).
eval:
  trials_per_configuration: 20
aggregate:
  rounds: 0
