"""The bilateral-control figures of one pair in a demonstration run with `run_episode(..., diagnostics=True)`:
free-motion tracking, force reflection (tau_l + tau_f against each side) and the RFOB against the simulator's true
contact torque. The same quantities tests/test_sim.py asserts for `balls`, per pair for any task."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from bihil.sim.episode import EpisodeResult
from bihil.sim.task import arm_name

# The contact solver's force chatters at 1 kHz while the RFOB is low-passed at 200 rad/s: both are compared after a
# 20 ms moving average (tests/test_sim.py, balls).
SMOOTH_STEPS = 20
FREE_TORQUE = 1e-9  # [N m] no contact on any follower joint
CONTACT_TORQUE = 0.05  # [N m] a follower arm joint clearly loaded by contact


@dataclass(frozen=True)
class PairFigures:
    free_fraction: float  # of the steps with no contact on the follower
    tracking_rms_rad: float  # leader - follower arm joints, over the free steps
    contact_s: float  # time with an arm joint loaded by contact
    mean_abs_tau_leader: float  # [N m] over the contact steps, arm joints
    mean_abs_tau_follower: float
    mean_abs_tau_sum: float  # |tau_l + tau_f|
    rfob_rel_rms: float  # smoothed RFOB vs true reaction torque, `joints`, contact steps
    rfob_corr_min: float


def _smooth(x: np.ndarray) -> np.ndarray:
    kernel = np.ones(SMOOTH_STEPS) / SMOOTH_STEPS
    return np.apply_along_axis(lambda c: np.convolve(c, kernel, mode="same"), 0, x)


def pair_figures(result: EpisodeResult, pair: str, joints: list[int]) -> PairFigures:
    """Figures of one pair; `joints`: the arm joint indices the RFOB comparison uses (those loaded by pushes)."""
    if result.true_contact_torque is None:
        raise ValueError("pair_figures needs an episode run with diagnostics=True")
    true = result.true_contact_torque[pair]
    lead, foll = result.joints[arm_name(pair, "leader")], result.joints[arm_name(pair, "follower")]
    n_arm = true.shape[1] - 1  # the gripper is last
    free = np.abs(true).max(axis=1) < FREE_TORQUE
    err = lead["position"][free, :n_arm] - foll["position"][free, :n_arm]
    contact = np.abs(true[:, :n_arm]).max(axis=1) > CONTACT_TORQUE
    tau_l, tau_f = lead["effort"][contact, :n_arm], foll["effort"][contact, :n_arm]
    est, ref = _smooth(foll["effort"][:, joints])[contact], _smooth(-true[:, joints])[contact]
    if contact.sum() > 1:
        rel = float(np.sqrt(np.mean((est - ref) ** 2)) / np.sqrt(np.mean(ref**2)))
        corr = float(min(np.corrcoef(est[:, j], ref[:, j])[0, 1] for j in range(len(joints))))
        means = (float(np.abs(tau_l).mean()), float(np.abs(tau_f).mean()), float(np.abs(tau_l + tau_f).mean()))
    else:
        rel, corr, means = float("nan"), float("nan"), (float("nan"),) * 3
    return PairFigures(
        free_fraction=float(free.mean()),
        tracking_rms_rad=float(np.sqrt(np.mean(err**2))) if free.any() else float("nan"),
        contact_s=float(contact.sum() * result.dt),
        mean_abs_tau_leader=means[0],
        mean_abs_tau_follower=means[1],
        mean_abs_tau_sum=means[2],
        rfob_rel_rms=rel,
        rfob_corr_min=corr,
    )
