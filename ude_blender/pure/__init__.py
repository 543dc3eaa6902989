"""The add-on's helpers that never import bpy: finding the engine, retargeting, bone mappings, timing, threads."""
