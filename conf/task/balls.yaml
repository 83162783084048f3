# Put-Three-Balls-in-Drawer (unimanual): green -> top drawer, red -> middle, white -> bottom.
# Configuration `left`: green ball on the left, white on the right; `right`: the two swap.
name: balls
sim_module: bihil.sim.balls
cameras: [top, gripper]
configurations: [left, right]
time_limit_s: 120.0
subtasks:
  - {name: open_top_drawer, instruction: "open the top drawer"}
  - {name: pick_green_ball, instruction: "pick up the green ball"}
  - {name: place_green_ball, instruction: "put the green ball in the top drawer"}
  - {name: close_top_drawer, instruction: "close the top drawer"}
  - {name: open_middle_drawer, instruction: "open the middle drawer"}
  - {name: pick_red_ball, instruction: "pick up the red ball"}
  - {name: place_red_ball, instruction: "put the red ball in the middle drawer"}
  - {name: close_middle_drawer, instruction: "close the middle drawer"}
  - {name: open_bottom_drawer, instruction: "open the bottom drawer"}
  - {name: pick_white_ball, instruction: "pick up the white ball"}
  - {name: place_white_ball, instruction: "put the white ball in the bottom drawer"}
  - {name: close_bottom_drawer, instruction: "close the bottom drawer"}
scene: {}
