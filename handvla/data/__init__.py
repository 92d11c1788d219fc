"""Training samples from episodes: human and robot samples, augmentation, datasets, collation."""
