"""The ego's receiving side: which lane a sample goes to, and the bookkeeping of every agent's batches.

Receiving: the Zenoh callback sorts each sample into a lane (one per configured agent, one per configured
peer ego, whose outputs are recorded) of a fair inbox (ego/inbox.py) and does nothing else; the outputs of an
ego that is no peer, tracks of an unknown agent and oversized payloads are counted and dropped right there,
unread. A lane that took more than LANE_WORK_S of the main thread within a second (valid but large
messages, many of them) is served only when the other lanes are empty, and an item of it is not started
when its lane's last one took longer than what is left of the tick's wait. The main thread serves the lanes round-robin, so a flood on one
key cannot delay a real agent's batch by more than one item per lane. A lane that brings more than
SUSPECT_REJECTS refusals within a second (a real agent sends 2.5 batches a second) is suspect for SUSPECT_S:
its backlog is dropped, the callback drops what comes on it without a look (`dropped_suspect`), and the ego
does not wait for its agent at a tick. Junk on one key then costs the other agents next to nothing; the
batches of an agent whose key is flooded are lost with the junk (only the router's ACL, router-acl.json5,
keeps an impersonator off an agent's key), and health names the lane.

Alignment is by grid tick: a batch more than FUTURE_TICKS ahead counts `from_future`, one for a tick
already processed `late`, a second one for the same (agent, tick) `duplicate`; a batch whose seq is below
the highest seen from its agent (but whose tick is still open) counts `reordered`, seq numbers that never
arrive count `seq_gap`. Each agent's clock offset is estimated from its `sent_at` against the
arrival time (the largest difference of the last CLOCK_WINDOW batches: the one with the least delay);
batches of an agent off by more than CLOCK_TOLERANCE_S count `clock_skewed`; a batch whose `sent_at` is
MAX_CLOCK_ERROR_S or more off its arrival is refused (`rejected_sent_at`), not booked. An agent is stale when its
liveliness token is gone or its last batch is more than STALE_TICKS old: health lists it.

`Intake` reads no clock of its own: the wall clock (seconds since the epoch) and a monotonic clock are
callables given to it, and arrival times come with each sample, so a test drives it with a clock it sets.
"""

from __future__ import annotations

import logging
import threading
from collections import Counter, deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass

from ego.inbox import FairInbox
from shared import keys, wire
from shared.errors import MessageError
from shared.timegrid import STEP_S
from shared.wire import TrackBatch, decode

log = logging.getLogger("coop-ego")
LANE_ITEMS = 4096  # per inbox lane: a real agent sends 2.5 batches a second
LANE_BYTES = 8 << 20
PEER = "~"  # a peer ego's inbox lane is PEER + its name (agent names cannot contain '~')
FUTURE_TICKS = 2  # a batch more than this far ahead of the ego's clock is a clock fault
SUSPECT_REJECTS = 500  # a short burst of junk is still counted reason by reason (tests/test_hostile.py)
SUSPECT_S = 2.0  # then its items are taken again: SUSPECT_REJECTS more refusals and it is suspect again
STALE_TICKS = 3  # an agent without a batch for this many ticks is stale (even if its token is still there)
CLOCK_WINDOW = 16
SEQ_WINDOW = 8  # a seq number missing while this many newer ones arrived is lost
CLOCK_TOLERANCE_S = 0.1
LANE_WORK_S = 0.05  # a lane that took more of the main thread than this within a second is served last
# a batch whose sent_at is further than this from its arrival is refused (`rejected_sent_at`) before its
# clock is booked: one forged timestamp then cannot blame the agent (clock_skewed) for CLOCK_WINDOW batches
MAX_CLOCK_ERROR_S = 30.0
OTHER_SCHEMAS = wire.published_by("ego")  # leaf -> spec of the messages other egos publish

InboxItem = tuple[str, bytes, int]  # (key, payload, arrival time in ns since the epoch)


@dataclass
class SeqState:
    """An agent's sequence numbers since it (re)started: the highest, the newest tick, those seen lately."""

    hi: int
    tick: int
    seen: set[int]
    first: int = -1

    def __post_init__(self) -> None:
        self.first = self.hi


class Intake:
    """Receiving for one ego: lanes, the fair inbox, and the per-agent seq/clock/suspect/staleness books.

    name: this ego's name (samples on its own output keys are echoes, dropped); agents: the configured
    agents, one inbox lane each. wall: the wall clock, seconds since the epoch (when an agent was last heard
    from); monotonic: seconds of a monotonic clock (the refusal windows and suspect periods).
    clock_speed: the simulated clock's speed (an agent is stale after STALE_TICKS ticks of simulated time).

    Threads: `admit`, `offer`, `receive` and `liveliness` run on the bus's threads (they touch only the
    inbox, the alive set and `bus_counters` under `bus_lock`); everything else runs on the main thread.
    """

    def __init__(self, name: str, agents: Sequence[str], *, wall: Callable[[], float],
                 monotonic: Callable[[], float], clock_speed: float = 1.0, peers: Sequence[str] = ()) -> None:
        self.name = name
        self.wall = wall
        self.monotonic = monotonic
        self.agent_set = set(agents)
        self.peer_set = set(peers) - {name}
        self.stale_after_s = STALE_TICKS * STEP_S / clock_speed
        self.inbox: FairInbox[InboxItem] = FairInbox([*agents, *(PEER + p for p in sorted(self.peer_set))],
                                                     LANE_ITEMS, LANE_BYTES)
        self.work: dict[str, tuple[float, float]] = {}  # lane -> (start of its one-second window, s spent)
        # what over_budget and too_costly look at, kept as the work is noted: they run before every item the
        # loop takes, and walking every lane each time made a tick's intake quadratic in the agents
        self.heavy: set[str] = set()  # lanes whose current window's total exceeds LANE_WORK_S
        self.item_s: dict[str, float] = {}  # lane that is no configured agent's -> seconds its last item took
        self.counters: Counter[str] = Counter()  # counted on the main thread
        self.bus_counters: Counter[str] = Counter()  # counted in the bus callbacks, under bus_lock
        self.bus_lock = threading.Lock()
        self.pending: dict[int, dict[str, TrackBatch]] = {}  # tick -> agent -> its batch for that tick
        self.last_seen: dict[str, float] = {}
        self.last_seq: dict[str, SeqState] = {}
        self.clock_offsets: dict[str, deque[float]] = {}
        self.alive: set[str] = set()
        self.lost_at: dict[str, float] = {}  # agent -> wall time its liveliness token last went away
        self.back: set[str] = set()  # agents whose batches arrive again after their token went away
        self.stale: set[str] = set()
        self.rejects: dict[str, tuple[float, int]] = {}  # lane -> (start of its one-second window, refusals)
        self.suspect_until: dict[str, float] = {}
        self.suspects: set[str] = set()

    # --- bus threads: sort into a lane, nothing else ---
    def lane_of(self, key: str) -> tuple[str | None, str]:
        """(inbox lane, or None to drop the sample; the counter to count a drop under)."""
        k = keys.parse(key)
        if k is not None and k.publisher == "agent":
            if k.leaf != wire.TRACK_BATCH.leaf:
                return None, "ignored_keys"
            return (k.name, "") if k.name in self.agent_set else (None, "rejected_unknown_sender")
        if k is not None and k.publisher == "ego" and k.leaf in OTHER_SCHEMAS:
            # our own outputs are recorded where we publish them; on our keys, the bus brings only echoes
            # or someone else's forgeries. Of other egos, only the configured peers' outputs are read (to
            # record them): any other ego's cost nothing but this count, however large or many.
            if k.name == self.name:
                return None, ""
            return (PEER + k.name, "") if k.name in self.peer_set else (None, "rejected_unknown_sender")
        return None, "ignored_keys"

    def admit(self, key: str) -> str | None:
        """The lane a sample on `key` goes to, or None if it is dropped unread (the drop is counted)."""
        lane, reason = self.lane_of(key)
        if lane is not None and lane in self.suspects:  # a set read is atomic; the main thread replaces it
            lane, reason = None, "dropped_suspect"
        if lane is None and reason:
            self.count_bus(reason)
        return lane

    def offer(self, lane: str, key: str, data: bytes, recv_ns: int) -> None:
        """Queue a sample `admit` gave `lane` (recv_ns: its arrival, ns since the epoch), unless oversized."""
        limit = OTHER_SCHEMAS[keys.leaf_of(key)].max_bytes if lane.startswith(PEER) else wire.TRACK_BATCH.max_bytes
        if len(data) > limit:
            self.count_bus("rejected_too_large")
            return
        self.inbox.put(lane, (key, data, recv_ns), len(data))
        self.count_bus("queued")

    def receive(self, key: str, data: bytes, recv_ns: int) -> None:
        """`admit` and `offer` in one, for a payload already in hand."""
        lane = self.admit(key)
        if lane is not None:
            self.offer(lane, key, data, recv_ns)

    def liveliness(self, key: str, present: bool) -> None:
        """An agent's liveliness token on `key` appeared (`present`) or went away (counted `agent_lost_<a>`)."""
        agent = keys.agent_of(key)
        if agent is None or agent not in self.agent_set:
            return
        with self.bus_lock:  # `back` is read and replaced on the main thread
            self.back.discard(agent)
            if present:
                self.alive.add(agent)
            else:
                self.alive.discard(agent)
                self.lost_at[agent] = self.wall()
        if not present:
            self.count_bus(f"agent_lost_{agent}")

    def count_bus(self, reason: str) -> None:
        with self.bus_lock:
            self.bus_counters[reason] += 1

    # --- main thread ---
    def handle(self, lane: str, key: str, data: bytes, recv_ns: int, current_tick: int) -> str | None:
        """Validate one sample of `lane` (as the inbox gave it) while the ego works on `current_tick`, and
        buffer it if it is an agent's batch for an open tick. Returns the topic the caller records it under:
        `key` for a batch buffered for its tick (or another ego's valid output), `keys.unused(key)` for a
        valid batch the ego will not use (late, duplicate, from the future), None if it failed validation (a
        record holds only valid messages, and replay takes exactly the batches recorded under their key).
        The main-thread time it took is booked to `lane` (`over_budget`)."""
        t0 = self.monotonic()
        try:
            return self._handle(lane, key, data, recv_ns, current_tick)
        finally:
            self.note_work(lane, self.monotonic() - t0)

    def _handle(self, lane: str, key: str, data: bytes, recv_ns: int, current_tick: int) -> str | None:
        if lane.startswith(PEER):  # a peer ego's output: kept in the record if valid, used for nothing
            try:
                OTHER_SCHEMAS[keys.leaf_of(key)].decode(data)
            except MessageError as exc:
                self.counters[f"rejected_{exc.reason}"] += 1
                self.note_reject(lane)
                return None
            return key
        try:
            batch = decode(data, TrackBatch, self.agent_set)
            if batch.header.sender != lane:
                raise MessageError("sender_mismatch", f"{batch.header.sender} published on {key}")
            if abs(batch.header.sent_at - recv_ns * 1e-9) > MAX_CLOCK_ERROR_S:
                raise MessageError("sent_at", f"{key}: sent_at {batch.header.sent_at} is more than "
                                              f"{MAX_CLOCK_ERROR_S:.0f} s from its arrival {recv_ns * 1e-9:.3f}")
        except MessageError as exc:
            self.counters[f"rejected_{exc.reason}"] += 1
            self.note_reject(lane)
            return None
        return key if self.classify(lane, batch, recv_ns, current_tick) else keys.unused(key)

    def classify(self, agent: str, batch: TrackBatch, recv_ns: int, current_tick: int) -> bool:
        """Book a valid batch of `agent` and buffer it for its tick if that is still open (see the module
        docstring for the counters: from_future, late, duplicate, reordered, tracks_accepted); True if it was
        buffered (the tick's forecast will use it)."""
        h = batch.header
        self.last_seen[agent] = self.wall()  # heard from, whether in time or not
        with self.bus_lock:
            if agent not in self.alive and recv_ns * 1e-9 > self.lost_at.get(agent, float("inf")):
                self.back.add(agent)  # sent after its token went away (a frozen agent continued): it lives
        self.observe_clock(agent, h.sent_at, recv_ns)
        # Alignment is by grid tick, not by sequence number: a sender's bogus huge seq cannot lock out
        # the real agent, and reordered batches within the wait window are still used.
        if h.tick > current_tick + FUTURE_TICKS:
            self.counters["from_future"] += 1
            return False
        newest = self.observe_seq(agent, h.seq, h.tick)
        if h.tick < current_tick:
            self.counters["late"] += 1
            return False
        slot = self.pending.setdefault(h.tick, {})
        if agent in slot:
            self.counters["duplicate"] += 1
            return False
        if h.tick < newest:
            self.counters["reordered"] += 1  # overtaken by a newer batch, still in time
        slot[agent] = batch
        self.counters["tracks_accepted"] += 1
        return True

    def observe_seq(self, agent: str, seq: int, tick: int) -> int:
        """Follow the agent's sequence numbers; returns the newest tick seen from it before this batch.

        A seq number counts as lost (`seq_gap`) once SEQ_WINDOW newer ones have arrived without it, so a batch
        overtaken on the way is not miscounted; seq going back while the tick moves on is a restart."""
        st = self.last_seq.get(agent)
        if st is None or (tick > st.tick and seq < st.hi - SEQ_WINDOW):
            if st is not None:
                self.counters["agent_restarted"] += 1
            self.last_seq[agent] = SeqState(seq, tick, {seq})
            return tick if st is None else st.tick
        newest = st.tick
        if seq > st.hi:
            # the seqs that leave the window [hi - W + 1, hi] now: those never seen are lost
            leaving = range(st.hi - SEQ_WINDOW + 1, min(st.hi, seq - SEQ_WINDOW) + 1)
            lost = sum(1 for s in leaving if s >= st.first and s not in st.seen)
            lost += max(0, seq - SEQ_WINDOW - st.hi)  # jumped over entirely
            if lost:
                self.counters["seq_gap"] += lost
            st.hi = seq
            st.seen = {s for s in st.seen if s > seq - SEQ_WINDOW}
        st.seen.add(seq)
        st.tick = max(st.tick, tick)
        return newest

    def observe_clock(self, agent: str, sent_at: float, recv_ns: int) -> None:
        """Track the agent's clock offset (its sent_at minus our arrival time) and count skewed batches."""
        window = self.clock_offsets.setdefault(agent, deque(maxlen=CLOCK_WINDOW))
        window.append(sent_at - recv_ns * 1e-9)
        if abs(max(window)) > CLOCK_TOLERANCE_S:
            self.counters["clock_skewed"] += 1
            self.counters[f"clock_skewed_{agent}"] += 1

    def clock_offset_s(self) -> dict[str, float]:
        """agent -> its estimated clock offset, s (its clock minus ours; < 0: behind), in agent order."""
        return {a: max(window) for a, window in sorted(self.clock_offsets.items())}

    def note_reject(self, lane: str) -> None:
        """Count a refusal from `lane`; too many within a second make it suspect (see the module docstring)."""
        now = self.monotonic()
        start, n = self.rejects.get(lane, (now, 0))
        if now - start > 1.0:
            start, n = now, 0
        self.rejects[lane] = (start, n + 1)
        if n + 1 > SUSPECT_REJECTS and lane not in self.suspects:
            self.counters["lane_suspected"] += 1
            self.counters["dropped_suspect"] += self.inbox.clear(lane)
            log.warning("inbox lane %s is suspect: %d refusals in a second", lane, n + 1)
            self.suspect_until[lane] = now + SUSPECT_S
            self.suspects = self.suspects | {lane}

    def note_work(self, lane: str, spent_s: float) -> None:
        """Book `spent_s` of main-thread time to `lane`, in its one-second window (monotonic clock)."""
        now = self.monotonic()
        start, total = self.work.get(lane, (now, 0.0))
        if now - start > 1.0:
            start, total = now, 0.0
        self.work[lane] = (start, total + spent_s)
        if total + spent_s > LANE_WORK_S:
            self.heavy.add(lane)
        else:
            self.heavy.discard(lane)
        if lane not in self.agent_set:
            self.item_s[lane] = spent_s

    def over_budget(self) -> set[str]:
        """The lanes that took more than LANE_WORK_S of the main thread in their current one-second window:
        the inbox serves them only when every other lane is empty, so a sender of valid but costly messages
        delays the real agents by at most one of them a second, and no more once it is over."""
        now = self.monotonic()
        return {lane for lane in self.heavy if now - self.work[lane][0] <= 1.0}

    def too_costly(self, left_s: float) -> set[str]:
        """The lanes other than the configured agents' own whose last item took longer than LANE_WORK_S and
        than half of `left_s`, the time left of the tick's wait: not started now (their items wait for a
        longer wait, or the stop). Half, as the next may take longer on a loaded machine and the agents'
        batches arrive meanwhile. An agent's own lane is never held back this way: its batches are what the
        tick waits for, and one slow item (a garbage collection, a hostile message on its key) would
        otherwise hold back all its later batches whenever the waits are short, as at a sped-up clock."""
        return {lane for lane, spent in self.item_s.items() if spent > max(left_s / 2, LANE_WORK_S)}

    def current_suspects(self) -> set[str]:
        """The lanes suspect now (those whose SUSPECT_S have passed are let in again)."""
        now = self.monotonic()
        if any(self.suspect_until[lane] <= now for lane in self.suspects):
            self.suspects = {lane for lane in self.suspects if self.suspect_until[lane] > now}
            self.rejects.clear()  # a fresh look at the lanes let in again
        return self.suspects

    def complete(self, tick: int) -> bool:
        """True once every live agent, but those of suspect lanes, has delivered its batch for `tick`
        (False while no agent is live: the loop then waits out its max_wait_s). Live: its liveliness token
        is known, or a batch it sent arrived after the token went away (`back`: a frozen agent that
        continued is waited for at once, not only when its token returns, which takes a few ticks)."""
        expected = ((self.alive | self.back) & self.agent_set) - self.current_suspects()
        have = self.pending.get(tick, {})
        return bool(expected) and all(a in have for a in expected)

    def take(self, tick: int) -> dict[str, TrackBatch]:
        """The batches buffered for `tick` (agent -> batch), removed; every older tick's are dropped too."""
        batches = self.pending.pop(tick, {})
        for old in [k for k in self.pending if k <= tick]:
            del self.pending[old]
        return batches

    def stale_agents(self, now: float) -> list[str]:
        """Configured agents that are gone (no liveliness) or silent for STALE_TICKS, once heard from.
        now: wall clock, s since the epoch."""
        return sorted(a for a, t in self.last_seen.items() if a not in self.alive or now - t > self.stale_after_s)

    def heard_but_not_alive(self, now: float) -> list[str]:
        """Configured agents whose batches still arrive (within STALE_TICKS) while their liveliness token is
        not known: the token's return was missed (e.g. after a freeze, the agent reached the ego again through
        another peer first), so the daemon asks for the tokens again. now: wall clock, s since the epoch."""
        return sorted(a for a, t in self.last_seen.items() if a not in self.alive and now - t <= self.stale_after_s)

    def staleness_s(self, now: float) -> dict[str, float]:
        """agent -> seconds since its last valid batch (wall clock `now`), for every agent heard from."""
        return {a: now - t for a, t in sorted(self.last_seen.items())}

    def update_stale(self, now: float) -> list[str]:
        """The stale agents at wall clock `now` (sorted); one that just became stale counts `agent_stale`."""
        stale = self.stale_agents(now)
        # an agent back without its token that falls silent again is no longer waited for
        with self.bus_lock:
            self.back = {a for a in self.back if now - self.last_seen.get(a, 0.0) <= self.stale_after_s}
        for a in set(stale) - self.stale:
            self.counters["agent_stale"] += 1
            log.warning("agent %s is stale (%s)", a, "liveliness lost" if a not in self.alive else "silent")
        for a in self.stale - set(stale):
            log.info("agent %s is back", a)
        self.stale = set(stale)
        return stale

    def backlog_ms(self, now_ns: int) -> float:
        """How long the oldest sample waiting in the inbox has waited (ms; 0 when none waits)."""
        heads = self.inbox.heads()
        return max(0.0, (now_ns - min(h[2] for h in heads)) * 1e-6) if heads else 0.0

    def all_counters(self) -> Counter[str]:
        """The main thread's counters with those of the bus callbacks and the inbox's drops."""
        with self.bus_lock:
            counters = Counter(self.counters) + self.bus_counters
        dropped = sum(self.inbox.dropped.values())
        if dropped:
            counters["dropped_queue_full"] = dropped
        return counters
