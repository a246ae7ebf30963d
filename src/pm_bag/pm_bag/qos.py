"""The QoS profiles a rosbag2 bag stores for each topic (``offered_qos_profiles``).

rosbag2 writes a topic's offered profiles twice: in the MCAP channel metadata
as a YAML *string* (``serialize_rclcpp_qos_vector``) and in metadata.yaml
(version 9) as a YAML *sequence*; in both, policies are rmw names
(``keep_last``, ``reliable``, ``volatile``, ``automatic``, ...) and durations
``{sec, nsec}``.  :class:`QosProfile` is one such profile; it reads rosbag2
dicts, rmw integers and rclpy ``QoSProfile`` objects (by attribute, without
importing rclpy).

As rosbag2 Jazzy (rosbag2_storage/qos.cpp) does:

* a bag stores what rmw reports of a publisher's *offered* profile, in which
  nothing is left to the system: a default rclpy/rclcpp publisher is reported
  with ``liveliness: automatic`` and infinite deadline, lifespan and lease
  (``{sec: 9223372036, nsec: 854775807}``, ``RMW_DURATION_INFINITE``).  An rclpy
  ``QoSProfile`` (or a ``TopicEndpointInfo`` from ``get_publishers_info_by_topic``)
  given to the writer is therefore stored so: ``system_default`` liveliness as
  ``automatic``, an unspecified (0) duration as infinite, a set lease as it is;
* the "infinite" durations Foxy-era rmw implementations wrote (Fast DDS
  ``{2147483647, 4294967295}``, Connext ``{2147483647, 2147483647}``, Cyclone
  ``2**63 - 1`` ns) read as infinite (``ros2 bag record`` bags of that time
  hold them, e.g. tests/fixtures/rosbag2/talker);
* a profile read from a bag (a dict) is taken as written.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from typing import Any

import yaml

from pm_description import interface as api

from .yaml_style import dump_yaml

__all__ = ["INFINITE_DURATION_NS", "QosProfile", "parse_qos_yaml", "qos_profiles", "qos_yaml",
           "contract_qos", "replay_spec"]

#: ``RMW_DURATION_INFINITE`` (2**63 - 1 ns), as rmw reports unset deadlines and lifespans.
INFINITE_DURATION_NS = 2**63 - 1
#: Foxy-era "infinite" ``{sec, nsec}`` of Fast DDS and Connext (rosbag2's qos.cpp translates them).
_FOXY_INFINITIES = ((0x7FFFFFFF, 0xFFFFFFFF), (0x7FFFFFFF, 0x7FFFFFFF))

# rmw enum values -> the names rmw_qos_*_policy_to_str gives (rosbag2 writes the names).
_HISTORY_NAMES = {0: "system_default", 1: "keep_last", 2: "keep_all", 3: "unknown"}
_RELIABILITY_NAMES = {0: "system_default", 1: "reliable", 2: "best_effort", 3: "unknown",
                      4: "best_available"}
_DURABILITY_NAMES = {0: "system_default", 1: "transient_local", 2: "volatile", 3: "unknown",
                     4: "best_available"}
_LIVELINESS_NAMES = {0: "system_default", 1: "automatic", 2: "manual_by_node",
                     3: "manual_by_topic", 4: "unknown", 5: "best_available"}
_POLICY_NAMES = {
    "history": _HISTORY_NAMES,
    "reliability": _RELIABILITY_NAMES,
    "durability": _DURABILITY_NAMES,
    "liveliness": _LIVELINESS_NAMES,
}
_DURATION_FIELDS = ("deadline", "lifespan", "liveliness_lease_duration")


def _policy_name(field: str, value: Any) -> str:
    """Return the rosbag2 (rmw) name of a QoS policy given as name, rmw integer or enum member."""
    names = _POLICY_NAMES[field]
    if isinstance(value, bool):
        raise ValueError(f"QoS {field} must be a policy name or rmw integer, got {value!r}")
    if isinstance(value, int):  # also rclpy's IntEnum members
        if value not in names:
            raise ValueError(f"QoS {field} integer {value!r} is not an rmw value {sorted(names)}")
        return names[int(value)]
    text = getattr(value, "name", value)  # a plain Enum member
    if isinstance(text, str):
        name = text.strip().lower()
        if name in names.values():
            return name
    raise ValueError(
        f"QoS {field} {value!r} is not one of {sorted(set(names.values()))} or their rmw integers")


def _duration_ns(field: str, value: Any) -> int:
    """Return the nanoseconds of a duration: int ns, ``{sec, nsec}`` or ``.nanoseconds``."""
    if isinstance(value, Mapping):
        try:
            sec, nsec = int(value["sec"]), int(value["nsec"])
        except (KeyError, TypeError, ValueError) as err:
            raise ValueError(f"QoS {field} {value!r} is not a {{sec, nsec}} mapping") from err
        if (sec, nsec) in _FOXY_INFINITIES:
            return INFINITE_DURATION_NS
        total = sec * 1_000_000_000 + nsec
    elif hasattr(value, "nanoseconds"):  # rclpy.duration.Duration
        total = int(value.nanoseconds)
    elif isinstance(value, int) and not isinstance(value, bool):
        total = value
    else:
        raise ValueError(f"QoS {field} {value!r} is not a duration (int ns, {{sec, nsec}})")
    if total < 0:
        raise ValueError(f"QoS {field} {value!r} is negative")
    return total


@dataclasses.dataclass(frozen=True)
class QosProfile:
    """One offered QoS profile, as rosbag2 stores it (policy names, durations in ns).

    The defaults describe a default rclpy/rclcpp publisher with depth 10 the way
    rmw reports it to a recorder: reliable, volatile, automatic liveliness and
    infinite (2**63 - 1 ns) deadline, lifespan and lease duration.
    """

    history: str = "keep_last"
    depth: int = 10
    reliability: str = "reliable"
    durability: str = "volatile"
    deadline_ns: int = INFINITE_DURATION_NS
    lifespan_ns: int = INFINITE_DURATION_NS
    liveliness: str = "automatic"
    liveliness_lease_duration_ns: int = INFINITE_DURATION_NS
    avoid_ros_namespace_conventions: bool = False

    def __post_init__(self) -> None:
        for field in _POLICY_NAMES:
            object.__setattr__(self, field, _policy_name(field, getattr(self, field)))
        for field in _DURATION_FIELDS:
            attr = field + "_ns"
            object.__setattr__(self, attr, _duration_ns(field, getattr(self, attr)))
        if isinstance(self.depth, bool) or not isinstance(self.depth, int) or self.depth < 0:
            raise ValueError(f"QoS depth must be a non-negative int, got {self.depth!r}")
        if not isinstance(self.avoid_ros_namespace_conventions, bool):
            raise ValueError("QoS avoid_ros_namespace_conventions must be a bool, got "
                             f"{self.avoid_ros_namespace_conventions!r}")

    @classmethod
    def from_any(cls, value: Any) -> QosProfile:
        """Return a profile from a ``QosProfile``, a rosbag2 dict or an rclpy ``QoSProfile``.

        Dicts use rosbag2's keys (``history``, ``depth``, ``reliability``,
        ``durability``, ``deadline``, ``lifespan``, ``liveliness``,
        ``liveliness_lease_duration``, ``avoid_ros_namespace_conventions``);
        missing keys take the defaults; policies may be names or rmw integers;
        durations ``{sec, nsec}`` or int nanoseconds.
        """
        if isinstance(value, cls):
            return value
        if hasattr(value, "qos_profile") and hasattr(value, "node_name"):  # TopicEndpointInfo
            value = value.qos_profile
        if isinstance(value, Mapping):
            known = set(_POLICY_NAMES) | set(_DURATION_FIELDS) | {
                "depth", "avoid_ros_namespace_conventions"}
            unknown = sorted(set(value) - known)
            if unknown:
                raise ValueError(f"QoS profile has unknown keys {unknown}; known: {sorted(known)}")
            get = value.get
        elif hasattr(value, "reliability") and hasattr(value, "durability"):  # rclpy QoSProfile
            return cls._as_offered(value)
        else:
            raise TypeError(f"cannot read a QoS profile from {value!r}")
        defaults = cls()
        kwargs: dict[str, Any] = {}
        for field in _POLICY_NAMES:
            kwargs[field] = get(field, getattr(defaults, field))
        for field in _DURATION_FIELDS:
            kwargs[field + "_ns"] = get(field, getattr(defaults, field + "_ns"))
        kwargs["depth"] = int(get("depth", defaults.depth))
        kwargs["avoid_ros_namespace_conventions"] = bool(
            get("avoid_ros_namespace_conventions", defaults.avoid_ros_namespace_conventions))
        return cls(**kwargs)

    @classmethod
    def _as_offered(cls, profile: Any) -> QosProfile:
        """Return an rclpy profile as rmw reports a publisher offering it (module docstring)."""
        def duration(field: str) -> int:
            ns = _duration_ns(field, getattr(profile, field))
            return INFINITE_DURATION_NS if ns == 0 else ns  # 0: RMW_DURATION_UNSPECIFIED

        liveliness = _policy_name("liveliness", profile.liveliness)
        return cls(history=profile.history, depth=int(profile.depth),
                   reliability=profile.reliability, durability=profile.durability,
                   deadline_ns=duration("deadline"), lifespan_ns=duration("lifespan"),
                   liveliness="automatic" if liveliness == "system_default" else liveliness,
                   liveliness_lease_duration_ns=duration("liveliness_lease_duration"),
                   avoid_ros_namespace_conventions=bool(
                       getattr(profile, "avoid_ros_namespace_conventions", False)))

    def to_rosbag2_dict(self) -> dict[str, Any]:
        """Return the profile as rosbag2 (metadata version 9) serialises it, keys in its order."""
        def duration(ns: int) -> dict[str, int]:
            return {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000}

        return {
            "history": self.history,
            "depth": self.depth,
            "reliability": self.reliability,
            "durability": self.durability,
            "deadline": duration(self.deadline_ns),
            "lifespan": duration(self.lifespan_ns),
            "liveliness": self.liveliness,
            "liveliness_lease_duration": duration(self.liveliness_lease_duration_ns),
            "avoid_ros_namespace_conventions": self.avoid_ros_namespace_conventions,
        }


def qos_profiles(qos: Any) -> tuple[QosProfile, ...]:
    """Return ``add_topic``'s ``qos`` argument (None, one profile or a sequence) as profiles."""
    if qos is None:
        return (QosProfile(),)
    if isinstance(qos, (QosProfile, Mapping)) or hasattr(qos, "reliability"):
        return (QosProfile.from_any(qos),)
    if isinstance(qos, (str, bytes)):
        raise TypeError(f"qos must be profiles (dicts, QosProfile, rclpy QoSProfile), got {qos!r}")
    return tuple(QosProfile.from_any(item) for item in qos)


def qos_yaml(profiles: Sequence[QosProfile]) -> str:
    """Return the channel metadata string ``offered_qos_profiles`` (as rosbag2 writes it)."""
    if not profiles:
        return ""
    return dump_yaml([p.to_rosbag2_dict() for p in profiles]).rstrip("\n")


def parse_qos_yaml(text: str) -> list[dict[str, Any]]:
    """Return the profiles (rosbag2 dicts) in an ``offered_qos_profiles`` string, [] if bad."""
    if not text:
        return []
    try:
        items = yaml.safe_load(text)
        return [QosProfile.from_any(item).to_rosbag2_dict() for item in items or []]
    except (yaml.YAMLError, TypeError, ValueError):
        return []


#: Depth for a recorded keep_last depth of 0 (some rmw report it so).
_REPLAY_DEFAULT_DEPTH = 10


def contract_qos(topic: str) -> api.QosSpec | None:
    """Return the contract QoS of a recorded topic (``/<trial>/joint_states``), or None.

    The trial's namespace is any prefix: the contract topic whose (relative) name
    ends the recorded name at a ``/`` -- the longest, so ``pm_sim/true_joint_states``
    is not ``joint_states``.
    """
    matches = [spec for spec in api.TOPICS
               if topic == spec.name or topic.endswith("/" + spec.name.lstrip("/"))]
    return max(matches, key=lambda spec: len(spec.name)).qos if matches else None


def replay_spec(profiles: Sequence[Mapping[str, Any]],
                contract: api.QosSpec | None = None) -> tuple[api.QosSpec, str]:
    """Return the contract QoS to republish a channel with, from its offered profiles.

    The first recorded profile (rosbag2 dicts), as a contract
    :class:`~pm_description.interface.QosSpec`; policies the contract has no name
    for (``system_default``, ``best_available``) fall back to its defaults, or to
    ``contract`` (the topic's contract QoS, when it is a contract topic).  rmw
    reports no history nor depth of a remote publisher (``unknown``, 0), so a bag
    recorded from the graph -- by ``ros2 bag record`` or pm_recorder -- has none:
    the contract's depth then keeps the loop's 10 s history on replay.
    Returns the spec and a note of what was changed ('' if exact).
    """
    default = contract if contract is not None else api.QosSpec()
    if not profiles:
        return default, "no recorded QoS: reliable, volatile, keep_last 10"
    p = profiles[0]
    known = {"reliability": ("reliable", "best_effort"),
             "durability": ("volatile", "transient_local"),
             "history": ("keep_last", "keep_all")}
    chosen = {name: p.get(name) if p.get(name) in allowed else getattr(default, name)
              for name, allowed in known.items()}
    depth = int(p.get("depth") or (contract.depth if contract is not None
                                   else _REPLAY_DEFAULT_DEPTH))
    notes = [f"{name} {p.get(name)!r} -> {chosen[name]}" for name in known
             if chosen[name] != p.get(name)]
    if not p.get("depth"):
        notes.append(f"depth {p.get('depth')!r} -> {depth}")
    spec = api.QosSpec(chosen["reliability"], chosen["durability"], chosen["history"], depth)
    return spec, "; ".join(notes)
