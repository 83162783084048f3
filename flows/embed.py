"""The embed stage as a Prefect flow: frozen image embeddings of every converted frame and instruction
embeddings of every subtask, cached under `data/processed/<task>/embeddings/<encoder_id>/`.

    .venv/bin/python flows/embed.py task=balls [overrides: encoder=clip, embed.frame_stride=10, ...]

Tasks are thin: the work is in `bihil.embed.stage` (and `bihil.embed.cache` / `bihil.embed.encoders`).
A re-run with nothing changed computes nothing."""

from __future__ import annotations

from typing import Any

from prefect import flow, task


@task(name="embed-frames")
def embed_frames_task(cfg: dict[str, Any]) -> dict[str, Any]:
    from bihil.embed.stage import embed_frames_for_config

    return embed_frames_for_config(cfg)


@task(name="embed-instructions")
def embed_instructions_task(cfg: dict[str, Any]) -> dict[str, Any]:
    from bihil.embed.stage import embed_instructions_for_config

    return embed_instructions_for_config(cfg)


@task(name="log-embed")
def log_embed_task(cfg: dict[str, Any], frames: dict[str, Any], instructions: dict[str, Any]) -> str:
    from bihil import tracking

    with tracking.start_run(cfg, "embed", tags={"stage": "embed"}) as run:
        import mlflow

        mlflow.set_tags(
            {
                "image_encoder_id": frames["encoder_id"],
                "text_encoder_id": instructions["encoder_id"],
                "image_key": frames["key"],
                "text_key": instructions["key"],
            }
        )
        mlflow.log_metrics(
            {f"embed/{k}": float(frames[k]) for k in ("frames", "computed", "reused", "seconds", "images_per_s")}
        )
        mlflow.log_metric("embed/instructions_computed", float(instructions["computed"]))
        return run.info.run_id


@flow(name="bihil-embed")  # Prefect refuses "/" in flow names
def embed_flow(cfg: dict[str, Any]) -> dict[str, Any]:
    frames = embed_frames_task(cfg)
    instructions = embed_instructions_task(cfg)
    run_id = log_embed_task(cfg, frames, instructions)
    return {"frames": frames, "instructions": instructions, "mlflow_run_id": run_id}


if __name__ == "__main__":
    from bihil.cli import stage_main  # overrides composed once; `-m` sweeps through Hydra's multirun

    def print_report(out: dict[str, Any]) -> None:
        f, i = out["frames"], out["instructions"]
        print(
            f"frames: {f['encoder_id']}: {f['frames']} in {len(f['episodes'])} episodes, "
            f"{f['computed']} computed, {f['reused']} reused ({f['images_per_s']:.0f} images/s); "
            f"instructions: {i['encoder_id']}: {i['n']} ({i['computed']} computed)"
        )

    stage_main(embed_flow, print_report)
