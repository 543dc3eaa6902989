"""Motion files: BVH read and write, any humanoid BVH to and from SMPL-24, a pickle reader that cannot run code."""
