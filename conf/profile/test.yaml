# @package _global_
# Tiny and fast, for pytest.
profile: test
n_episodes: 2
sim:
  camera: {width: 64, height: 48, rate_hz: 100.0}
embed:  # a tiny seeded image encoder: embedding in pytest takes milliseconds
  image:
    seeded: {image_size: 32, patch_size: 8, hidden_size: 32, num_hidden_layers: 1, num_attention_heads: 2, intermediate_size: 64, projection_dim: 32}
  batch_size: 8
  read_chunk: 16
