"""When a neighbour's consensus message is handed to the agent; shared by the
one-process driver and the networked agent process, so that both give the same numbers.

Two rules:

- Neighbour-only: a message of timestep t from robot k reaches robot j only if k is
  among j's radio neighbours in j's sensor data of t. Anything else that arrives (on a
  subscription not yet undeclared, or a second copy of a message) is dropped.
- In step with the agent: a message is held until j works on its timestep and, within
  it, until j's consensus reaches the iteration the message matters for (a state of
  iteration i at i, "done after i" from i + 1); once j has finished the timestep, it is
  handed over at once. The agent counts a message's bytes with the timestep it is
  working on (the next one, once it has finished), so this makes that count a function
  of the agent's own deterministic progress, not of the order in which messages from
  different neighbours happen to arrive.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from dataclasses import dataclass

from agents.agent import Agent, Phase
from protocol import ConsensusDone, peek

_WAIT = "wait"


@dataclass(frozen=True, slots=True)
class Envelope:
    """A consensus payload with its routing header (read by ``peek``, not validated)."""

    sender: int  # the robot id of the key it came on
    kind: str
    t: int
    iteration: int
    payload: bytes

    @classmethod
    def of(cls, sender: int, payload: bytes) -> Envelope:
        """Read the header of ``payload``; raises ``ProtocolError`` if there is none."""
        h = peek(payload)
        return cls(sender, h.kind, h.t, h.iteration, payload)

    @property
    def stage(self) -> int:
        """The consensus iteration from which the message matters."""
        return self.iteration + 1 if self.kind == ConsensusDone.KIND else self.iteration


class Inbox:
    """Consensus messages for one agent, held until they may be delivered.

    Feed the agent's sensor data with ``on_sense`` (before the agent gets it), arrivals
    with ``offer``, and after every event the agent handled take what may go to it with
    ``pop_ready`` until it returns None. ``on_drop(envelope, reason)`` hears of every
    message dropped.
    """

    def __init__(self, on_drop: Callable[[Envelope, str], None] | None = None) -> None:
        self._on_drop = on_drop
        self._nbrs: dict[int, frozenset[int]] = {}  # timestep -> neighbours in its data
        self._held: list[Envelope] = []
        # (sender, kind, t, iteration) -> the payloads offered with that header
        self._seen: dict[tuple[int, str, int, int], list[bytes]] = {}
        self._open_from = -1  # timesteps before this one are closed

    def on_sense(self, t: int, neighbours: Iterable[int]) -> None:
        """Robot's sensor data of timestep ``t`` lists these radio neighbours."""
        self._nbrs[t] = frozenset(int(j) for j in neighbours)

    def neighbours_at(self, t: int) -> frozenset[int]:
        """The neighbours in the sensor data of timestep ``t`` (none if unknown)."""
        return self._nbrs.get(t, frozenset())

    def refuses(self, sender: int, t: int) -> bool:
        """Whether a message of timestep ``t`` from ``sender`` could only be dropped: its
        sensor data of ``t`` came and does not list ``sender`` as a neighbour."""
        nbrs = self._nbrs.get(t)
        return nbrs is not None and sender not in nbrs

    def neighbours(self) -> dict[int, int]:
        """Every robot that is a neighbour at a timestep still open to messages, with the
        first such timestep: the consensus keys to subscribe to, and from when."""
        first: dict[int, int] = {}
        for t in sorted(self._nbrs):
            for j in self._nbrs[t]:
                first.setdefault(j, t)
        return first

    def offer(self, env: Envelope) -> None:
        """A message arrived; a second copy of one already offered is dropped (the same
        bytes: a forged message with a genuine one's header does not shadow it)."""
        same_header = self._seen.setdefault((env.sender, env.kind, env.t, env.iteration), [])
        if env.payload in same_header:  # compares bytes only where the headers agree
            self._drop(env, "duplicate")
            return
        same_header.append(env.payload)
        self._held.append(env)

    def pop_ready(self, agent: Agent) -> Envelope | None:
        """The first held message that may go to ``agent`` now, or None."""
        self._forget_before(agent.timestep - 1)
        i = 0
        while i < len(self._held):
            env = self._held[i]
            verdict = self._verdict(env, agent)
            if verdict == _WAIT:
                i += 1
                continue
            del self._held[i]
            if verdict is None:
                return env
            self._drop(env, verdict)
        return None

    def _verdict(self, env: Envelope, agent: Agent) -> str | None:
        """None: deliver; ``_WAIT``: hold; anything else: drop, for that reason."""
        nbrs = self._nbrs.get(env.t)
        if nbrs is None:
            newest = max(self._nbrs, default=-1)
            return _WAIT if env.t > newest else f"timestep {env.t} is over"
        if env.sender not in nbrs:
            return f"robot {env.sender} is not a neighbour at timestep {env.t}"
        if agent.timestep != env.t:
            return _WAIT if agent.timestep < env.t else None
        if agent.phase is Phase.IDLE or agent.iteration >= env.stage:
            return None
        return _WAIT

    def _forget_before(self, t: int) -> None:
        """Close timesteps before ``t`` to messages."""
        if t <= self._open_from:
            return
        self._open_from = t
        for old in [s for s in self._nbrs if s < t]:
            del self._nbrs[old]
        self._seen = {key: seen for key, seen in self._seen.items() if key[2] >= t}

    def _drop(self, env: Envelope, reason: str) -> None:
        if self._on_drop is not None:
            self._on_drop(env, reason)
