"""Generation: segments and job files in, chained SMPL-24 motion out."""
