"""BVH motion files: export of our clips, import of ours or of other skeletons via a mapping.

Export (`save`): the hierarchy is our humanoid, one BVH joint per body that has a joint
(pelvis root, torso, head, upper/lower arms, thighs, shins, feet; hands, the head top and
the toes are End Sites), z up, facing +x, metres. Every joint has the channels
`Xrotation Yrotation Zrotation`, which BVH applies in the listed order (R = Rx Ry Rz), the
same product as our three MuJoCo hinges, so the channels ARE the hinge angles (degrees);
knees and elbows write (0, angle, 0). The root adds `Xposition Yposition Zposition`.

Import (`load`): any BVH whose joints are mapped onto ours by a small YAML mapping file:

    up_axis: y            # the BVH world's up axis: x | y | z (our z)
    forward_axis: z       # the axis the character faces in its rest pose (our x)
    scale: 0.01           # BVH length unit -> metres
    root: Hips            # the BVH root joint (our pelvis)
    joints:               # our joint -> BVH joints whose local rotations are composed
      abdomen: [Spine, Spine1]
      right_shoulder: [RightShoulder, RightArm]
      ...                 # every one of our 12 joints must be listed
    rest_alignment:       # optional: our rest frame of a body in the BVH's rest frame,
      right_upper_arm: [x, -90]   # axis and degrees (T-pose arms: x -90 right, x 90 left)

The rotation of our joint = D_parent^T (C L C^T) D_child with C the axis change and D the
rest alignment (as for AMASS, teamhoi.motion.formats.amass); then the exact hinge
decomposition, on the branch inside the joint's range (`skeleton.joint_quat_to_dof_in_range`:
hips and shoulders bend past 90 degrees, where the principal branch would not give back the
angles our export wrote). The default mapping (no file) is our own export convention.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import yaml

from teamhoi import rotations as R
from teamhoi.motion import skeleton as S
from teamhoi.motion.clip import Clip, MotionError
from teamhoi.sim import humanoid_spec as H

_AXES = {"x": 0, "y": 1, "z": 2}
# End sites of our export (m, in the last body's frame).
_END_SITES = {
    "head": (0.0, 0.0, 0.27),
    "right_lower_arm": tuple(H.BODY_OFFSETS[H.BODY_NAMES.index("right_hand")]),
    "left_lower_arm": tuple(H.BODY_OFFSETS[H.BODY_NAMES.index("left_hand")]),
    "right_foot": (0.1335, 0.0, -0.05),
    "left_foot": (0.1335, 0.0, -0.05),
}
EXPORT_BODIES = tuple(b for b in H.BODY_NAMES if b not in ("right_hand", "left_hand"))


@dataclass
class BvhJoint:
    name: str
    parent: int
    offset: np.ndarray
    channels: list[str] = field(default_factory=list)


@dataclass
class BvhData:
    joints: list[BvhJoint]
    frame_time: float
    frames: np.ndarray  # (F, total channels)

    def index(self, name: str) -> int:
        for i, j in enumerate(self.joints):
            if j.name == name:
                return i
        raise KeyError(name)


# ---- parsing ---------------------------------------------------------------------------------


def parse(text: str, where: str = "<bvh>") -> BvhData:
    tokens = text.split()
    pos = 0

    def expect(word: str) -> None:
        nonlocal pos
        if pos >= len(tokens) or tokens[pos].upper() != word:
            got = tokens[pos] if pos < len(tokens) else "end of file"
            raise MotionError(f"{where}: BVH syntax: expected '{word}', got '{got}'")
        pos += 1

    def number() -> float:
        nonlocal pos
        try:
            v = float(tokens[pos])
        except (IndexError, ValueError) as e:
            raise MotionError(
                f"{where}: BVH syntax: expected a number, got '{tokens[pos] if pos < len(tokens) else 'EOF'}'"
            ) from e
        pos += 1
        return v

    joints: list[BvhJoint] = []
    expect("HIERARCHY")

    def parse_joint(parent: int) -> None:
        nonlocal pos
        name = tokens[pos]
        pos += 1
        expect("{")
        expect("OFFSET")
        offset = np.array([number(), number(), number()])
        idx = len(joints)
        joint = BvhJoint(name=name, parent=parent, offset=offset)
        joints.append(joint)
        if tokens[pos].upper() == "CHANNELS":
            pos += 1
            n = int(number())
            joint.channels = tokens[pos : pos + n]
            pos += n
        while tokens[pos] != "}":
            kind = tokens[pos].upper()
            if kind == "JOINT":
                pos += 1
                parse_joint(idx)
            elif kind == "END":
                pos += 2  # End Site
                expect("{")
                expect("OFFSET")
                number(), number(), number()
                expect("}")
            else:
                raise MotionError(f"{where}: BVH syntax: unexpected '{tokens[pos]}' in joint '{name}'")
        pos += 1

    if tokens[pos].upper() != "ROOT":
        raise MotionError(f"{where}: BVH syntax: expected 'ROOT'")
    pos += 1
    parse_joint(-1)
    expect("MOTION")
    expect("FRAMES:")
    n_frames = int(number())
    if tokens[pos].upper() != "FRAME" or tokens[pos + 1].upper() != "TIME:":
        raise MotionError(f"{where}: BVH syntax: expected 'Frame Time:'")
    pos += 2
    frame_time = number()
    n_ch = sum(len(j.channels) for j in joints)
    values = tokens[pos:]
    if n_frames <= 0:
        raise MotionError(f"{where}: clip has zero frames")
    if len(values) != n_frames * n_ch:
        raise MotionError(f"{where}: BVH has {len(values)} motion values, expected {n_frames} frames x {n_ch} channels")
    try:
        frames = np.array(values, dtype=np.float64).reshape(n_frames, n_ch)
    except ValueError as e:
        raise MotionError(f"{where}: BVH motion data is not numeric ({e})") from e
    if not np.all(np.isfinite(frames)):
        raise MotionError(f"{where}: BVH motion data contains NaN/inf")
    if not frame_time > 0:
        raise MotionError(f"{where}: Frame Time must be positive, got {frame_time}")
    return BvhData(joints=joints, frame_time=frame_time, frames=frames)


def _joint_rotations(data: BvhData) -> tuple[np.ndarray, np.ndarray]:
    """(F, J, 4) local rotations from the rotation channels in their order, and (F, 3) the
    root's position channels (zeros where absent)."""
    F = data.frames.shape[0]
    rots = R.quat_identity((F, len(data.joints)))
    root_pos = np.zeros((F, 3))
    col = 0
    for i, j in enumerate(data.joints):
        q = R.quat_identity((F,))
        for ch in j.channels:
            m = re.fullmatch(r"([XYZ])(position|rotation)", ch, flags=re.IGNORECASE)
            if m is None:
                raise MotionError(f"unknown BVH channel '{ch}' in joint '{j.name}'")
            axis = _AXES[m.group(1).lower()]
            v = data.frames[:, col]
            if m.group(2).lower() == "rotation":
                q = R.quat_mul(q, R.quat_about_axis(np.deg2rad(v), axis))
            elif i == 0:
                root_pos[:, axis] = v
            col += 1
        rots[:, i] = q
    return rots, root_pos


# ---- mapping ---------------------------------------------------------------------------------


@dataclass
class BvhMapping:
    up_axis: str = "z"
    forward_axis: str = "x"
    scale: float = 1.0
    root: str = "pelvis"
    joints: dict[str, list[str]] = field(default_factory=lambda: {j.name: [j.body] for j in H.JOINTS})
    rest_alignment: dict[str, tuple[str, float]] = field(default_factory=dict)

    def axis_change(self) -> np.ndarray:
        """C (3, 3): rows are our x, y, z axes written in BVH coordinates."""
        if self.up_axis not in _AXES or self.forward_axis not in _AXES or self.up_axis == self.forward_axis:
            raise MotionError(
                f"BVH mapping: up_axis/forward_axis must be two different of x, y, z, got {self.up_axis!r}, {self.forward_axis!r}"
            )
        ex = np.eye(3)[_AXES[self.forward_axis]]
        ez = np.eye(3)[_AXES[self.up_axis]]
        ey = np.cross(ez, ex)
        return np.stack((ex, ey, ez))

    def rest_quats(self) -> np.ndarray:
        d = R.quat_identity((H.NUM_BODIES,))
        for body, (axis, deg) in self.rest_alignment.items():
            if body not in H.BODY_NAMES:
                raise MotionError(f"BVH mapping: rest_alignment body '{body}' unknown; allowed: {list(H.BODY_NAMES)}")
            if axis not in _AXES:
                raise MotionError(f"BVH mapping: rest_alignment axis for '{body}' must be x, y or z, got {axis!r}")
            d[H.BODY_NAMES.index(body)] = R.quat_about_axis(np.array(np.deg2rad(float(deg))), _AXES[axis])
        return d


def read_mapping(path: str | Path) -> BvhMapping:

    path = Path(path)
    try:
        doc = yaml.safe_load(path.read_text())
    except (OSError, yaml.YAMLError) as e:
        raise MotionError(f"{path}: cannot read BVH mapping ({e})") from e
    if not isinstance(doc, dict):
        raise MotionError(f"{path}: BVH mapping must be a mapping with up_axis, forward_axis, scale, root, joints")
    allowed = {"up_axis", "forward_axis", "scale", "root", "joints", "rest_alignment"}
    unknown = set(doc) - allowed
    if unknown:
        raise MotionError(f"{path}: unknown keys {sorted(unknown)}; allowed: {sorted(allowed)}")
    joints = doc.get("joints")
    names = [j.name for j in H.JOINTS]
    if not isinstance(joints, dict) or set(joints) != set(names):
        got = sorted(joints) if isinstance(joints, dict) else joints
        raise MotionError(
            f"{path}: 'joints' must map every one of our joints {names} to a list of BVH joints, got {got}"
        )
    m = BvhMapping(
        up_axis=str(doc.get("up_axis", "y")),
        forward_axis=str(doc.get("forward_axis", "z")),
        scale=float(doc.get("scale", 1.0)),
        root=str(doc.get("root", "Hips")),
        joints={k: [str(x) for x in (v if isinstance(v, list) else [v])] for k, v in joints.items()},
        rest_alignment={k: (str(v[0]), float(v[1])) for k, v in (doc.get("rest_alignment") or {}).items()},
    )
    m.axis_change()
    return m


def load(path: str | Path, mapping: str | Path | BvhMapping | None = None) -> Clip:
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as e:
        raise MotionError(f"{path}: cannot read ({e})") from e
    data = parse(text, str(path))
    m = mapping if isinstance(mapping, BvhMapping) else (read_mapping(mapping) if mapping is not None else BvhMapping())
    try:
        rots, root_pos = _joint_rotations(data)
    except MotionError as e:
        raise MotionError(f"{path}: {e}") from e
    try:
        root_i = data.index(m.root)
        idx = {name: [data.index(b) for b in chain] for name, chain in m.joints.items()}
    except KeyError as e:
        names = [j.name for j in data.joints]
        raise MotionError(
            f"{path}: wrong skeleton: BVH joint {e} named by the mapping is not in the file (joints: {names})"
        ) from e
    if root_i != 0:
        raise MotionError(f"{path}: mapping root '{m.root}' is not the BVH root '{data.joints[0].name}'")
    C = m.axis_change()
    c_q = R.matrix_to_quat(C)
    D = m.rest_quats()
    F = data.frames.shape[0]
    conv = lambda q: R.quat_mul(R.quat_mul(c_q, q), R.quat_conjugate(c_q))  # noqa: E731  C L C^T
    root_quat = R.quat_mul(conv(rots[:, 0]), D[0])
    joint_quat = np.empty((F, S.NUM_JOINTS, 4))
    for j, spec in enumerate(H.JOINTS):
        q = R.quat_identity((F,))
        for bi in idx[spec.name]:
            q = R.quat_mul(q, rots[:, bi])
        b = S.JOINT_BODY_IDS[j]
        joint_quat[:, j] = R.quat_mul(R.quat_mul(R.quat_conjugate(D[H.BODY_PARENTS[b]]), conv(q)), D[b])
    S.warn_one_dof_residual(joint_quat, str(path))
    pos = (root_pos + data.joints[0].offset) @ C.T * m.scale
    fps = 1.0 / data.frame_time
    if abs(fps - round(fps)) < 1e-4 * fps:  # "Frame Time: 0.01666667" means 60 fps
        fps = float(round(fps))
    return Clip(
        fps=fps,
        root_pos=pos,
        root_quat=root_quat,
        dof_pos=S.joint_quat_to_dof_in_range(joint_quat),
        name=path.stem,
        source=str(path),
    )


# ---- export ----------------------------------------------------------------------------------


def save(clip: Clip, path: str | Path) -> None:
    """Write the clip as BVH in our convention (module doc); hinge angles are the channels."""
    lines = ["HIERARCHY"]
    children = {
        b: [c for c in EXPORT_BODIES if H.BODY_PARENTS[H.BODY_NAMES.index(c)] == H.BODY_NAMES.index(b)]
        for b in EXPORT_BODIES
    }

    def emit(body: str, depth: int) -> None:
        ind = "  " * depth
        off = H.BODY_OFFSETS[H.BODY_NAMES.index(body)]
        lines.append(f"{ind}{'ROOT' if depth == 0 else 'JOINT'} {body}")
        lines.append(f"{ind}{{")
        lines.append(f"{ind}  OFFSET {off[0]:.6f} {off[1]:.6f} {off[2]:.6f}")
        ch = (
            "CHANNELS 6 Xposition Yposition Zposition Xrotation Yrotation Zrotation"
            if depth == 0
            else "CHANNELS 3 Xrotation Yrotation Zrotation"
        )
        lines.append(f"{ind}  {ch}")
        for c in children[body]:
            emit(c, depth + 1)
        if body in _END_SITES:
            e = _END_SITES[body]
            lines.extend(
                [f"{ind}  End Site", f"{ind}  {{", f"{ind}    OFFSET {e[0]:.6f} {e[1]:.6f} {e[2]:.6f}", f"{ind}  }}"]
            )
        lines.append(f"{ind}}}")

    emit("pelvis", 0)
    T = clip.num_frames
    lines += ["MOTION", f"Frames: {T}", f"Frame Time: {1.0 / clip.fps:.8f}"]
    root_xyz = np.rad2deg(R.quat_to_hinge_xyz(clip.root_quat))
    dof_deg = np.rad2deg(clip.dof_pos)
    body_joint = {H.JOINTS[j].body: j for j in range(S.NUM_JOINTS)}
    order = []
    for body in _dfs_order(children):
        if body == "pelvis":
            continue
        j = body_joint[body]
        start = H.DOF_OFFSETS[j]
        order.append((j, start, H.JOINTS[j].num_dof))
    for t in range(T):
        vals = list(clip.root_pos[t]) + list(root_xyz[t])
        for _j, start, n in order:
            vals += list(dof_deg[t, start : start + 3]) if n == 3 else [0.0, dof_deg[t, start], 0.0]
        lines.append(" ".join(f"{v:.6f}" for v in vals))
    Path(path).write_text("\n".join(lines) + "\n")


def _dfs_order(children: dict[str, list[str]]) -> list[str]:
    out: list[str] = []

    def visit(b: str) -> None:
        out.append(b)
        for c in children[b]:
            visit(c)

    visit("pelvis")
    return out


def save_rollout(path: str | Path, fps: float, body_pos: np.ndarray, body_quat: np.ndarray) -> list[Path]:
    """A simulated team (body_pos (T, n, 15, 3), body_quat (T, n, 15, 4)) as one BVH per
    agent, `<stem>_agent<i>.bvh`; joint values are recovered from the relative body rotations."""
    path = Path(path)
    body_pos = np.asarray(body_pos, dtype=np.float64)
    body_quat = np.asarray(body_quat, dtype=np.float64)
    if body_pos.ndim != 4 or body_pos.shape[2:] != (H.NUM_BODIES, 3) or body_quat.shape != body_pos.shape[:3] + (4,):
        raise MotionError(
            f"{path}: rollout needs body_pos (T, n, 15, 3) and body_quat (T, n, 15, 4), got {body_pos.shape}, {body_quat.shape}"
        )
    out = []
    for i in range(body_pos.shape[1]):
        q = R.quat_normalize(body_quat[:, i])
        clip = Clip(
            fps=fps,
            root_pos=body_pos[:, i, 0],
            root_quat=q[:, 0],
            dof_pos=S.joint_quat_to_dof(S.joint_quat_from_body_quat(q)),
            name=f"{path.stem}_agent{i}",
        )
        p = path.with_name(f"{path.stem}_agent{i}.bvh")
        save(clip, p)
        out.append(p)
    return out


def save_rigid(
    path: str | Path,
    name: str,
    fps: float,
    pos: np.ndarray,
    quat: np.ndarray,
    end_site: tuple[float, float, float] = (0.1, 0.0, 0.0),
) -> None:
    """A rigid body's trajectory (pos (T, 3) world, quat (T, 4) xyzw) as a one-joint BVH in the
    convention of `save`: z up, metres, channels position + `Xrotation Yrotation Zrotation`
    (R = Rx Ry Rz, the hinge decomposition), so an animation tool can parent a mesh to it."""
    pos = np.asarray(pos, dtype=np.float64)
    rot = np.rad2deg(R.quat_to_hinge_xyz(np.asarray(quat, dtype=np.float64)))
    e = end_site
    lines = [
        "HIERARCHY",
        f"ROOT {name}",
        "{",
        "  OFFSET 0.000000 0.000000 0.000000",
        "  CHANNELS 6 Xposition Yposition Zposition Xrotation Yrotation Zrotation",
        "  End Site",
        "  {",
        f"    OFFSET {e[0]:.6f} {e[1]:.6f} {e[2]:.6f}",
        "  }",
        "}",
        "MOTION",
        f"Frames: {pos.shape[0]}",
        f"Frame Time: {1.0 / fps:.8f}",
    ]
    lines += [" ".join(f"{v:.6f}" for v in (*pos[t], *rot[t])) for t in range(pos.shape[0])]
    Path(path).write_text("\n".join(lines) + "\n")
