"""UDE Motion: a Blender add-on in which text prompts and music drive a rig.

The engine (`ude_core`) never touches bpy; this package is the thin Blender layer
over it. Each module owns a `classes` tuple and its own register/unregister.

The modules here are the Blender layer: blender_rig, keys, sequencer, apply, props, ops,
takes (the take list's operators), motion_file (a .npz or .bvh onto the rig), ui, prefs,
and batch (`python -m ude_blender.batch`, headless). What needs no bpy lives in `pure/`
and is unit-tested without Blender: engine (finds the engine), rig_retarget, mapping,
smpl_rig, smpl_body, timeline, worker, takes, provenance.
"""

_modules: tuple = ()


def _load():
    global _modules
    if not _modules:
        from . import motion_file, ops, prefs, props, takes, ui

        _modules = (props, prefs, ops, takes, motion_file, ui)
    return _modules


def register():
    for m in _load():
        m.register()


def unregister():
    for m in reversed(_load()):
        m.unregister()
