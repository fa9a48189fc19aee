"""The RayViT reference trainer: ray-conditioned ViT encoders + EDM/BESO xLSTM diffusion policy.

One concept per module: ``config`` (presets), ``gated_attention`` (ray MLP, gated cross-attention),
``encoder`` (rgb / rayvit-cls / rayvit), ``diffusion`` (EDM math, DDIM), ``policy`` (xLSTM denoiser),
``data`` (store -> batches), ``language`` (task embeddings), ``loop`` (training), ``rollout``
(:class:`Policy` for evaluation), ``synthetic`` (small generated stores).
"""
