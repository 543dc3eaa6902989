"""BVH motion files: a defensive reader, an exact writer, and forward kinematics.

A BVH file is a joint tree (HIERARCHY) followed by one line of channel values per
frame (MOTION). Semantics used here, which are also Blender's:
- the rest pose is every channel at zero: all joint frames aligned with the file's
  world axes, joints placed by their OFFSETs;
- rotation channels multiply in the order they are listed ("Zrotation Xrotation
  Yrotation" is R = Rz @ Rx @ Ry), angles in degrees;
- position channels *replace* the matching OFFSET component (the root's channels are
  its position in the world, a child's are its position in the parent's frame);
- a joint's local transform is translate(position) @ rotate(rotation), wherever its
  position channels sit among the rotation channels.

Every problem with a file raises `UDEError("walk.bvh:123: what is wrong")`.
"""

from __future__ import annotations

import os
import re
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import NoReturn

import numpy as np

from ..motion import rotations as rot
from ..errors import UDEError, atomic_output

MAX_BYTES = 512 * 1024 * 1024
MAX_FRAMES = 1_000_000
MAX_JOINTS = 1000
MAX_HEADER_BYTES = 8 * 1024 * 1024  # 1000 joints need well under 1 MB

CHANNEL_NAMES = ("Xposition", "Yposition", "Zposition", "Xrotation", "Yrotation", "Zrotation")
_CANONICAL = {c.lower(): c for c in CHANNEL_NAMES}


@dataclass
class BVH:
    """A BVH skeleton and its motion. Parents come before children (files: file order)."""

    names: list[str]
    parents: list[int]  # -1 for a root
    offsets: np.ndarray  # (J, 3) rest offset from the parent, file units
    channels: list[tuple[str, ...]]  # per joint, canonical names from CHANNEL_NAMES
    frame_time: float  # seconds
    motion: np.ndarray  # (T, C) channel values, columns in joint order
    end_sites: list[tuple[int, np.ndarray]] = field(default_factory=list)  # (joint, offset)
    source: str = ""  # file name, for messages

    def __post_init__(self):
        # Files are checked line by line as they are parsed; these checks catch our own
        # code building an inconsistent BVH, so they are not UDEErrors.
        self.offsets = np.asarray(self.offsets, dtype=np.float64).reshape(-1, 3)
        self.motion = np.asarray(self.motion, dtype=np.float64)
        self.channels = [tuple(c) for c in self.channels]
        self.parents = [int(p) for p in self.parents]
        if any(c not in CHANNEL_NAMES for ch in self.channels for c in ch):
            raise ValueError(f"BVH channels must be among {', '.join(CHANNEL_NAMES)}")
        if self.motion.ndim != 2:
            raise ValueError(f"BVH motion must be a (frames, channels) array, got shape {self.motion.shape}")
        n = len(self.names)
        if not (len(self.parents) == len(self.offsets) == len(self.channels) == n):
            raise ValueError("BVH joints, parents, offsets and channels differ in number")
        if any(not (-1 <= p < j) for j, p in enumerate(self.parents)):
            raise ValueError("BVH parents must come before their children")
        if self.motion.shape[1] != self.num_channels:
            raise ValueError(f"BVH motion has {self.motion.shape[1]} columns, channels say {self.num_channels}")

    @property
    def num_joints(self) -> int:
        return len(self.names)

    @property
    def num_frames(self) -> int:
        return len(self.motion)

    @property
    def num_channels(self) -> int:
        return sum(len(c) for c in self.channels)

    @property
    def fps(self) -> float:
        return 1.0 / self.frame_time

    def children(self, j: int) -> list[int]:
        return [k for k, p in enumerate(self.parents) if p == j]

    def channel_start(self) -> list[int]:
        """Index of each joint's first column in `motion`."""
        starts, c = [], 0
        for ch in self.channels:
            starts.append(c)
            c += len(ch)
        return starts

    def rest_positions(self) -> np.ndarray:
        """World joint positions with every channel at zero (J, 3)."""
        pos = np.zeros((self.num_joints, 3))
        for j, p in enumerate(self.parents):
            pos[j] = self.offsets[j] + (pos[p] if p >= 0 else 0.0)
        return pos

    def _locals(self, frames, joints):
        motion = self.motion if frames is None else self.motion[frames]
        starts = self.channel_start()
        t = len(motion)
        rots, trans = [], []
        for j in joints:
            ch = self.channels[j]
            cols = motion[:, starts[j]:starts[j] + len(ch)]
            tr = np.broadcast_to(self.offsets[j], (t, 3)).copy()
            axes, angle_cols = "", []
            for k, name in enumerate(ch):
                if name.endswith("position"):
                    tr[:, "XYZ".index(name[0])] = cols[:, k]
                else:
                    axes += name[0]
                    angle_cols.append(k)
            if axes:
                rots.append(rot.euler_to_matrix(cols[:, angle_cols], axes))
            else:
                rots.append(np.broadcast_to(np.eye(3), (t, 3, 3)))
            trans.append(tr)
        return rots, trans

    def fk(self, frames=None, joints=None):
        """World positions (T, J', 3) and rotations (T, J', 3, 3), file units and axes.

        `joints` limits the work to those joints (and their ancestors, which are
        needed anyway); the result has one entry per requested joint, in that order.
        """
        wanted = list(range(self.num_joints)) if joints is None else [int(j) for j in joints]
        need = set()
        for j in wanted:
            while j >= 0 and j not in need:
                need.add(j)
                j = self.parents[j]
        order = sorted(need)  # parents come first in file order
        local_r, local_t = self._locals(frames, order)
        world_r, world_p = {}, {}
        for i, j in enumerate(order):
            p = self.parents[j]
            if p < 0:
                world_r[j], world_p[j] = local_r[i], local_t[i]
            else:
                world_r[j] = world_r[p] @ local_r[i]
                world_p[j] = world_p[p] + (world_r[p] @ local_t[i][:, :, None])[..., 0]
        t = len(self.motion if frames is None else self.motion[frames])
        if not wanted:
            return np.zeros((t, 0, 3)), np.zeros((t, 0, 3, 3))
        return np.stack([world_p[j] for j in wanted], 1), np.stack([world_r[j] for j in wanted], 1)

    def end_site_positions(self, frames=None) -> np.ndarray:
        """World positions of the End Sites (T, E, 3), in `end_sites` order."""
        t = len(self.motion if frames is None else self.motion[frames])
        if not self.end_sites:
            return np.zeros((t, 0, 3))
        owners = [j for j, _ in self.end_sites]
        pos, rm = self.fk(frames, owners)
        off = np.stack([o for _, o in self.end_sites])
        return pos + (rm @ off[None, :, :, None])[..., 0]


# --- reading ------------------------------------------------------------------------------

def read_bvh(path: str | os.PathLike, *, max_bytes: int = MAX_BYTES, max_frames: int = MAX_FRAMES,
             max_joints: int = MAX_JOINTS) -> BVH:
    """Read a BVH file; any problem raises UDEError naming the file and line."""
    path = Path(path)
    if not path.is_file():
        raise UDEError(f"{path}: no such file")
    size = path.stat().st_size
    if size > max_bytes:
        raise UDEError(f"{path}: {size} bytes is more than the limit of {max_bytes} for a BVH file")
    try:
        data = path.read_bytes()
    except OSError as e:
        raise UDEError(f"{path}: cannot be read ({e.strerror or e})") from None
    return parse_bvh(data, name=path.name, max_frames=max_frames, max_joints=max_joints)


_MOTION_RE = re.compile(rb"^[ \t]*MOTION[ \t]*\r?$", re.MULTILINE | re.IGNORECASE)


def parse_bvh(data: bytes | str, name: str = "<bvh>", *, max_frames: int = MAX_FRAMES,
              max_joints: int = MAX_JOINTS) -> BVH:
    """Parse BVH text (bytes or str). `name` prefixes error messages."""
    if isinstance(data, str):
        data = data.encode("utf-8")
    if data.startswith(b"\xef\xbb\xbf"):
        data = data[3:]  # a UTF-8 byte order mark
    if b"\r" in data and b"\n" not in data:
        data = data.replace(b"\r", b"\n")  # classic Mac line ends
    m = _MOTION_RE.search(data)
    head_end = m.start() if m else len(data)
    if head_end > MAX_HEADER_BYTES:
        raise UDEError(f"{name}: no MOTION section in the first {MAX_HEADER_BYTES >> 20} MB (not a BVH file?)")
    header = data[:head_end].decode("utf-8", errors="replace")
    names, parents, offsets, channels, end_sites = _parse_hierarchy(header, name, max_joints, m is not None)
    motion_line = header.count("\n") + 1
    frame_time, motion = _parse_motion(data[m.end():], name, motion_line, sum(len(c) for c in channels),
                                       max_frames)
    return BVH(names, parents, np.array(offsets).reshape(-1, 3), channels, frame_time, motion, end_sites, name)


class _Tokens:
    """Header tokens with their line numbers; braces are tokens of their own."""

    def __init__(self, text: str, name: str):
        self.name = name
        self.items: list[tuple[str, int]] = []
        for lineno, line in enumerate(text.split("\n"), 1):
            for tok in line.replace("{", " { ").replace("}", " } ").split():
                self.items.append((tok, lineno))
        self.i = 0
        self.last_line = max(1, text.count("\n") + 1)

    def error(self, msg: str, line: int | None = None):
        if line is None:
            line = self.items[self.i][1] if self.i < len(self.items) else self.last_line
        raise UDEError(f"{self.name}:{line}: {msg}")

    def peek(self) -> str | None:
        return self.items[self.i][0] if self.i < len(self.items) else None

    def next(self, what: str) -> tuple[str, int]:
        if self.i >= len(self.items):
            self.error(f"file ends where {what} was expected")
        tok = self.items[self.i]
        self.i += 1
        return tok

    def expect(self, word: str):
        tok, line = self.next(f"'{word}'")
        if tok.upper() != word.upper():
            self.error(f"expected '{word}', found '{tok}'", line)

    def rest_of_line(self, line: int) -> str:
        """Tokens left on `line` before any brace, joined: joint names may contain spaces."""
        out = []
        while self.i < len(self.items) and self.items[self.i][1] == line and self.items[self.i][0] not in "{}":
            out.append(self.items[self.i][0])
            self.i += 1
        return " ".join(out)

    def number(self, what: str) -> float:
        tok, line = self.next(what)
        try:
            v = float(tok)
        except ValueError:
            self.error(f"expected {what}, found '{tok}'", line)
        if not np.isfinite(v):
            self.error(f"{what} is not finite ('{tok}')", line)
        return v


def _parse_hierarchy(text: str, name: str, max_joints: int, has_motion: bool):
    tk = _Tokens(text, name)
    tok, line = tk.next("'HIERARCHY'")
    if tok.upper() != "HIERARCHY":
        tk.error(f"not a BVH file: expected 'HIERARCHY', found '{tok[:40]}'", line)
    names, parents, offsets, channels, end_sites = [], [], [], [], []
    stack: list[int] = []  # joints whose braces are open
    while True:
        tok = tk.peek()
        if tok is None:
            if stack:
                tk.error(f"file ends inside joint '{names[stack[-1]]}' (missing '}}')")
            if not has_motion:
                tk.error("no MOTION section")
            break
        tok, line = tk.next("a joint")
        word = tok.upper()
        if word in ("ROOT", "JOINT"):
            if word == "JOINT" and not stack:
                tk.error("JOINT outside any ROOT", line)
            if word == "ROOT" and stack:
                tk.error("ROOT inside another joint", line)
            jname = tk.rest_of_line(line)
            if not jname:
                tk.error(f"{word} without a name", line)
            if len(names) >= max_joints:
                tk.error(f"more than {max_joints} joints", line)
            tk.expect("{")
            off, ch = _joint_body(tk)
            names.append(jname)
            parents.append(stack[-1] if stack else -1)
            offsets.append(off)
            channels.append(ch)
            stack.append(len(names) - 1)
        elif word == "END":
            if not stack:
                tk.error("End Site outside any joint", line)
            tk.rest_of_line(line)  # "Site"
            tk.expect("{")
            tk.expect("OFFSET")
            off = [tk.number("an OFFSET number") for _ in range(3)]
            tk.expect("}")
            end_sites.append((stack[-1], np.array(off)))
        elif tok == "}":
            if not stack:
                tk.error("'}' without a matching '{'", line)
            stack.pop()
        elif word in ("OFFSET", "CHANNELS"):
            tk.error(f"{tok} must come right after a joint's '{{'", line)
        else:
            tk.error(f"unexpected '{tok[:40]}' in HIERARCHY", line)
    if not names:
        tk.error("the HIERARCHY has no joints", 1)
    return names, parents, offsets, channels, end_sites


def _joint_body(tk: _Tokens):
    """OFFSET and CHANNELS of a joint, in either order, each once."""
    off, ch = None, None
    while tk.peek() is not None and tk.peek().upper() in ("OFFSET", "CHANNELS"):
        tok, ln = tk.next("OFFSET")
        if tok.upper() == "OFFSET":
            if off is not None:
                tk.error("second OFFSET in one joint", ln)
            off = [tk.number("an OFFSET number") for _ in range(3)]
        else:
            if ch is not None:
                tk.error("second CHANNELS in one joint", ln)
            count_tok, cl = tk.next("a channel count")
            if not re.fullmatch(r"[0-6]", count_tok):
                tk.error(f"channel count must be 0 to 6, found '{count_tok}'", cl)
            ch = []
            for _ in range(int(count_tok)):
                c, cl = tk.next("a channel name")
                canon = _CANONICAL.get(c.lower())
                if canon is None:
                    tk.error(f"unknown channel '{c}'", cl)
                if canon in ch:
                    tk.error(f"channel '{canon}' listed twice", cl)
                ch.append(canon)
    if off is None:
        tk.error("joint has no OFFSET")
    return off, tuple(ch or ())


def _parse_motion(data: bytes, name: str, line0: int, num_channels: int, max_frames: int):
    """Frames / Frame Time lines and the numbers. `line0` is the MOTION line's number."""
    pos, lineno = 0, line0
    if data.startswith(b"\n"):
        pos = 1  # the end of the MOTION line itself
    values = {}
    for key, pattern in (("frames", rb"frames\s*:?\s*(\S*)\s*"), ("frame time", rb"frame\s+time\s*:?\s*(\S*)\s*")):
        text = b""
        while pos < len(data) and not text:  # blank lines between header lines are tolerated
            end = data.find(b"\n", pos)
            end = len(data) if end < 0 else end
            text, pos, lineno = data[pos:end].strip(), end + 1, lineno + 1
        if not text:
            raise UDEError(f"{name}:{lineno}: file ends where '{key.title()}:' was expected")
        mt = re.fullmatch(pattern, text, re.IGNORECASE)
        if not mt or not mt.group(1):
            raise UDEError(f"{name}:{lineno}: expected '{key.title()}: <number>', found "
                           f"'{text[:40].decode('utf-8', 'replace')}'")
        values[key] = (mt.group(1).decode("utf-8", "replace"), lineno)
    frames_tok, frames_line = values["frames"]
    if not re.fullmatch(r"[0-9]+", frames_tok):
        raise UDEError(f"{name}:{frames_line}: frame count must be a whole number, found '{frames_tok[:40]}'")
    num_frames = int(frames_tok[:18])  # Python refuses to parse huge digit strings; these are too big anyway
    if len(frames_tok) > 18 or num_frames > max_frames:
        raise UDEError(f"{name}:{frames_line}: {frames_tok[:20]} frames is more than the limit of {max_frames}")
    ft_tok, ft_line = values["frame time"]
    try:
        frame_time = float(ft_tok)
    except ValueError:
        frame_time = float("nan")
    if not (np.isfinite(frame_time) and frame_time > 0):
        raise UDEError(f"{name}:{ft_line}: frame time must be a positive number, found '{ft_tok[:40]}'")
    if num_channels == 0:
        return frame_time, np.zeros((num_frames, 0))
    body = data[min(pos, len(data)):]
    first = lineno + 1  # line number of body's first line
    arr = np.zeros(0)
    if body.strip():  # np.fromstring returns [-1] for all-whitespace input
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            try:
                arr = np.fromstring(body, dtype=np.float64, sep=" ")
            except (DeprecationWarning, ValueError):
                arr = None  # a token that is not a number: found below
    ok = arr is not None and arr.size == num_frames * num_channels
    if ok and _simple_line_count(body) == num_frames:
        rows = None  # one frame per line, no blank lines: line of frame f is first + f
    else:
        lines = body.split(b"\n")
        rows = [i for i, ln in enumerate(lines) if ln.strip()]
        if not (ok and len(rows) == num_frames):
            _diagnose(lines, rows, first, name, num_channels, num_frames)
    motion = arr.reshape(num_frames, num_channels)
    bad = ~np.isfinite(motion)
    if bad.any():
        f = int(np.argwhere(bad)[0, 0])
        raise UDEError(f"{name}:{first + (f if rows is None else rows[f])}: NaN or infinite value in frame {f}")
    return frame_time, motion


def _simple_line_count(body: bytes) -> int:
    """Number of lines when no line is blank, else -1; cheap on big inputs."""
    end = len(body)
    while end > 0 and body[end - 1:end].isspace():
        end -= 1
    start = 0
    while start < end and body[start:start + 1].isspace():
        if body[start:start + 1] == b"\n":
            return -1  # a blank line first
        start += 1
    if body.find(b"\n\n", start, end) >= 0 or body.find(b"\n\r\n", start, end) >= 0:
        return -1
    return body.count(b"\n", start, end) + 1 if end > start else 0


def _diagnose(lines, rows, first, name, num_channels, num_frames) -> NoReturn:
    """Slow path: find the first bad frame line and say what is wrong with it. Called only
    when the numbers do not fit the header; always raises (its last line is an
    unconditional raise), so its caller needs no fallback."""
    for f, i in enumerate(rows):
        if f >= num_frames:
            raise UDEError(f"{name}:{first + i}: more frame lines than the {num_frames} declared")
        toks = lines[i].split()
        if len(toks) != num_channels:
            raise UDEError(f"{name}:{first + i}: expected {num_channels} numbers, found {len(toks)}")
        for t in toks:
            try:
                v = float(t)
            except ValueError:
                raise UDEError(f"{name}:{first + i}: '{t[:40].decode('utf-8', 'replace')}' is not a number") from None
            if not np.isfinite(v):
                raise UDEError(f"{name}:{first + i}: NaN or infinite value in frame {f}")
    end = first + (rows[-1] + 1 if rows else 0)
    if len(rows) >= num_frames:
        raise UDEError(f"{name}:{first}: the MOTION numbers could not be read")
    raise UDEError(f"{name}:{end}: file ends after {len(rows)} of {num_frames} frames (truncated?)")


# --- writing ------------------------------------------------------------------------------

def dfs_order(parents) -> list[int]:
    """Joints in the order a BVH file lists them (depth first, children in index order)."""
    kids: dict[int, list[int]] = {j: [] for j in range(-1, len(parents))}
    for j, p in enumerate(parents):
        kids[p].append(j)
    order, todo = [], list(reversed(kids[-1]))
    while todo:
        j = todo.pop()
        order.append(j)
        todo += reversed(kids[j])
    return order


def bvh_to_text(bvh: BVH, precision: int = 6) -> str:
    """The HIERARCHY and MOTION header lines (not the frame lines); `precision` decimals."""
    fmt = f"%.{precision}f"
    ends: dict[int, list[np.ndarray]] = {j: [] for j in range(bvh.num_joints)}
    for j, off in bvh.end_sites:
        ends[j].append(off)
    depth = [0] * bvh.num_joints
    for j, p in enumerate(bvh.parents):
        depth[j] = depth[p] + 1 if p >= 0 else 0
    out = ["HIERARCHY"]
    open_: list[int] = []

    def close_until(d):
        while open_ and depth[open_[-1]] >= d:
            out.append("\t" * depth[open_.pop()] + "}")

    def nums(v):
        return " ".join(fmt % x for x in v)

    for j in dfs_order(bvh.parents):
        close_until(depth[j])
        ind = "\t" * depth[j]
        out.append(f"{ind}{'ROOT' if bvh.parents[j] < 0 else 'JOINT'} {bvh.names[j]}")
        out.append(f"{ind}{{")
        out.append(f"{ind}\tOFFSET {nums(bvh.offsets[j])}")
        out.append(f"{ind}\tCHANNELS {len(bvh.channels[j])}" + "".join(" " + c for c in bvh.channels[j]))
        for off in ends[j]:
            out += [f"{ind}\tEnd Site", f"{ind}\t{{", f"{ind}\t\tOFFSET {nums(off)}", f"{ind}\t}}"]
        open_.append(j)
    close_until(0)
    out += ["MOTION", f"Frames: {bvh.num_frames}", f"Frame Time: {bvh.frame_time:.9g}"]
    return "\n".join(out) + "\n"


def write_bvh(path: str | os.PathLike, bvh: BVH, precision: int = 6) -> None:
    """Write `bvh` to `path` atomically. Joints are written depth first (the file order)."""
    if not isinstance(bvh, BVH):
        raise TypeError("write_bvh takes (path, bvh)")
    if not np.isfinite(bvh.motion).all() or not np.isfinite(bvh.offsets).all():
        raise UDEError(f"{path}: refusing to write NaN or infinite values")
    starts = bvh.channel_start()
    cols = [c for j in dfs_order(bvh.parents) for c in range(starts[j], starts[j] + len(bvh.channels[j]))]
    with atomic_output(path) as tmp:
        with open(tmp, "w", encoding="utf-8", newline="\n") as f:
            f.write(bvh_to_text(bvh, precision))
            if bvh.num_channels and bvh.num_frames:
                np.savetxt(f, bvh.motion[:, cols], fmt=f"%.{precision}f", delimiter=" ")
            elif bvh.num_frames:
                f.write("\n" * bvh.num_frames)
