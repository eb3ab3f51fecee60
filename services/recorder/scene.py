"""What the Foxglove 3D panel draws, derived from the arm's URDF (curvvae.robot.gen3) and the recorded streams.

`ArmScene` reads the URDF once: each joint's origin (parent, child, xyz, rpy, axis) and each link's visual
primitives. From a RobotState's seven angles it gives every link's frame as ``foxglove.FrameTransforms``
(parent -> child, base_link the root); the geometry goes out once as a ``foxglove.SceneUpdate`` whose
entities are locked to the link frames, so the panel shows the arm and the fork moving without any URDF
set-up. The planned and executed fork-tip paths are SceneUpdate line strips in ``base_link``.
"""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET

import numpy as np

from curvvae.robot.gen3 import BASE_FRAME, JOINT_NAMES, TIP_FRAME, urdf

__all__ = ["ArmScene"]


def _floats(text: str | None, n: int = 3) -> tuple[float, ...]:
    return tuple(float(v) for v in text.split()) if text else (0.0,) * n


def _quat_xyzw(R: np.ndarray) -> tuple[float, float, float, float]:
    """Unit quaternion (x, y, z, w) of a rotation matrix (Shepperd's method)."""
    t = R[0, 0] + R[1, 1] + R[2, 2]
    if t > 0:
        s = math.sqrt(t + 1.0) * 2
        return ((R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s, 0.25 * s)
    i = int(np.argmax([R[0, 0], R[1, 1], R[2, 2]]))
    j, k = (i + 1) % 3, (i + 2) % 3
    s = math.sqrt(1.0 + R[i, i] - R[j, j] - R[k, k]) * 2
    q = [0.0, 0.0, 0.0]
    q[i] = 0.25 * s
    q[j] = (R[j, i] + R[i, j]) / s
    q[k] = (R[k, i] + R[i, k]) / s
    return (q[0], q[1], q[2], (R[k, j] - R[j, k]) / s)


def _rpy(r: float, p: float, y: float) -> np.ndarray:
    cr, sr, cp, sp, cy, sy = math.cos(r), math.sin(r), math.cos(p), math.sin(p), math.cos(y), math.sin(y)
    return np.array([[cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
                     [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
                     [-sp, cp * sr, cp * cr]])


def _axis_angle(axis: np.ndarray, a: float) -> np.ndarray:
    x, y, z = axis
    c, s, C = math.cos(a), math.sin(a), 1 - math.cos(a)
    return np.array([[c + x * x * C, x * y * C - z * s, x * z * C + y * s],
                     [y * x * C + z * s, c + y * y * C, y * z * C - x * s],
                     [z * x * C - y * s, z * y * C + x * s, c + z * z * C]])


class ArmScene:
    def __init__(self, urdf_text: str | None = None) -> None:
        self.urdf = urdf_text if urdf_text is not None else urdf()
        root = ET.fromstring(self.urdf)
        colors = {m.get("name"): _floats(m.find("color").get("rgba"), 4)
                  for m in root.findall("material") if m.find("color") is not None}
        self.joints = []  # (name, parent, child, xyz, R_origin, axis or None for fixed)
        for j in root.findall("joint"):
            origin = j.find("origin")
            xyz = _floats(origin.get("xyz") if origin is not None else None)
            rpy = _floats(origin.get("rpy") if origin is not None else None)
            axis = None
            if j.get("type") in ("revolute", "continuous"):
                a = j.find("axis")
                axis = np.asarray(_floats(a.get("xyz") if a is not None else "1 0 0"), dtype=np.float64)
            self.joints.append((j.get("name"), j.find("parent").get("link"), j.find("child").get("link"),
                                np.asarray(xyz), _rpy(*rpy), axis))
        self._index = {name: JOINT_NAMES.index(name) for name, *_rest in self.joints if name in JOINT_NAMES}
        self.visuals = []  # (link, kind, size or (radius, length), xyz, R, rgba)
        for link in root.findall("link"):
            for v in link.findall("visual"):
                origin = v.find("origin")
                xyz = _floats(origin.get("xyz") if origin is not None else None)
                R = _rpy(*_floats(origin.get("rpy") if origin is not None else None))
                mat = v.find("material")
                rgba = colors.get(mat.get("name") if mat is not None else None, (0.7, 0.7, 0.7, 1.0))
                geo = v.find("geometry")
                if geo.find("box") is not None:
                    self.visuals.append((link.get("name"), "cube", _floats(geo.find("box").get("size")), xyz, R, rgba))
                elif geo.find("cylinder") is not None:
                    c = geo.find("cylinder")
                    self.visuals.append((link.get("name"), "cylinder", (float(c.get("radius")), float(c.get("length"))),
                                         xyz, R, rgba))

    def transforms(self, q_rad, stamp_ns: int) -> bytes:
        """foxglove.FrameTransforms of every joint at these seven angles, encoded."""
        import foxglove.messages as fm

        ts = fm.Timestamp(sec=stamp_ns // 1_000_000_000, nsec=stamp_ns % 1_000_000_000)
        out = []
        for name, parent, child, xyz, R0, axis in self.joints:
            R = R0 if axis is None else R0 @ _axis_angle(axis, float(q_rad[self._index[name]]))
            x, y, z, w = _quat_xyzw(R)
            out.append(fm.FrameTransform(timestamp=ts, parent_frame_id=parent, child_frame_id=child,
                                         translation=fm.Vector3(x=float(xyz[0]), y=float(xyz[1]), z=float(xyz[2])),
                                         rotation=fm.Quaternion(x=x, y=y, z=z, w=w)))
        return fm.FrameTransforms(transforms=out).encode()

    def geometry(self, stamp_ns: int) -> bytes:
        """foxglove.SceneUpdate: the arm, gripper and fork primitives, each locked to its link's frame."""
        import foxglove.messages as fm

        ts = fm.Timestamp(sec=stamp_ns // 1_000_000_000, nsec=stamp_ns % 1_000_000_000)
        entities = []
        for i, (link, kind, size, xyz, R, rgba) in enumerate(self.visuals):
            x, y, z, w = _quat_xyzw(R)
            pose = fm.Pose(position=fm.Vector3(x=xyz[0], y=xyz[1], z=xyz[2]), orientation=fm.Quaternion(x=x, y=y, z=z, w=w))
            color = fm.Color(r=rgba[0], g=rgba[1], b=rgba[2], a=rgba[3])
            if kind == "cube":
                prim = {"cubes": [fm.CubePrimitive(pose=pose, size=fm.Vector3(x=size[0], y=size[1], z=size[2]),
                                                   color=color)]}
            else:
                d = 2 * size[0]
                prim = {"cylinders": [fm.CylinderPrimitive(pose=pose, size=fm.Vector3(x=d, y=d, z=size[1]),
                                                           bottom_scale=1.0, top_scale=1.0, color=color)]}
            entities.append(fm.SceneEntity(timestamp=ts, frame_id=link, id=f"arm/{link}/{i}", frame_locked=True,
                                           **prim))
        return fm.SceneUpdate(entities=entities).encode()

    @staticmethod
    def path(name: str, points_m, stamp_ns: int, rgba: tuple[float, float, float, float]) -> bytes:
        """foxglove.SceneUpdate: one fork-tip path as a line strip in the base frame."""
        import foxglove.messages as fm

        ts = fm.Timestamp(sec=stamp_ns // 1_000_000_000, nsec=stamp_ns % 1_000_000_000)
        pts = [fm.Point3(x=float(p[0]), y=float(p[1]), z=float(p[2])) for p in points_m]
        line = fm.LinePrimitive(type=fm.LinePrimitiveLineType.LineStrip, thickness=0.004, scale_invariant=False,
                                points=pts, color=fm.Color(r=rgba[0], g=rgba[1], b=rgba[2], a=rgba[3]))
        return fm.SceneUpdate(entities=[fm.SceneEntity(timestamp=ts, frame_id=BASE_FRAME, id=name, lines=[line])]).encode()


TIP = TIP_FRAME
