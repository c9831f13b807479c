"""The ego's intake driven by a clock the test sets: lanes, seq gaps and reorders, late/duplicate/from_future
batches, clock offsets and skew, suspect lanes and their recovery, staleness. Real encoded messages, the
real fair inbox; no bus."""

from __future__ import annotations

import numpy as np
import pytest

from ego.health import build_health, clock_timings
from ego.intake import (
    CLOCK_WINDOW,
    FUTURE_TICKS,
    MAX_CLOCK_ERROR_S,
    PEER,
    SEQ_WINDOW,
    SUSPECT_REJECTS,
    SUSPECT_S,
    Intake,
)
from shared import keys
from shared.wire import TRACK_BATCH, ForecastBatch, Header, Health, Track, TrackBatch, decode, encode

SITE = "demo"
T0 = 1_000.0  # wall clock, s since the epoch, at the start of each test


class ManualClock:
    """A wall clock and a monotonic clock that move only when the test says so."""

    def __init__(self) -> None:
        self.t_wall = T0
        self.t_mono = 50.0

    def wall(self) -> float:
        return self.t_wall

    def monotonic(self) -> float:
        return self.t_mono

    def advance(self, s: float) -> None:
        self.t_wall += s
        self.t_mono += s


def make_intake(clock: ManualClock, agents: tuple[str, ...] = ("cam1", "cam2"), speed: float = 1.0) -> Intake:
    """An intake of ego1 with `agents` and one peer ego, ego2."""
    return Intake("ego1", list(agents), wall=clock.wall, monotonic=clock.monotonic, clock_speed=speed,
                  peers=["ego2"])


OTHER = PEER + "ego2"  # the peer's lane


def batch_bytes(sender: str, seq: int, tick: int, sent_at: float = T0) -> bytes:
    return encode(TrackBatch(Header(sender, seq, tick, sent_at), [Track(1, np.ones(3), np.zeros(3), None, True)]))


def ns(t: float) -> int:
    return int(round(t * 1e9))


def pump(intake: Intake, tick: int) -> int:
    """Handle everything waiting in the inbox as the ego working on `tick` would; returns how many items
    passed validation (those the daemon records)."""
    valid = 0
    while (got := intake.inbox.get(timeout=0.0, demoted=intake.suspects)) is not None:
        lane, (key, data, recv_ns) = got
        valid += intake.handle(lane, key, data, recv_ns, tick) is not None
    return valid


def send(intake: Intake, agent: str, seq: int, tick: int, current_tick: int | None = None,
         sent_at: float = T0, recv_at: float = T0, sender: str | None = None) -> int:
    """One batch of `agent` through the bus side and the main thread; returns 1 if it passed validation."""
    intake.receive(keys.tracks(SITE, agent), batch_bytes(sender or agent, seq, tick, sent_at), ns(recv_at))
    return pump(intake, tick if current_tick is None else current_tick)


def counts(intake: Intake, *names: str) -> dict[str, int]:
    c = intake.all_counters()
    return {k: c.get(k, 0) for k in names}


FAULTS = ("seq_gap", "reordered", "late", "duplicate", "from_future", "agent_restarted", "tracks_accepted")


# --- sequence numbers ---


def test_a_missing_seq_is_lost_only_once_seq_window_newer_ones_arrived() -> None:
    intake = make_intake(ManualClock())
    for seq in [*range(5), *range(6, 5 + SEQ_WINDOW)]:  # 5 never comes; 6..12 are 7 newer ones
        send(intake, "cam1", seq, 100 + seq)
    assert counts(intake, "seq_gap")["seq_gap"] == 0  # it may still be on its way
    send(intake, "cam1", 5 + SEQ_WINDOW, 100 + 5 + SEQ_WINDOW)  # the 8th newer one: now it is lost
    assert counts(intake, *FAULTS) == dict.fromkeys(FAULTS, 0) | {"seq_gap": 1, "tracks_accepted": SEQ_WINDOW + 5}
    for seq in range(6 + SEQ_WINDOW, 40):
        send(intake, "cam1", seq, 100 + seq)
    assert counts(intake, "seq_gap")["seq_gap"] == 1  # counted once, not again as the window moves on


def test_reordering_within_the_window_is_not_loss() -> None:
    intake = make_intake(ManualClock())
    for seq in range(5):
        send(intake, "cam1", seq, 100 + seq)
    send(intake, "cam1", 6, 106, current_tick=105)  # overtakes seq 5 on the way
    send(intake, "cam1", 5, 105, current_tick=105)  # its tick still open: used, counted reordered
    for seq in range(7, 30):
        send(intake, "cam1", seq, 100 + seq)
    assert counts(intake, *FAULTS) == dict.fromkeys(FAULTS, 0) | {"reordered": 1, "tracks_accepted": 30}
    assert set(intake.take(105)) == {"cam1"}  # seq 5 went into its tick


def test_a_batch_overtaken_past_its_tick_is_late_not_lost() -> None:
    intake = make_intake(ManualClock())
    for seq in [*range(5), *range(6, 9)]:
        send(intake, "cam1", seq, 100 + seq)
    send(intake, "cam1", 5, 105, current_tick=108)  # its tick is over: late, but it did arrive
    for seq in range(9, 30):
        send(intake, "cam1", seq, 100 + seq)
    assert counts(intake, *FAULTS) == dict.fromkeys(FAULTS, 0) | {"late": 1, "tracks_accepted": 29}


def test_a_jump_in_seq_counts_each_number_jumped_over_once() -> None:
    intake = make_intake(ManualClock())
    for seq in range(11):
        send(intake, "cam1", seq, 100 + seq)
    send(intake, "cam1", 30, 130)  # 11..29 never come: 19 lost
    assert counts(intake, "seq_gap")["seq_gap"] == 30 - SEQ_WINDOW - 10  # those already out of the window
    for seq in range(31, 60):
        send(intake, "cam1", seq, 100 + seq)
    assert counts(intake, "seq_gap", "agent_restarted") == {"seq_gap": 19, "agent_restarted": 0}
    assert intake.last_seq["cam1"].seen == set(range(60 - SEQ_WINDOW, 60))  # bounded: only the window is kept


def test_seq_back_to_zero_with_the_tick_moving_on_is_a_restart_not_loss() -> None:
    intake = make_intake(ManualClock())
    for seq in range(21):
        send(intake, "cam1", seq, 100 + seq)
    for seq in range(20):  # the agent restarted: counts from 0 again, ticks go on
        send(intake, "cam1", seq, 121 + seq)
    assert counts(intake, *FAULTS) == dict.fromkeys(FAULTS, 0) | {"agent_restarted": 1, "tracks_accepted": 41}
    assert intake.last_seq["cam1"].hi == 19


# --- alignment by tick ---


def test_late_duplicate_and_from_future_are_counted_once_each_and_still_recorded() -> None:
    intake = make_intake(ManualClock())
    current = 100
    assert send(intake, "cam1", 0, 100, current) == 1
    assert send(intake, "cam1", 0, 100, current) == 1  # the same batch again
    assert send(intake, "cam1", 1, current + FUTURE_TICKS, current) == 1  # as far ahead as allowed
    assert send(intake, "cam1", 2, current + FUTURE_TICKS + 1, current) == 1  # one tick more: a clock fault
    assert send(intake, "cam1", 3, current - 1, current) == 1  # for a tick already processed
    assert counts(intake, *FAULTS) == dict.fromkeys(FAULTS, 0) | {
        "duplicate": 1, "from_future": 1, "late": 1, "tracks_accepted": 2}
    assert 2 not in intake.last_seq["cam1"].seen  # a batch from the future does not enter the seq books
    assert sorted(intake.pending) == [100, 102]
    got = intake.take(100)
    assert list(got) == ["cam1"] and got["cam1"].header.seq == 0
    assert sorted(intake.pending) == [102]


def test_take_drops_the_ticks_before_it() -> None:
    intake = make_intake(ManualClock())
    send(intake, "cam1", 0, 100, 100)
    send(intake, "cam2", 0, 101, 100)
    send(intake, "cam2", 1, 102, 100)
    waiting = intake.pending[101]["cam2"]
    assert intake.take(101) == {"cam2": waiting}
    assert sorted(intake.pending) == [102]  # tick 100's batch went with it: that tick is over
    assert intake.take(101) == {}


def test_complete_waits_for_every_live_agent_but_no_one_else() -> None:
    intake = make_intake(ManualClock(), agents=("cam1", "cam2", "cam3"))
    send(intake, "cam1", 0, 100)
    assert not intake.complete(100)  # nobody is live: the loop waits out max_wait_s
    intake.liveliness(keys.alive(SITE, "cam1"), True)
    intake.liveliness(keys.alive(SITE, "cam2"), True)
    intake.liveliness(keys.alive(SITE, "cam9"), True)  # not configured: not waited for
    assert intake.alive == {"cam1", "cam2"}
    assert not intake.complete(100)
    send(intake, "cam2", 0, 100)
    assert intake.complete(100)  # cam3 has no liveliness token: not waited for
    assert not intake.complete(101)



def test_an_agent_whose_batches_arrive_after_its_token_went_away_is_waited_for_until_it_falls_silent() -> None:
    """A frozen agent's token lapses; when it continues, its batches come back before its token does (a
    few ticks): the ego waits for it again at once. A batch that arrived before the loss (the last one of
    an agent that crashed) does not make it waited for."""
    clock = ManualClock()
    intake = make_intake(clock)
    for cam in ("cam1", "cam2"):
        intake.liveliness(keys.alive(SITE, cam), True)
    send(intake, "cam1", 0, 100, sent_at=clock.wall(), recv_at=clock.wall())
    clock.advance(0.4)
    intake.liveliness(keys.alive(SITE, "cam1"), False)  # lapsed while frozen
    send(intake, "cam2", 0, 101, current_tick=101, sent_at=clock.wall(), recv_at=clock.wall())
    assert intake.complete(101)  # cam1 is lost: not waited for
    clock.advance(4.0)
    send(intake, "cam1", 1, 111, current_tick=111, sent_at=clock.wall(), recv_at=clock.wall())  # continued
    send(intake, "cam2", 1, 112, current_tick=111, sent_at=clock.wall(), recv_at=clock.wall())
    assert intake.back == {"cam1"} and "cam1" not in intake.alive
    assert not intake.complete(112)  # waited for, its token not back yet
    send(intake, "cam1", 2, 112, current_tick=111, sent_at=clock.wall(), recv_at=clock.wall())
    assert intake.complete(112)
    intake.liveliness(keys.alive(SITE, "cam1"), True)  # the token returns: alive as before
    assert intake.back == set() and "cam1" in intake.alive
    # lost again, and one batch that arrived before the loss is handled after it: not waited for
    intake.liveliness(keys.alive(SITE, "cam1"), False)
    send(intake, "cam1", 3, 113, current_tick=112, sent_at=clock.wall() - 0.1, recv_at=clock.wall() - 0.1)
    assert intake.back == set()
    clock.advance(0.1)
    send(intake, "cam1", 4, 114, current_tick=112, sent_at=clock.wall(), recv_at=clock.wall())
    assert intake.back == {"cam1"}
    clock.advance(intake.stale_after_s + 0.1)  # silent again
    intake.update_stale(clock.wall())
    assert intake.back == set()
    send(intake, "cam2", 2, 120, current_tick=120, sent_at=clock.wall(), recv_at=clock.wall())
    assert intake.complete(120)


# --- clocks ---


def test_clock_offset_is_that_of_the_least_delayed_batch_and_skew_is_counted() -> None:
    intake = make_intake(ManualClock(), agents=("cam1", "cam2", "cam3"))
    delays = [0.05, 0.01, 0.03, 0.2] * 3  # network delay of each batch, s
    for i, d in enumerate(delays):
        t = T0 + 0.4 * i  # true time of sending
        send(intake, "cam1", i, 100 + i, sent_at=t - 0.3, recv_at=t + d)  # cam1's clock 300 ms slow
        # cam2 on time; one of its batches held up 0.5 s on the way is delay, not skew
        send(intake, "cam2", i, 100 + i, sent_at=t, recv_at=t + (0.5 if i == 5 else d))
    offsets = intake.clock_offset_s()
    assert list(offsets) == ["cam1", "cam2"]
    assert offsets["cam1"] == pytest.approx(-0.31, abs=1e-6)
    assert offsets["cam2"] == pytest.approx(-0.01, abs=1e-6)
    c = intake.all_counters()
    assert c["clock_skewed_cam1"] == len(delays) and c["clock_skewed"] == len(delays)
    assert "clock_skewed_cam2" not in c
    timings = clock_timings(offsets)
    assert timings == {"clock_behind_ms_cam1": pytest.approx(310, abs=1e-3),
                       "clock_behind_ms_cam2": pytest.approx(10, abs=1e-3)}


def test_a_fast_clock_set_right_stays_skewed_until_it_leaves_the_window() -> None:
    intake = make_intake(ManualClock())
    for i in range(30):
        t = T0 + 0.4 * i
        ahead = 0.2 if i < 5 else 0.0  # cam1 5 batches 200 ms fast, then set right
        send(intake, "cam1", i, 100 + i, sent_at=t + ahead, recv_at=t + 0.01)
    # the offset is the window's largest: the fast batches count until CLOCK_WINDOW newer ones pushed them out
    assert intake.all_counters()["clock_skewed_cam1"] == 5 + CLOCK_WINDOW - 1
    assert intake.clock_offset_s()["cam1"] == pytest.approx(-0.01, abs=1e-6)


# --- lanes and senders ---


def test_lanes_unknown_senders_ignored_keys_and_own_echoes() -> None:
    intake = make_intake(ManualClock())
    assert intake.lane_of(keys.tracks(SITE, "cam1")) == ("cam1", "")
    assert intake.lane_of(keys.tracks(SITE, "cam9")) == (None, "rejected_unknown_sender")
    assert intake.lane_of(keys.features(SITE, "cam1")) == (None, "ignored_keys")
    assert intake.lane_of(keys.forecasts(SITE, "ego1")) == (None, "")  # our own output, echoed
    assert intake.lane_of(keys.forecasts(SITE, "ego2")) == (OTHER, "")
    assert intake.lane_of(keys.health(SITE, "ego2")) == (OTHER, "")
    assert intake.lane_of(keys.forecasts(SITE, "ego3")) == (None, "rejected_unknown_sender")  # no peer
    assert intake.lane_of(f"coop/{SITE}/ego/ego2/features") == (None, "ignored_keys")
    assert intake.lane_of("somewhere/else") == (None, "ignored_keys")

    good = batch_bytes("cam9", 0, 100)
    for _ in range(3):  # a well-formed batch of an agent nobody configured, on its own key
        intake.receive(keys.tracks(SITE, "cam9"), good, ns(T0))
    intake.receive(keys.forecasts(SITE, "ego1"), b"{}", ns(T0))
    intake.receive(keys.forecasts(SITE, "ego3"), b"{}", ns(T0))  # an ego that is no peer: counted, unread
    intake.receive(keys.features(SITE, "cam1"), b"{}", ns(T0))
    intake.receive(keys.tracks(SITE, "cam1"), b" " * (TRACK_BATCH.max_bytes + 1), ns(T0))
    intake.receive(keys.tracks(SITE, "cam1"), b" " * TRACK_BATCH.max_bytes, ns(T0))  # at the limit: queued
    assert intake.inbox.backlog() == {"cam1": 1, "cam2": 0, OTHER: 0}
    assert pump(intake, 100) == 0
    # on a configured agent's key: claiming another configured agent, or one nobody configured
    assert send(intake, "cam1", 0, 100, sender="cam2") == 0
    assert send(intake, "cam1", 1, 100, sender="cam9") == 0
    assert send(intake, "cam1", 2, 100) == 1
    c = intake.all_counters()
    assert {k: c[k] for k in c if k.startswith(("rejected", "ignored"))} == {
        "rejected_unknown_sender": 5, "rejected_too_large": 1, "ignored_keys": 1, "rejected_sender_mismatch": 1,
        "rejected_malformed": 1}
    assert c["tracks_accepted"] == 1 and intake.last_seen == {"cam1": T0}


def test_another_egos_outputs_are_validated_and_kept_for_the_record_only() -> None:
    intake = make_intake(ManualClock())
    fb = encode(ForecastBatch(Header("ego2", 0, 100, T0), [], "constant_velocity", []))
    intake.receive(keys.forecasts(SITE, "ego2"), fb, ns(T0))
    intake.receive(keys.forecasts(SITE, "ego2"), b"not json", ns(T0))
    intake.receive(keys.poses(SITE, "ego2"), fb, ns(T0))  # a forecast batch where a pose belongs
    assert pump(intake, 100) == 1
    c = intake.all_counters()
    assert c["rejected_malformed"] == 1 and c["rejected_wrong_schema"] == 1
    assert intake.pending == {} and intake.last_seen == {}


# --- suspect lanes ---


def test_a_lane_is_suspect_after_suspect_rejects_refusals_in_a_second_and_let_in_after_suspect_s() -> None:
    clock = ManualClock()
    intake = make_intake(clock)
    key = keys.tracks(SITE, "cam1")
    for liveliness in ("cam1", "cam2"):
        intake.liveliness(keys.alive(SITE, liveliness), True)
    for _ in range(SUSPECT_REJECTS):
        intake.receive(key, b"{", ns(clock.wall()))
        clock.advance(0.9 / SUSPECT_REJECTS)  # all within one second
    pump(intake, 100)
    assert counts(intake, "rejected_malformed", "lane_suspected") == {
        "rejected_malformed": SUSPECT_REJECTS, "lane_suspected": 0}
    assert intake.current_suspects() == set()
    # one refusal more, with three good batches of cam1 queued behind it
    intake.receive(key, b"{", ns(clock.wall()))
    for seq in range(3):
        intake.receive(key, batch_bytes("cam1", seq, 100), ns(clock.wall()))
    got = intake.inbox.get(0.0)
    assert got is not None and got[1][1] == b"{"  # the junk comes first in cam1's lane
    assert not intake.handle(got[0], *got[1], 100)
    assert intake.current_suspects() == {"cam1"}
    assert intake.inbox.backlog()["cam1"] == 0  # its backlog is dropped
    intake.receive(key, batch_bytes("cam1", 3, 100), ns(clock.wall()))  # dropped unread
    assert intake.inbox.backlog()["cam1"] == 0
    send(intake, "cam2", 0, 100)  # the other agents' batches still go through
    assert counts(intake, "lane_suspected", "dropped_suspect", "tracks_accepted") == {
        "lane_suspected": 1, "dropped_suspect": 3 + 1, "tracks_accepted": 1}
    assert intake.complete(100)  # cam1 is live, but its lane is suspect: not waited for

    clock.advance(SUSPECT_S - 0.1)
    assert intake.current_suspects() == {"cam1"}
    clock.advance(0.2)
    assert intake.current_suspects() == set()
    assert not intake.complete(100)  # cam1 is waited for again
    assert send(intake, "cam1", 4, 100) == 1
    assert intake.complete(100)
    # a fresh look: SUSPECT_REJECTS refusals are taken again before it is suspect a second time
    for _ in range(SUSPECT_REJECTS):
        intake.receive(key, b"{", ns(clock.wall()))
    pump(intake, 100)
    assert intake.current_suspects() == set()
    intake.receive(key, b"{", ns(clock.wall()))
    pump(intake, 100)
    assert intake.current_suspects() == {"cam1"}
    assert counts(intake, "lane_suspected", "rejected_malformed") == {
        "lane_suspected": 2, "rejected_malformed": 2 * SUSPECT_REJECTS + 2}


def test_refusals_spread_over_more_than_a_second_do_not_make_a_lane_suspect() -> None:
    clock = ManualClock()
    intake = make_intake(clock)
    key = keys.tracks(SITE, "cam1")
    for _ in range(SUSPECT_REJECTS):
        intake.receive(key, b"{", ns(clock.wall()))
    pump(intake, 100)
    clock.advance(1.5)  # a new one-second window begins with the next refusal
    for _ in range(SUSPECT_REJECTS):
        intake.receive(key, b"{", ns(clock.wall()))
    pump(intake, 100)
    assert intake.current_suspects() == set()
    assert counts(intake, "lane_suspected", "rejected_malformed") == {
        "lane_suspected": 0, "rejected_malformed": 2 * SUSPECT_REJECTS}
    intake.receive(key, b"{", ns(clock.wall()))
    pump(intake, 100)
    assert intake.current_suspects() == {"cam1"}


def test_junk_from_other_egos_makes_the_other_lane_suspect() -> None:
    clock = ManualClock()
    intake = make_intake(clock)
    for _ in range(SUSPECT_REJECTS + 1):
        intake.receive(keys.forecasts(SITE, "ego2"), b"[1]", ns(clock.wall()))
    pump(intake, 100)
    assert intake.current_suspects() == {OTHER}
    send(intake, "cam1", 0, 100)  # the agents' lanes are untouched
    assert counts(intake, "lane_suspected", "tracks_accepted") == {"lane_suspected": 1, "tracks_accepted": 1}


# --- liveliness and staleness ---


def test_an_agent_is_stale_once_silent_for_stale_ticks_or_its_token_gone() -> None:
    clock = ManualClock()
    intake = make_intake(clock)  # speed 1: stale after 3 ticks = 1.2 s
    intake.liveliness(keys.alive(SITE, "cam1"), True)
    intake.liveliness(keys.alive(SITE, "cam2"), True)
    send(intake, "cam1", 0, 100)  # heard from at T0; cam2 never: not listed
    assert intake.update_stale(T0 + 1.1) == []
    assert intake.staleness_s(T0 + 1.1) == {"cam1": pytest.approx(1.1)}
    assert intake.update_stale(T0 + 1.3) == ["cam1"]
    assert intake.update_stale(T0 + 1.4) == ["cam1"]
    assert counts(intake, "agent_stale")["agent_stale"] == 1  # counted when it becomes stale, not each tick
    clock.advance(2.0)
    send(intake, "cam1", 1, 105)
    assert intake.update_stale(T0 + 2.1) == []  # back
    intake.liveliness(keys.alive(SITE, "cam1"), False)
    assert intake.update_stale(T0 + 2.1) == ["cam1"]  # its token is gone: stale at once
    assert counts(intake, "agent_stale", "agent_lost_cam1") == {"agent_stale": 2, "agent_lost_cam1": 1}
    intake.liveliness(keys.alive(SITE, "cam9"), False)  # not configured: nothing counted
    intake.liveliness(keys.forecasts(SITE, "ego2"), False)  # not an agent's key
    assert set(intake.all_counters()) == {"queued", "tracks_accepted", "agent_stale", "agent_lost_cam1"}


def test_stale_time_follows_the_simulated_clock_speed() -> None:
    clock = ManualClock()
    intake = make_intake(clock, speed=2.0)  # 3 ticks of simulated time are 0.6 s of wall time
    intake.liveliness(keys.alive(SITE, "cam1"), True)
    send(intake, "cam1", 0, 100)
    assert intake.update_stale(T0 + 0.5) == []
    assert intake.update_stale(T0 + 0.7) == ["cam1"]


def test_the_intake_figures_make_an_encodable_health() -> None:
    clock = ManualClock()
    intake = make_intake(clock)
    intake.liveliness(keys.alive(SITE, "cam1"), True)
    send(intake, "cam1", 0, 100, sent_at=T0 + 0.25, recv_at=T0 + 0.05)
    send(intake, "cam1", 0, 100)
    h = build_health("ego1", 100, T0 + 0.5, intake.all_counters(), intake.staleness_s(T0 + 0.5),
                     clock_timings(intake.clock_offset_s()), "ok", intake.agent_set)
    back = decode(encode(h), Health)
    assert back.counters == {"queued": 2, "tracks_accepted": 1, "duplicate": 1, "clock_skewed": 2, "clock_skewed_cam1": 2}
    assert back.staleness_s == {"cam1": pytest.approx(0.5)}
    assert back.timings_ms == {"clock_ahead_ms_cam1": pytest.approx(200, abs=1e-3)}


# --- liveliness ---

def test_an_agent_heard_without_its_token_is_asked_for_it_until_the_token_is_back() -> None:
    clock = ManualClock()
    intake = make_intake(clock)
    intake.liveliness(keys.alive(SITE, "cam1"), True)
    send(intake, "cam1", 0, 0)
    assert intake.heard_but_not_alive(clock.wall()) == []
    intake.liveliness(keys.alive(SITE, "cam1"), False)  # frozen past the lease: the token is gone
    assert intake.heard_but_not_alive(clock.wall()) == ["cam1"]  # its last batch is still recent
    clock.advance(2.0)  # silent for 5 ticks: stale, and nothing to ask about
    assert intake.heard_but_not_alive(clock.wall()) == [] and intake.stale_agents(clock.wall()) == ["cam1"]
    send(intake, "cam1", 1, 5)  # continued: batches again, but the token's return was missed
    assert intake.heard_but_not_alive(clock.wall()) == ["cam1"] and intake.stale_agents(clock.wall()) == ["cam1"]
    intake.liveliness(keys.alive(SITE, "cam1"), True)  # the reply to the daemon's query
    assert intake.heard_but_not_alive(clock.wall()) == [] and intake.stale_agents(clock.wall()) == []


# --- work budgets ---


def test_a_lane_over_its_work_budget_goes_last_and_a_costly_one_waits_for_time() -> None:
    clock = ManualClock()
    intake = make_intake(clock)
    intake.note_work("cam1", 0.001)
    intake.note_work(OTHER, 0.6)  # one 740 KB forecast batch of the peer
    assert intake.over_budget() == {OTHER}
    assert intake.too_costly(0.3) == {OTHER} and intake.too_costly(1.2) == set()
    intake.receive(keys.forecasts(SITE, "ego2"), b"[1]", ns(T0))
    for seq in range(2):
        intake.receive(keys.tracks(SITE, "cam1"), batch_bytes("cam1", seq, 100), ns(T0))
    # the peer's item is skipped while its cost exceeds the time left, the agent's go first when it is over budget
    got = intake.inbox.get(0.0, demoted=intake.over_budget(), skip=intake.too_costly(0.3))
    assert got is not None and got[0] == "cam1"
    assert intake.inbox.get(0.0, demoted=intake.over_budget(), skip=intake.too_costly(0.3))[0] == "cam1"  # type: ignore[index]
    assert intake.inbox.get(0.0, skip=intake.too_costly(0.3)) is None and intake.inbox.backlog()[OTHER] == 1
    assert intake.inbox.get(0.0, demoted=intake.over_budget(), skip=intake.too_costly(1.2))[0] == OTHER  # type: ignore[index]
    clock.advance(1.1)  # a new window: the budget is fresh
    assert intake.over_budget() == set()
    for _ in range(100):  # a real agent's cost: far below the budget
        intake.note_work("cam2", 0.0002)
    assert intake.over_budget() == set() and intake.too_costly(0.0) == {OTHER}


def test_an_agents_own_lane_is_never_held_back_by_one_slow_item() -> None:
    # one 146 ms item on cam1's lane (a deep-nesting payload during a garbage collection, in the hostile-stream
    # test) held back every later batch of the real cam1 while the waits of a 2x clock were under 0.29 s
    clock = ManualClock()
    intake = make_intake(clock)
    intake.note_work("cam1", 0.146)
    intake.note_work(OTHER, 0.146)
    assert intake.too_costly(0.1) == {OTHER}
    intake.receive(keys.tracks(SITE, "cam1"), batch_bytes("cam1", 0, 100), ns(T0))
    got = intake.inbox.get(0.0, demoted=intake.over_budget(), skip=intake.too_costly(0.1))
    assert got is not None and got[0] == "cam1"


def test_handle_names_the_topic_a_sample_is_recorded_under() -> None:
    """A batch buffered for its tick is recorded under its key, a valid one the ego will not use (late,
    duplicate, from the future) under keys.unused(key), a refused one not at all; a sent_at more than
    MAX_CLOCK_ERROR_S off its arrival is refused before its clock is booked."""
    intake = make_intake(ManualClock())
    key = keys.tracks(SITE, "cam1")

    def handle(seq: int, tick: int, sent_at: float = T0) -> str | None:
        return intake.handle("cam1", key, batch_bytes("cam1", seq, tick, sent_at), ns(T0), 100)

    assert handle(0, 100) == key
    assert handle(1, 100) == keys.unused(key)  # duplicate
    assert handle(2, 99) == keys.unused(key)  # late
    assert handle(3, 100 + FUTURE_TICKS + 1) == keys.unused(key)  # from the future
    assert handle(4, 101, sent_at=T0 + MAX_CLOCK_ERROR_S + 1) is None
    assert handle(5, 101, sent_at=T0 - MAX_CLOCK_ERROR_S - 1) is None
    assert handle(6, 101, sent_at=T0 + MAX_CLOCK_ERROR_S - 1) == key
    assert counts(intake, "duplicate", "late", "from_future", "rejected_sent_at", "tracks_accepted") == {
        "duplicate": 1, "late": 1, "from_future": 1, "rejected_sent_at": 2, "tracks_accepted": 2}
    assert keys.parse(keys.unused(key)) is None and keys.key_of_topic(keys.unused(key)) == key
