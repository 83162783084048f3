# Root of the config tree. The structured schema (bihil/config/schema.py) comes first, so every key
# below and in the groups is type-checked against it.
defaults:
  - base_config
  - task: balls
  - encoder: offline  # frozen encoders (conf/encoder/): offline | clip
  - profile: quick
  - _self_
