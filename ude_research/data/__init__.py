"""The training set: motion archives to SMPL-24 clips with texts and synthetic music, and its loaders."""
