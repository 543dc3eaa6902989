"""Training: `ude train vq|utt|dmd`, one stage per call, with checkpoints and resume."""
