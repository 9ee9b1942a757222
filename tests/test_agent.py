"""The agent as a sans-IO state machine, and the one-process driver's routing."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from agents.agent import (
    CONSENSUS,
    REPORT,
    SENSE,
    Agent,
    Deadline,
    NewerData,
    PeerFinished,
    PeerJoined,
    PeerLeft,
    Phase,
    Received,
    Send,
)
from agents.inbox import Envelope, Inbox
from agents.se2 import compose
from cslam.driver import LocalNetwork
from protocol import ConsensusMsg, Report, SensorData, decode, encode
from protocol.messages import FRAME_STRIDE, frame_id, frame_origin
from tests.factories import (
    agent_config,
    consensus_msg,
    random_particles,
    scenario_text,
    sensor_data,
)
from world.scenario import load_scenario, parse_scenario
from world.simulation import World


def only(sends: list[Send], channel: str) -> list[Send]:
    return [s for s in sends if s.channel == channel]


def report_of(sends: list[Send]) -> Report:
    (rep,) = only(sends, REPORT)
    msg = decode(rep.payload)
    assert isinstance(msg, Report)
    return msg


def sense(agent: Agent, t: int, nbrs: tuple[int, ...] = (), now: float = 0.0,
          **kw: object) -> list[Send]:
    msg = sensor_data(robot=agent.robot, t=t, nbrs=nbrs, **kw)
    return agent.handle(Received(SENSE, 0, encode(msg)), now)


def test_alone_a_robot_reports_at_once_in_single_mode() -> None:
    agent = Agent(agent_config())
    out = sense(agent, 0)
    rep = report_of(out)
    assert not only(out, CONSENSUS)
    assert (rep.t, rep.mode, rep.iterations, rep.frame) == (0, "single", 0, 1)
    assert rep.map_means.shape[0] == 3  # three observations, three new landmarks
    assert agent.phase is Phase.IDLE and agent.deadline is None


def test_with_a_neighbour_it_publishes_and_waits_until_the_deadline() -> None:
    agent = Agent(agent_config(method="posterior", iterations=3), deadline_s=2.0)
    out = sense(agent, 0, nbrs=(2,), now=10.0)
    (msg,) = only(out, CONSENSUS)
    assert msg.to == (2,) and not only(out, REPORT)
    cm = decode(msg.payload)
    assert isinstance(cm, ConsensusMsg) and (cm.t, cm.iteration, cm.change) == (0, 1, -1.0)
    assert agent.phase is Phase.ITERATING and agent.deadline == pytest.approx(12.0)
    # Nothing came: at the deadline it goes on alone, through iterations 2 and 3
    # without waiting again for the neighbour that missed it.
    out = agent.handle(Deadline(), 12.0)
    assert [decode(m.payload).iteration for m in only(out, CONSENSUS)] == [2, 3]
    rep = report_of(out)
    assert rep.mode == "single" and rep.wait_ms == pytest.approx(2000.0)
    assert agent.phase is Phase.IDLE
    # The next timestep waits for it again; a neighbour that left is not waited for.
    sense(agent, 1, nbrs=(2,), now=13.0)
    assert agent.deadline == pytest.approx(15.0)
    rep = report_of(agent.handle(PeerLeft(2), 13.5))
    assert rep.mode == "single" and rep.wait_ms == pytest.approx(500.0)


def test_a_neighbour_that_left_and_came_back_is_waited_for_again() -> None:
    agent = Agent(agent_config(method="posterior", iterations=3), deadline_s=2.0)
    agent.handle(PeerLeft(2), 0.0)
    report_of(sense(agent, 0, nbrs=(2,)))  # not waited for: done at once
    agent.handle(PeerJoined(2), 1.0)  # robot 2's agent started again
    out = sense(agent, 1, nbrs=(2,), now=1.0)
    assert only(out, CONSENSUS) and not only(out, REPORT)
    assert agent.phase is Phase.ITERATING  # waiting for the new robot 2
    agent.handle(PeerJoined(3), 1.5)  # a robot that never left: nothing changes
    assert agent.phase is Phase.ITERATING


def test_a_neighbour_that_has_finished_the_timestep_is_not_waited_for() -> None:
    agent = Agent(agent_config(method="posterior", iterations=3), deadline_s=2.0)
    sense(agent, 5, nbrs=(2,), now=10.0)
    assert agent.waiting_for == [2]
    assert agent.handle(PeerFinished(2, 4), 10.1) == []  # done with an earlier one only
    assert agent.waiting_for == [2] and agent.phase is Phase.ITERATING
    # Robot 2 has reported timestep 7 (it is ahead): nothing more of timestep 5 will
    # come from it, so the agent goes on at once, not at its deadline.
    out = agent.handle(PeerFinished(2, 7), 10.3)
    assert [decode(m.payload).iteration for m in only(out, CONSENSUS)] == [2, 3]
    rep = report_of(out)
    assert rep.t == 5 and rep.wait_ms == pytest.approx(300.0)
    assert agent.phase is Phase.IDLE and agent.waiting_for == []
    sense(agent, 6, nbrs=(2,), now=11.0)
    assert agent.waiting_for == [2]  # the next timestep waits for it again


@pytest.mark.parametrize(("newer", "cut"), [(0, False), (1, True)])
def test_behind_the_world_an_agent_ends_the_consensus_with_the_iteration_at_hand(
        newer: int, cut: bool) -> None:
    """Real-time mode: once the world has published a later timestep, the agent stops
    iterating on this one (its neighbour hears it is done) and catches up."""
    alone_a, alone_b = _exchange(*_pair(iterations=4), 0)
    assert alone_a.iterations == alone_b.iterations >= 2
    a, b = _pair(iterations=4)
    a.handle(NewerData(newer), 0.0)  # timestep 0 itself: not behind
    ra, rb = _exchange(a, b, 0)
    assert ra.iterations == (1 if cut else alone_a.iterations)
    # Robot 2 is told, and goes on to the last iteration with robot 1's last state.
    assert rb.iterations == (4 if cut else alone_b.iterations)


def test_sensor_data_queued_behind_the_timestep_end_its_consensus_too() -> None:
    a, b = _pair(iterations=4)
    sense(a, 0, nbrs=(2,))
    (state_of_b,) = only(sense(b, 0, nbrs=(1,)), CONSENSUS)
    sense(a, 1, nbrs=(2,))  # queued behind timestep 0
    out = a.handle(Received(CONSENSUS, 2, state_of_b.payload), 0.0)
    sent = [decode(m.payload) for m in only(out, CONSENSUS)]
    assert [(m.KIND, m.t, m.iteration) for m in sent] == [("done", 0, 1), ("consensus", 1, 1)]
    assert report_of(out).iterations == 1


def test_a_robot_started_mid_run_is_in_a_frame_of_its_own() -> None:
    agent = Agent(agent_config(robot=3))
    assert report_of(sense(agent, 57)).frame == frame_id(3, 57) == 3 + 57 * FRAME_STRIDE
    assert frame_origin(frame_id(3, 57)) == (3, 57)
    assert frame_id(3, 0) == 3  # from the start: its robot id, as always
    assert report_of(sense(agent, 58)).frame == frame_id(3, 57)  # kept


def test_bad_messages_are_rejected_with_a_reason_and_counted() -> None:
    agent = Agent(agent_config())
    agent.handle(Received(SENSE, 0, b"\x00garbage"), 0.0)
    other = sensor_data(robot=2, t=0, nbrs=(1,))  # someone else's data
    agent.handle(Received(SENSE, 0, encode(other)), 0.0)
    out = sense(agent, 0, nbrs=(2,))
    neighbour = decode(only(out, CONSENSUS)[0].payload)
    assert isinstance(neighbour, ConsensusMsg)
    # A message claiming to come from robot 3 on robot 2's key.
    agent.handle(Received(CONSENSUS, 2, only(out, CONSENSUS)[0].payload), 0.0)
    out = agent.handle(PeerLeft(2), 1.0)
    rep = report_of(out)
    assert rep.rejected == 3
    assert rep.rejections[0].startswith("world: not a msgpack message")
    assert "robot 2" in rep.rejections[1]
    assert "does not match its key" in rep.rejections[2]
    assert rep.bytes_recv > 0  # rejected bytes still came over the wire


def _pair(method: str = "posterior", iterations: int = 4) -> tuple[Agent, Agent]:
    return (Agent(agent_config(robot=1, method=method, iterations=iterations)),
            Agent(agent_config(robot=2, method=method, iterations=iterations)))


def _exchange(a: Agent, b: Agent, t: int) -> tuple[Report, Report]:
    """Run one timestep of two linked agents by hand, delivering messages in order."""
    queue: list[tuple[Agent, Send]] = []
    reports: dict[int, Report] = {}
    for agent in (a, b):
        nbr = 2 if agent.robot == 1 else 1
        queue += [(agent, s) for s in sense(agent, t, nbrs=(nbr,))]
    while queue:
        sender, s = queue.pop(0)
        if s.channel == REPORT:
            reports[sender.robot] = report_of([s])
            continue
        receiver = b if sender is a else a
        queue += [(receiver, x) for x in
                  receiver.handle(Received(CONSENSUS, sender.robot, s.payload), 0.0)]
    return reports[1], reports[2]


def _bytes(reports: list[Report], peer: int, field: str) -> int:
    return sum(int(getattr(r, field)[r.peer_ids == peer].sum()) for r in reports)


def test_two_agents_iterate_and_count_the_same_bytes() -> None:
    a, b = _pair()
    reps_a, reps_b = [], []
    for t in range(3):
        ra, rb = _exchange(a, b, t)
        assert ra.iterations == rb.iterations >= 1
        reps_a.append(ra)
        reps_b.append(rb)
    # No detections: the frames stay apart, so nothing is fused.
    assert ra.mode == rb.mode == "single" and ra.nbr_types.tolist() == [3]
    # A message that arrives after its timestep's report (a neighbour's "done") is
    # counted in the next report: over a run the two ends agree exactly.
    reps_a.append(report_of(sense(a, 3)))
    reps_b.append(report_of(sense(b, 3)))
    assert _bytes(reps_a, 2, "peer_bytes_sent") == _bytes(reps_b, 1, "peer_bytes_recv") > 0
    assert _bytes(reps_b, 1, "peer_bytes_sent") == _bytes(reps_a, 2, "peer_bytes_recv") > 0
    assert sum(r.msgs_sent for r in reps_a) == sum(r.msgs_recv for r in reps_b)


def test_messages_that_arrive_before_the_sensor_data_are_used() -> None:
    a, b = _pair(iterations=2)
    early = only(sense(b, 0, nbrs=(1,)), CONSENSUS)[0]
    a.handle(Received(CONSENSUS, 2, early.payload), 0.0)  # before a's own timestep 0
    out = sense(a, 0, nbrs=(2,))
    msgs = [decode(s.payload) for s in only(out, CONSENSUS)]
    # Iteration 1 was completed with b's early message: a is already at iteration 2.
    assert [m.iteration for m in msgs] == [1, 2]


@pytest.mark.parametrize("detect_prob", [1.0, 0.2])
def test_a_neighbours_landmark_is_taken_once_its_count_reaches_three(
        detect_prob: float) -> None:
    # Three sightings at detect_prob 1; at 0.2, where a sighting counts 8, one (a count
    # of 2 there is a landmark seen once and then missed 6 times).
    below, enough = 2, 3 if detect_prob == 1.0 else 8
    agent = Agent(agent_config(robot=1, detect_prob=detect_prob, iterations=1))
    sense(agent, 0, nbrs=(2,), n_obs=0)
    theirs = random_particles(n=25, m=2, seed=3)
    theirs.labels = np.tile(np.array([100, 101], np.int64), (25, 1))
    theirs.counts = np.tile(np.array([below, enough], np.int16), (25, 1))
    msg = consensus_msg(theirs, sender=2, t=0, iteration=1, frame=agent.frame)
    report_of(agent.handle(Received(CONSENSUS, 2, encode(msg)), 0.0))
    assert set(agent.ps.labels[agent.ps.labels >= 0].tolist()) == {101}


@pytest.mark.parametrize("third", [False, True])
def test_a_landmark_both_hold_under_different_labels_takes_the_smaller_on_both(
        third: bool) -> None:
    # Global data association (20)-(22) in the agent: our landmark 10 and neighbour 2's
    # 5 lie at the same place, 11 is held by both; after one iteration we call it 5 and
    # have fused their estimates. A third robot that still calls it 10 is associated
    # with the map as relabelled, and fused too.
    nbrs = (2, 3) if third else (2,)
    agent = Agent(agent_config(robot=1, iterations=1))
    sense(agent, 0, nbrs=nbrs, n_obs=0)
    where = np.array([[10.0, 0.0], [0.0, 10.0]])
    agent.ps = random_particles(n=25, m=2, seed=4, labels=np.tile(np.array([10, 11]), (25, 1)))
    agent.ps.means[:] = where
    agent.ps.covs[:] = 0.1 * np.eye(2)
    for k in nbrs:
        labels = np.array([5 if k == 2 else 10, 11])
        theirs = random_particles(n=25, m=2, seed=4 + k, labels=np.tile(labels, (25, 1)))
        theirs.means[:] = where + 0.06
        theirs.covs[:] = 0.1 * np.eye(2)
        msg = consensus_msg(theirs, sender=k, t=0, iteration=1, frame=agent.frame)
        out = agent.handle(Received(CONSENSUS, k, encode(msg)), 0.0)
    report_of(out)
    assert set(agent.ps.labels[agent.ps.labels >= 0].tolist()) == {5, 11}
    # Metropolis weights: 1/2 each with one neighbour, 1/3 each with two.
    pull = 0.03 if not third else 0.04
    assert np.allclose(agent.ps.means[:, :2], where + pull, atol=1e-9)


def test_a_label_both_hold_is_never_matched_again() -> None:
    # Neighbour 2 holds our 11 where we hold 10, and its 5 far away: association looks
    # only at the labels the other side lacks (our 10, its 5): nothing is matched to 10.
    agent = Agent(agent_config(robot=1, iterations=1))
    sense(agent, 0, nbrs=(2,), n_obs=0)
    agent.ps = random_particles(n=25, m=2, seed=4, labels=np.tile(np.array([10, 11]), (25, 1)))
    agent.ps.means[:] = np.array([[10.0, 0.0], [0.0, 10.0]])
    agent.ps.covs[:] = 0.1 * np.eye(2)
    theirs = random_particles(n=25, m=2, seed=6, labels=np.tile(np.array([11, 5]), (25, 1)))
    theirs.means[:] = np.array([[10.06, 0.06], [-40.0, -40.0]])
    theirs.covs[:] = 0.1 * np.eye(2)
    msg = consensus_msg(theirs, sender=2, t=0, iteration=1, frame=agent.frame)
    report_of(agent.handle(Received(CONSENSUS, 2, encode(msg)), 0.0))
    assert {10, 11} <= set(agent.ps.labels[agent.ps.labels >= 0].tolist())
    ten = agent.ps.labels == 10
    assert np.allclose(agent.ps.means[ten], [10.0, 0.0], atol=1e-9)  # nothing fused in


def test_the_single_method_never_communicates() -> None:
    agent = Agent(agent_config(method="single"))
    out = sense(agent, 0, nbrs=(2, 3))
    assert not only(out, CONSENSUS) and report_of(out).mode == "single"


def _small_world(robots: int, **kw: object) -> World:
    return World(parse_scenario(scenario_text(robots=robots, **kw), "small.toml"), "t")


def test_driver_delivers_only_to_current_neighbours() -> None:
    world = _small_world(3, steps=30)
    net = LocalNetwork([world.agent_config(k) for k in world.robot_ids])
    seen: dict[int, set[int]] = {k: set() for k in world.robot_ids}
    while (ws := world.step()) is not None:
        links = ws.truth.links
        ids = ws.truth.robot_ids.tolist()
        for rep in net.step(ws.sensor):
            k = rep.sender
            seen[k] |= set(rep.peer_ids[rep.peer_bytes_recv > 0].tolist())
            linked = {ids[j] for j in np.nonzero(links[ids.index(k)] > 0)[0]}
            assert set(rep.nbr_ids.tolist()) == linked
            assert set(rep.peer_ids[rep.peer_bytes_recv > 0].tolist()) <= linked
    assert seen[1] == {2} and seen[2] == {1}  # robot 3 is never in their range
    assert seen[3] == set()


def test_driver_offers_a_message_only_to_robots_whose_neighbour_sent_it(
        monkeypatch: pytest.MonkeyPatch) -> None:
    # As the network brings it only to the subscribers of the sender's key; offering it
    # to every robot gave the same results at a cost quadratic in the team's size.
    from_neighbour: list[bool] = []
    offer = Inbox.offer

    def spy(inbox: Inbox, env: Envelope) -> None:
        from_neighbour.append(env.sender in inbox.neighbours_at(env.t))
        offer(inbox, env)

    monkeypatch.setattr(Inbox, "offer", spy)
    world = _small_world(3, steps=30)
    net = LocalNetwork([world.agent_config(k) for k in world.robot_ids])
    while (ws := world.step()) is not None:
        net.step(ws.sensor)
    assert len(from_neighbour) > 20 and all(from_neighbour)


def test_two_robots_that_meet_merge_frames_and_maps() -> None:
    world = _small_world(2, steps=40, method="posterior", iterations=5)
    net = LocalNetwork([world.agent_config(k) for k in world.robot_ids])
    last: dict[int, Report] = {}
    while (ws := world.step()) is not None:
        for rep in net.step(ws.sensor):
            last[rep.sender] = rep
    assert last[1].frame == last[2].frame == 1
    assert last[2].mode == "multi"
    # Robot 2 now holds robot 1's landmarks too: the maps share most labels.
    shared = np.intersect1d(last[1].map_labels, last[2].map_labels)
    assert shared.size >= 0.8 * min(last[1].map_labels.size, last[2].map_labels.size)


def _headingless(msg: SensorData) -> SensorData:
    """The sensor data with relative headings not measured (as in recorded data)."""
    return replace(msg, det=msg.det * np.array([1.0, 1.0, 0.0]),
                   det_has_heading=np.zeros_like(msg.det_has_heading))


@pytest.mark.parametrize("one_way", [False, True])
def test_robots_merge_from_detections_without_heading(one_way: bool) -> None:
    """Mutual headingless detections give the relative heading from the two bearings;
    one-way ones (robot 1's detections dropped) are paired over a window."""
    world = _small_world(2, steps=45, method="posterior", iterations=3)
    net = LocalNetwork([world.agent_config(k) for k in world.robot_ids])
    last: dict[int, Report] = {}
    starts = {int(k): s for k, s in zip(world.info().robot_ids, world.info().starts,
                                        strict=True)}
    while (ws := world.step()) is not None:
        sensor = {k: _headingless(m) for k, m in ws.sensor.items()}
        if one_way:
            m = sensor[1]
            sensor[1] = replace(m, det_ids=m.det_ids[:0], det=m.det[:0],
                                det_has_heading=m.det_has_heading[:0])
        for rep in net.step(sensor):
            last[rep.sender] = rep
        truth = ws.truth
    assert last[2].frame == 1 and last[2].mode == "multi"
    # Robot 2's pose, mapped with robot 1's true start, is where robot 2 truly is.
    est = compose(starts[1], last[2].pose)
    true = truth.poses[truth.robot_ids.tolist().index(2)]
    assert np.hypot(*(est[:2] - true[:2])) < 3.0


def test_no_particle_ever_holds_a_label_twice() -> None:
    """With several neighbours, one's association can rename our labels after another's
    message was aligned with them: the alignment must follow, or a landmark held under
    its new label is copied in again (in the paper scenario, robot 4 at timestep 153)."""
    world = World(load_scenario("paper").with_overrides(steps=160, seed=1), "t")
    net = LocalNetwork([world.agent_config(k) for k in world.robot_ids])
    multi = 0
    while (ws := world.step()) is not None:
        multi += sum(rep.mode == "multi" for rep in net.step(ws.sensor))
        for agent in net.agents.values():
            for row in agent.ps.labels:
                held = row[row >= 0]
                assert np.unique(held).size == held.size, (agent.robot, ws.t)
    assert multi > 0
