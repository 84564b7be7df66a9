"""Every key, attachment and liveliness format of ROS 2 on Zenoh, for both ways of getting there.

rmw_zenoh (Humble 0.1, Jazzy 0.2, Kilted 0.6, Lyrical 0.10, Rolling 0.12):
- data on `<domain>/<topic without outer '/'>/<pkg>::msg::dds_::<Name>_/<type hash>`, the payload
  classic CDR with its 4-byte header; Lyrical and Rolling publishers of images and point clouds
  send on `<that key>/_buf_cpu` to subscribers whose token ends in `backends:cpu:`, and nothing
  before a subscription appears;
- a 33-byte attachment on every sample (zenoh-ext serialisation of int64 sequence number, int64
  source time in ns, 16-byte gid as a length-prefixed sequence), or the 77-byte layout of Humble
  0.1.0-0.1.1 and Jazzy 0.2.0-0.2.3 with each field preceded by its name;
- the type hash `RIHS01_<sha256>` (Jazzy and later, what rosbags' `hash_rihs01` computes) or the
  literal `TypeHashNotSupported` (Humble);
- liveliness tokens `@ros2_lv/<domain>/<zid>/<node id>/<entity id>/<NN|MP|MS|SS|SC>/<enclave>/
  <namespace>/<node>/<topic>/<dds type>/<hash>/<qos>[/<more>]` with '/' inside names as '%'.

zenoh-bridge-ros2dds: data on `<bridge namespace>/<topic>` (no domain, type or hash), the raw DDS
sample without attachment; tokens `@/<zid>/@ros2_lv/<MP|MS|...>/<key, '/' as '§'>/<type, '/' as
'§'>/<qos>`.
"""

from __future__ import annotations

import dataclasses
import functools
import re
import struct
from dataclasses import dataclass

from rosbags.typesys import Stores, get_typestore
from rosbags.typesys.store import Typestore
from zenoh.ext import Int64, z_serialize

RELEASES = ("humble", "jazzy", "kilted", "lyrical", "rolling")
FLAVOURS = ("rmw_zenoh", "ros2dds")
ADMIN_SPACE = "@ros2_lv"
TYPE_HASH_NOT_SUPPORTED = "TypeHashNotSupported"
BUF_CPU_SUFFIX = "_buf_cpu"
CPU_BACKENDS = "backends:cpu:"
"""Last part of a subscription token that asks Lyrical/Rolling publishers for `_buf_cpu` data."""
RELEASES_SILENT_UNTIL_SUBSCRIBED = ("lyrical", "rolling")
SILENT_TYPES = ("sensor_msgs/msg/Image", "sensor_msgs/msg/CompressedImage",
                "sensor_msgs/msg/PointCloud2")
"""Types whose volatile publishers send nothing, in those releases, until a subscriber shows."""
DEFAULT_QOS = "::,:,:,:,,"
"""rmw_zenoh writes only the QoS fields that differ from the default profile."""
SENSOR_DATA_QOS = "2::,5:,:,:,,"
"""Best effort, keep last 5 (rmw_qos_profile_sensor_data)."""
TRANSIENT_LOCAL_QOS = ":1:,1:,:,:,,"
"""Reliable, transient local, keep last 1 (/tf_static, latched topics)."""

_STORES = {"humble": Stores.ROS2_HUMBLE, "jazzy": Stores.ROS2_JAZZY,
           "kilted": Stores.ROS2_KILTED, "lyrical": Stores.ROS2_LYRICAL,
           "rolling": Stores.LATEST, "auto": Stores.LATEST}
_NAME_RE = re.compile(r"^[A-Za-z0-9_~{}/]+$")
_DDS_RE = re.compile(r"^([A-Za-z0-9_]+)::(msg|srv|action)::dds_::([A-Za-z0-9_]+)_$")
_ROS_TYPE_RE = re.compile(r"^([A-Za-z0-9_]+)/(msg|srv|action)/([A-Za-z0-9_]+)$")
_CURRENT_ATTACHMENT_BYTES = 33
_GID_BYTES = 16
_ATTACHMENT_NAMES = (b"sequence_number", b"source_timestamp", b"source_gid")


class Ros2KeyError(ValueError):
    """A topic, type, key, token or attachment that does not follow the ROS 2 / Zenoh formats."""


# ----------------------------------------------------------------------------- types and hashes


def check_release(release: str, allow_auto: bool = True) -> str:
    allowed = (*RELEASES, "auto") if allow_auto else RELEASES
    if release not in allowed:
        raise Ros2KeyError(f"release must be one of {', '.join(allowed)}, got {release!r}")
    return release


@functools.cache
def typestore_for(release: str) -> Typestore:
    """rosbags' message definitions of a release (the newest for "rolling" and "auto")."""
    return get_typestore(_STORES[check_release(release)])


@functools.cache
def type_hash(release: str, msgtype: str) -> str:
    """The hash a release puts in keys and tokens for `msgtype` ("sensor_msgs/msg/Image")."""
    if check_release(release, allow_auto=False) == "humble":
        return TYPE_HASH_NOT_SUPPORTED
    return typestore_for(release).hash_rihs01(msgtype)


@functools.cache
def accepted_type_hashes(release: str, msgtype: str) -> frozenset[str]:
    """Hashes that name the definition we decode: the release's own, or for "auto" Humble's
    literal and the RIHS01 hash of every later release we know."""
    if check_release(release) != "auto":
        return frozenset({type_hash(release, msgtype)})
    return frozenset(type_hash(r, msgtype) for r in RELEASES)


def dds_type(msgtype: str) -> str:
    """`sensor_msgs/msg/Image` -> `sensor_msgs::msg::dds_::Image_` (the name in keys)."""
    match = _ROS_TYPE_RE.match(msgtype)
    if match is None:
        raise Ros2KeyError(f"not a ROS 2 type name: {msgtype!r}")
    package, kind, name = match.groups()
    return f"{package}::{kind}::dds_::{name}_"


def ros_type(dds: str) -> str:
    """`sensor_msgs::msg::dds_::Image_` -> `sensor_msgs/msg/Image`."""
    match = _DDS_RE.match(dds)
    if match is None:
        raise Ros2KeyError(f"not a DDS type name: {dds!r}")
    package, kind, name = match.groups()
    return f"{package}/{kind}/{name}"


# ------------------------------------------------------------------------------- names and keys


def resolve_topic(name: str, namespace: str = "") -> str:
    """A fully qualified topic name: absolute names stay, relative ones go into `namespace`
    (ROS 2 name resolution, without remapping or `~`)."""
    for text, what in ((name, "topic"), (namespace, "namespace")):
        if text and (not _NAME_RE.match(text) or "//" in text or "~" in text):
            raise Ros2KeyError(f"bad ROS {what} name {text!r}")
    if not name.strip("/"):
        raise Ros2KeyError(f"empty topic name {name!r}")
    if name.startswith("/"):
        full = name
    else:
        full = "/" + "/".join(part for part in (namespace.strip("/"), name) if part)
    return full.rstrip("/")


def _strip(topic: str) -> str:
    return topic.strip("/")


def rmw_zenoh_key(domain_id: int, topic: str, msgtype: str, hash_: str) -> str:
    """The key rmw_zenoh publishes `topic` on (without the `_buf_cpu` suffix)."""
    return f"{domain_id}/{_strip(topic)}/{dds_type(msgtype)}/{hash_}"


def rmw_zenoh_subscription_key(domain_id: int, topic: str, msgtype: str) -> str:
    """Every key `topic` of `msgtype` can arrive on: any hash (we check it), with or without a
    buffer-backend suffix."""
    return f"{domain_id}/{_strip(topic)}/{dds_type(msgtype)}/*/**"


def parse_rmw_zenoh_key(key: str, domain_id: int, topic: str, msgtype: str) -> str | None:
    """The type hash of a data key of `topic`/`msgtype`, or None where the key is another
    topic's (a deeper name the wildcard caught) or carries a suffix we do not read."""
    prefix = f"{domain_id}/{_strip(topic)}/{dds_type(msgtype)}/"
    if not key.startswith(prefix):
        return None
    parts = key[len(prefix):].split("/")
    if len(parts) == 1 or (len(parts) == 2 and parts[1] == BUF_CPU_SUFFIX):
        return parts[0]
    return None


def ros2dds_key(namespace: str, topic: str) -> str:
    """The key zenoh-bridge-ros2dds routes `topic` to: the bridge namespace, then the name."""
    return "/".join(part for part in (_strip(namespace), _strip(topic)) if part)


# -------------------------------------------------------------------------------- attachments


@dataclass(frozen=True)
class Attachment:
    """What rmw_zenoh attaches to every sample."""

    sequence_number: int
    source_timestamp_ns: int
    source_gid: bytes


def encode_attachment(attachment: Attachment, layout: str = "current") -> bytes:
    """The attachment as a publisher writes it: "current" (33 bytes) or "named" (77 bytes, Humble
    0.1.0-0.1.1 and Jazzy 0.2.0-0.2.3)."""
    if len(attachment.source_gid) != _GID_BYTES:
        raise Ros2KeyError("a gid has 16 bytes")
    seq, stamp = Int64(attachment.sequence_number), Int64(attachment.source_timestamp_ns)
    gid = bytes(attachment.source_gid)
    if layout == "current":
        return z_serialize((seq, stamp, gid)).to_bytes()
    if layout == "named":
        names = [name.decode() for name in _ATTACHMENT_NAMES]
        return z_serialize((names[0], seq, names[1], stamp, names[2], gid)).to_bytes()
    raise Ros2KeyError(f"attachment layout must be 'current' or 'named', got {layout!r}")


def _leb128(data: bytes, offset: int) -> tuple[int, int]:
    value, shift = 0, 0
    while offset < len(data) and shift < 64:
        byte = data[offset]
        offset += 1
        value |= (byte & 0x7F) << shift
        if not byte & 0x80:
            return value, offset
        shift += 7
    raise Ros2KeyError("attachment: truncated length")


def parse_attachment(data: bytes) -> Attachment:
    """Either attachment layout; Ros2KeyError for anything else."""
    if len(data) == _CURRENT_ATTACHMENT_BYTES and data[16] == _GID_BYTES:
        seq, stamp = struct.unpack_from("<qq", data, 0)
        return Attachment(seq, stamp, bytes(data[17:]))
    offset, values = 0, []
    for name, fmt in zip(_ATTACHMENT_NAMES, ("<q", "<q", None), strict=True):
        length, offset = _leb128(data, offset)
        if data[offset:offset + length] != name:
            raise Ros2KeyError(f"attachment of {len(data)} bytes in neither known layout")
        offset += length
        if fmt is not None:
            if offset + 8 > len(data):
                raise Ros2KeyError("attachment: truncated")
            values.append(struct.unpack_from(fmt, data, offset)[0])
            offset += 8
        else:
            length, offset = _leb128(data, offset)
            if length != _GID_BYTES or offset + length != len(data):
                raise Ros2KeyError("attachment: gid is not 16 bytes at the end")
            values.append(bytes(data[offset:]))
    return Attachment(*values)


# ------------------------------------------------------------------------- liveliness tokens


def mangle(name: str) -> str:
    """A name inside one key chunk: rmw_zenoh writes '/' as '%' ("/" alone becomes "%")."""
    return name.replace("/", "%")


def demangle(chunk: str) -> str:
    return chunk.replace("%", "/")


@dataclass(frozen=True)
class LivelinessEntity:
    """One rmw_zenoh liveliness token (a node, or a publisher, subscription, service, client)."""

    domain_id: int
    zid: str
    node_id: str
    entity_id: str
    kind: str
    """NN (node), MP (publisher), MS (subscription), SS (service), SC (client)."""
    enclave: str
    namespace: str
    node: str
    topic: str = ""
    msgtype: str = ""
    """ROS type name ("sensor_msgs/msg/Image"); the token holds the DDS name."""
    type_hash: str = ""
    qos: str = DEFAULT_QOS
    extra: tuple[str, ...] = ()
    """Parts after the QoS (Lyrical and Rolling: `backends:cpu:`)."""

    def key(self) -> str:
        parts = [ADMIN_SPACE, str(self.domain_id), self.zid, self.node_id, self.entity_id,
                 self.kind, mangle(self.enclave), mangle(self.namespace), mangle(self.node)]
        if self.kind != "NN":
            parts += [mangle(self.topic), dds_type(self.msgtype), self.type_hash, self.qos,
                      *self.extra]
        if any(not part for part in parts):
            raise Ros2KeyError(f"liveliness token with an empty part: {parts}")
        return "/".join(parts)


def parse_liveliness_key(key: str) -> LivelinessEntity | None:
    """An rmw_zenoh token, or None for anything else (another admin space, a malformed token)."""
    parts = key.split("/")
    if len(parts) < 9 or parts[0] != ADMIN_SPACE or not parts[1].isdigit():
        return None
    kind = parts[5]
    if kind not in ("NN", "MP", "MS", "SS", "SC"):
        return None
    entity = LivelinessEntity(
        domain_id=int(parts[1]), zid=parts[2], node_id=parts[3], entity_id=parts[4], kind=kind,
        enclave=demangle(parts[6]), namespace=demangle(parts[7]), node=demangle(parts[8]))
    if kind == "NN":
        return entity
    if len(parts) < 13:
        return None
    try:
        msgtype = ros_type(parts[10])
    except Ros2KeyError:
        return None
    return dataclasses.replace(entity, topic=demangle(parts[9]), msgtype=msgtype,
                               type_hash=parts[11], qos=parts[12], extra=tuple(parts[13:]))


def ros2dds_liveliness_key(zid: str, kind: str, key: str, msgtype: str, qos: str) -> str:
    """A zenoh-bridge-ros2dds discovery token."""
    return f"@/{zid}/{ADMIN_SPACE}/{kind}/{key.replace('/', '§')}/{msgtype.replace('/', '§')}/{qos}"


def parse_ros2dds_liveliness_key(key: str) -> tuple[str, str, str] | None:
    """(kind, topic as "/" + its Zenoh key, ROS type) of a ros2dds token, or None."""
    parts = key.split("/")
    if len(parts) < 6 or parts[0] != "@" or parts[2] != ADMIN_SPACE:
        return None
    kind, topic, msgtype = parts[3], parts[4].replace("§", "/"), parts[5].replace("§", "/")
    if not _ROS_TYPE_RE.match(msgtype):
        return None
    return kind, "/" + topic, msgtype
