"""The peg fits in the test rig (bihil/sim/peg_rig.py), per shape: an aligned push, pushes off by 1.5 mm and by more
than clearance + chamfer, a 4-degree tilt, and a 5 s hold after letting go.

    .venv/bin/python bench/pegs_fit.py

Prints per case the depth reached [mm] (of the hole's depth), the drift and tilt change over the hold, the deepest
contact penetration [um] and the peak peg-board normal force [N]."""

from __future__ import annotations

from bihil.sim.peg_rig import RigPush, run_push
from bihil.sim.pegs_board import PegsScene


def main() -> None:
    s = PegsScene()
    beyond = s.clearance + s.chamfer + 0.0015
    cases = {
        "aligned, 5 s hold": RigPush(hold_s=5.0),
        "off 1.5 mm": RigPush(offset_xy=(0.0015, 0.0), hold_s=0.2),
        f"off {beyond * 1e3:.2f} mm": RigPush(offset_xy=(beyond, 0.0), hold_s=0.2),
        "tilted 4 deg": RigPush(tilt_deg=4.0, hold_s=0.2),
    }
    print(
        f"hole depth {s.depth * 1e3:.1f} mm, clearance {s.clearance * 1e3:.2f} mm a side, "
        f"chamfer {s.chamfer * 1e3:.1f} mm"
    )
    for peg in s.pegs:
        for label, push in cases.items():
            r = run_push(s, peg.name, push)
            print(
                f"{peg.name:12s} {label:18s} depth {r.depth * 1e3:6.2f} mm  drift {r.drift * 1e6:7.1f} um  "
                f"tilt {r.tilt_change_deg:6.2f} deg  penetration {r.max_penetration * 1e6:5.0f} um  "
                f"peak force {r.peak_force:6.1f} N"
            )


if __name__ == "__main__":
    main()
