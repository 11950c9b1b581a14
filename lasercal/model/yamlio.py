"""Strict YAML reading, a strict-schema field reader, and atomic writers for YAML, JSON and bytes.

Every error raised here is a :class:`~lasercal.errors.LasercalError` that names the file, the full dotted key
(``cameras.thermal.mount``) and the fix, so the CLI can print it as one ``error:`` line.

Writers never leave a partial file: they write a temp file in the target's folder, fsync it and ``os.replace`` it
over the target, so a failed write leaves the previous file intact and no temp file behind.
"""

from __future__ import annotations

import datetime as _dt
import difflib
import json
import math
import os
import tempfile
from pathlib import Path
from typing import Any, Callable, Iterable, Mapping

import numpy as np
import yaml

from ..errors import InputError, OutputError, ValidationError, excerpt
from ..geometry.pose import T_from_xyz_quat, T_from_xyz_rpy

# --- reading ---------------------------------------------------------------------------------------------------------


YAML_MAX_DEPTH = 64
"""Deepest nesting of mappings and lists read, aliases expanded (lasercal's own files nest 6 deep): PyYAML composes
recursively, so a 10,000-deep document would otherwise end in a RecursionError."""
YAML_MAX_NODES = 1_000_000
"""Most values in one document with its aliases expanded (a calibration of 1,000 captures has about 100,000): a
"billion laughs" document of 2 KB expands to 10^9 values and gigabytes as soon as anything walks it."""


class _StrictLoader(yaml.SafeLoader):
    """SafeLoader that rejects duplicate mapping keys (PyYAML silently keeps the last one), recursive aliases, and
    documents nested deeper than :data:`YAML_MAX_DEPTH` or larger than :data:`YAML_MAX_NODES` with their aliases
    (``*name``) expanded."""

    _depth = 0

    def compose_node(self, parent, index):
        self._depth += 1
        try:
            if self._depth > YAML_MAX_DEPTH:
                raise yaml.composer.ComposerError(None, None, f"nested more than {YAML_MAX_DEPTH} levels deep",
                                                  self.peek_event().start_mark)
            return super().compose_node(parent, index)
        finally:
            self._depth -= 1

    def compose_document(self):
        node = super().compose_document()
        _check_expanded(node)
        return node

    def construct_mapping(self, node, deep=False):
        if isinstance(node, yaml.MappingNode):
            seen = {}
            for key_node, _ in node.value:
                key = self.construct_object(key_node, deep=True)
                try:
                    hash(key)
                except TypeError:
                    continue  # let SafeLoader report unhashable keys
                if key in seen:
                    raise yaml.constructor.ConstructorError(
                        "while constructing a mapping", node.start_mark,
                        f"found duplicate key {excerpt(key)} (first at line {seen[key].line + 1})", key_node.start_mark)
                seen[key] = key_node.start_mark
        return super().construct_mapping(node, deep=deep)


def _check_expanded(root) -> None:
    """Raise ComposerError when the document, aliases expanded, is recursive, deeper than YAML_MAX_DEPTH or has
    more than YAML_MAX_NODES values (counted over the node graph with memoisation: no expansion happens)."""
    size: dict[int, tuple[int, int]] = {}
    active: set[int] = set()
    stack = [(root, False)]
    while stack:
        node, children_done = stack.pop()
        key = id(node)
        if children_done:
            active.discard(key)
            kids = _children(node)
            n = 1 + sum(size[id(c)][0] for c in kids)
            d = 1 + max((size[id(c)][1] for c in kids), default=0)
            size[key] = (n, d)
            if n > YAML_MAX_NODES or d > YAML_MAX_DEPTH:
                what = (f"more than {YAML_MAX_NODES:,} values" if n > YAML_MAX_NODES
                        else f"nested more than {YAML_MAX_DEPTH} levels deep")
                raise yaml.composer.ComposerError(None, None, f"with its aliases (*name) expanded the document has "
                                                  f"{what}", node.start_mark)
            continue
        if key in size:
            continue
        if key in active:
            raise yaml.composer.ComposerError(None, None, "found a recursive alias (a value that contains itself)",
                                              node.start_mark)
        active.add(key)
        stack.append((node, True))
        stack.extend((c, False) for c in _children(node) if id(c) not in size)


def _children(node) -> list:
    if isinstance(node, yaml.SequenceNode):
        return list(node.value)
    if isinstance(node, yaml.MappingNode):
        return [x for kv in node.value for x in kv]
    return []


def parse_yaml_text(text: str, path) -> object:
    """Parse YAML text with the strict loader; InputError naming ``path``, the line and column for a syntax error,
    an alias, too deep a nesting or a duplicate key."""
    try:
        return yaml.load(text, Loader=_StrictLoader)  # noqa: S506 (a SafeLoader subclass)
    except yaml.YAMLError as e:
        mark = getattr(e, "problem_mark", None) or getattr(e, "context_mark", None)
        where = f"line {mark.line + 1}, column {mark.column + 1}: " if mark is not None else ""
        problem = str(getattr(e, "problem", None) or type(e).__name__)[:160]
        if isinstance(e, yaml.composer.ComposerError) and ("alias" in problem or "nested" in problem):
            raise InputError(f"YAML document refused at {where}{problem}", path=str(path),
                             fix="write the values out, without anchors and aliases (&name, *name), as lasercal "
                                 "writes its files") from None
        raise InputError(f"YAML syntax error at {where}{problem}", path=str(path),
                         fix="fix the YAML at that line (indentation, ':' and quoting)") from None


def read_yaml(path) -> dict:
    """Parse a YAML file whose top level is a mapping.

    Raises :class:`InputError` naming the file for a missing or unreadable file, one that is not a regular file
    (a FIFO, a device) or larger than :data:`lasercal.model.files.TEXT_MAX_BYTES`, a YAML syntax error (with line
    and column), an alias, nesting deeper than :data:`YAML_MAX_DEPTH` or duplicate keys, and
    :class:`ValidationError` if the top level is not a mapping.
    """
    from .files import read_text

    path = Path(path)
    text = read_text(path, "YAML")
    data = parse_yaml_text(text, path)
    if data is None:
        raise ValidationError("file is empty", path=str(path), fix="write the YAML document described in FORMATS.md")
    if not isinstance(data, dict):
        raise ValidationError(f"top level is {_type_name(data)}, expected a mapping of keys (is this the YAML file "
                              f"meant?)", path=str(path), fix="write 'key: value' lines at the top level")
    return data


# --- strict schema ---------------------------------------------------------------------------------------------------

def _type_name(v) -> str:
    """What a value is, for a message: its type and at most a short excerpt (:func:`lasercal.errors.excerpt`)."""
    if v is None:
        return "null"
    if isinstance(v, bool):
        return f"bool ({v})"
    if isinstance(v, Mapping):
        return "a mapping"
    if isinstance(v, (list, tuple)):
        return "a list"
    if isinstance(v, str):
        return f"a string ({excerpt(v)})"
    if _is_number(v):
        return f"a number ({excerpt(float(v) if isinstance(v, (float, np.floating)) else int(v))})"
    return f"a {type(v).__name__}"


def _is_number(v) -> bool:
    return isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, (bool, np.bool_))


NUMBER_ABS_MAX = 1e12
"""Largest magnitude of a number read from a file: no quantity lasercal reads in SI units comes near it (UTM
northings are below 1e7 m, pixel counts below 1e9), while 1e308 overflows every product it enters ("SVD did not
converge")."""
INT_ABS_MAX = 2 ** 53
"""Largest magnitude of an integer read from a file (exact in float64; counts and indices are far below)."""

Checker = Callable[[Any, str, str], Any]
"""A custom type for :meth:`Fields.req`: ``check(value, path, key) -> converted value``, raising ValidationError."""


def _check_type(value, kind, path: str, key: str):
    """Check ``value`` against a type (str, int, float, bool, dict, list) or a Checker; return the converted value."""
    if kind is float:
        if not _is_number(value):
            raise ValidationError(f"expected a number, got {_type_name(value)}", path=path, key=key,
                                  fix="write a plain number in SI units (true/false are not numbers)")
        try:
            value = float(value)
        except OverflowError:  # an integer beyond float range
            value = math.inf
        if not math.isfinite(value):
            raise ValidationError(f"expected a finite number, got {excerpt(value)}", path=path, key=key,
                                  fix="replace .nan/.inf with a real value")
        if abs(value) > NUMBER_ABS_MAX:
            raise ValidationError(f"{value:g} is beyond +-{NUMBER_ABS_MAX:g}, no quantity in SI units", path=path,
                                  key=key, fix="write the value in SI units (metres, radians, seconds)")
        return value
    if kind is int:
        if not isinstance(value, (int, np.integer)) or isinstance(value, (bool, np.bool_)):
            raise ValidationError(f"expected an integer, got {_type_name(value)}", path=path, key=key,
                                  fix="write a whole number")
        if abs(int(value)) > INT_ABS_MAX:
            raise ValidationError(f"integer {excerpt(int(value))} is beyond +-{INT_ABS_MAX:g}", path=path, key=key,
                                  fix="write a plausible count or index")
        return int(value)
    if kind is bool:
        if not isinstance(value, bool):
            raise ValidationError(f"expected true or false, got {_type_name(value)}", path=path, key=key,
                                  fix="write true or false")
        return value
    if kind is str:
        if not isinstance(value, str) or not value.strip():
            raise ValidationError(f"expected a non-empty string, got {_type_name(value)}", path=path, key=key,
                                  fix="write a non-empty text value (quote it if YAML reads it as something else)")
        return value
    if kind is dict:
        if not isinstance(value, Mapping):
            raise ValidationError(f"expected a mapping, got {_type_name(value)}", path=path, key=key,
                                  fix="write 'key: value' entries (or {key: value})")
        return value
    if kind is list:
        if not isinstance(value, (list, tuple)):
            raise ValidationError(f"expected a list, got {_type_name(value)}", path=path, key=key,
                                  fix="write a YAML list ('- item' lines or [a, b])")
        return list(value)
    if callable(kind):
        return kind(value, path, key)
    raise TypeError(f"unsupported kind {kind!r}")


def vector(n: int, *, nonzero: bool = False) -> Checker:
    """Checker for a list of ``n`` finite numbers, returned as a (n,) float64 array."""

    def check(value, path, key):
        if not isinstance(value, (list, tuple)) or len(value) != n:
            got = f"a list of {len(value)}" if isinstance(value, (list, tuple)) else _type_name(value)
            raise ValidationError(f"expected a list of {n} numbers, got {got}", path=path, key=key,
                                  fix=f"write [{', '.join('v' + str(i) for i in range(n))}]")
        out = np.array([_check_type(v, float, path, f"{key}[{i}]") for i, v in enumerate(value)])
        if nonzero and np.linalg.norm(out) < 1e-9:
            raise ValidationError("has zero norm", path=path, key=key,
                                  fix="a quaternion [qx, qy, qz, qw] must be non-zero; identity is [0, 0, 0, 1]")
        return out

    return check


def number_list(value, path: str, key: str) -> np.ndarray:
    """Checker for a list of any length of finite numbers, returned as a float64 array."""
    items = _check_type(value, list, path, key)
    return np.array([_check_type(v, float, path, f"{key}[{i}]") for i, v in enumerate(items)], dtype=np.float64)


NAME_MAX_CHARS = 64
"""Longest id or name (camera, pan-tilt, capture, target): names become file names (``CAMERA.yaml``,
``CAPTURE_CAMERA.csv``) and frame names."""


def safe_name(value, path: str, key: str) -> str:
    """Checker for a name that may become part of a file name (a camera, a pan-tilt unit, a capture id): a
    non-empty string (or an integer, YAML reads ``id: 1`` as int) of at most :data:`NAME_MAX_CHARS` characters,
    with no ``/`` or ``\\``, no control character and no leading ``.`` (``../../evilcam`` would write outside the
    folder it is exported into)."""
    if isinstance(value, int) and not isinstance(value, bool):
        value = str(value)
    value = _check_type(value, str, path, key)
    bad = ("/" in value or "\\" in value or value.startswith(".") or len(value) > NAME_MAX_CHARS
           or any(ord(ch) < 32 or ord(ch) == 127 for ch in value))
    if bad:
        raise ValidationError(f"the name {excerpt(value)} cannot be used: names become file names", path=path,
                              key=key, fix=f"use letters, digits, '_', '-' (at most {NAME_MAX_CHARS} characters, no "
                                           "'/', no leading '.')")
    return value


def identifier(value, path: str, key: str) -> str:
    """Checker for an id: a non-empty string, or an integer (YAML reads ``id: 1`` as int), returned as str (use
    :func:`safe_name` for an id that becomes part of a file name)."""
    if isinstance(value, int) and not isinstance(value, bool):
        return str(value)
    return _check_type(value, str, path, key)


XYZ = vector(3)
RPY = vector(3)
QUAT = vector(4, nonzero=True)


class Fields:
    """Strict reader of one mapping of a YAML file.

    ``f = Fields(mapping, path, "cameras.thermal")``; ``f.req("mount", str)``; ``f.opt("nominal", dict)``; then
    ``f.done()`` raises :class:`ValidationError` for any key that was not asked for, with a did-you-mean hint.
    ``kind`` is ``str``, ``int``, ``float`` (ints accepted, bool rejected, finite only), ``bool``, ``dict``, ``list``
    or a :data:`Checker` such as :data:`XYZ`, :data:`RPY`, :data:`QUAT`.
    """

    def __init__(self, mapping, path, prefix: str = ""):
        self.path = str(path)
        self.prefix = prefix
        if not isinstance(mapping, Mapping):
            raise ValidationError(f"expected a mapping, got {_type_name(mapping)}", path=self.path,
                                  key=prefix or None, fix="write 'key: value' entries")
        self.mapping = mapping
        self.known: list[str] = []

    def key(self, name: str) -> str:
        """Full dotted key of ``name`` in this mapping."""
        return f"{self.prefix}.{name}" if self.prefix else str(name)

    def error(self, name: str | None, message: str, fix: str | None = None) -> ValidationError:
        """A ValidationError for key ``name`` (None: this mapping itself), to ``raise``."""
        return ValidationError(message, path=self.path, key=self.key(name) if name else (self.prefix or None), fix=fix)

    def has(self, name: str) -> bool:
        return name in self.mapping

    def req(self, name: str, kind=str):
        """The value of a required key, checked against ``kind``."""
        self.known.append(name)
        if name in self.mapping and self.mapping[name] is None:
            raise self.error(name, "has no value", fix=f"give '{name}' a value")
        if name not in self.mapping:
            others = [str(k) for k in self.mapping if k not in self.known and len(str(k)) <= 60]
            close = difflib.get_close_matches(name, others, n=1, cutoff=0.6)
            hint = f" (found '{self.key(close[0])}' — a typo?)" if close else ""
            raise self.error(name, f"missing required key{hint}",
                             fix=f"add '{name}:' to {self.prefix or 'the top level'}")
        return _check_type(self.mapping[name], kind, self.path, self.key(name))

    def opt(self, name: str, kind=str, default=None):
        """The value of an optional key (``default`` if absent or null), checked against ``kind``."""
        self.known.append(name)
        if name not in self.mapping or self.mapping[name] is None:
            return default
        return _check_type(self.mapping[name], kind, self.path, self.key(name))

    def sub(self, name: str, required: bool = True) -> "Fields | None":
        """A :class:`Fields` for the nested mapping under ``name`` (None if optional and absent)."""
        value = self.req(name, dict) if required else self.opt(name, dict)
        return None if value is None else Fields(value, self.path, self.key(name))

    def done(self) -> None:
        """Raise for keys that no :meth:`req` / :meth:`opt` asked for."""
        for k in self.mapping:
            if k not in self.known:
                close = difflib.get_close_matches(str(k), self.known, n=1, cutoff=0.6) if len(str(k)) <= 60 else []
                hint = f" — did you mean '{close[0]}'?" if close else ""
                name = self.key(str(k)[:60] + ("..." if len(str(k)) > 60 else ""))
                raise ValidationError(f"unknown key '{name}'; known keys: {', '.join(self.known)}{hint}",
                                      path=self.path, fix="remove or rename it (keys are case-sensitive)")


def check_schema_version(f: Fields, supported: int = 1) -> int:
    """Read the required ``schema_version`` and check it equals ``supported``."""
    version = f.req("schema_version", int)
    if version != supported:
        raise f.error("schema_version", f"schema_version {version} is not supported (this lasercal reads "
                      f"{supported})", fix=f"set schema_version: {supported} or upgrade lasercal")
    return version


def read_pose(f: Fields, *, allow_rpy: bool = True) -> np.ndarray:
    """Read ``xyz_m`` and exactly one of ``quat_xyzw`` / ``rpy_rad`` from ``f`` into a (4, 4) transform.

    Does not call ``f.done()`` so callers can read more keys (``rms_m``). ``rpy_rad`` is URDF fixed-axis
    roll-pitch-yaw, ``R = Rz(yaw) Ry(pitch) Rx(roll)``; the quaternion is ROS order and is normalised.
    """
    xyz = f.req("xyz_m", XYZ)
    quat = f.opt("quat_xyzw", QUAT)
    rpy = f.opt("rpy_rad", RPY) if allow_rpy else None
    choices = "quat_xyzw: [qx, qy, qz, qw]" + (" or rpy_rad: [roll, pitch, yaw]" if allow_rpy else "")
    if quat is not None and rpy is not None:
        raise f.error(None, "gives both quat_xyzw and rpy_rad", fix="keep only one of them")
    if quat is None and rpy is None:
        raise f.error(None, "pose has no rotation", fix=f"add {choices}")
    return T_from_xyz_quat(xyz, quat) if quat is not None else T_from_xyz_rpy(xyz, rpy)


def pose_field(mapping, path, key: str, *, allow_rpy: bool = True) -> np.ndarray:
    """A strict ``{xyz_m, quat_xyzw}`` or ``{xyz_m, rpy_rad}`` mapping at ``key`` -> (4, 4) transform."""
    f = Fields(mapping, path, key)
    T = read_pose(f, allow_rpy=allow_rpy)
    f.done()
    return T


def resolve(base_file, relative) -> Path:
    """Path ``relative`` (as written in ``base_file``) resolved against the folder of ``base_file``."""
    return (Path(base_file).parent / Path(relative).expanduser()).resolve()


def iso_stamp(value) -> str:
    """A datetime (as YAML parses timestamps) or ISO 8601 string -> UTC ISO string ending in ``Z``.

    Naive times are taken as UTC. Raises ``ValueError`` for anything else.
    """
    if isinstance(value, str):
        if len(value.strip()) <= 10:  # a date alone is not an instant
            raise ValueError(f"not a date and time: {value!r}")
        value = _dt.datetime.fromisoformat(value.strip())
    if not isinstance(value, _dt.datetime):
        raise ValueError(f"not a date and time: {value!r}")
    if value.tzinfo is not None:
        value = value.astimezone(_dt.timezone.utc).replace(tzinfo=None)
    return value.isoformat(timespec="milliseconds" if value.microsecond else "seconds") + "Z"


def nonfinite_keys(data, prefix: str = "") -> list[str]:
    """Dotted keys (``cameras.visible.rms_px``, ``T_body_scan.xyz_m[0]``) of NaN / inf numbers in nested data."""
    out: list[str] = []
    if isinstance(data, Mapping):
        for k, v in data.items():
            out += nonfinite_keys(v, f"{prefix}.{k}" if prefix else str(k))
    elif isinstance(data, (list, tuple, np.ndarray)):
        for i, v in enumerate(data):
            out += nonfinite_keys(v, f"{prefix}[{i}]")
    elif _is_number(data) and not math.isfinite(float(data)):
        out.append(prefix)
    return out


def require_finite(data, path) -> None:
    """Raise :class:`ValidationError` naming the first NaN / inf key of ``data`` (before writing ``path``)."""
    bad = nonfinite_keys(data)
    if bad:
        more = f" (and {len(bad) - 1} more)" if len(bad) > 1 else ""
        raise ValidationError(f"refusing to write a non-finite value{more}", path=str(path), key=bad[0],
                              fix="the estimate failed for this quantity; fix the input or drop the entry")


# --- writing ---------------------------------------------------------------------------------------------------------

def to_plain(data):
    """Nested data with numpy scalars / arrays, tuples and Paths turned into plain Python for YAML / JSON."""
    if isinstance(data, Mapping):
        return {(str(k) if isinstance(k, Path) else k): to_plain(v) for k, v in data.items()}
    if isinstance(data, np.ndarray):
        return to_plain(data.tolist())
    if isinstance(data, (list, tuple)):
        return [to_plain(v) for v in data]
    if isinstance(data, (bool, np.bool_)):
        return bool(data)
    if isinstance(data, np.integer):
        return int(data)
    if isinstance(data, np.floating):
        return float(data)
    if isinstance(data, Path):
        return data.as_posix()
    return data


class _Dumper(yaml.SafeDumper):
    """Block mappings, flow lists of scalars (``xyz_m: [1.0, 2.0, 3.0]``), no aliases."""

    def ignore_aliases(self, data):
        return True


def _represent_list(dumper, data):
    flow = all(not isinstance(v, (list, tuple, dict)) for v in data)
    return dumper.represent_sequence("tag:yaml.org,2002:seq", data, flow_style=flow)


_Dumper.add_representer(list, _represent_list)


def _dump_yaml(data, stream) -> None:
    """Serialise into an open text stream (floats by repr, i.e. round-trip float64; key order kept)."""
    yaml.dump(data, stream, Dumper=_Dumper, sort_keys=False, default_flow_style=False, allow_unicode=True,
              width=4096)


def _file_mode(path: Path) -> int:
    try:
        return path.stat().st_mode & 0o7777
    except OSError:
        umask = os.umask(0)
        os.umask(umask)
        return 0o666 & ~umask


def _write_atomic(path, write: Callable[[Any], None], binary: bool = False) -> Path:
    """Run ``write(stream)`` into a temp file next to ``path``, fsync, then ``os.replace`` it over ``path``."""
    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.p{os.getpid()}.", suffix=".tmp")
    except OSError as e:
        raise OutputError(f"cannot write: {e.strerror}", path=str(path),
                          fix="check the folder and permissions") from None
    try:
        with os.fdopen(fd, "wb" if binary else "w", **({} if binary else {"encoding": "utf-8", "newline": "\n"})) as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, _file_mode(path))
        os.replace(tmp, path)
    except BaseException as e:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        if isinstance(e, OSError):
            raise OutputError(f"cannot write: {e.strerror}", path=str(path),
                              fix="check disk space and permissions; the previous file, if any, is intact") from None
        raise
    try:  # make the rename durable; not possible on every platform
        dfd = os.open(path.parent, os.O_RDONLY)
        try:
            os.fsync(dfd)
        finally:
            os.close(dfd)
    except OSError:
        pass
    return path


def yaml_bytes(data, header_lines: Iterable[str] = ()) -> bytes:
    """The bytes :func:`write_yaml_atomic` would write (for a file that goes into a history version)."""
    import io

    buf = io.StringIO()
    for line in header_lines:
        buf.write(f"# {line}\n" if line else "#\n")
    _dump_yaml(to_plain(data), buf)
    return buf.getvalue().encode("utf-8")


def write_yaml_atomic(path, data, header_lines: Iterable[str] = ()) -> Path:
    """Write ``data`` as YAML to ``path`` atomically, preceded by ``# line`` header comments.

    Key order is kept; numpy values are converted; floats are written by repr (round-trip float64). Lists of
    scalars are written in flow style. The parent folder is created if needed. Returns ``path``.
    """
    plain = to_plain(data)

    def write(f):
        for line in header_lines:
            f.write(f"# {line}\n" if line else "#\n")
        _dump_yaml(plain, f)

    return _write_atomic(path, write)


def write_json_atomic(path, data) -> Path:
    """Write ``data`` as indented JSON (key order kept) atomically. NaN / inf are refused (not valid JSON)."""
    plain = to_plain(data)
    require_finite(plain, path)

    def write(f):
        json.dump(plain, f, indent=2, allow_nan=False)
        f.write("\n")

    return _write_atomic(path, write)


def write_bytes_atomic(path, data: bytes) -> Path:
    """Write raw bytes (an image, an archive) to ``path`` atomically."""
    return _write_atomic(path, lambda f: f.write(bytes(data)), binary=True)
