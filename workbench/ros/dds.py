"""Live ROS 2 topics without a ROS installation: the ROS 2 wire format spoken over DDS by Cyclone DDS's Python binding.

Why Cyclone DDS: every ROS 2 distribution's default middleware is DDS (Fast DDS or Cyclone DDS, both RTPS on the
wire), so a standard ROS 2 node receives what is published here and publishes what is read here with no bridge,
router or ROS package; rmw_zenoh would need a Zenoh router and is not any distribution's default.

One codec: what crosses the wire is the CDR of the message, encapsulation header included, which is also what a ROS
2 bag stores. Readers and writers here move those bytes unchanged (`RawReader.take`, `RawWriter.write`) and
`rosbags` decodes and encodes them, as for bags. Cyclone needs a type for each topic only to announce its name and
structure in discovery; `idl_type` builds it from the same `rosbags` message definition.

ROS 2 conventions kept: topic `/a/b` is DDS topic `rt/a/b`; type `pkg/msg/Name` is `pkg::msg::dds_::Name_`; the
domain is `ROS_DOMAIN_ID` unless one is named.

Discovery: with `localhost`, only over 127.0.0.1 with unicast discovery (no multicast-capable interface needed; what
`ROS_LOCALHOST_ONLY=1` asks for); otherwise Cyclone's default (multicast on the machine's interface), or the
`CYCLONEDDS_URI` configuration where that variable is set. Either way large messages (images) are sent in 62 kB
fragments into receive buffers of up to 4 MB, so a best-effort reader does not lose every image on a loaded host.
"""

from __future__ import annotations

import os
import threading
from dataclasses import dataclass
from functools import cache
from typing import Any

from cyclonedds._clayer import ddspy_take, ddspy_write, ddspy_write_ts
from cyclonedds.core import DDSException, InstanceState, Policy, Qos, ReadCondition, SampleState, ViewState, WaitSet
from cyclonedds.domain import Domain, DomainParticipant
from cyclonedds.idl import IdlStruct, make_idl_struct
from cyclonedds.idl import types as t
from cyclonedds.pub import DataWriter
from cyclonedds.sub import DataReader
from cyclonedds.topic import Topic
from rosbags.typesys.store import Nodetype

from workbench.ros import DdsError
from workbench.ros import messages as m

ANY_SAMPLE = SampleState.Any | ViewState.Any | InstanceState.Any
_BASE_TYPES: dict[str, Any] = {
    "bool": bool, "byte": t.uint8, "char": t.uint8, "int8": t.int8, "uint8": t.uint8, "int16": t.int16,
    "uint16": t.uint16, "int32": t.int32, "uint32": t.uint32, "int64": t.int64, "uint64": t.uint64,
    "float32": t.float32, "float64": t.float64, "string": str,
}  # fmt: skip


@dataclass(frozen=True)
class QosProfile:
    """A topic's quality of service, in ROS 2's terms (rclcpp's profiles are named where one is used)."""

    reliable: bool
    depth: int
    transient_local: bool = False

    def dds(self) -> Qos:
        reliability = Policy.Reliability.Reliable(max_blocking_time=100_000_000) if self.reliable else None
        policies = [
            reliability or Policy.Reliability.BestEffort,
            Policy.History.KeepLast(self.depth),
            Policy.Durability.TransientLocal if self.transient_local else Policy.Durability.Volatile,
        ]
        return Qos(*policies)


# A best-effort reader matches reliable and best-effort publishers alike, and a slow reader never holds a camera
# driver back: rclcpp's SensorDataQoS, for the camera and joint streams.
SENSOR_DATA = QosProfile(reliable=False, depth=5)
# What tf2's static listener and static_transform_publisher use: the last message reaches late subscribers.
LATCHED = QosProfile(reliable=True, depth=1, transient_local=True)


def dds_topic(ros_topic: str) -> str:
    """The DDS topic name of a ROS 2 topic (`/a/b` -> `rt/a/b`)."""
    return "rt/" + ros_topic.lstrip("/")


def dds_type_name(msgtype: str) -> str:
    """`pkg/msg/Name` -> `pkg::msg::dds_::Name_`, the type name ROS 2's DDS middlewares announce."""
    package, kind, name = msgtype.split("/")
    return f"{package}::{kind}::dds_::{name}_"


@cache
def idl_type(msgtype: str) -> type[IdlStruct]:
    """The Cyclone type of a ROS 2 message type, field for field from its `rosbags` definition (ROS 2 Humble)."""
    store = m.typestore(ros1=False)
    if msgtype not in store.fielddefs:
        raise DdsError(f"unknown ROS 2 message type {msgtype!r}")

    def field_type(node: tuple) -> Any:
        kind, spec = node
        if kind == Nodetype.BASE:
            name, bound = spec
            return t.bounded_str[bound] if name == "string" and bound else _BASE_TYPES[name]
        if kind == Nodetype.NAME:
            return idl_type(spec)
        inner, size = spec
        if kind == Nodetype.ARRAY:
            return t.array[field_type(inner), size]
        return t.sequence[field_type(inner), size] if size else t.sequence[field_type(inner)]

    _, fields = store.fielddefs[msgtype]
    members = {name: field_type(node) for name, node in fields}
    # ROS gives an empty message (std_msgs/Empty) this one member, as IDL structs cannot be empty.
    members = members or {"structure_needs_at_least_one_member": t.uint8}
    return make_idl_struct(msgtype.replace("/", "__"), dds_type_name(msgtype), members)


def _config(localhost: bool) -> str | None:
    """The Cyclone configuration XML of a participant (None: `CYCLONEDDS_URI`'s, else Cyclone's defaults)."""
    if os.environ.get("CYCLONEDDS_URI"):
        return None
    general = "<MaxMessageSize>65500B</MaxMessageSize><FragmentSize>62000B</FragmentSize>"
    discovery = ""
    if localhost:
        general = '<Interfaces><NetworkInterface address="127.0.0.1"/></Interfaces>'
        general += "<AllowMulticast>false</AllowMulticast><MaxMessageSize>65500B</MaxMessageSize>"
        general += "<FragmentSize>62000B</FragmentSize>"
        # Unicast discovery probes the ports of participant indices 0..N on the peer: room for this many processes.
        discovery = "<ParticipantIndex>auto</ParticipantIndex><MaxAutoParticipantIndex>60</MaxAutoParticipantIndex>"
        discovery += '<Peers><Peer address="127.0.0.1"/></Peers>'
    internal = '<Internal><SocketReceiveBufferSize min="default" max="4MB"/></Internal>'
    return (
        f'<CycloneDDS><Domain id="any"><General>{general}</General><Discovery>{discovery}</Discovery>'
        f"{internal}</Domain></CycloneDDS>"
    )


def domain_id(domain: int | None) -> int:
    """The domain to join: the one named, else `ROS_DOMAIN_ID`, else 0 (ROS 2's rule)."""
    if domain is not None:
        return int(domain)
    value = os.environ.get("ROS_DOMAIN_ID", "0") or "0"
    try:
        return int(value)
    except ValueError:
        raise DdsError(f"ROS_DOMAIN_ID={value!r} is not a domain number") from None


class Participant:
    """This process's place on a ROS 2 network: one DDS participant in `domain`, the topics and the endpoints made
    from it. `localhost` (or ROS_LOCALHOST_ONLY=1) keeps discovery on 127.0.0.1 (see the module doc)."""

    def __init__(self, domain: int | None = None, localhost: bool = False) -> None:
        self.domain = domain_id(domain)
        self.localhost = localhost or os.environ.get("ROS_LOCALHOST_ONLY") == "1"
        self._topics: dict[str, Topic] = {}
        self._lock = threading.Lock()
        try:
            config = _config(self.localhost)
            self._domain = Domain(self.domain, config) if config is not None else None
            self.dp = DomainParticipant(self.domain)
        except DDSException as e:
            raise DdsError(f"cannot join DDS domain {self.domain}: {e}") from None

    def topic(self, ros_topic: str, msgtype: str) -> Topic:
        with self._lock:
            if ros_topic not in self._topics:
                try:
                    self._topics[ros_topic] = Topic(self.dp, dds_topic(ros_topic), idl_type(msgtype))
                except DDSException as e:
                    raise DdsError(f"{ros_topic} ({msgtype}): cannot make the DDS topic: {e}") from None
            return self._topics[ros_topic]

    def reader(self, ros_topic: str, msgtype: str, qos: QosProfile) -> RawReader:
        return RawReader(self, ros_topic, msgtype, qos)

    def writer(self, ros_topic: str, msgtype: str, qos: QosProfile) -> RawWriter:
        return RawWriter(self, ros_topic, msgtype, qos)


_participants: dict[tuple[int, bool], Participant] = {}


def participant(domain: int | None = None, localhost: bool = False) -> Participant:
    """The process's participant in `domain` (made once: a source and a sink in one process share it)."""
    key = (domain_id(domain), localhost or os.environ.get("ROS_LOCALHOST_ONLY") == "1")
    if key not in _participants:
        _participants[key] = Participant(*key)
    return _participants[key]


class RawReader:
    """A subscription whose samples are the serialised messages (CDR with its header, as in a ROS 2 bag)."""

    def __init__(self, participant: Participant, ros_topic: str, msgtype: str, qos: QosProfile) -> None:
        self.topic, self.msgtype = ros_topic, msgtype
        self.reader = DataReader(participant.dp, participant.topic(ros_topic, msgtype), qos.dds())
        self.condition = ReadCondition(self.reader, ANY_SAMPLE)

    def take(self, max_samples: int = 64) -> list[bytes]:
        """The samples received since the last call, oldest first (their data, without DDS's sample info)."""
        samples = ddspy_take(self.reader._ref, ANY_SAMPLE, max_samples)
        if isinstance(samples, int):
            raise DdsError(f"{self.topic}: taking samples failed (DDS return code {samples})")
        return [data for data, info in samples if info.valid_data]

    def decode(self, data: bytes) -> object:
        """One sample decoded by the bags' codec."""
        return m.typestore(ros1=False).deserialize_cdr(data, self.msgtype)


class RawWriter:
    """A publication of serialised messages (CDR with its header, as `rosbags` writes them and bags store them)."""

    def __init__(self, participant: Participant, ros_topic: str, msgtype: str, qos: QosProfile) -> None:
        self.topic, self.msgtype = ros_topic, msgtype
        self.writer = DataWriter(participant.dp, participant.topic(ros_topic, msgtype), qos.dds())

    def write(self, data: bytes, source_time_ns: int | None = None) -> None:
        ref = self.writer._ref
        ret = ddspy_write(ref, data) if source_time_ns is None else ddspy_write_ts(ref, data, int(source_time_ns))
        if ret < 0:
            raise DdsError(f"{self.topic}: writing failed (DDS return code {ret})")

    def publish(self, msg: object) -> None:
        """Serialise `msg` with the bags' codec and write it."""
        self.write(bytes(m.typestore(ros1=False).serialize_cdr(msg, self.msgtype)))

    def subscribers(self) -> int:
        """How many subscriptions are matched now."""
        return len(self.writer.get_matched_subscriptions())


class Waiter:
    """Blocks until one of several readers has data, or a timeout passes."""

    def __init__(self, participant: Participant, readers: list[RawReader]) -> None:
        self.waitset = WaitSet(participant.dp)
        for reader in readers:
            self.waitset.attach(reader.condition)

    def wait(self, timeout_s: float) -> None:
        self.waitset.wait(int(timeout_s * 1e9))
