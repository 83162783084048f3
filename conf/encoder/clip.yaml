# @package embed
# The paper's encoders: frozen CLIP ViT-B/32 (image) and SigLIP (instructions). They must be in the local
# Hugging Face cache (or set image.name / text.name to local directories, or embed.allow_download=true).
image:
  source: pretrained
  name: openai/clip-vit-base-patch32
  revision: main
  pooling: projection
  resize: processor
text:
  name: google/siglip-base-patch16-224
  revision: main
  pooling: pooler
  normalize: true
  padding: max_length
  max_length: 64
