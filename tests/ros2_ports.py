"""Ports of what ROS 2 does with lasercal's bring-up files, for the tests (ROS 2 does not install from PyPI or
Debian here). Each port follows the named upstream source; none of it is lasercal code.

- :func:`static_transform_publisher_args`: tf2_ros ``static_transform_broadcaster_program.cpp`` ``parse_args``:
  the flags ``--x --y --z --qx --qy --qz --qw --roll --pitch --yaw --frame-id --child-frame-id``, the deprecated
  positional forms (8 values ``x y z yaw pitch roll parent child``, 9 values ``x y z qx qy qz qw parent child``),
  its errors ("Cannot specify both quaternion and Euler rotations", "Frame id must not be empty", ...) and
  ``tf2::Quaternion::setRPY`` (fixed axes: R = Rz(yaw) Ry(pitch) Rx(roll)).
- :func:`static_broadcaster_node`: tf2_ros ``static_transform_broadcaster_node.cpp``: the parameters the composable
  ``tf2_ros::StaticTransformBroadcasterNode`` declares (read only, doubles and strings, defaults 0 / w = 1 /
  "/frame" / "/child"), the type check rclcpp applies to an override of a declared double (an int or a string is an
  InvalidParameterTypeException), and its frame_id == child_frame_id refusal.
- :func:`run_launch_file`: launch / launch_ros as far as a Python launch file uses them: the file is executed as
  ``ros2 launch`` loads it (``__file__`` set, ``generate_launch_description()`` called), with stand-ins for
  ``launch.LaunchDescription``, ``launch.actions.DeclareLaunchArgument`` / ``OpaqueFunction``,
  ``launch.substitutions.LaunchConfiguration``, ``launch.conditions.IfCondition`` / ``UnlessCondition``,
  ``launch_ros.actions.Node`` / ``ComposableNodeContainer``, ``launch_ros.descriptions.ComposableNode`` and
  ``launch_ros.parameter_descriptions.ParameterValue``; launch arguments resolve from ``name:=value`` overrides or
  the declared defaults (an undeclared configuration is an error, as in launch), conditions evaluate with launch's
  true/false spellings, ``ParameterValue(value_type=float)`` converts as launch_ros does (a string that is not a
  number is an error). Returns the nodes that would start, with their resolved parameters.
"""

from __future__ import annotations

import math
import runpy
import sys
import types
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

# --- static_transform_publisher ------------------------------------------------------------------------------------


class PortError(Exception):
    """What the ported program would print as its error (and exit 1)."""


def _quat_from_rpy(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """tf2::Quaternion::setRPY: rotation about fixed x by roll, then y by pitch, then z by yaw (xyzw)."""
    hr, hp, hy = roll / 2, pitch / 2, yaw / 2
    cr, sr, cp, sp, cy, sy = math.cos(hr), math.sin(hr), math.cos(hp), math.sin(hp), math.cos(hy), math.sin(hy)
    return np.array([sr * cp * cy - cr * sp * sy, cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy,
                     cr * cp * cy + sr * sp * sy])


def static_transform_publisher_args(argv: list[str]) -> dict:
    """``{translation (3,), quat_xyzw (4,), frame_id, child_frame_id}`` from the arguments after the program name."""
    doubles = {"--qx": ("q", 0), "--qy": ("q", 1), "--qz": ("q", 2), "--qw": ("q", 3), "--roll": ("rpy", 0),
               "--pitch": ("rpy", 1), "--yaw": ("rpy", 2), "--x": ("t", 0), "--y": ("t", 1), "--z": ("t", 2)}
    q, rpy, t = [0.0, 0.0, 0.0, 1.0], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]
    frame = {"--frame-id": "", "--child-frame-id": ""}
    saw = {"q": False, "rpy": False, "t": False, "frame": False}
    positional = []

    def to_double(name, text):
        try:
            return float(text)   # std::stod: accepts what Python's float does for these files' numbers
        except ValueError:
            raise PortError(f"Failed to parse {name} argument as float") from None

    i = 0
    while i < len(argv):
        a = argv[i]
        if a in doubles or a in frame:
            if i == len(argv) - 1:
                raise PortError(f"Not enough arguments for {a}")
            i += 1
            if a in doubles:
                kind, k = doubles[a]
                {"q": q, "rpy": rpy, "t": t}[kind][k] = to_double(a, argv[i])
                saw[kind] = True
            else:
                frame[a] = argv[i]
                saw["frame"] = True
        elif a in ("--help", "-h"):
            return {"help": True}
        else:
            positional.append(a)
        i += 1
    if saw["rpy"] and saw["q"]:
        raise PortError("Cannot specify both quaternion and Euler rotations")
    if saw["rpy"]:
        q = list(_quat_from_rpy(*rpy))
    if len(positional) in (8, 9):
        if saw["frame"] or saw["t"] or saw["q"]:
            raise PortError("Cannot specify both new-style (flags) and old-style (arguments)")
        t = [to_double(n, v) for n, v in zip("xyz", positional[:3])]
        if len(positional) == 8:
            yaw, pitch, roll = (to_double(n, v) for n, v in zip(("yaw", "pitch", "roll"), positional[3:6]))
            q = list(_quat_from_rpy(roll, pitch, yaw))
            frame = {"--frame-id": positional[6], "--child-frame-id": positional[7]}
        else:
            q = [to_double(n, v) for n, v in zip(("qx", "qy", "qz", "qw"), positional[3:7])]
            frame = {"--frame-id": positional[7], "--child-frame-id": positional[8]}
    elif positional:
        raise PortError("Extra unparsed arguments on command-line")
    if frame["--frame-id"] == "":
        raise PortError("Frame id must not be empty")
    if frame["--child-frame-id"] == "":
        raise PortError("Child frame id must not be empty")
    return {"translation": np.array(t), "quat_xyzw": np.array(q), "frame_id": frame["--frame-id"],
            "child_frame_id": frame["--child-frame-id"]}


def static_broadcaster_node(parameters: dict) -> dict:
    """What ``tf2_ros::StaticTransformBroadcasterNode`` publishes given its flat parameter overrides."""
    declared = {"translation.x": 0.0, "translation.y": 0.0, "translation.z": 0.0, "rotation.x": 0.0,
                "rotation.y": 0.0, "rotation.z": 0.0, "rotation.w": 1.0, "frame_id": "/frame",
                "child_frame_id": "/child"}
    values = dict(declared)
    for name, v in parameters.items():
        if name not in declared:
            continue   # not declared by the node: ignored (no automatic declaration from overrides)
        want = type(declared[name])
        if want is float and (isinstance(v, bool) or not isinstance(v, float)):
            raise PortError(f"parameter '{name}' has invalid type: expected [double] got [{type(v).__name__}]")
        if want is str and not isinstance(v, str):
            raise PortError(f"parameter '{name}' has invalid type: expected [string] got [{type(v).__name__}]")
        values[name] = v
    if values["frame_id"] == values["child_frame_id"]:
        raise PortError("child_frame_id cannot equal frame_id")
    return {"translation": np.array([values[f"translation.{a}"] for a in "xyz"]),
            "quat_xyzw": np.array([values[f"rotation.{a}"] for a in "xyzw"]),
            "frame_id": values["frame_id"], "child_frame_id": values["child_frame_id"]}


# --- launch files ----------------------------------------------------------------------------------------------------

@dataclass
class LaunchedNode:
    """A process (or component) the launch would start, with its parameters resolved (flat dict)."""

    package: str
    executable: str | None = None
    plugin: str | None = None
    name: str | None = None
    arguments: list = field(default_factory=list)
    parameters: dict = field(default_factory=dict)
    container: str | None = None


class _Context:
    def __init__(self, declared: dict, overrides: dict):
        self.declared, self.overrides = declared, overrides

    def value(self, name: str) -> str:
        if name in self.overrides:
            return self.overrides[name]
        if name in self.declared and self.declared[name] is not None:
            return self.declared[name]
        raise PortError(f"launch configuration '{name}' does not exist")


def _stand_ins():
    """Module stand-ins recording what the launch file builds."""
    launch = types.ModuleType("launch")
    actions = types.ModuleType("launch.actions")
    subst = types.ModuleType("launch.substitutions")
    conditions = types.ModuleType("launch.conditions")
    lr = types.ModuleType("launch_ros")
    lr_actions = types.ModuleType("launch_ros.actions")
    lr_desc = types.ModuleType("launch_ros.descriptions")
    lr_params = types.ModuleType("launch_ros.parameter_descriptions")

    class LaunchDescription:
        def __init__(self, entities=()):
            self.entities = list(entities)

        def add_action(self, a):
            self.entities.append(a)

    class DeclareLaunchArgument:
        def __init__(self, name, default_value=None, description=None, **kw):
            self.name, self.default_value, self.description = name, default_value, description

    class OpaqueFunction:
        def __init__(self, function, args=None, kwargs=None):
            self.function, self.args, self.kwargs = function, args or [], kwargs or {}

    class LaunchConfiguration:
        def __init__(self, name, default=None):
            self.name, self.default = name, default

        def perform(self, context):
            return context.value(self.name)

    class _Condition:
        def __init__(self, predicate):
            self.predicate = predicate

        def _truth(self, context):
            text = self.predicate.perform(context) if hasattr(self.predicate, "perform") else str(self.predicate)
            if text.lower() in ("true", "1"):
                return True
            if text.lower() in ("false", "0"):
                return False
            raise PortError(f"condition expression {text!r} is not 'true' or 'false'")

    class IfCondition(_Condition):
        def evaluate(self, context):
            return self._truth(context)

    class UnlessCondition(_Condition):
        def evaluate(self, context):
            return not self._truth(context)

    class ParameterValue:
        def __init__(self, value, *, value_type=None):
            self.value, self.value_type = value, value_type

    class Node:
        def __init__(self, *, package, executable, name=None, namespace=None, parameters=None, arguments=None,
                     remappings=None, condition=None, output=None, **kw):
            self.kind = "node"
            self.package, self.executable, self.name = package, executable, name
            self.parameters, self.arguments, self.condition = parameters or [], arguments or [], condition

    class ComposableNode:
        def __init__(self, *, package, plugin, name=None, namespace=None, parameters=None, remappings=None, **kw):
            self.package, self.plugin, self.name, self.parameters = package, plugin, name, parameters or []

    class ComposableNodeContainer(Node):
        def __init__(self, *, name, namespace, package, executable, composable_node_descriptions=None, **kw):
            super().__init__(package=package, executable=executable, name=name, **kw)
            self.kind = "container"
            self.composable = list(composable_node_descriptions or [])

    launch.LaunchDescription = LaunchDescription
    actions.DeclareLaunchArgument, actions.OpaqueFunction = DeclareLaunchArgument, OpaqueFunction
    subst.LaunchConfiguration = LaunchConfiguration
    conditions.IfCondition, conditions.UnlessCondition = IfCondition, UnlessCondition
    lr_actions.Node, lr_actions.ComposableNodeContainer = Node, ComposableNodeContainer
    lr_desc.ComposableNode = ComposableNode
    lr_params.ParameterValue = ParameterValue
    launch.actions, launch.substitutions, launch.conditions = actions, subst, conditions
    lr.actions, lr.descriptions, lr.parameter_descriptions = lr_actions, lr_desc, lr_params
    return {"launch": launch, "launch.actions": actions, "launch.substitutions": subst,
            "launch.conditions": conditions, "launch_ros": lr, "launch_ros.actions": lr_actions,
            "launch_ros.descriptions": lr_desc, "launch_ros.parameter_descriptions": lr_params}


def _resolve(value, context):
    if hasattr(value, "perform"):
        return value.perform(context)
    if type(value).__name__ == "ParameterValue":
        v = _resolve(value.value, context)
        if value.value_type is float:
            try:
                return float(v)
            except (TypeError, ValueError):
                raise PortError(f"unable to convert {v!r} to float") from None
        if value.value_type is str:
            return str(v)
        return v
    return value


def _flatten(params: dict, prefix: str = "") -> dict:
    """launch_ros flattens nested parameter dicts into dotted names."""
    out = {}
    for k, v in params.items():
        if isinstance(v, dict):
            out.update(_flatten(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def _parameters(items, context) -> dict:
    out = {}
    for item in items:
        if isinstance(item, dict):
            out.update(_flatten({k: _resolve(v, context) for k, v in item.items()}))
        else:
            raise PortError(f"parameters entry {item!r}: the port reads dicts only")
    return out


def run_launch_file(path, overrides: dict | None = None) -> list[LaunchedNode]:
    """The nodes ``ros2 launch PATH name:=value...`` would start (see the module docstring)."""
    saved = {k: sys.modules.get(k) for k in _stand_ins()}
    sys.modules.update(_stand_ins())
    try:
        module = runpy.run_path(str(Path(path)), run_name="launch_file")
        description = module["generate_launch_description"]()
    finally:
        for k, v in saved.items():
            if v is None:
                sys.modules.pop(k, None)
            else:
                sys.modules[k] = v
    declared = {e.name: e.default_value for e in description.entities if type(e).__name__ == "DeclareLaunchArgument"}
    context = _Context(declared, dict(overrides or {}))
    entities = list(description.entities)
    started = []
    while entities:
        e = entities.pop(0)
        kind = type(e).__name__
        if kind == "OpaqueFunction":
            entities = list(e.function(context, *e.args, **e.kwargs) or []) + entities
        elif kind in ("Node", "ComposableNodeContainer"):
            if e.condition is not None and not e.condition.evaluate(context):
                continue
            started.append(LaunchedNode(e.package, e.executable, None, e.name,
                                        [_resolve(a, context) for a in e.arguments], _parameters(e.parameters,
                                                                                                 context)))
            for c in getattr(e, "composable", []):
                started.append(LaunchedNode(c.package, None, c.plugin, c.name, [], _parameters(c.parameters,
                                                                                               context), e.name))
    return started
