"""Post-processing of generated motion: planted feet, beat sync, time warps."""
