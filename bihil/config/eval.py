"""Config of closed-loop evaluation (`bihil/eval/`, `flows/evaluate.py`).

The trained system drives the follower in the simulator the demos were recorded in: the high-level policy
at `high_rate_hz`, the low-level policy at `low_rate_hz`, the follower's controller at 1 / sim.timestep.
Trials run on seeds of their own stream (`seed_stream`), never the recording's."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Optional

from omegaconf import II


@dataclass
class VideoConfig:
    enabled: bool = True
    fps: float = 25.0  # mp4 frame rate (simulated time, real speed); a divisor of the camera rate
    trial: int = 0  # which trial of each configuration is filmed (and plotted), -1: none
    quality: int = 6  # imageio-ffmpeg quality 0..10


@dataclass
class EvalConfig:
    # What to evaluate (bihil/variants.py SYSTEMS; the pipeline trains what these need): the paper's
    # models, `oracle` (the scripted operator replayed through the autonomous path: the evaluation's own
    # soundness check, reported beside them), `hold` (holds the start pose: a known failure).
    # Diagnostics, not in the default list (each adds 20 trials to the pipeline's hour): `oracle_high_bihil` /
    # `oracle_high_command`, a trained low level under a high level that reads the simulator's subtask checks
    # (what the low level does when the high level makes no mistake).
    variants: list[str] = field(
        default_factory=lambda: ["bi_act", "bi_act_no_force", "wo_kf_spr", "wo_spr", "wo_kf", "bihil", "oracle"]
    )
    trials_per_configuration: int = 10
    configurations: list[str] = field(default_factory=list)  # empty: every configuration of the task
    seed: int = II("seed")
    # Eval seeds are SeedSequence([seed, seed_stream, configuration index, trial]); recordings use
    # SeedSequence([seed, episode index]), so the two streams never share a seed (checked at run time).
    seed_stream: int = 7919
    # Rates. The low-level policy acts once per camera frame (its training data is at the camera rate).
    high_rate_hz: float = II("high.rate_hz")
    low_rate_hz: float = II("sim.camera.rate_hz")
    # Between low-level ticks the 1 kHz controller tracks: `hold` the tick's action, or `linear` from the
    # previous action to this one (the action is the leader state one low-level step ahead).
    interpolation: str = "linear"
    time_limit_s: float = II("task.time_limit_s")  # a trial that runs past this is cut off
    # A detected failure: no subtask completed for this long (0: off, the paper's time limit only). The balls
    # demonstrations complete one every 6.8 s at most, so 30 s ends a failing trial at a quarter of the
    # time. Off by default: measured on balls, 30 s cut 2 of 20 Bi-ACT trials that opened the first drawer
    # later (55 % -> 45 % first subtask), so it biases the per-subtask table.
    stall_s: float = 0.0
    # The oracle's action at low tick i is the recorded leader at tick i + oracle_offset (the trained
    # policies' action_offset: they predict the next leader state).
    oracle_offset: int = II("low.action_offset")
    # The low level's inference chunking for this evaluation; None: what the policy was trained with
    # (`low.execute_horizon`, `low.temporal_ensemble`, `low.ensemble_k`, saved in policy.pt).
    execute_horizon: Optional[int] = None  # noqa: UP045 (OmegaConf reads Optional, not `int | None`)
    temporal_ensemble: Optional[bool] = None  # noqa: UP045
    ensemble_k: Optional[float] = None  # noqa: UP045
    torch_threads: int = 1  # per rollout worker (workers x threads <= cores)
    # Trials a worker runs together in lockstep (bihil/eval/lockstep.py): one batched forward of each model a
    # tick for all of them; 1: one trial at a time. The aggregate stage's rollouts too. Only the models' share
    # of a trial shrinks (physics and the controller stay per world). bench/evaluate.py, quick profile, the
    # untrained stand-in Bi-HIL, 8 trials of 5 s, two runs on the loaded 2-core machine, CPU s per trial
    # against one at a time: balls x0.86-0.87 at 2, x0.82-0.83 at 4, x0.74-0.80 at 8; pegs (physics 60 % of
    # the loop) x0.97-0.98, x0.93-0.95, x0.91-0.95. 4: most of 8's saving, and the quick profile's 20 trials
    # a system / 40 rollouts a round split into batches that 2 workers share evenly (8 leaves one worker a
    # batch alone at the end).
    lockstep: int = 4
    device: str = "cpu"
    high_checkpoint: str = "best.pt"  # in <high run dir>/checkpoints/; falls back to last.pt
    # Runs directories (as `paths.runs_dir`) to read the trained high / low levels from; empty: `paths.runs_dir`.
    # `flows/evaluate.py` only: one evaluation can pair one run's high level with another run's low level, or
    # try a lever's training, without copying or linking models (the pipeline refuses them: it evaluates what
    # it trained). Reports still go under `paths.runs_dir`.
    high_runs_dir: str = ""
    low_runs_dir: str = ""
    # More runs directories whose low level of the same variant joins the one above in a run-time ensemble (other
    # training seeds of the same data): each query asks every model and the chunk is the mean of their leader
    # targets (`LowLevelRunner(members=...)`); each model costs its forward a query. `flows/evaluate.py` only.
    low_ensemble_runs_dirs: list[str] = field(default_factory=list)
    # Which training run of each low level to load when `low.select.candidates` > 1: None, the one the
    # select_low stage chose (<runs>/<task>/select/<variant>/selection.json); k, candidate k (each run's own
    # figures on the same trials). `flows/evaluate.py` only.
    low_candidate: Optional[int] = None  # noqa: UP045
    video: VideoConfig = field(default_factory=VideoConfig)

    def __post_init__(self) -> None:
        # A structured config built directly (tests, tools); a composed one is checked by bihil/config/counts.py.
        if isinstance(self.lockstep, int) and self.lockstep < 1:
            raise ValueError(f"eval.lockstep={self.lockstep}: trials run together, at least 1 (1: one at a time)")


# The options above that read models from other runs directories: `flows/evaluate.py` only (the pipeline refuses
# them, `bihil.pipeline.plan`).
EVALUATE_ONLY_FIELDS = ("high_runs_dir", "low_runs_dir", "low_ensemble_runs_dirs", "low_candidate")
