"""`cslam drop` and `cslam restore`: ask the world of a run to cut or give back links.

The request is a ``Control`` message, sent as a query on this process's own control
key (its id is the process id). The world validates it, applies it from its next
timestep on and answers with what it did, or refuses it with the reason.
"""

from __future__ import annotations

import os

import numpy as np

from protocol import encode
from protocol.bus import Bus
from protocol.keys import WORLD, control_key
from protocol.messages import Control
from protocol.session import SessionError


def control_message(run: str, action: str, robots: list[int], duration: float) -> Control:
    """The request of this process; ``ProtocolError`` if it is not a valid one."""
    return Control(run=run, sender=os.getpid(), action=action,
                   robots=np.array(robots, dtype=np.int32), duration=duration)


def send_control(bus: Bus, msg: Control, timeout_s: float) -> str:
    """Send ``msg`` to the world of the bus's run; return its answer. ``SessionError``
    (one line) if no world shows up within ``timeout_s`` or it refuses."""
    if not bus.wait_for(WORLD, timeout_s):
        raise SessionError(f"no world of run {bus.run} within {timeout_s:g} s "
                           "(has the run ended?)")
    try:
        answer = bus.fetch(control_key(bus.run, msg.sender), timeout_s, encode(msg))
    except SessionError as err:
        raise SessionError(f"the world of run {bus.run}: {err}") from None
    return answer.decode(errors="replace")
