"""The ego's Health message from plain figures: the per-map limit, clock offsets as timings, the status
line, and an encodable result for a site larger than the schema's limits."""

from __future__ import annotations

import pytest

from ego.health import (
    COUNT_MAX,
    HEALTH_ENTRIES,
    STALENESS_MAX_S,
    TIMING_MAX_MS,
    build_health,
    clock_timings,
    encode_health_or_failure,
    health_map,
    health_status,
)
from shared.wire import Health, decode, encode


def test_health_map_keeps_a_small_map_as_it_is() -> None:
    values = {"ticks": 3, "rejected_malformed": 2, "no_pose_cam1": 1}
    assert list(health_map(values, {"cam1"}).items()) == list(values.items())


def test_health_map_of_a_large_site_keeps_site_wide_entries_first() -> None:
    agents = {f"cam{i:03d}" for i in range(300)}
    values = {f"no_pose_{a}": 1 for a in agents} | {"ticks": 10, "forecasts": 20, "zz_late": 1}
    out = health_map(values, agents)
    assert len(out) == HEALTH_ENTRIES
    assert list(out)[:3] == ["forecasts", "ticks", "zz_late"]  # site-wide ones, in key order, before any agent's
    assert list(out)[3:] == [f"no_pose_cam{i:03d}" for i in range(HEALTH_ENTRIES - 3)]


def test_clock_offsets_become_timings_with_the_sign_in_the_name() -> None:
    assert clock_timings({"cam1": -0.31, "cam2": 0.0, "cam3": 0.2}) == {
        "clock_behind_ms_cam1": pytest.approx(310), "clock_ahead_ms_cam2": 0.0,
        "clock_ahead_ms_cam3": pytest.approx(200)}
    assert clock_timings({}) == {}


def test_status_names_stale_agents_the_budget_and_suspect_lanes() -> None:
    assert health_status([], "", set()) == "ok"
    assert (health_status(["cam1"], "", set(), faults=["recording_failed: No space left on device"])
            == "recording_failed: No space left on device; stale: cam1")
    assert health_status(["cam1", "cam3"], "", set()) == "stale: cam1,cam3"
    assert health_status([], "", {"~other", "cam2"}) == "suspect: cam2,other"
    assert (health_status(["cam1"], "degraded: 4/50 samples", {"cam3"})
            == "stale: cam1; degraded: 4/50 samples; suspect: cam3")


def test_status_names_configured_agents_never_heard_from() -> None:
    # a secure site whose ACL forwarded nothing once said `ok` for ten minutes: silence is not health
    assert health_status([], "", set(), silent={"cam2", "cam1"}) == "no data from cam1,cam2"
    assert health_status(["cam3"], "", set(), silent=["cam1"]) == "no data from cam1; stale: cam3"


def test_a_large_sites_health_is_encodable_and_reads_back() -> None:
    agents = {f"cam{i:03d}" for i in range(300)}
    counters = {f"no_pose_{a}": 2 for a in agents} | {"ticks": 7}
    staleness = {a: 0.5 for a in agents}
    timings = clock_timings(dict.fromkeys(agents, -0.25)) | {"fuse_ms": 1.5}
    with pytest.raises(ValueError):  # uncut, the maps break the schema's limit
        encode(Health(build_health("ego1", 9, 1000.0, {}, {}, {}, "ok", agents).header, counters, staleness,
                      timings, "ok"))
    h = decode(encode(build_health("ego1", 9, 1000.0, counters, staleness, timings, "stale: cam000", agents)), Health)
    assert (h.header.sender, h.header.seq, h.header.tick, h.header.sent_at) == ("ego1", 9, 9, 1000.0)
    assert len(h.counters) == len(h.staleness_s) == len(h.timings_ms) == HEALTH_ENTRIES
    assert h.counters["ticks"] == 7 and h.timings_ms["fuse_ms"] == 1.5
    assert h.timings_ms["clock_behind_ms_cam000"] == pytest.approx(250)
    assert h.status == "stale: cam000"


def test_figures_past_the_schemas_limits_saturate() -> None:
    h = build_health("ego1", 9, 1000.0, {"seq_gap": 2**54, "ticks": 7}, {"cam1": 3e11},
                     {"clock_ahead_ms_cam1": 9.7e13}, "ok", {"cam1"})
    back = decode(encode(h), Health)
    assert back.counters == {"seq_gap": COUNT_MAX, "ticks": 7}
    assert back.staleness_s == {"cam1": STALENESS_MAX_S} and back.timings_ms == {"clock_ahead_ms_cam1": TIMING_MAX_MS}


def test_a_health_that_cannot_be_encoded_says_so_instead_of_an_older_one() -> None:
    good = build_health("ego1", 9, 1000.0, {"ticks": 7}, {}, {}, "ok", {"cam1"})
    data, failure = encode_health_or_failure(good, 1)
    assert failure == "" and decode(data, Health).counters == {"ticks": 7}
    bad = build_health("ego1", 10, 1000.4, {"x" * 65: 1, "ticks": 8}, {}, {}, "ok", {"cam1"})  # key too long
    data, failure = encode_health_or_failure(bad, 3)
    h = decode(data, Health)
    assert failure.startswith("health not encodable: ") and h.status == failure[:256]
    assert h.header.tick == 10 and h.counters == {"health_failed": 3} and h.status != "ok"
