"""Diffusion Policy on UMI data: representation, dataset, normalizer, model, training, checkpoints."""
