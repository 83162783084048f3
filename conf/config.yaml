# Root of the config tree. The structured schema (bihil/config/schema.py) comes first, so every key
# below and in the groups is type-checked against it.
defaults:
  - base_config
  - task: balls
  - encoder: offline  # frozen encoders (conf/encoder/): offline | clip
  - profile: quick
  - source: sim  # where convert reads recordings from (conf/source/): sim | ros2 | ros2_bimanual
  # What one task needs from one profile (conf/task_profile/<task>_<profile>.yaml, where there is one):
  # composed after both, so it wins over the profile's values for every task.
  - optional task_profile: ${task}_${profile}
  - _self_
  # Hydra's application (only `-m` / `--cfg` ... use it, bihil/cli.py): leave logging to Prefect, keep
  # its run and sweep folders under runs/.
  - override hydra/job_logging: none
  - override hydra/hydra_logging: none

hydra:
  run: {dir: "runs/hydra/${now:%Y-%m-%d_%H-%M-%S}"}
  sweep: {dir: "runs/hydra/multirun/${now:%Y-%m-%d_%H-%M-%S}", subdir: "${hydra.job.num}"}
  job: {chdir: false}
