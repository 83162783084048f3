"""Which loop runs at which 1 kHz control step, and what the controller tracks between low-level ticks.

    HierarchySchedule   rates -> integer step periods; high / low / camera ticks of step k
    CommandInterpolator the leader command for every control step from one action per low-level tick

The control loop steps at 1 / dt. At a step that is both a high-level and a low-level tick the high level
runs first, so the low level sees the command of this tick. Every period is a whole number of control
steps (a rate that does not divide the control rate is refused: holding it approximately would drift)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

INTERPOLATIONS = ("hold", "linear")
_RATE_TOLERANCE = 1e-6  # relative: 1 kHz / 100 Hz computed in floating point is 10 +- rounding


def steps_per_tick(rate_hz: float, dt: float, what: str) -> int:
    """Control steps per tick of a loop at `rate_hz` (a whole number, else ValueError naming `what`)."""
    if rate_hz <= 0:
        raise ValueError(f"eval: {what} rate {rate_hz} Hz must be positive")
    n = 1.0 / (rate_hz * dt)
    if n < 1 - _RATE_TOLERANCE or abs(n - round(n)) > _RATE_TOLERANCE * n:
        raise ValueError(f"eval: {what} rate {rate_hz} Hz is not a whole divisor of the control rate {1.0 / dt:g} Hz")
    return int(round(n))


@dataclass(frozen=True)
class HierarchySchedule:
    """Periods, in control steps, of the high level, the low level and the cameras."""

    dt: float
    high_every: int
    low_every: int
    camera_every: int

    @classmethod
    def from_rates(cls, dt: float, high_rate_hz: float, low_rate_hz: float, camera_rate_hz: float) -> HierarchySchedule:
        high = steps_per_tick(high_rate_hz, dt, "high-level")
        low = steps_per_tick(low_rate_hz, dt, "low-level")
        cam = steps_per_tick(camera_rate_hz, dt, "camera")
        if high % low:
            raise ValueError(
                f"eval: the high-level period ({high} steps) must be a multiple of the low-level one ({low})"
            )
        if low % cam:
            # The low level reads a camera frame every tick: a tick between frames would see none.
            raise ValueError(
                f"eval: the low-level period ({low} steps) must be a multiple of the camera period ({cam})"
            )
        return cls(dt, high, low, cam)

    @classmethod
    def from_config(cls, cfg) -> HierarchySchedule:
        ev, sim = cfg["eval"], cfg["sim"]
        return cls.from_rates(
            float(sim["timestep"]),
            float(ev["high_rate_hz"]),
            float(ev["low_rate_hz"]),
            float(sim["camera"]["rate_hz"]),
        )

    def is_high(self, k: int) -> bool:
        return k % self.high_every == 0

    def is_low(self, k: int) -> bool:
        return k % self.low_every == 0

    def is_camera(self, k: int) -> bool:
        return k % self.camera_every == 0

    def frame_index(self, k: int) -> int:
        """The camera frame of control step k (the latest one at or before it)."""
        return k // self.camera_every

    def low_tick_index(self, k: int) -> int:
        return k // self.low_every


class CommandInterpolator:
    """The leader command the controller tracks at each control step.

    `set(action)` at a low-level tick; `value()` at every control step after it, `low_every` times per
    tick. `hold`: the action itself. `linear`: from the previous action (the leader state the previous tick
    predicted for now) to this one, reaching it at the next tick; the first tick starts from `start`."""

    def __init__(self, mode: str, low_every: int, start: np.ndarray):
        if mode not in INTERPOLATIONS:
            raise ValueError(f"eval.interpolation={mode!r}: expected one of {INTERPOLATIONS}")
        if low_every < 1:
            raise ValueError(f"eval: low-level period {low_every} must be >= 1 control step")
        self.mode, self.low_every = mode, int(low_every)
        self._prev = np.asarray(start, dtype=np.float64).copy()
        self._target = self._prev.copy()
        self._j = 0
        self._delta = np.zeros_like(self._prev)
        self._out = self._prev.copy()

    def set(self, action: np.ndarray) -> None:
        action = np.asarray(action, dtype=np.float64)
        if action.shape != self._prev.shape:
            raise ValueError(f"eval: action of shape {action.shape}, expected {self._prev.shape}")
        self._prev = self._target
        self._target = action.copy()
        self._delta = (self._target - self._prev) / self.low_every
        self._j = 0

    def value(self) -> np.ndarray:
        """The command for this control step (advances within the tick). The returned array is reused."""
        if self.mode == "hold":
            self._out[:] = self._target
        else:
            j = min(self._j, self.low_every)
            np.multiply(self._delta, j, out=self._out)
            self._out += self._prev
        self._j += 1
        return self._out
