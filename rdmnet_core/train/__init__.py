"""Training of RDMNet: pair datasets, augmentation, losses, the training loop (single process or torchrun)."""
