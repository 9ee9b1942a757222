"""Wire format of consensus-slam: messages, codec, keys and byte accounting."""

from protocol.codec import MAX_PAYLOAD_BYTES, decode, encode
from protocol.errors import ProtocolError
from protocol.messages import (
    WORLD_ID,
    AgentConfig,
    ConsensusDone,
    ConsensusMsg,
    GroundTruth,
    Message,
    Report,
    SensorData,
    WorldInfo,
)

__all__ = [
    "MAX_PAYLOAD_BYTES",
    "WORLD_ID",
    "AgentConfig",
    "ConsensusDone",
    "ConsensusMsg",
    "GroundTruth",
    "Message",
    "ProtocolError",
    "Report",
    "SensorData",
    "WorldInfo",
    "decode",
    "encode",
]
