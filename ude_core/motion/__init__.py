"""Motion and the body: rotations, the SMPL-24 skeleton, the Motion container, frame features, foot contacts, beats."""
