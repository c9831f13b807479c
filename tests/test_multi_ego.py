"""Beyond one ego: two real egos on one site behind two real routers (`coop router`, the redundant-router
configuration of deploy/zenoh), each subscribing to its own agents only (`subscribe: agents`): the routers bring
each ego its neighbourhood's batches and nothing of the other's, and each forecasts and records its own."""

from __future__ import annotations

import pytest

from ego.bench.multi_ego import run_site

pytestmark = pytest.mark.slow
TRACKS = 5


def test_each_ego_gets_its_neighbourhood_and_nothing_else() -> None:
    run = run_site(egos=2, agents_per_ego=2, tracks=TRACKS, duration=6.0, subscribe="agents")
    for ego in run.egos:
        assert ego.unknown_dropped == 0, ego  # no batch of the other ego's agents reached it
        # what the bus handed it is its own agents' batches (2 x 2.5 per s) and no more
        assert ego.delivered <= ego.sent + 2 * 2 * 2.5 * 2, ego  # (+ the 2 s around the window)
        assert ego.sent > 0 and ego.recorded == ego.sent, ego  # every batch of its agents is in its record
        assert ego.used >= 0.9 * ego.sent and ego.forecasts_per_tick > TRACKS, ego  # and forecast from
