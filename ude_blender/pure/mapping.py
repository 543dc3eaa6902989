"""Bone-mapping presets (JSON) and auto-detection of a rig's naming scheme. No bpy.

A preset names, for SMPL joints, the bone that plays that joint:

    {"name": "Mixamo", "priority": 1,
     "bones": {"Pelvis": "Hips", "L_Hip": "LeftUpLeg", ...},
     "root": "Hips",              # optional: the bone that takes root motion
     "geometry": {...},           # optional: bones whose rest heads mark the joints
     "properties": {"bone": {"prop": value}}}   # optional: custom properties to key

Names match a rig's bones exactly, or after dropping a namespace ("mixamorig:Hips",
"mixamorig1:Hips") or a known prefix ("mixamorig_", SMPL's "m_avg_"), ignoring case.
The bundled presets live in assets/rig_presets (rig_presets/ inside the extension); the
user's own go to the extension's user folder and override bundled ones of the same name.
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass, field
from pathlib import Path

from .engine import UDEError, errors
from .rig_retarget import JOINT_INDEX

# At least this many joints, the pelvis among them, before a preset counts as a match.
MIN_MATCHED = 8
_PREFIX = re.compile(r"^(mixamorig\d*_|[mf]_avg_|smpl_|bip0*1[ _])", re.IGNORECASE)


@dataclass
class Preset:
    name: str
    bones: dict[str, str]
    root: str = ""
    geometry: dict[str, str] = field(default_factory=dict)
    properties: dict[str, dict[str, float]] = field(default_factory=dict)
    description: str = ""
    priority: int = 100
    key: str = ""  # file stem

    def to_json(self) -> dict:
        out = {"name": self.name, "description": self.description, "priority": self.priority,
               "bones": self.bones}
        if self.root:
            out["root"] = self.root
        if self.geometry:
            out["geometry"] = self.geometry
        if self.properties:
            out["properties"] = self.properties
        return out


@dataclass
class Mapping:
    """A preset resolved against one rig: actual bone names."""

    preset: str
    bones: dict[str, str]  # SMPL joint -> bone
    root: str = ""
    geometry: dict[str, str] = field(default_factory=dict)
    properties: dict[str, dict[str, float]] = field(default_factory=dict)


def bundled_dir() -> Path:
    addon = Path(__file__).resolve().parents[1]
    inside = addon / "rig_presets"  # the built extension
    return inside if inside.is_dir() else addon.parent / "assets" / "rig_presets"


def _str_dict(value, where: str) -> dict[str, str]:
    if not isinstance(value, dict) or not all(isinstance(k, str) and isinstance(v, str) for k, v in value.items()):
        raise UDEError(f"{where} must map names to bone names")
    return value


def parse_preset(doc, where: str, key: str = "") -> Preset:
    if not isinstance(doc, dict):
        raise UDEError(f"{where}: a preset must be a JSON object")
    bones = _str_dict(doc.get("bones"), f"{where}: 'bones'")
    unknown = sorted(set(bones) - set(JOINT_INDEX))
    if unknown:
        raise UDEError(f"{where}: not SMPL joint names: {', '.join(unknown)}")
    geometry = _str_dict(doc.get("geometry", {}), f"{where}: 'geometry'")
    props = doc.get("properties", {})
    if not isinstance(props, dict) or not all(
            isinstance(p, dict) and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in p.values())
            for p in props.values()):
        raise UDEError(f"{where}: 'properties' must map bone names to {{property: number}}")
    name, root = doc.get("name", key), doc.get("root", "")
    if not isinstance(name, str) or not isinstance(root, str):
        raise UDEError(f"{where}: 'name' and 'root' must be strings")
    priority = doc.get("priority", 100)
    if not isinstance(priority, int) or isinstance(priority, bool):
        raise UDEError(f"{where}: 'priority' must be an integer")
    return Preset(name or key, dict(bones), root, dict(geometry), {k: dict(v) for k, v in props.items()},
                  str(doc.get("description", "")), priority, key)


def load_preset(path: str | Path) -> Preset:
    path = Path(path)
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise UDEError(f"{path}: no such preset") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise UDEError(f"{path}: not a readable JSON preset ({e})") from None
    return parse_preset(doc, str(path), path.stem)


def load_presets(*folders: str | Path | None, problems: list[str] | None = None) -> list[Preset]:
    """Presets from the folders in order (a later folder's file replaces an earlier one's).
    An unreadable file is skipped, its one-line reason added to `problems`, so one bad
    user preset never blocks the others."""
    found: dict[str, Preset] = {}
    for folder in folders:
        if folder and Path(folder).is_dir():
            for path in sorted(Path(folder).glob("*.json")):
                try:
                    found[path.stem] = load_preset(path)
                except UDEError as e:
                    if problems is not None:
                        problems.append(str(e))
    return sorted(found.values(), key=lambda p: (p.priority, p.key))


def slug(name: str) -> str:
    s = re.sub(r"[^A-Za-z0-9_-]+", "_", name.strip()).strip("_").lower()
    if not s:
        raise UDEError("a preset needs a name with letters or digits")
    return s[:64]


def save_preset(folder: str | Path, preset: Preset, overwrite: bool = False) -> Path:
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f"{slug(preset.name)}.json"
    if path.exists() and not overwrite:
        raise UDEError(f"a preset named {path.stem!r} already exists (tick Overwrite to replace it)")
    with errors.atomic_output(path) as tmp:
        tmp.write_text(json.dumps(preset.to_json(), indent=2) + "\n", encoding="utf-8")
    return path


def normalize(name: str) -> str:
    return _PREFIX.sub("", name.rsplit(":", 1)[-1]).lower()


def resolve(preset: Preset, bone_names) -> Mapping:
    """The preset's names as they are spelled on this rig; joints it cannot find are left out."""
    exact = set(bone_names)
    loose: dict[str, str] = {}
    for b in bone_names:
        loose.setdefault(normalize(b), b)

    def find(name: str) -> str:
        if not name:
            return ""
        if name in exact:
            return name
        return loose.get(normalize(name), "")

    bones = {j: find(n) for j, n in preset.bones.items()}
    bones = {j: b for j, b in bones.items() if b}
    geometry = {j: find(n) for j, n in preset.geometry.items() if j in bones}
    props = {find(b): p for b, p in preset.properties.items() if find(b)}
    return Mapping(preset.key or preset.name, bones, find(preset.root),
                   {j: b for j, b in geometry.items() if b}, props)


def detect(bone_names, presets: list[Preset], rig_name: str = "the armature") -> Mapping:
    """The preset that finds the most joints on this rig (ties: the higher-priority preset)."""
    best, best_score = None, 0
    for preset in presets:
        m = resolve(preset, bone_names)
        score = len(m.bones) if "Pelvis" in m.bones else 0
        if score > best_score:
            best, best_score = m, score
    if best is None or best_score < MIN_MATCHED:
        tried = ", ".join(p.name for p in presets) or "none"
        raise UDEError(f"{rig_name} has no recognisable humanoid bones (tried {tried}); "
                       "fill in the bone mapping by hand")
    return best
