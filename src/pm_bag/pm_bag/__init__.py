"""rosbag2 bags with MCAP storage, written and read without rosbag2_py; the bag nodes.

The pure library (no rclpy), one module per concern:

* :mod:`pm_bag.qos` -- :class:`QosProfile`, the offered QoS as rosbag2 stores it;
* :mod:`pm_bag.schema` -- message definitions and type hashes from installed files;
* :mod:`pm_bag.metadata` -- metadata.yaml (BagMetadata version 9), written atomically;
* :mod:`pm_bag.writer` -- :class:`Rosbag2Writer`;
* :mod:`pm_bag.reader` -- :func:`read_bag`, :func:`bag_info`, truncated files;
* :mod:`pm_bag.recovery` -- :func:`recover`;
* :mod:`pm_bag.decode` -- :func:`iter_decoded`, :func:`deserialize_cdr` (rosbags);
* :mod:`pm_bag.cli` -- ``python -m pm_bag info|recover <bag>``.

The ROS modules: :mod:`pm_bag.rclpy_decode` (decoding into rclpy message
classes), :mod:`pm_bag.recorder_node` and :mod:`pm_bag.replay_node`.
"""

from .decode import DecodedBagMessage, Decoder, RosbagsDecoder, deserialize_cdr, iter_decoded
from .metadata import BAG_METADATA_VERSION, read_metadata_yaml
from .qos import QosProfile
from .reader import BagMessage, bag_info, read_bag
from .recovery import RecoveryReport, recover
from .schema import (
    MessageDefinitionNotFoundError,
    message_definition,
    msg_dependencies,
    type_description_hash,
)
from .writer import DEFAULT_CHUNK_SIZE, BagClosedError, Rosbag2Writer, UnknownTopicError

__all__ = [
    "BAG_METADATA_VERSION",
    "BagClosedError",
    "BagMessage",
    "DEFAULT_CHUNK_SIZE",
    "DecodedBagMessage",
    "Decoder",
    "MessageDefinitionNotFoundError",
    "QosProfile",
    "RecoveryReport",
    "Rosbag2Writer",
    "RosbagsDecoder",
    "UnknownTopicError",
    "bag_info",
    "deserialize_cdr",
    "iter_decoded",
    "message_definition",
    "msg_dependencies",
    "read_bag",
    "read_metadata_yaml",
    "recover",
    "type_description_hash",
]
