"""Training Hydra on GNM-format navigation data: the dataset loader (:mod:`.gnm`), the training
objective and its optimiser step (:mod:`.objective`), the VAE fit for presets without a
pretrained VAE (:mod:`.vae_fit`), a run's settings (:mod:`.config`), the training loop with
checkpoints and resume (:mod:`.trainer`), one optimizer step and its share of the data
(:mod:`.step`) with the loss's noise by sample (:mod:`.noise`), the processes of a torchrun run
(:mod:`.distributed`, :mod:`.latent_share`), the optimizer file beside each checkpoint
(:mod:`.optimizer_state`), the ``hydra-train`` command (:mod:`.cli`), and small synthetic GNM
datasets for tests and smoke runs (:mod:`.synthetic`). docs/training.md describes a run.
"""
