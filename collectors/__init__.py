"""Dataset collection (stage 5): TorchRL collectors that track motions through the latent space
and write the text-state-action-latent dataset. Not written yet; see the issue."""
