# @package _global_
# 4-Peg-in-Hole (bimanual, bihil/sim/pegs.py): four FMB-style pegs (rectangle, round, hexagon, 3-prong) at 0.8
# scale, picked and inserted into a board with 0.75 mm clearance per side; the right arm works on the rectangle and
# the round peg, the left arm on the hexagon and the 3-prong, taking turns. One configuration, as the paper's task.
# This file also sets the scripted hand's gains for the ALPHA-alpha arm (sim.operator.*.alpha), which the task
# needs and the 4-DOF defaults do not have.
task:
  name: pegs
  sim_module: bihil.sim.pegs
  cameras: [top, side, left_gripper, right_gripper]
  configurations: [default]
  time_limit_s: 90.0
  subtasks:
    - {name: pick_rectangle, instruction: "pick up the red rectangular peg with the right arm"}
    - {name: insert_rectangle, instruction: "insert the rectangular peg into the rectangular hole"}
    - {name: pick_hexagon, instruction: "pick up the blue hexagonal peg with the left arm"}
    - {name: insert_hexagon, instruction: "insert the hexagonal peg into the hexagonal hole"}
    - {name: pick_round, instruction: "pick up the yellow round peg with the right arm"}
    - {name: insert_round, instruction: "insert the round peg into the round hole"}
    - {name: pick_three_prong, instruction: "pick up the green three-prong peg with the left arm"}
    - {name: insert_three_prong, instruction: "insert the three-prong peg into the three-prong hole"}
  scene:
    # A board fixed to the table and pegs set out within +-3 mm of their marks (bihil/sim/pegs.py,
    # PegsLayout.board_jitter / peg_jitter; null: sim.position_jitter_m's +-10 mm, as before 2026-12-25). The cameras
    # cannot place a peg to the 0.75 mm clearance: the top one sees 7.8 mm a pixel, and a trained low level reaches
    # for the demonstrations' mean grasp and the mean hole, to 0.1 mm. Measured 2026-12-25 (docs/results.md), Bi-HIL's
    # low level under the scripted high level, trials 0-9: the first peg met its hole a median 2.0 mm off and went
    # in in 7 of 10, against 7.8-11.1 mm and 0-1 of 10 with +-10 mm everywhere; the scripted hand 42 of 42.
    board_jitter: 0.0
    peg_jitter: 0.003
    # The hand can feel for the hole (bihil/sim/pegs.py, PegsLayout.search_miss: e.g. [0.004, 0.014] sets each peg
    # down 4-14 mm beside its hole and slides it over). Off: measured 2026-12-23 night (docs/results.md), the
    # scripted oracle through the closed loop makes 20 / 20 without it and 17 / 20 with it (the round peg tips over
    # after the slide), and the low level trained on its demonstrations inserted no better (first insertion 1 and
    # 0 of 10 trials, 2 and 1 with task.scene.search_cone=0.785, against 1 and 2 without the search).
    search_miss: [0.0, 0.0]
    # With it, `spiral_pitch` (e.g. 0.003) makes the hand trace a spiral from where it set the peg down, not slide
    # toward the hole: a search that needs no sense of where the hole lies (an option; docs/pegs.md). Measured
    # 2026-12-25 (docs/results.md) with [0.004, 0.010] and 0.003: 39 of 42 scripted demonstrations complete, the oracle
    # 19 / 20 through the closed loop, but a low level trained on such demonstrations does not spiral (0 / 10 inserted).
sim:
  operator:
    # 1.6 (not the default 1.2): demonstrations of 49.0-51.6 s over 18 seeds, the paper's 50-55 s (docs/pegs.md).
    speed: 1.6
    stiffness: {alpha: [12.0, 16.0, 12.0, 6.0, 6.0, 4.0, 40.0]}
    damping: {alpha: [0.7, 0.9, 0.7, 0.25, 0.25, 0.15, 2.0]}
    # A person lines a peg up over its hole more carefully than a ball over a drawer: the hand moves on once the
    # leader is within 4 mrad of each waypoint (about 1 mm at the TCP), not 30 mrad.
    converge_tol: 0.004
    converge_timeout_s: 2.0
