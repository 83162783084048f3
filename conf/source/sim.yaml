# @package _global_
# Our own recordings (flows/record.py): foxglove.JointStates / foxglove.CompressedImage channels and an
# `episode` metadata record (docs/contracts.md, "Raw recording").
convert:
  source:
    kind: sim
