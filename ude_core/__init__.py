"""UDE engine: text and music drive SMPL-24 human motion (no bpy here)."""

__version__ = "0.1.0"
