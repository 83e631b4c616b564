"""Training pieces: TransFusionHead targets, assignment and losses (the trainer itself comes later)."""
