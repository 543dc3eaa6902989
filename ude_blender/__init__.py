"""UDE Motion: a Blender add-on in which text prompts and music drive a rig.

The engine (`ude_core`) never touches bpy; this package is the thin Blender layer
over it. Each module owns a `classes` tuple and its own register/unregister.
"""

_modules: tuple = ()


def register():
    for m in _modules:
        m.register()


def unregister():
    for m in reversed(_modules):
        m.unregister()
