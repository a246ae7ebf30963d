r"""Message definitions and type hashes of ROS interface types, from their installed files.

An MCAP schema of rosbag2 (encoding ``ros2msg``, name ``pkg/msg/Type``) holds
the type's ``.msg`` text followed, for each dependency once (depth first,
dependencies of one file in sorted order), by ``\n`` + a line of 80 ``=`` +
``MSG: pkg/Type`` + that file's text -- rosbag2_cpp's
``LocalMessageDefinitionSource::get_full_text``.  A type without ``.msg`` falls
back to ``.idl`` (``ros2idl``, ``IDL:`` headers), as rosbag2 does.  The type
hash (``RIHS01_...``) is read from the type's installed ``.json``.

Files are found through the ament index, else under ``<prefix>/share`` of
sys.prefix and each ``AMENT_PREFIX_PATH`` entry (a pip-installed venv).
Results are cached; :func:`clear_caches` forgets them.
"""

from __future__ import annotations

import functools
import json
import os
import re
import sys
from pathlib import Path

__all__ = [
    "MessageDefinitionNotFoundError",
    "TYPE_NAME_RE",
    "clear_caches",
    "message_definition",
    "msg_dependencies",
    "split_type_name",
    "type_description_hash",
]

_DEFINITION_SEPARATOR = "=" * 80 + "\n"
_MAX_DEFINITION_DEPTH = 50
#: A full message, service or action type name: ``pkg/msg/Type``.
TYPE_NAME_RE = re.compile(r"^([A-Za-z][A-Za-z0-9_]*)/(msg|srv|action)/([A-Za-z][A-Za-z0-9_]*)$")
_DEPENDENCY_NAME_RE = re.compile(
    r"^([A-Za-z][A-Za-z0-9_]*)/(?:([A-Za-z][A-Za-z0-9_]*)/)?([A-Za-z][A-Za-z0-9_]*)$")
_IDL_INCLUDE_RE = re.compile(r'(?:^|\n)#include\s+(?:"|<)([a-zA-Z0-9_/]+)\.idl(?:"|>)')
_PRIMITIVE_TYPES = frozenset({
    "bool", "byte", "char", "float32", "float64", "int8", "uint8", "int16", "uint16",
    "int32", "uint32", "int64", "uint64", "string", "wstring",
})


class MessageDefinitionNotFoundError(LookupError):
    """No ``.msg`` or ``.idl`` file was found for a message type."""


def _share_directory(package: str) -> Path:
    """Return the share directory of an installed ROS package.

    ament_index first (it needs AMENT_PREFIX_PATH), then ``<prefix>/share/<package>``
    for sys.prefix and each AMENT_PREFIX_PATH entry (a pip-installed venv).
    """
    try:
        from ament_index_python.packages import get_package_share_directory
        return Path(get_package_share_directory(package))
    except (ImportError, LookupError, OSError, ValueError):
        pass
    prefixes = [sys.prefix] + [p for p in os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep)
                               if p]
    for prefix in prefixes:
        candidate = Path(prefix) / "share" / package
        if candidate.is_dir():
            return candidate
    raise MessageDefinitionNotFoundError(
        f"ROS package {package!r} is not installed (searched ament index and "
        f"{[str(Path(p) / 'share') for p in prefixes]})")


def split_type_name(name: str) -> tuple[str, str, str]:
    """Return ``(package, namespace, type)`` of ``pkg/msg/Type`` or ``pkg/Type`` (msg)."""
    match = _DEPENDENCY_NAME_RE.match(name)
    if not match:
        raise ValueError(f"type name {name!r} is not of the form pkg/msg/Type or pkg/Type")
    package, namespace, type_ = match.groups()
    return package, namespace or "msg", type_


def msg_dependencies(text: str, package: str) -> set[str]:
    """Return the types a ``.msg`` text uses, as written in it (``pkg/Type``), no builtins.

    Skips comments, blank lines and builtin types (constants have builtin types);
    strips array and bound suffixes (``float64[]``, ``Foo[3]``, ``string<=10``,
    ``string<=8[<=4]``); a short name is of the file's own package, except
    ``Header`` which is ``std_msgs/Header``.  For valid files this is the set
    rosbag2's ``MSG_FIELD_TYPE_REGEX`` finds.
    """
    dependencies: set[str] = set()
    for raw_line in text.splitlines():
        line = raw_line.strip()
        if not line or line.startswith("#"):
            continue
        field_type = line.split(None, 1)[0]
        base = field_type.split("[", 1)[0].split("<=", 1)[0]
        if not base or base in _PRIMITIVE_TYPES:
            continue
        if "/" in base:
            dependencies.add(base)
        elif base == "Header":
            dependencies.add("std_msgs/Header")
        else:
            dependencies.add(f"{package}/{base}")
    return dependencies


@functools.lru_cache(maxsize=None)
def _definition_file(name: str, extension: str) -> tuple[str, str] | None:
    """Return ``(text, package)`` of the ``.msg``/``.idl`` file of a type, None if absent."""
    package, namespace, type_ = split_type_name(name)
    try:
        share = _share_directory(package)
    except MessageDefinitionNotFoundError:
        return None
    path = share / namespace / f"{type_}.{extension}"
    if not path.is_file():
        return None
    return path.read_bytes().decode("utf-8"), package


@functools.lru_cache(maxsize=None)
def message_definition(type_name: str) -> tuple[str, str]:
    """Return ``(schema_encoding, full_text)`` of a type, as rosbag2's MCAP schemas hold it.

    ``ros2msg`` with the concatenated ``.msg`` texts when the type has a
    ``.msg`` file, else ``ros2idl`` with the ``.idl`` texts.  Raises
    :class:`MessageDefinitionNotFoundError` naming the missing type otherwise.
    """
    split_type_name(type_name)  # validates the name
    for extension, encoding, header in (("msg", "ros2msg", "MSG: "), ("idl", "ros2idl", "IDL: ")):
        if _definition_file(type_name, extension) is None:
            continue
        seen: set[str] = set()

        def append_recursive(name: str, depth: int) -> str:
            if depth <= 0:
                raise RecursionError(f"max recursion depth resolving definition of {type_name}")
            found = _definition_file(name, extension)
            if found is None:
                raise MessageDefinitionNotFoundError(
                    f"no .{extension} definition for {name!r} (a dependency of {type_name!r})")
            text, package = found
            if extension == "msg":
                dependencies = msg_dependencies(text, package)
            else:
                dependencies = set(_IDL_INCLUDE_RE.findall(text))
            result = text
            for dependency in sorted(dependencies):
                if dependency not in seen:
                    seen.add(dependency)
                    result += ("\n" + _DEFINITION_SEPARATOR + header + dependency + "\n"
                               + append_recursive(dependency, depth - 1))
            return result

        if extension == "msg":
            return encoding, append_recursive(type_name, _MAX_DEFINITION_DEPTH)
        return encoding, (_DEFINITION_SEPARATOR + header + type_name + "\n"
                          + append_recursive(type_name, _MAX_DEFINITION_DEPTH))
    raise MessageDefinitionNotFoundError(
        f"no .msg or .idl file for message type {type_name!r}; is its package installed?")


@functools.lru_cache(maxsize=None)
def type_description_hash(type_name: str) -> str:
    """Return the ``RIHS01_...`` hash of a type from its installed ``.json``, ``""`` if absent."""
    try:
        package, namespace, type_ = split_type_name(type_name)
        path = _share_directory(package) / namespace / f"{type_}.json"
        entries = json.loads(path.read_text(encoding="utf-8")).get("type_hashes", [])
    except (ValueError, OSError, MessageDefinitionNotFoundError):
        return ""
    full_name = f"{package}/{namespace}/{type_}"
    for entry in entries:
        if entry.get("type_name") == full_name:
            return str(entry.get("hash_string", ""))
    return ""


def clear_caches() -> None:
    """Forget the definitions and hashes found so far (after the installed files changed)."""
    for cached in (_definition_file, message_definition, type_description_hash):
        cached.cache_clear()
