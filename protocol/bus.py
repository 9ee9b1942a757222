"""One process's Zenoh session, turned into a single stream of events.

Zenoh calls back on its own threads; every callback here only puts an event on one FIFO
queue, which the process's single worker thread takes with ``Bus.next``. So the pure
code behind a process (agent, world, recorder) runs in one thread and sees events one at
a time, in arrival order. The callbacks run directly on Zenoh's receiving thread
(``indirect=False``), so that what one peer published, on any of its keys, is queued
in the order it was sent (Python callback threads would reorder messages of different
subscriptions). Every publication is reliable. The world's and the recorder's block under
congestion rather than drop. An agent's are dropped when a link's queue stays full
(Zenoh's ``transport/link/tx/queue/congestion_control/drop`` waits: 1 ms, 50 ms for a
message in fragments), and so are every process's queries: a link cut while its peer
still looks alive keeps its queue full until Zenoh gives the link up, and a put or query
that blocked on it would stop the process from serving its other neighbours meanwhile
(without shared memory, between hosts, a cut link stalled every agent for the whole
cut). Zenoh may also drop a message carried in shared memory (a buffer it judges dead,
under CPU starvation, or whose sender has exited). So whoever waits for a message asks
its sender again (``History``, ``query``), and lock-step runs lose nothing.

Zenoh's threads are not Python's: for each callback, the binding (pyo3) makes a Python
thread state and deletes it after, and with it the frame stack it maps, so every
message cost an mmap, its page faults and an munmap (with its TLB shootdowns). The
first callback on each Zenoh thread keeps that thread's state for the life of the
process (``_keep_thread_state``): receiving a 146 kB set took 20% less CPU.
"""

from __future__ import annotations

import collections
import contextlib
import ctypes
import logging
import queue
import signal
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from types import FrameType, TracebackType
from typing import Any, Self

import zenoh

from protocol.codec import decode
from protocol.errors import ProtocolError
from protocol.keys import Key, alive_key, parse_key
from protocol.session import SessionError, open_session, zenoh_reason

log = logging.getLogger("cslam")


@dataclass(frozen=True, slots=True)
class Incoming:
    """A payload that came on a subscription or as a query reply, tagged ``channel``."""

    channel: str
    key: Key
    payload: bytes


@dataclass(frozen=True, slots=True)
class Presence:
    """A process of the run appeared (``alive``) or went away."""

    role: str
    ident: int
    alive: bool


@dataclass(frozen=True, slots=True)
class Request:
    """A query that came with a payload, tagged ``channel``; the worker thread answers
    it once, with ``reply`` or ``refuse``, when it has handled it."""

    channel: str
    key: Key
    payload: bytes
    query: zenoh.Query

    def reply(self, text: str) -> None:
        """Answer with ``text`` and end the query."""
        self.query.reply(self.query.key_expr, text.encode())
        self.query.drop()

    def refuse(self, reason: str) -> None:
        """Answer with an error ``reason`` and end the query."""
        self.query.reply_err(reason)
        self.query.drop()


BusEvent = Incoming | Presence | Request

STOP_POLL_S = 0.2  # a loop under ``signals_as_flag`` waits this long at most per event
FROM = "from"  # the query parameter of ``History``: the first timestep wanted


def retry_after(deadline_s: float) -> float:
    """How long a process waits for a message before it asks the sender again: a
    quarter of the deadline, at most 1 s."""
    return min(1.0, deadline_s / 4)


class History:
    """The payloads a process published per timestep on one key, kept (the newest
    ``keep``) to answer queries ``key?from=<t>`` of a process that missed them (a
    recorder started again); shared with the Zenoh thread that answers."""

    def __init__(self, keep: int = 100_000) -> None:
        self._items: collections.deque[tuple[int, bytes]] = collections.deque(maxlen=keep)
        self._lock = threading.Lock()

    def add(self, t: int, payload: bytes) -> None:
        with self._lock:
            self._items.append((t, payload))

    def since(self, t: int) -> list[bytes]:
        """The payloads of timestep ``t`` on, in the order published."""
        with self._lock:
            return [payload for s, payload in self._items if s >= t]

    def answer(self, query: zenoh.Query, key: str) -> list[bytes]:
        """Reply to ``query`` with the payloads it asks for, on ``key``; return them."""
        try:
            since = int(query.parameters.get(FROM) or "0")
        except ValueError:
            query.reply_err(f"expected the parameter {FROM}=<timestep>")
            return []
        found = self.since(since)
        for payload in found:
            query.reply(key, payload)
        return found


def interrupt_on_signals() -> None:
    """Make SIGINT and SIGTERM end the process with ``KeyboardInterrupt``, so that
    ``finally`` blocks write what was finished and close the session; also when SIGINT
    was ignored on start (as in a child of a non-interactive shell's ``&``)."""

    def _raise(signum: int, frame: FrameType | None) -> None:
        raise KeyboardInterrupt

    signal.signal(signal.SIGINT, _raise)
    signal.signal(signal.SIGTERM, _raise)


def _key_of(sample: zenoh.Sample) -> Key | None:
    """The parsed key of a sample, or None (logged) if it is not one of ours."""
    try:
        return parse_key(str(sample.key_expr))
    except ValueError as err:
        log.warning("ignored a sample: %s", err)
        return None


# Set on a thread whose Python thread state is kept (a thread-local lives in the
# thread state, so a thread state made afresh does not have it).
_KEPT = threading.local()


def _keep_thread_state() -> None:
    """Keep the calling thread's Python state after the callback that runs now: one more
    hold of the GIL state, never released, so that releasing the binding's hold at the
    callback's end does not delete it (nor does it keep the GIL: the binding releases
    that as it would)."""
    ctypes.pythonapi.PyGILState_Ensure()
    _KEPT.done = True


def _direct(call: Callable[[Any], None]) -> zenoh.handlers.Callback:
    """``call`` as a callback run on Zenoh's own thread, in arrival order."""
    def run(arg: Any) -> None:
        if not getattr(_KEPT, "done", False):
            _keep_thread_state()
        call(arg)

    return zenoh.handlers.Callback(run, indirect=False)


@contextlib.contextmanager
def signals_as_flag() -> Iterator[Callable[[], bool]]:
    """Within the block, SIGINT and SIGTERM only set a flag, read with the function
    yielded, so that a loop that writes files can stop at a safe point."""
    caught: list[int] = []
    previous = {sig: signal.signal(sig, lambda signum, frame: caught.append(signum))
                for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield lambda: bool(caught)
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


class Bus:
    """A run's view of a Zenoh session; a context manager that closes it."""

    def __init__(self, session: zenoh.Session, run: str, drop: bool = False) -> None:
        self.session = session
        self.run = run
        # What a put does while a link's queue is full (see the module docstring).
        self._congestion = zenoh.CongestionControl.DROP if drop else \
            zenoh.CongestionControl.BLOCK
        self._events: queue.SimpleQueue[BusEvent] = queue.SimpleQueue()
        self._publishers: dict[str, zenoh.Publisher] = {}
        self._entities: list[Any] = []

    @classmethod
    def open(cls, config: zenoh.Config, run: str, drop: bool = False) -> Bus:
        """Open a session (``SessionError`` if it cannot be) for run ``run``; ``drop``:
        its puts drop rather than block under congestion."""
        return cls(open_session(config), run, drop)

    def __enter__(self) -> Self:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()

    def close(self) -> None:
        """Undeclare everything and close the session (its tokens vanish at once)."""
        if self.session.is_closed():
            return
        for entity in [*self._entities, *self._publishers.values()]:
            entity.undeclare()
        self._entities.clear()
        self._publishers.clear()
        self.session.close()

    # --- input --------------------------------------------------------------------------

    def _incoming(self, channel: str) -> Callable[[zenoh.Sample], None]:
        def on_sample(sample: zenoh.Sample) -> None:
            if (key := _key_of(sample)) is not None:
                self._events.put(Incoming(channel, key, sample.payload.to_bytes()))
        return on_sample

    def subscribe(self, key: str, channel: str) -> zenoh.Subscriber:
        """Subscribe to ``key``; its samples arrive as ``Incoming(channel, ...)``. The
        subscriber lives until ``unsubscribe`` or ``close``."""
        sub = self.session.declare_subscriber(key, _direct(self._incoming(channel)))
        self._entities.append(sub)
        return sub

    def unsubscribe(self, sub: zenoh.Subscriber) -> None:
        """Undeclare a subscriber made by ``subscribe``."""
        self._entities.remove(sub)
        sub.undeclare()

    def watch(self, role: str) -> None:
        """Report every process of ``role`` that is there now or comes or goes, as
        ``Presence`` events."""
        def on_token(sample: zenoh.Sample) -> None:
            if (key := _key_of(sample)) is not None:
                alive = sample.kind == zenoh.SampleKind.PUT
                self._events.put(Presence(key.channel, key.robot, alive))

        self._entities.append(self.session.liveliness().declare_subscriber(
            alive_key(self.run, role, "*"), _direct(on_token), history=True))

    def wait_for(self, role: str, timeout_s: float) -> bool:
        """Watch ``role`` and wait at most ``timeout_s`` until a process of it is alive;
        return whether one is. Events before it are dropped: call this before
        subscribing to anything."""
        self.watch(role)
        until = time.monotonic() + timeout_s
        while (left := until - time.monotonic()) > 0:
            ev = self.next(left)
            if isinstance(ev, Presence) and ev.role == role and ev.alive:
                return True
        return False

    def take_requests(self, key: str, channel: str) -> None:
        """Serve queries of ``key`` from the worker thread: each arrives as a
        ``Request(channel, ...)`` to be answered with its ``reply`` or ``refuse``."""
        def on_query(q: zenoh.Query) -> None:
            try:
                key = parse_key(str(q.key_expr))
            except ValueError as err:
                q.reply_err(str(err))
                q.drop()
                return
            payload = b"" if q.payload is None else q.payload.to_bytes()
            self._events.put(Request(channel, key, payload, q))

        self._entities.append(self.session.declare_queryable(key, _direct(on_query)))

    def query(self, key: str, channel: str, parameters: dict[str, str],
              timeout_s: float = 10.0) -> None:
        """Ask the queryables of ``key``; their replies arrive as ``Incoming(channel,
        ...)``, all of them and in order (no consolidation: a queryable may send several
        payloads on one key), error replies are logged (a timeout only at info level:
        the query may have been dropped, and whoever asked asks again)."""
        on_sample = self._incoming(channel)

        def on_reply(reply: zenoh.Reply) -> None:
            if reply.ok is not None:
                on_sample(reply.ok)
            elif reply.err is not None:  # a timeout is routine: a dropped query is asked again
                text = reply.err.payload.to_string()
                (log.info if text == "Timeout" else log.warning)("query %s: %s", key, text)

        self.session.get(zenoh.Selector(key, zenoh.Parameters(parameters)),
                         _direct(on_reply), timeout=timeout_s,
                         consolidation=zenoh.ConsolidationMode.NONE,  # every reply
                         congestion_control=zenoh.CongestionControl.DROP)  # asked again

    def fetch(self, key: str, timeout_s: float, payload: bytes | None = None) -> bytes:
        """The first reply to a query of ``key`` (with ``payload``, if any), waiting at
        most ``timeout_s``; raise ``SessionError`` on an error reply or when none comes."""
        for reply in self.session.get(key, timeout=timeout_s, payload=payload):
            if reply.ok is not None:
                return reply.ok.payload.to_bytes()
            if reply.err is not None:
                raise SessionError(reply.err.payload.to_string())
        raise SessionError(f"no answer on {key} within {timeout_s:g} s")

    def next(self, timeout_s: float | None) -> BusEvent | None:
        """The next event, waiting at most ``timeout_s`` (None: no limit); None if none."""
        try:
            return self._events.get(timeout=timeout_s)
        except queue.Empty:
            return None

    # --- output -------------------------------------------------------------------------

    def announce(self, role: str, ident: int) -> None:
        """Declare this process's liveliness token."""
        self._entities.append(self.session.liveliness().declare_token(
            alive_key(self.run, role, ident)))

    def answer(self, key: str, respond: Callable[[zenoh.Query], None]) -> None:
        """Serve queries of ``key`` with ``respond(query)``, which runs on a Zenoh thread
        (it must only read state that is safe to share)."""
        def on_query(q: zenoh.Query) -> None:
            with q:
                try:
                    respond(q)
                except Exception as err:  # a failing reply must not kill Zenoh's thread
                    log.error("answering %s: %s", key, err)
                    q.reply_err(str(err))

        self._entities.append(self.session.declare_queryable(key, _direct(on_query)))

    def put(self, key: str, payload: bytes) -> None:
        """Publish ``payload`` on ``key`` (reliably; blocking or dropping under
        congestion, as the bus was opened)."""
        pub = self._publishers.get(key)
        if pub is None:
            pub = self._publishers[key] = self.session.declare_publisher(
                key, congestion_control=self._congestion)
        try:
            pub.put(payload)
        except zenoh.ZError as err:
            raise SessionError(f"cannot publish on {key}: {zenoh_reason(err)}") from None


class RejectionLog:
    """Logs rejected messages: the first ``first`` in full, then one line per ``every``
    (a flood of bad messages must not flood the log, nor block a process on a full
    stderr pipe)."""

    def __init__(self, logger: logging.Logger, first: int = 20, every: int = 1000) -> None:
        self._log, self._first, self._every = logger, first, every
        self.count = 0

    def __call__(self, text: str, *args: object) -> None:
        self.count += 1
        if self.count <= self._first:
            self._log.warning(text, *args)
        elif self.count % self._every == 0:
            self._log.warning("%d messages rejected so far (only the first %d logged)",
                              self.count, self._first)


def decode_incoming(ev: Incoming | Request, expect: type, run: str) -> Any:
    """Decode and validate ``ev`` as a message of type ``expect`` of run ``run`` whose
    sender id is the robot id of its key; raise ``ProtocolError`` otherwise."""
    msg = decode(ev.payload, expect=expect)
    if msg.run != run:
        raise ProtocolError(f"message of run {msg.run!r}, not {run!r}")
    if msg.sender != ev.key.robot:
        raise ProtocolError(f"sender id {msg.sender} does not match its key ({ev.key.robot})")
    return msg
