"""Wire format of consensus-slam: messages, codec, keys and byte accounting."""

from protocol.codec import MAX_PAYLOAD_BYTES, Header, decode, encode, peek
from protocol.errors import ProtocolError
from protocol.messages import (
    WORLD_ID,
    AgentConfig,
    ConsensusCompact,
    ConsensusDone,
    ConsensusMsg,
    GroundTruth,
    Message,
    ProcessStats,
    Report,
    SensorData,
    WorldInfo,
)

__all__ = [
    "MAX_PAYLOAD_BYTES",
    "WORLD_ID",
    "AgentConfig",
    "ConsensusCompact",
    "ConsensusDone",
    "ConsensusMsg",
    "GroundTruth",
    "Header",
    "Message",
    "ProcessStats",
    "ProtocolError",
    "Report",
    "SensorData",
    "WorldInfo",
    "decode",
    "encode",
    "peek",
]
