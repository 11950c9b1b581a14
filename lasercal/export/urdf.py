"""URDF / xacro export of a calibration, and merging it into an existing URDF.

Generated tree (all names from :mod:`lasercal.export`)::

    body_frame ─ <cam>_joint (fixed, origin T_body_link) ─ <cam>_link
               ─ <cam>_optical_joint (fixed, rpy -pi/2 0 -pi/2) ─ frame
    body_frame ─ <ptu>_pan_joint (revolute, axis 0 0 1, origin T_body_pan) ─ <ptu>_pan_link
               ─ <ptu>_tilt_joint (revolute, axis 0 1 0, origin T_pan_tilt) ─ <ptu>_tilt_link
               ─ <cam>_joint (fixed, origin T_tilt_cam @ inv(T_link_optical)) ─ <cam>_link ─ ... ─ frame

URDF gives ``T_parent_child = origin @ Rot(axis, q)``, so at joint positions (pan, tilt) = the angles as the unit
reports them the tree gives exactly ``T_body_pan @ Rz(pan) @ T_pan_tilt @ Ry(tilt) @ T_tilt_cam``.

Merging (:func:`merge_into_urdf`) changes only the ``xyz`` / ``rpy`` attribute values of the ``<origin>`` of the
calibrated joints (or inserts the attribute / tag where it is missing); every other byte of the file is kept. The
joints are found from the tree: the path from the body frame to the camera's optical frame (a link named as in the
calibration). On a fixed camera's path the calibrated joint is the one whose child is the optical frame, or its
parent joint when that one is only the standard link -> optical rotation (``--joint CAMERA=NAME`` chooses). On a
pan-tilt camera's path the two moving joints are pan then tilt, with whatever axes the file gives (real heads differ:
the FLIR PTU-D46 description turns frames by -pi/2 and tilts about 0 -1 0): the new origins absorb the axes so that
the file's joints at the unit's reported angles give the calibrated chain, and they are chosen among the equivalent
solutions (a turn about / slide along each joint axis is unobservable) as the closest to the file's old origins, so
meshes on the pan and tilt links keep their place. Joint positions are the angles as the unit reports them; a
``<calibration>`` tag is left as it is.
"""

from __future__ import annotations

import re
import xml.parsers.expat
from dataclasses import dataclass, field
from html import escape

import numpy as np
from scipy.spatial.transform import Rotation

from ..errors import InputError
from ..geometry.pose import R_from_rpy, T_from_R_t, invert, rpy_from_R
from . import (RPY_LINK_OPTICAL, T_LINK_OPTICAL, camera_link, nums, pan_link, select_cameras, tilt_link,
               use_camera_link)

XACRO_NS = "http://www.ros.org/wiki/xacro"
DEFAULT_PAN_LIMITS = (-np.pi, np.pi)
DEFAULT_TILT_LIMITS = (-np.pi / 2, np.pi / 2)
CHECK_TOL = 1e-9


@dataclass(frozen=True)
class JointLimits:
    """``<limit>`` of a revolute joint: radians, N m, rad/s."""

    lower: float
    upper: float
    effort: float = 10.0
    velocity: float = 1.0


@dataclass
class _Origin:
    """One joint origin of the generated file: the transform and its xacro property stem."""

    T: np.ndarray
    stem: str


def xyz_rpy_text(T) -> tuple[str, str]:
    """(4, 4) -> URDF ``xyz``, ``rpy`` attribute values (shortest round-trip floats)."""
    T = np.asarray(T, dtype=np.float64)
    return nums(T[:3, 3]), nums(rpy_from_R(T[:3, :3]))


def _T_body_link(T_body_cam) -> np.ndarray:
    return np.asarray(T_body_cam, dtype=np.float64) @ invert(T_LINK_OPTICAL)


# --- generation ------------------------------------------------------------------------------------------------------

def urdf_from_calibration(cal, *, cameras=None, camera_links: bool = True, xacro: bool = False,
                          pan_limits: JointLimits | None = None, tilt_limits: JointLimits | None = None,
                          header_lines=()) -> str:
    """The URDF (or xacro) text of the calibrated cameras in ``cal``'s body frame.

    cameras : names to include (default all); a pan-tilt camera brings its pan and tilt joints.
    camera_links : add the body-aligned ``<camera>_link`` above each optical frame (see :mod:`lasercal.export`).
    xacro : write ``xacro:property`` values (``<joint>_xyz``, ``<joint>_rpy``, limits) and ``${pi/2}``.
    """
    names = select_cameras(cal, cameras)
    pan_limits = pan_limits or JointLimits(*DEFAULT_PAN_LIMITS)
    tilt_limits = tilt_limits or JointLimits(*DEFAULT_TILT_LIMITS)
    links = [cal.body_frame]
    joints = []  # (name, type, parent, child, origin _Origin | "optical", axis, limits, limit stem)
    for cam in names:
        res = cal.cameras[cam]
        with_link = use_camera_link(cal, cam, camera_links)
        if res.mount == "body":
            parent, T_parent_cam = cal.body_frame, res.T_body_cam
        else:
            ptu = res.mount
            chain = cal.pan_tilts[ptu]
            links += [pan_link(ptu), tilt_link(ptu)]
            joints.append((f"{ptu}_pan_joint", "revolute", cal.body_frame, pan_link(ptu),
                           _Origin(chain.T_body_pan, f"{ptu}_pan_joint"), (0, 0, 1), pan_limits, f"{ptu}_pan"))
            joints.append((f"{ptu}_tilt_joint", "revolute", pan_link(ptu), tilt_link(ptu),
                           _Origin(chain.T_pan_tilt, f"{ptu}_tilt_joint"), (0, 1, 0), tilt_limits, f"{ptu}_tilt"))
            parent, T_parent_cam = tilt_link(ptu), chain.T_tilt_cam
        if with_link:
            links += [camera_link(cam), res.frame]
            joints.append((f"{cam}_joint", "fixed", parent, camera_link(cam),
                           _Origin(_T_body_link(T_parent_cam), f"{cam}_joint"), None, None, None))
            joints.append((f"{cam}_optical_joint", "fixed", camera_link(cam), res.frame, "optical", None, None, None))
        else:
            links.append(res.frame)
            joints.append((f"{cam}_joint", "fixed", parent, res.frame,
                           _Origin(np.asarray(T_parent_cam, dtype=np.float64), f"{cam}_joint"), None, None, None))

    out = ['<?xml version="1.0"?>']
    out += [f"<!-- {escape(line.replace('--', '- -'))} -->" for line in header_lines]
    out.append("<!-- Calibrated camera frames (lasercal). Pan-tilt joint positions are the angles as the unit "
               "reports them (radians). -->")
    ns = f' xmlns:xacro="{XACRO_NS}"' if xacro else ""
    out.append(f'<robot name="{escape(cal.robot)}"{ns}>')
    if xacro:
        for _name, _, _, _, origin, _, limits, lstem in joints:
            if isinstance(origin, _Origin):
                xyz, rpy = xyz_rpy_text(origin.T)
                out.append(f'  <xacro:property name="{origin.stem}_xyz" value="{xyz}"/>')
                out.append(f'  <xacro:property name="{origin.stem}_rpy" value="{rpy}"/>')
            if limits is not None:
                for k in ("lower", "upper", "effort", "velocity"):
                    out.append(f'  <xacro:property name="{lstem}_{k}" value="{nums([getattr(limits, k)])}"/>')
    for link in links:
        out.append(f'  <link name="{escape(link)}"/>')
    for name, jtype, parent, child, origin, axis, limits, lstem in joints:
        out.append(f'  <joint name="{escape(name)}" type="{jtype}">')
        out.append(f'    <parent link="{escape(parent)}"/>')
        out.append(f'    <child link="{escape(child)}"/>')
        if origin == "optical":
            rpy = "${-pi/2} 0 ${-pi/2}" if xacro else nums(RPY_LINK_OPTICAL)
            out.append(f'    <origin xyz="0 0 0" rpy="{rpy}"/>')
        elif xacro:
            out.append(f'    <origin xyz="${{{origin.stem}_xyz}}" rpy="${{{origin.stem}_rpy}}"/>')
        else:
            xyz, rpy = xyz_rpy_text(origin.T)
            out.append(f'    <origin xyz="{xyz}" rpy="{rpy}"/>')
        if axis is not None:
            out.append(f'    <axis xyz="{nums(axis)}"/>')
        if limits is not None:
            if xacro:
                vals = {k: f"${{{lstem}_{k}}}" for k in ("lower", "upper", "effort", "velocity")}
            else:
                vals = {k: nums([getattr(limits, k)]) for k in ("lower", "upper", "effort", "velocity")}
            out.append('    <limit lower="{lower}" upper="{upper}" effort="{effort}" velocity="{velocity}"/>'
                       .format(**vals))
        out.append("  </joint>")
    out.append("</robot>")
    text = "\n".join(out) + "\n"
    if not xacro:
        check_urdf_against_calibration(text, cal, names)
    return text


# --- reading a URDF (kinematics and byte positions) -----------------------------------------------------------------

@dataclass
class UrdfJoint:
    """One top-level ``<joint>``: kinematics as the file gives them, and where its tags are (byte offsets)."""

    name: str
    type: str
    parent: str | None = None
    child: str | None = None
    xyz: str | None = None  # attribute texts as written (None: absent)
    rpy: str | None = None
    axis_text: str | None = None
    start_tag: tuple[int, int] = (0, 0)  # [begin, end) of <joint ...>
    origin_tag: tuple[int, int] | None = None  # [begin, end) of <origin ...> or <origin .../>
    first_child_at: int | None = None  # byte offset of the first child element's '<'
    has_calibration_tag: bool = False

    def T_origin(self, path=None) -> np.ndarray:
        """(4, 4) ``<origin>`` of the joint (zero when absent). Raises InputError for unreadable values."""
        xyz = _floats(self.xyz, 3, path, f"joint '{self.name}' origin xyz")
        rpy = _floats(self.rpy, 3, path, f"joint '{self.name}' origin rpy")
        return T_from_R_t(R_from_rpy(rpy), xyz)

    def axis(self, path=None) -> np.ndarray:
        """(3,) unit joint axis (URDF default 1 0 0)."""
        a = _floats(self.axis_text if self.axis_text is not None else "1 0 0", 3, path,
                    f"joint '{self.name}' axis xyz")
        n = np.linalg.norm(a)
        if abs(n - 1.0) > 1e-6:
            raise InputError(f"axis of joint '{self.name}' is {self.axis_text!r}, not a unit vector", path=path,
                             fix="give a unit axis (e.g. 0 0 1)")
        return a / n


def _floats(text, n, path, what) -> np.ndarray:
    if text is None:
        return np.zeros(n)
    try:
        v = np.array([float(s) for s in text.split()])
    except ValueError:
        hint = " (a xacro expression: run xacro first, or export --format xacro)" if "$" in text else ""
        raise InputError(f"{what} is {text!r}, not {n} numbers{hint}", path=path,
                         fix="merge into a plain URDF with numeric origins") from None
    if v.shape != (n,):
        raise InputError(f"{what} is {text!r}, not {n} numbers", path=path, fix=f"give {n} numbers")
    return v


def _start_tag_end(data: bytes, begin: int) -> int:
    """Offset just past the '>' of the tag starting at ``begin``, skipping quoted attribute values."""
    quote = None
    i = begin
    while i < len(data):
        c = data[i:i + 1]
        if quote:
            if c == quote:
                quote = None
        elif c in (b'"', b"'"):
            quote = c
        elif c == b">":
            return i + 1
        i += 1
    raise ValueError("unterminated tag")


def read_urdf(data: bytes, path=None) -> tuple[dict[str, UrdfJoint], set[str]]:
    """Joints (top level, by name) and link names of a URDF given as bytes, with byte offsets of their tags."""
    parser = xml.parsers.expat.ParserCreate()
    joints: dict[str, UrdfJoint] = {}
    links: set[str] = set()
    stack: list[str] = []
    current: list[UrdfJoint | None] = [None]

    def start(tag, attrs):
        at = parser.CurrentByteIndex
        depth = len(stack)
        stack.append(tag)
        if depth == 1 and tag == "link" and "name" in attrs:
            links.add(attrs["name"])
        if depth == 1 and tag == "joint":
            name = attrs.get("name")
            if name is None:
                raise InputError(f"a <joint> at byte {at} has no name", path=path, fix="name every joint")
            j = UrdfJoint(name=name, type=attrs.get("type", ""), start_tag=(at, _start_tag_end(data, at)))
            if name in joints:
                raise InputError(f"joint '{name}' is defined twice", path=path, fix="give joints unique names")
            joints[name] = j
            current[0] = j
        elif depth == 2 and current[0] is not None and stack[1] == "joint":
            j = current[0]
            if j.first_child_at is None:
                j.first_child_at = at
            if tag == "parent":
                j.parent = attrs.get("link")
            elif tag == "child":
                j.child = attrs.get("link")
            elif tag == "origin":
                if j.origin_tag is not None:
                    raise InputError(f"joint '{j.name}' has two <origin> tags", path=path, fix="keep one")
                j.origin_tag = (at, _start_tag_end(data, at))
                j.xyz, j.rpy = attrs.get("xyz"), attrs.get("rpy")
            elif tag == "axis":
                j.axis_text = attrs.get("xyz")
            elif tag == "calibration":
                j.has_calibration_tag = True

    def end(tag):
        stack.pop()
        if len(stack) == 1 and tag == "joint":
            current[0] = None

    parser.StartElementHandler = start
    parser.EndElementHandler = end
    try:
        parser.Parse(data, True)
    except xml.parsers.expat.ExpatError as e:
        raise InputError(f"not well-formed XML: {xml.parsers.expat.ErrorString(e.code)} at line {e.lineno}, "
                         f"column {e.offset + 1}", path=path, fix="fix the XML at that line") from None
    return joints, links


class UrdfTree:
    """Kinematic tree of a URDF: path from a link up to the body frame, and transforms along it."""

    def __init__(self, joints: dict[str, UrdfJoint], links: set[str], path=None):
        self.joints, self.links, self.path = joints, links, path
        self.joint_of_child: dict[str, UrdfJoint] = {}
        for j in joints.values():
            if j.child is None or j.parent is None:
                raise InputError(f"joint '{j.name}' lacks <parent link> or <child link>", path=path,
                                 fix="give both")
            if j.child in self.joint_of_child:
                raise InputError(f"link '{j.child}' is the child of two joints ('{self.joint_of_child[j.child].name}'"
                                 f" and '{j.name}')", path=path, fix="a URDF link has one parent")
            self.joint_of_child[j.child] = j

    def path_to(self, body: str, link: str, what: str) -> list[UrdfJoint]:
        """Joints from ``body`` down to ``link`` (first joint's parent is ``body``)."""
        if body not in self.links:
            raise InputError(f"has no link '{body}' (the calibration's body frame)", path=self.path,
                             fix="merge into the robot's URDF whose base link is the calibration's body_frame")
        if link not in self.links:
            raise InputError(f"has no link '{link}' ({what}), so no joint to calibrate", path=self.path,
                             fix=f"add the link '{link}' and a fixed joint to it from its mount, or export a new "
                                 "URDF with --format urdf")
        out, at, seen = [], link, set()
        while at != body:
            j = self.joint_of_child.get(at)
            if j is None or at in seen:
                raise InputError(f"link '{link}' ({what}) is not below the body frame '{body}'", path=self.path,
                                 fix=f"connect it to '{body}' through joints")
            seen.add(at)
            out.append(j)
            at = j.parent
        return out[::-1]

    def fixed_product(self, joints: list[UrdfJoint]) -> np.ndarray:
        """Product of the origins of fixed joints (identity for an empty list)."""
        T = np.eye(4)
        for j in joints:
            T = T @ j.T_origin(self.path)
        return T


def _joint_rotation(axis, q) -> np.ndarray:
    return T_from_R_t(Rotation.from_rotvec(np.asarray(axis) * q).as_matrix(), np.zeros(3))


def tree_T_body_link(tree: UrdfTree, body: str, link: str, positions: dict[str, float]) -> np.ndarray:
    """(4, 4) pose of ``link`` in ``body`` with the given joint positions (radians; missing = 0)."""
    T = np.eye(4)
    for j in tree.path_to(body, link, "evaluated link"):
        T = T @ j.T_origin(tree.path)
        if j.type in ("revolute", "continuous"):
            T = T @ _joint_rotation(j.axis(tree.path), positions.get(j.name, 0.0))
        elif j.type != "fixed":
            raise InputError(f"joint '{j.name}' is of type '{j.type}'", path=tree.path,
                             fix="lasercal evaluates fixed, revolute and continuous joints only")
    return T


def check_urdf_against_calibration(text, cal, cameras, path=None,
                                   angles=((0.0, 0.0), (0.7, -0.4), (-2.1, 1.1))) -> None:
    """Evaluate the URDF's (str or bytes) chains and compare with the calibration; a mismatch is a bug
    (RuntimeError)."""
    joints, links = read_urdf(text.encode("utf-8") if isinstance(text, str) else text, path)
    tree = UrdfTree(joints, links, path)
    for cam in cameras:
        res = cal.cameras[cam]
        path = tree.path_to(cal.body_frame, res.frame, f"camera {cam}")
        moving = [j for j in path if j.type in ("revolute", "continuous")]
        for pan, tilt in (angles if moving else angles[:1]):
            q = {moving[0].name: pan, moving[1].name: tilt} if moving else {}
            err = np.abs(tree_T_body_link(tree, cal.body_frame, res.frame, q) - cal.T_body_cam(cam, pan, tilt)).max()
            if err > CHECK_TOL:
                raise RuntimeError(f"URDF differs from the calibration by {err:.3g} for camera {cam} at "
                                   f"pan {pan}, tilt {tilt}")


# --- merging ---------------------------------------------------------------------------------------------------------

def _is_optical_rotation(T) -> bool:
    return np.abs(T[:3, 3]).max() < 1e-9 and np.abs(T[:3, :3] - T_LINK_OPTICAL[:3, :3]).max() < 1e-6


def _pick_fixed_joint(segment: list[UrdfJoint], cam: str, override: str | None, path) -> int:
    """Index in ``segment`` (fixed joints ending at the optical frame) of the joint to calibrate."""
    if override is not None:
        for i, j in enumerate(segment):
            if j.name == override:
                return i
        raise InputError(f"joint '{override}' (--joint {cam}={override}) is not a fixed joint on the path to "
                         f"camera {cam}'s frame; candidates: {', '.join(j.name for j in segment) or 'none'}",
                         path=path, fix="name one of the candidates")
    if not segment:
        return -1
    i = len(segment) - 1
    try:
        optical = _is_optical_rotation(segment[i].T_origin(path))
    except InputError:
        optical = False
    if optical and i > 0:
        i -= 1
    return i


def _screw_gauge(old: np.ndarray | None, axis: int, make) -> np.ndarray:
    """Among ``make(G)`` with ``G`` a turn about / slide along coordinate ``axis`` (which the next joint's rotation
    about that axis commutes with), the ``G`` bringing ``make(G)`` closest to the old origin ``old`` (4, 4)."""
    if old is None:
        return np.eye(4)
    e = np.zeros(3)
    e[axis] = 1.0
    # rotation: maximise trace(old_R^T make(Rot(e, a))_R); make() is affine in the gauge, sample it at 3 angles
    f = [np.trace(old[:3, :3].T @ make(_joint_rotation(e, a))[:3, :3]) for a in (0.0, np.pi / 2, np.pi)]
    # trace(...) = c0 + c1 cos a + c2 sin a
    c0 = (f[0] + f[2]) / 2
    c1, c2 = f[0] - c0, f[1] - c0
    a = np.arctan2(c2, c1)
    G = _joint_rotation(e, a)
    # translation: make(G @ Trans(e d)) translation is affine in d; least squares against old
    t0 = make(G)[:3, 3]
    slide = np.eye(4)
    slide[:3, 3] = e
    u = make(G @ slide)[:3, 3] - t0
    d = float(u @ (old[:3, 3] - t0) / (u @ u)) if u @ u > 1e-18 else 0.0
    slide[:3, 3] = e * d
    return G @ slide


def _axis_frame(axis, canonical: int) -> np.ndarray:
    """(4, 4) rotation M with ``M @ e_canonical = axis`` (smallest such rotation; a half turn about the next axis
    when ``axis`` is opposite)."""
    e = np.zeros(3)
    e[canonical] = 1.0
    a = np.asarray(axis, dtype=np.float64)
    c = float(e @ a)
    if c < -1 + 1e-12:
        other = np.zeros(3)
        other[(canonical + 1) % 3] = 1.0
        R = Rotation.from_rotvec(np.pi * other).as_matrix()
    else:
        v = np.cross(e, a)
        s = np.linalg.norm(v)
        R = np.eye(3) if s < 1e-15 else Rotation.from_rotvec(v / s * np.arctan2(s, c)).as_matrix()
    return T_from_R_t(R, np.zeros(3))


@dataclass
class MergeReport:
    """What a merge changed: ``changes`` is ``[(joint, T_old (4, 4) or None if unreadable, T_new (4, 4))]``;
    ``notes`` are warnings for the user."""

    changes: list = field(default_factory=list)
    notes: list = field(default_factory=list)


def merge_into_urdf(data: bytes, cal, *, cameras=None, joint_names: dict[str, str] | None = None,
                    path=None) -> tuple[bytes, MergeReport]:
    """Write the calibrated origins into an existing URDF (bytes in, bytes out; everything else byte-for-byte).

    joint_names : ``{camera: joint}`` chooses the fixed joint that carries a camera's calibration.
    Raises :class:`InputError` naming the missing link or joint and the fix, or a pan-tilt path that is not two
    revolute joints.
    """
    joint_names = dict(joint_names or {})
    names = select_cameras(cal, cameras, path)
    for cam in joint_names:
        if cam not in names:
            raise InputError(f"--joint names camera '{cam}' which is not exported", path=path, key="--joint",
                             fix=f"use one of: {', '.join(names)}")
    joints, links = read_urdf(data, path)
    tree = UrdfTree(joints, links, path)
    new_origins: dict[str, np.ndarray] = {}
    report = MergeReport()

    def old_T(j):
        try:
            return j.T_origin(path)
        except InputError:
            return None

    for cam in names:
        res = cal.cameras[cam]
        where = f"camera {cam}'s optical frame"
        p = tree.path_to(cal.body_frame, res.frame, where)
        moving = [i for i, j in enumerate(p) if j.type != "fixed"]
        bad = [p[i] for i in moving if p[i].type not in ("revolute", "continuous")]
        if bad:
            raise InputError(f"joint '{bad[0].name}' on the path to {where} is '{bad[0].type}'", path=path,
                             fix="lasercal calibrates fixed cameras and pan-tilt (two revolute joints) chains only")
        if res.mount == "body":
            if moving:
                raise InputError(f"camera {cam} is fixed to the body in the calibration, but the path from "
                                 f"'{cal.body_frame}' to '{res.frame}' has moving joint(s) "
                                 f"{', '.join(p[i].name for i in moving)}", path=path,
                                 fix="attach the camera's link to the body with fixed joints")
            k = _pick_fixed_joint(p, cam, joint_names.get(cam), path)
            T_before, T_after = tree.fixed_product(p[:k]), tree.fixed_product(p[k + 1:])
            new_origins[p[k].name] = invert(T_before) @ res.T_body_cam @ invert(T_after)
            continue
        if len(moving) != 2:
            raise InputError(f"camera {cam} is on pan-tilt '{res.mount}' but the path from '{cal.body_frame}' to "
                             f"'{res.frame}' has {len(moving)} moving joint(s) "
                             f"({', '.join(p[i].name for i in moving) or 'none'}), expected pan then tilt", path=path,
                             fix="describe the head as two revolute joints (pan, then tilt) above the camera")
        ip, it = moving
        jp, jt = p[ip], p[it]
        chain = cal.pan_tilts[res.mount]
        M_p, M_t = _axis_frame(jp.axis(path), 2), _axis_frame(jt.axis(path), 1)
        # Rot(axis_p, q) = M_p Rz(q) M_p^T, Rot(axis_t, q) = M_t Ry(q) M_t^T, so with gauges G_p (about/along z of
        # the pan frame) and G_t (y of the tilt frame) the file reproduces the chain when
        #   A O_pan M_p = T_body_pan G_p,  M_p^T B O_tilt M_t = G_p^-1 T_pan_tilt G_t,
        #   M_t^T C1 O_cam C2 = G_t^-1 T_tilt_cam
        A, B = tree.fixed_product(p[:ip]), tree.fixed_product(p[ip + 1:it])
        tail = p[it + 1:]
        k = _pick_fixed_joint(tail, cam, joint_names.get(cam), path)
        if k < 0:
            raise InputError(f"the tilt joint '{jt.name}' of camera {cam} has the optical frame '{res.frame}' as its "
                             "child, so there is no fixed joint to carry T_tilt_cam", path=path,
                             fix=f"add a link between them: tilt link -> fixed joint -> '{res.frame}'")
        C1, C2 = tree.fixed_product(tail[:k]), tree.fixed_product(tail[k + 1:])

        def O_pan(G_p):
            return invert(A) @ chain.T_body_pan @ G_p @ M_p.T

        G_p = _screw_gauge(old_T(jp), 2, O_pan)

        def O_tilt(G_t):
            return invert(B) @ M_p @ invert(G_p) @ chain.T_pan_tilt @ G_t @ M_t.T

        G_t = _screw_gauge(old_T(jt), 1, O_tilt)
        new_origins[jp.name] = O_pan(G_p)
        new_origins[jt.name] = O_tilt(G_t)
        new_origins[tail[k].name] = invert(C1) @ M_t @ invert(G_t) @ chain.T_tilt_cam @ invert(C2)
        for j in (jp, jt):
            if j.has_calibration_tag:
                report.notes.append(f"joint '{j.name}' has a <calibration> tag, left as it is: the new origins "
                                    "assume joint positions equal the angles the unit reports")

    # splice, from the end of the file so earlier offsets stay valid
    edits = []
    for name, T in new_origins.items():
        j = joints[name]
        xyz, rpy = xyz_rpy_text(T)
        report.changes.append((name, old_T(j), T))
        edits += _origin_edits(data, j, xyz, rpy)
    out = data
    for begin, end, new in sorted(edits, key=lambda e: e[0], reverse=True):
        out = out[:begin] + new + out[end:]
    check_urdf_against_calibration(out, cal, names, path)
    return out, report


_ATTR = {name: re.compile(rb"(\s" + name.encode() + rb"\s*=\s*)([\"'])(.*?)\2", re.S) for name in ("xyz", "rpy")}


def _origin_edits(data: bytes, j: UrdfJoint, xyz: str, rpy: str) -> list[tuple[int, int, bytes]]:
    """Byte edits ``(begin, end, replacement)`` setting the origin of joint ``j``."""
    new = {"xyz": xyz.encode(), "rpy": rpy.encode()}
    if j.origin_tag is None:  # insert a tag before the first child element, indented like it
        at = j.first_child_at if j.first_child_at is not None else j.start_tag[1]
        line_start = data.rfind(b"\n", 0, at) + 1
        indent = data[line_start:at] if not data[line_start:at].strip() else b"  "
        tag = b'<origin xyz="' + new["xyz"] + b'" rpy="' + new["rpy"] + b'"/>'
        if j.first_child_at is not None:
            return [(at, at, tag + b"\n" + indent)]
        return [(at, at, tag)]
    begin, end = j.origin_tag
    tag = data[begin:end]
    edits = []
    for name in ("xyz", "rpy"):
        m = _ATTR[name].search(tag)
        if m is not None:
            edits.append((begin + m.start(3), begin + m.end(3), new[name]))
        else:  # insert the attribute after the tag name
            at = begin + len(b"<origin")
            edits.append((at, at, b" " + name.encode() + b'="' + new[name] + b'"'))
    return edits
