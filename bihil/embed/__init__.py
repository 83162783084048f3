"""Frozen image / instruction encoders and the embedding cache (issue 4).

- `bihil.embed.encoders`: `ImageEncoder` (CLIP vision: pretrained, or the seeded offline model) and
  `TextEncoder` (SigLIP text, or the packaged all-MiniLM-L6-v2), `image_encoder_id` / `text_encoder_id`
  (the cache folder names, from the config alone), `EncoderUnavailable`, `FrameDecodeError`.
- `bihil.embed.cache`: `embed_episode`, `embed_instructions`, and the readers the policies call:
  `load_frame_embeddings(processed_task_dir, encoder_id, episode_id)` and
  `load_instruction_embeddings(processed_task_dir, encoder_id)`; the on-disk layout is in its docstring.
- `bihil.embed.stage`: the stage over a task's dataset (what `flows/embed.py` runs).

Kept import-light: nothing here imports torch or transformers until a submodule is used."""
