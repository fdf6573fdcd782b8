"""The frame IDs and message classes of the network, and the DBC's node names.

Message set (11-bit IDs; a lower ID wins arbitration):

=========  ===========  ==========================================================
ID         name         content
=========  ===========  ==========================================================
0x080      SYNC         step counter (16 bit) and the zoom epoch beta (CANopen SYNC)
0x100 + i  STATE_i      agent i's state codewords, beta, saturation flag, counter
0x180 + i  REFRESH_i    agent i's absolute state (``refresh_steps`` > 0): resets estimates
0x200 + i  CMD_i        follower i's input codeword k q(u_i/k), beta, flag, counter
0x300 + i  SENSOR_i     hanging point i's measured position and velocity, counter
=========  ===========  ==========================================================

SYNC opens a step and outranks everything. STATE outranks CMD and SENSOR:
it is the consensus traffic of the backbone, while CMD and SENSOR are plant
I/O that a site keeps local (``plant_io = "separate"`` puts them on a
second bus). Every frame of step n carries ``n mod 16`` in a 4-bit counter,
so a receiver files each frame under its step whatever order the bus
delivers them in, and tells a late frame from a current one.
"""

from __future__ import annotations

from enum import StrEnum

__all__ = [
    "BACKBONE_CLASSES", "BETA_BITS", "CMD_BASE", "COUNTER_BITS", "COUNTER_MOD", "LEADER",
    "LOGGER", "PLANT", "REFRESH_BASE", "SENSOR_BASE", "STATE_BASE", "SYNC_COUNTER_BITS",
    "SYNC_ID", "MessageClass", "agent_node", "message_class", "sender_of",
]

SYNC_ID = 0x080
STATE_BASE = 0x100
REFRESH_BASE = 0x180
CMD_BASE = 0x200
SENSOR_BASE = 0x300
COUNTER_BITS = 4
COUNTER_MOD = 1 << COUNTER_BITS
BETA_BITS = 8
SYNC_COUNTER_BITS = 16

PLANT = "PLANT"
LEADER = "LEADER"
LOGGER = "LOGGER"



class MessageClass(StrEnum):
    """A message's class. Each member equals its name as a string (``MessageClass.SYNC ==
    "SYNC"``, same hash), so dictionaries keyed by either and JSON written from them agree.

    :func:`message_class` classifies by ID range (REFRESH frames count as STATE traffic);
    the codec's kinds tell REFRESH apart by the DBC message name.
    """

    SYNC = "SYNC"
    STATE = "STATE"
    REFRESH = "REFRESH"
    CMD = "CMD"
    SENSOR = "SENSOR"
    OTHER = "OTHER"


#: The classes that cross the backbone (SENSOR and CMD are plant I/O).
BACKBONE_CLASSES = (MessageClass.SYNC, MessageClass.STATE)

_RANGES = (
    (STATE_BASE, MessageClass.STATE), (CMD_BASE, MessageClass.CMD),
    (SENSOR_BASE, MessageClass.SENSOR),
)


def agent_node(i: int) -> str:
    return LEADER if i == 0 else f"FOLLOWER_{i}"


def sender_of(arbitration_id: int) -> str | None:
    """The node (by its run-time name: plant, leader, follower_i) that sends a frame of ours:
    the plant SYNC and SENSOR, agent i STATE_i, REFRESH_i and CMD_i; None for other IDs."""
    if arbitration_id == SYNC_ID or SENSOR_BASE <= arbitration_id < SENSOR_BASE + 0x100:
        return "plant"
    for base in (STATE_BASE, REFRESH_BASE, CMD_BASE):
        if base <= arbitration_id < base + 0x80:
            agent = arbitration_id - base
            return "leader" if agent == 0 else f"follower_{agent}"
    return None


def message_class(arbitration_id: int) -> MessageClass:
    """SYNC, STATE (REFRESH included), CMD or SENSOR by ID range; OTHER for anything else."""
    if arbitration_id == SYNC_ID:
        return MessageClass.SYNC
    for base, name in _RANGES:
        if base <= arbitration_id < base + 0x100:
            return name
    return MessageClass.OTHER
