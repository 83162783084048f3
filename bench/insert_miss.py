"""Where a system's pegs come down against their holes (task=pegs): the diagnosis of an insertion that fails.

    .venv/bin/python bench/insert_miss.py OUT.json SYSTEM TRIALS SECONDS [hydra overrides...]

TRIALS and SYSTEM as in `bench/grasp_miss.py` (e.g. `oracle_high_bihil` for a trained low level under the scripted
high level, `oracle` for the control). While the referee is at an `insert_<peg>` subtask, the probe watches that
peg: the first time its bottom, carried above the board, comes within `RIM_M` of the hole's top (the moment a peg
either enters its hole or lands on the board beside it) it writes down, in the world's x and y, the hole's centre,
the peg's bottom centre and the follower TCP (the arm's `tcp` site), and the peg's offset from the TCP (how it sits
in the fingers). Then it prints per subtask the median miss (peg minus hole at the rim, mm), the share of insertions
that came within the 2 mm chamfer, and across trials the slopes (`grasp_probe.follow_slopes`): of the peg on the
hole (1: the peg goes where the hole is, 0: to one spot wherever the board stands) and of the TCP on where the TCP
had to be for the peg to meet the hole (hole minus the peg's offset in the fingers; 1: the hand makes up for both
the board and the grasp).
Only the simulator is read, after the referee's check; the policy sees nothing of it.
"""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path
from typing import Any

os.environ.setdefault("MUJOCO_GL", "egl")

RIM_M = 0.002  # the peg's bottom this close above the hole's top (or lower): it meets the board here
LIFTED_M = 0.01  # ... after it was carried this far above the rim (on the table it stands below the rim)
CHAMFER_MM = 2.0  # the holes' chamfer: a miss within it is caught and guided in


class InsertProbe:
    """A `closed_loop.Watcher` for one pegs trial; `events` holds one row per insertion it saw reach the rim."""

    def __init__(self, cfg: dict[str, Any]):
        self.cfg = cfg
        self.events: list[dict[str, Any]] = []
        self._state = None
        self._seen: set[str] = set()
        self._lifted: set[str] = set()
        self._last: tuple[Any, float | None, float] | None = None  # the search's last (xy, angle, time)

    def __call__(self, k: int, world) -> None:
        import numpy as np

        if self._state is None:
            self._state = world.module.peg_state(world.model, world.scene)
        subtasks = self.cfg["task"]["subtasks"]
        i = len(world.tracker.completed)
        sub = subtasks[i]["name"] if i < len(subtasks) else ""
        if not sub.startswith("insert_"):
            return
        peg, st, data = sub.removeprefix("insert_"), self._state, world.data
        depth = st.depth(peg, data)
        if sub in self._seen:
            self._search(self.events[-1], depth, np.asarray(data.xpos[st.body[peg]][:2], dtype=float), k * world.dt)
            return
        if depth < -LIFTED_M:
            self._lifted.add(sub)
        if sub not in self._lifted or depth < -RIM_M:
            return
        self._seen.add(sub)
        pair = world.scene.facts["pegs"][peg]["pair"]
        tcp_site = world.model.site(world.scene.pairs[pair].follower + "tcp").id
        hole = np.asarray(data.site_xpos[st.site[peg]], dtype=float)
        bottom = np.asarray(data.xpos[st.body[peg]], dtype=float)
        tcp = np.asarray(data.site_xpos[tcp_site], dtype=float)
        in_hand = bottom - tcp
        mm = 1000.0
        start = world.scene.facts["pegs"][peg]  # where the scene set the peg out, and its turn
        self.events.append({
            "t": round(k * world.dt, 3), "subtask": sub, "pair": pair,
            "hole_mm": (hole[:2] * mm).tolist(), "peg_mm": (bottom[:2] * mm).tolist(),
            "tcp_mm": (tcp[:2] * mm).tolist(),
            "in_hand_mm": (in_hand[:2] * mm).tolist(), "miss_mm": float(np.linalg.norm(bottom[:2] - hole[:2]) * mm),
            "start_mm": [v * mm for v in start["xy"]], "start_yaw": start["yaw"],
        })  # fmt: skip
        # the search starts here, at the rim: its closest approach so far is this miss
        self.events[-1]["search"] = {"on_board_s": 0.0, "path_mm": 0.0, "turns": 0.0,
                                     "closest_mm": self.events[-1]["miss_mm"]}  # fmt: skip
        self._last = (bottom[:2].copy(), None, k * world.dt)

    def _search(self, event: dict[str, Any], depth: float, xy, t: float) -> None:
        """While the peg of `event` rests at the rim (on the board or in its hole) until its subtask completes: the
        time there, the path its bottom traces, the turns it makes around the point where it first met the board
        (a spiral search makes several, a slide none) and its closest approach to the hole's centre."""
        import math

        import numpy as np

        prev, angle, t_prev = self._last
        if depth < -RIM_M:
            self._last = (xy.copy(), angle, t)
            return  # lifted off the board again
        s, mm = event["search"], 1000.0
        start = np.asarray(event["peg_mm"]) / mm
        rel = xy - start
        s["on_board_s"] = round(s["on_board_s"] + t - t_prev, 6)  # the probe runs at the referee's checks
        s["path_mm"] += float(np.linalg.norm(xy - prev) * mm)
        if np.linalg.norm(rel) > 0.001:  # the angle is defined a mm out from the touch point
            a = math.atan2(rel[1], rel[0])
            if angle is not None:
                s["turns"] += ((a - angle + math.pi) % (2 * math.pi) - math.pi) / (2 * math.pi)
            angle = a
        hole = np.asarray(event["hole_mm"]) / mm
        d = float(np.linalg.norm(xy - hole) * mm)
        s["closest_mm"] = min(s["closest_mm"], d)
        self._last = (xy.copy(), angle, t)


def slopes(events: list[dict[str, Any]], target: str, actual: str) -> str:
    """`follow_slopes` of `actual` on `target` (both world x, y in mm) across the events, as text."""
    from bihil.eval.grasp_probe import follow_slopes

    rows = [{"grasp_mm": [*e[target], 0.0], "dx_mm": e[actual][0] - e[target][0],
             "dy_mm": e[actual][1] - e[target][1], "dz_mm": 0.0} for e in events]  # fmt: skip
    got = follow_slopes(rows)
    if got is None:
        return "too few"
    return "; ".join(f"{a} {v['grasp_std_mm']:.1f} / {v['tcp_std_mm']:.1f}, {v['slope']:.2f}" for a, v in got.items())


def main(argv: list[str]) -> None:
    import numpy as np

    from bihil.config import compose_config, to_dict
    from bihil.eval.closed_loop import run_rollouts, trial_range
    from bihil.eval.stage import policies_for

    out, system, n, seconds, *overrides = argv
    cfg = to_dict(compose_config(overrides))
    if not hasattr(__import__(cfg["task"]["sim_module"], fromlist=["peg_state"]), "peg_state"):
        sys.exit(f"bench/insert_miss.py: task {cfg['task']['name']} has no pegs (its sim module has no peg_state)")
    cfg["eval"]["time_limit_s"] = float(seconds)
    rows = []
    for trial in trial_range(cfg, system, n):
        probe = InsertProbe(cfg)
        (r,) = run_rollouts(cfg, policies_for(cfg, system, 1), [trial], watchers=[probe])
        rows.append({"trial": trial.trial, "seed": trial.seed, "completed": r.completed, "events": probe.events})
        print(f"trial {trial.trial} seed {trial.seed}: {len(r.completed)} subtasks; at the rim: "
              + ", ".join(f"{e['subtask']} {e['miss_mm']:.1f} mm" for e in probe.events), flush=True)  # fmt: skip
    Path(out).write_text(json.dumps({"system": system, "seconds": float(seconds), "trials": rows}, indent=1))
    by_sub: dict[str, list[dict]] = {}
    for row in rows:
        for e in row["events"]:
            by_sub.setdefault(e["subtask"], []).append(e)
    print(f"{system}, {len(rows)} trials of {seconds} s: per insertion that reached the rim, its median miss [mm], "
          f"within the {CHAMFER_MM} mm chamfer; across trials (world x, y) spread of the target / of the actual [mm] "
          "and slope (1: follows, 0: one spot)")  # fmt: skip
    for sub, evs in by_sub.items():
        miss = np.array([e["miss_mm"] for e in evs])
        print(f"  {sub}: {len(evs)}, miss {np.median(miss):.1f}, within {int((miss <= CHAMFER_MM).sum())} / {len(evs)}")
        searches = [e["search"] for e in evs]
        turns = np.abs([x["turns"] for x in searches])
        print(f"    at the rim afterwards: median {np.median([x['on_board_s'] for x in searches]):.1f} s, path "
              f"{np.median([x['path_mm'] for x in searches]):.0f} mm, |turns| around the touch point median "
              f"{np.median(turns):.1f} (max {turns.max():.1f}), closest to the hole median "
              f"{np.median([x['closest_mm'] for x in searches]):.1f} mm")  # fmt: skip
        print(f"    peg on hole: {slopes(evs, 'hole_mm', 'peg_mm')}")
        for e in evs:
            e["needed_tcp_mm"] = [h - o for h, o in zip(e["hole_mm"], e["in_hand_mm"], strict=True)]
        print(f"    TCP on the TCP the peg needed: {slopes(evs, 'needed_tcp_mm', 'tcp_mm')}")
        spread = np.std([e["in_hand_mm"] for e in evs], axis=0)
        print(
            f"    the peg's offset in the fingers, spread across trials (x, y) [mm]: {spread[0]:.1f}, {spread[1]:.1f}"
        )


if __name__ == "__main__":
    if len(sys.argv) < 5:
        sys.exit(__doc__)
    main(sys.argv[1:])
