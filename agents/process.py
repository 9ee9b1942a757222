"""`cslam agent --id K`: one robot as a process, the thin shell around ``Agent``.

Start: wait for the world's liveliness token, fetch this robot's ``AgentConfig`` from
the world, subscribe to its own sensor key, then declare its own token (the world
starts once every agent's token is there).

Every event (sensor data, a neighbour's consensus message, a process coming or going,
a passed deadline) reaches the agent in this one thread, through ``Bus.next``; what
the agent returns is published at once. Consensus messages pass through an ``Inbox``
(the neighbour-only rule and delivery in step with the agent, as in the one-process
driver). The agent subscribes to the consensus keys of the robots that are its
neighbours at a timestep still open to messages (the one it works on and the one
before), and undeclares the others.

The subscription race: a new neighbour may publish its first message of timestep t
before this agent has learnt at t that they are neighbours and subscribed. So each
agent keeps its own consensus payloads of its latest two timesteps and answers queries
for them; on subscribing to a neighbour, the agent queries it for its messages since
that timestep, for this robot. Zenoh delivers the subscription's declaration to the
neighbour before the query (declarations go first, on the same link), so a message is
either in the reply or published after the subscription took effect; copies of a
message that comes both ways are dropped by the ``Inbox``. If the neighbour's token is
not visible yet (no direct link to it: peers do not relay), the query waits until it
appears. As a safety net, when the consensus has not moved for ``retry_s`` (a quarter
of the deadline, at most 1 s), the agent asks its neighbours of the timestep again.
Lock-step runs lose nothing.

It keeps its reports and answers queries for them (``History``), for a recorder started
again mid-run. The agent also subscribes to its current neighbours' reports: sensor data
of t + 1 waits in a ``SenseGate`` until each neighbour of t has reported t, so that all
their messages of t are in first (Zenoh keeps one peer's messages in order, and the
callbacks run in that order). A neighbour's report that has not come for ``retry_s``
is asked for again (a report lost on the way held the robot for the whole deadline,
and its neighbours, waiting for its messages, with it).

End: when the world's token vanishes (after the final timestep's reports, or because
it died), the agent waits for the reports of its last neighbours (at most the
deadline: their last messages may still be on the way), publishes its traffic and
leaves, after a run that ended (not a world that died), once every recorder has (at
most ``LINGER_S``): a recorder may still ask for a report that was lost on the way.
A neighbour that has reported the timestep the agent works on is not waited for there
(``PeerFinished``: its report came after all its messages of it), and sensor data of a
later timestep tell the agent it is behind the world (``NewerData``, real-time mode).
A neighbour whose token vanishes is not waited for (``PeerLeft``); when it comes back
(the robot's agent was started again), it is a fresh robot in a frame of its own
(``PeerJoined``), waited for again, that merges back by the frame agreement.
"""

from __future__ import annotations

import logging
import threading
import time

import zenoh

from agents import kernels
from agents.agent import (
    CONSENSUS,
    REPORT,
    SENSE,
    Agent,
    Deadline,
    Event,
    NewerData,
    PeerFinished,
    PeerJoined,
    PeerLeft,
    Received,
    Send,
)
from agents.gate import SenseGate
from agents.inbox import Envelope, Inbox
from protocol import (
    WORLD_ID,
    AgentConfig,
    ProtocolError,
    Report,
    SensorData,
    decode,
    encode,
    peek,
)
from protocol.accounting import ANY, Ledger
from protocol.bus import (
    FROM,
    STOP_POLL_S,
    Bus,
    History,
    Incoming,
    Presence,
    RejectionLog,
    decode_incoming,
    retry_after,
    signals_as_flag,
)
from protocol.keys import AGENT, CONFIG, RECORDER, STATS, WORLD, agent_key, robot_world_key
from protocol.session import SessionError

log = logging.getLogger("cslam.agent")

INVALID = "invalid"  # ledger kind of a payload whose header cannot be read
MAX_STATS_REASONS = 1000  # reasons of refused reports kept for the traffic stats
LINGER_S = 5.0  # how long an agent waits at the end for the recorders to leave, at most


class Recent:
    """This agent's own consensus payloads of its latest ``keep`` timesteps, for
    neighbours that subscribed late; shared with the Zenoh thread that answers."""

    def __init__(self, keep: int = 2) -> None:
        self._keep = keep
        self._sent: dict[int, list[tuple[str, tuple[int, ...], bytes]]] = {}
        self._lock = threading.Lock()

    def add(self, t: int, kind: str, to: tuple[int, ...], payload: bytes) -> None:
        with self._lock:
            self._sent.setdefault(t, []).append((kind, to, payload))
            for old in [s for s in self._sent if s <= t - self._keep]:
                del self._sent[old]

    def since(self, t: int, robot: int) -> list[tuple[str, bytes]]:
        """The payloads of timestep ``t`` on that were meant for ``robot``, in order."""
        with self._lock:
            return [(kind, payload) for s in sorted(self._sent) if s >= t
                    for kind, to, payload in self._sent[s] if robot in to]


def fetch_config(bus: Bus, robot: int, timeout_s: float) -> AgentConfig:
    """Wait for the world of the bus's run, then fetch robot ``robot``'s configuration;
    ``SessionError`` if the world does not show up or answers with an error."""
    if not bus.wait_for(WORLD, timeout_s):
        raise SessionError(f"no world of run {bus.run!r} within {timeout_s:g} s "
                           "(is it running, with the same --run?)")
    try:
        payload = bus.fetch(robot_world_key(bus.run, robot, CONFIG), timeout_s)
        config = decode(payload, expect=AgentConfig)
    except (SessionError, ProtocolError) as err:
        raise SessionError(f"robot {robot}: no configuration from the world of run "
                           f"{bus.run!r}: {err}") from None
    if config.robot != robot or config.run != bus.run:
        raise SessionError(f"robot {robot}: the world sent the configuration of robot "
                           f"{config.robot} of run {config.run!r}")
    return config


class AgentProcess:
    """Runs one ``Agent`` on ``bus``; ``run()`` returns when the world has left."""

    def __init__(self, bus: Bus, config: AgentConfig, deadline_s: float) -> None:
        self.bus = bus
        self.run_id = config.run
        self.robot = config.robot
        self.agent = Agent(config, deadline_s=deadline_s)
        self.ledger = Ledger()
        self.inbox = Inbox(on_drop=self._on_drop)
        self.recent = Recent()
        self.reports = History()  # for a recorder that missed them
        self.gate = SenseGate(deadline_s)
        self._subs: dict[int, tuple[zenoh.Subscriber, zenoh.Subscriber]] = {}
        self._unqueried: dict[int, int] = {}  # subscribed, not yet visible: robot -> from t
        self._visible: set[int] = set()  # agents whose token this process sees
        self._recorders: set[int] = set()  # recorders whose token this process sees
        self.rejections: list[str] = []  # neighbours' reports this shell refused
        self._log_rejected = RejectionLog(log)
        self._last_sense = -1
        self._final = False  # the world's data of the final timestep came
        self._world_gone_at: float | None = None
        # A safety net: when the consensus makes no progress for a while, ask the
        # neighbours again for their messages of this timestep (copies are dropped).
        self.retry_s = retry_after(deadline_s)
        self._progress: tuple[int, int, float] = (-1, 0, 0.0)  # timestep, iteration, when
        self._reports_asked = 0.0  # when this process last asked for late reports

    def run(self) -> None:
        """Serve until the world leaves, then publish the traffic. SIGINT and SIGTERM
        end it (``KeyboardInterrupt``) once the timestep at hand is finished with the
        messages that came and the traffic is published."""
        run = self.run_id
        self.bus.subscribe(robot_world_key(run, self.robot, SENSE), SENSE)
        self.bus.answer(agent_key(run, self.robot, CONSENSUS), self._answer)
        self.bus.answer(agent_key(run, self.robot, REPORT), self._answer_reports)
        self.bus.watch(AGENT)
        self.bus.watch(RECORDER)
        self.bus.announce(AGENT, self.robot)
        with signals_as_flag() as stopped:
            while not self._done() and not stopped():
                self._serve_one()
            interrupted = stopped()
        if interrupted:
            t = self.agent.timestep
            while self.agent.deadline is not None and self.agent.timestep == t:
                self._handle(Deadline())  # the current row, with what came
        stats = self.ledger.stats(run, AGENT, self.robot, self.rejections)
        self.bus.put(agent_key(run, self.robot, STATS), encode(stats))
        if interrupted:
            raise KeyboardInterrupt
        if self._final:  # a world that died mid-run: no final report is awaited
            self._linger()

    def _linger(self) -> None:
        """Answer queries (on Zenoh's threads) until every recorder has left, at most
        ``LINGER_S``: a recorder asks again for a report it lost, and one lost as this
        process left (its shared-memory buffers go with it) could not be asked for."""
        until = time.monotonic() + LINGER_S
        while self._recorders and (left := until - time.monotonic()) > 0:
            ev = self.bus.next(min(left, STOP_POLL_S))
            if isinstance(ev, Presence) and ev.role == RECORDER:
                self._on_presence(ev)

    def _serve_one(self) -> None:
        """Wait for the next event (or deadline) and handle it."""
        wake = min((d for d in (self.agent.deadline, self.gate.deadline(),
                                self._retry_at(), self._reports_retry_at(),
                                self._leave_by()) if d is not None),
                   default=time.monotonic() + STOP_POLL_S)
        ev = self.bus.next(min(max(wake - time.monotonic(), 0.0), STOP_POLL_S))
        if isinstance(ev, Incoming):
            self._on_incoming(ev)
        elif isinstance(ev, Presence):
            self._on_presence(ev)
        deadline = self.agent.deadline
        if deadline is not None and time.monotonic() >= deadline:
            self._handle(Deadline())
        self._release_senses()
        self._retry_if_stalled()
        self._ask_for_late_reports()

    def _done(self) -> bool:
        """The world has left, and so has every neighbour of the last timestep, or it
        has reported it (so all its messages are in), or the deadline passed."""
        if self._world_gone_at is None:
            return False
        t = self._last_sense
        late = self.gate.unreported(t, self.inbox.neighbours_at(t), self._visible)
        return not late or time.monotonic() >= self._world_gone_at + self.gate.wait_s

    def _leave_by(self) -> float | None:
        return None if self._world_gone_at is None else self._world_gone_at + self.gate.wait_s

    # --- events -------------------------------------------------------------------------

    def _on_incoming(self, ev: Incoming) -> None:
        sender = ev.key.robot
        if ev.channel == SENSE:
            self._on_sense(ev.payload)
            return
        if ev.channel == REPORT:
            self.ledger.received(sender, REPORT, len(ev.payload))
            try:
                rep: Report = decode_incoming(ev, Report, self.run_id)
            except ProtocolError as err:
                self._log_rejected("robot %d rejected a report of robot %d: %s", self.robot,
                            sender, err)
                if len(self.rejections) < MAX_STATS_REASONS:  # a flood is logged, not kept
                    self.rejections.append(f"{sender}: report: {err}")
                return
            self.gate.reported(sender, rep.t)
            if sender in self.agent.waiting_for:  # at a timestep the sender is done with
                self._deliver_ready()
            return
        try:
            env = Envelope.of(sender, ev.payload)
        except ProtocolError:  # the agent decodes it, rejects it and reports why
            self.ledger.received(sender, INVALID, len(ev.payload))
            self._handle(Received(CONSENSUS, sender, ev.payload))
            return
        log.debug("robot %d got a %s of robot %d (t %d, iteration %d)", self.robot,
                  env.kind, sender, env.t, env.iteration)
        self.inbox.offer(env)
        self._deliver_ready()

    def _on_sense(self, payload: bytes) -> None:
        self.ledger.received(WORLD_ID, SENSE, len(payload))
        try:
            msg = decode(payload, expect=SensorData)
        except ProtocolError:
            msg = None  # the agent rejects it and reports why
        t = None
        if (msg is not None and msg.run == self.run_id and msg.robot == self.robot
                and msg.t > self._last_sense):
            t = self._last_sense = msg.t
            self._final = msg.final
            self.inbox.on_sense(msg.t, msg.nbr_ids.tolist())
            self._sync_subscriptions()
        self.gate.add(t, payload, time.monotonic())
        if t is not None:  # it only tells the agent: nothing to send or hand over
            self._emit(self.agent.handle(NewerData(t), time.monotonic()))

    def _release_senses(self) -> None:
        """Hand the agent the sensor data the gate lets through."""
        while (payload := self.gate.pop_ready(time.monotonic(), self.inbox.neighbours_at,
                                              self._visible)) is not None:
            self._handle(Received(SENSE, WORLD_ID, payload))

    def _on_presence(self, ev: Presence) -> None:
        if ev.role == RECORDER:
            (self._recorders.add if ev.alive else self._recorders.discard)(ev.ident)
            return
        if ev.role == WORLD:
            if not ev.alive and self._world_gone_at is None:
                if self._final:
                    log.info("robot %d: the world has left", self.robot)
                else:
                    log.warning("robot %d: the world of run %s is gone before the end "
                                "(last timestep %d); stopping", self.robot, self.run_id,
                                self._last_sense)
                self._world_gone_at = time.monotonic()
            return
        if ev.ident == self.robot:
            return
        if ev.alive:
            self._visible.add(ev.ident)
            self._handle(PeerJoined(ev.ident))
            if ev.ident in self._unqueried:
                self._query(ev.ident, self._unqueried.pop(ev.ident))
        else:
            self._visible.discard(ev.ident)
            self._handle(PeerLeft(ev.ident))

    def _handle(self, event: Event) -> None:
        """Feed the agent one event, publish what it says, deliver what it now needs."""
        self._emit(self.agent.handle(event, time.monotonic()))
        self._deliver_ready()

    def _deliver_ready(self) -> None:
        """Hand the agent every held message it may have now; then, if it still waits
        for a neighbour that has reported the timestep at hand, tell it that nothing
        more of that neighbour's will come (its report came after all its messages of
        the timestep), and go on."""
        while True:
            while (env := self.inbox.pop_ready(self.agent)) is not None:
                self.ledger.received(env.sender, env.kind, len(env.payload))
                self._emit(self.agent.handle(Received(CONSENSUS, env.sender, env.payload),
                                             time.monotonic()))
            t, waiting = self.agent.timestep, self.agent.waiting_for
            finished = self.gate.reported_since(t, waiting)
            if not finished:
                break
            log.debug("robot %d: robot %d has finished timestep %d without it", self.robot,
                      finished[0], t)
            self._emit(self.agent.handle(PeerFinished(finished[0], t), time.monotonic()))
            if (self.agent.timestep, self.agent.waiting_for) == (t, waiting):
                break  # the agent had no use for it: nothing more to hand over
        self._sync_subscriptions()

    def _on_drop(self, env: Envelope, reason: str) -> None:
        log.debug("robot %d dropped a %s of robot %d: %s", self.robot, env.kind,
                  env.sender, reason)
        self.ledger.dropped(env.sender, env.kind, len(env.payload))

    # --- output -------------------------------------------------------------------------

    def _emit(self, sends: list[Send]) -> None:
        for send in sends:
            size = len(send.payload)
            if send.channel == CONSENSUS:
                head = peek(send.payload)
                self.recent.add(head.t, head.kind, send.to, send.payload)
                self.bus.put(agent_key(self.run_id, self.robot, CONSENSUS), send.payload)
                self.ledger.sent(send.to, head.kind, size)
            elif send.channel == REPORT:
                self.bus.put(agent_key(self.run_id, self.robot, REPORT), send.payload)
                self.ledger.sent([ANY], REPORT, size)
                self.reports.add(peek(send.payload).t, send.payload)

    def _answer_reports(self, query: zenoh.Query) -> None:
        for payload in self.reports.answer(query, agent_key(self.run_id, self.robot, REPORT)):
            self.ledger.replayed(ANY, REPORT, len(payload))

    def _answer(self, query: zenoh.Query) -> None:
        """Reply to a neighbour's query with this agent's recent messages for it."""
        params = query.parameters
        try:
            robot, since = int(params.get("robot") or ""), int(params.get("from") or "")
        except ValueError:
            query.reply_err("expected the parameters robot=<id>;from=<timestep>")
            return
        key = agent_key(self.run_id, self.robot, CONSENSUS)
        for kind, payload in self.recent.since(since, robot):
            query.reply(key, payload)
            self.ledger.replayed(robot, kind, len(payload))

    # --- subscriptions ------------------------------------------------------------------

    def _sync_subscriptions(self) -> None:
        """Subscribe to the consensus and report keys of the current neighbours, and
        only those."""
        wanted = self.inbox.neighbours()
        for k in [k for k in self._subs if k not in wanted]:
            for sub in self._subs.pop(k):
                self.bus.unsubscribe(sub)
            self._unqueried.pop(k, None)
        for k, since in wanted.items():
            if k in self._subs:
                continue
            self._subs[k] = (
                self.bus.subscribe(agent_key(self.run_id, k, CONSENSUS), CONSENSUS),
                self.bus.subscribe(agent_key(self.run_id, k, REPORT), REPORT))
            if k in self._visible:
                self._query(k, since)
            else:
                self._unqueried[k] = since

    def _retry_at(self) -> float | None:
        """When to ask the neighbours again if the consensus stays where it is."""
        if self.agent.deadline is None:
            return None
        t, iteration, since = self._progress
        if (t, iteration) != (self.agent.timestep, self.agent.iteration):
            return time.monotonic() + self.retry_s
        return since + self.retry_s

    def _retry_if_stalled(self) -> None:
        now = time.monotonic()
        t, iteration = self.agent.timestep, self.agent.iteration
        if self._progress[:2] != (t, iteration):
            self._progress = (t, iteration, now)
        elif self.agent.deadline is not None and now >= self._progress[2] + self.retry_s:
            self._progress = (t, iteration, now)
            for k in sorted(self.inbox.neighbours_at(t) & self._visible):
                log.info("robot %d: no progress at timestep %d, iteration %d for %.1f s; "
                         "asking robot %d again", self.robot, t, iteration, self.retry_s, k)
                self._query(k, t)

    def _late_reports(self) -> tuple[float, int, list[int]] | None:
        """``(when, t, robots)``: the neighbours whose report of timestep t this process
        waits for (for the sensor data the gate holds, or, once the world has left, of
        the last timestep), and when to ask them again; None when it waits for none."""
        held = self.gate.held()
        if held is not None:
            t, since = held[0] - 1, held[1]
        elif self._world_gone_at is not None:
            t, since = self._last_sense, self._world_gone_at
        else:
            return None
        late = self.gate.unreported(t, self.inbox.neighbours_at(t), self._visible)
        return (max(since, self._reports_asked) + self.retry_s, t, late) if late else None

    def _reports_retry_at(self) -> float | None:
        late = self._late_reports()
        return None if late is None else late[0]

    def _ask_for_late_reports(self) -> None:
        now = time.monotonic()
        late = self._late_reports()
        if late is None or now < late[0]:
            return
        self._reports_asked = now
        _, t, robots = late
        for k in robots:
            log.info("robot %d: no report of timestep %d from robot %d for %.1f s; asking "
                     "again", self.robot, t, k, self.retry_s)
            self.bus.query(agent_key(self.run_id, k, REPORT), REPORT, {FROM: str(t)})

    def _query(self, robot: int, since: int) -> None:
        log.debug("robot %d asks robot %d for its messages since timestep %d", self.robot,
                  robot, since)
        self.bus.query(agent_key(self.run_id, robot, CONSENSUS), CONSENSUS,
                       {"robot": str(self.robot), "from": str(since)})


def serve(robot: int, run: str, config: zenoh.Config, deadline_s: float,
          join_timeout_s: float) -> None:
    """Run robot ``robot``'s agent in run ``run`` until the world leaves."""
    with Bus.open(config, run, drop=True) as bus:  # a cut link must not stop it
        agent_config = fetch_config(bus, robot, join_timeout_s)
        log.info("robot %d: configured (%s, %d particles)", robot, agent_config.method,
                 agent_config.particles)
        process = AgentProcess(bus, agent_config, deadline_s)
        if process.agent.params.kernels:  # load them now, not inside the first timestep
            kernels.warm_up()
        process.run()
