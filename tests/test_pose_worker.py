"""The ego's pose worker without a bus: which cameras it asks for, when it asks again, what an outcome
does to the registry and the counters, and its thread turning a failed fetch into a counted refusal."""

from __future__ import annotations

import threading
import time

import numpy as np

from ego.config import EgoConfig, PoseConfig
from ego.pose_recovery import Outcome
from ego.pose_registry import PoseEntry, PoseRegistry
from ego.pose_worker import PoseWorker
from shared.errors import MessageError
from shared.wire import Features

CFG = EgoConfig(camera="cam2", agents=["cam1", "cam2", "cam3", "cam4"],
                poses={"cam4": PoseConfig(rpy_deg=(0.0, 0.0, 0.0), t=(1.0, 0.0, 0.0))})


def no_reply(camera: str) -> Features:
    raise MessageError("no_reply", f"no features from {camera}")


def worker() -> PoseWorker:
    registry = PoseRegistry("cam2")
    registry.set("cam4", PoseEntry(np.eye(3), np.array([1.0, 0.0, 0.0]), "configured"))
    return PoseWorker(CFG, registry, no_reply)


def estimated(t: float) -> PoseEntry:
    return PoseEntry(np.eye(3), np.array([t, 0.0, 0.0]), "estimated", 0.1, 0.01, 40)


def test_asks_only_for_live_cameras_without_a_pose_and_once_at_a_time() -> None:
    w = worker()
    assert w.schedule({"cam1", "cam3", "cam4"}, 100.0) == []  # the ego's own camera is not up yet
    assert w.schedule({"cam1", "cam2", "cam3", "cam4", "cam9"}, 100.0) == ["cam1", "cam3"]
    assert w.schedule({"cam1", "cam2", "cam3"}, 100.0) == []  # both in flight
    assert [w.jobs.get_nowait(), w.jobs.get_nowait()] == ["cam1", "cam3"] and w.jobs.empty()


def test_a_refusal_is_counted_and_tried_again_after_retry_s() -> None:
    w = worker()
    w.schedule({"cam1", "cam2"}, 100.0)
    w.outcomes.put(Outcome("cam1", False, "too_few_inliers"))
    assert w.apply_outcomes(100.5) == 1
    assert w.counters == {"pose_refused_too_few_inliers": 1}
    retry = CFG.pose_recovery.retry_s
    assert w.next_try["cam1"] == 100.5 + retry
    assert w.schedule({"cam1", "cam2"}, 100.5 + retry - 0.1) == []
    assert w.schedule({"cam1", "cam2"}, 100.5 + retry) == ["cam1"]


def test_an_accepted_pose_goes_into_the_registry_and_is_asked_again_only_on_refresh() -> None:
    w = worker()
    w.schedule({"cam1", "cam2"}, 100.0)
    entry = estimated(2.0)
    w.outcomes.put(Outcome("cam1", True, "ok", entry))
    w.outcomes.put(Outcome("cam4", True, "ok", estimated(3.0)))  # a configured pose is never replaced
    assert w.apply_outcomes(100.0) == 2
    assert w.registry.get("cam1") is entry and w.registry.get("cam4").source == "configured"  # type: ignore[union-attr]
    assert w.counters == {"pose_accepted_cam1": 1, "pose_refused_ok": 1}
    assert w.schedule({"cam1", "cam2"}, 200.0) == []  # it has a pose now
    assert w.request_refresh("cam2", 200.0).startswith("refused")  # the ego's own camera
    assert w.request_refresh("cam9", 200.0).startswith("refused")  # not configured
    assert w.request_refresh("cam1", 200.0) == "queued cam1"
    assert w.schedule({"cam1", "cam2"}, 200.0) == ["cam1"]
    w.outcomes.put(Outcome("cam1", True, "ok", estimated(2.5)))
    w.apply_outcomes(200.0)
    assert w.schedule({"cam1", "cam2"}, 300.0) == []  # the refresh was served


def test_the_thread_turns_a_failed_fetch_into_a_refusal_and_an_estimator_error_into_another() -> None:
    w = worker()
    stop = threading.Event()
    thread = w.start(stop)
    try:
        w.schedule({"cam1", "cam2"}, 100.0)
        deadline = time.monotonic() + 5.0
        while w.outcomes.empty() and time.monotonic() < deadline:
            time.sleep(0.01)
        assert w.apply_outcomes(100.0) == 1
        assert w.counters == {"pose_refused_features_no_reply": 1}
    finally:
        stop.set()
        thread.join(2.0)
    assert not thread.is_alive()

    def broken(camera: str) -> Features:
        raise RuntimeError("estimator bug")

    w.fetch = broken
    assert w.work("cam3") == Outcome("cam3", False, "estimator_error")


def test_a_stored_pose_is_checked_against_a_new_estimate_and_replaced_when_they_disagree() -> None:
    w = worker()
    w.registry.set("cam1", PoseEntry(np.eye(3), np.array([2.0, 0.0, 0.0]), "stored"), persist=False)
    w.registry.set("cam3", PoseEntry(np.eye(3), np.array([5.0, 0.0, 0.0]), "stored"), persist=False)
    assert w.schedule({"cam1", "cam2", "cam3"}, 100.0) == ["cam1", "cam3"]  # both have a pose, unchecked
    w.outcomes.put(Outcome("cam1", True, "ok", estimated(2.05)))  # 5 cm off: the same pose
    w.outcomes.put(Outcome("cam3", True, "ok", estimated(1.0)))  # 4 m off: the stored one was wrong
    assert w.apply_outcomes(100.0) == 2
    assert w.counters == {"pose_verified_cam1": 1, "pose_stored_replaced_cam3": 1}
    assert w.registry.get("cam1").source == "stored"  # type: ignore[union-attr]
    assert w.registry.get("cam3").t[0] == 1.0 and w.registry.get("cam3").source == "estimated"  # type: ignore[union-attr]
    assert w.schedule({"cam1", "cam2", "cam3"}, 200.0) == []  # checked once per run


def test_a_stored_pose_whose_check_is_refused_is_kept_and_checked_again() -> None:
    w = worker()
    w.registry.set("cam1", PoseEntry(np.eye(3), np.array([2.0, 0.0, 0.0]), "stored"), persist=False)
    w.schedule({"cam1", "cam2"}, 100.0)
    w.outcomes.put(Outcome("cam1", False, "suspect_identical_features"))
    w.apply_outcomes(100.0)
    assert w.counters == {"pose_check_refused_suspect_identical_features": 1}
    assert w.registry.get("cam1").source == "stored"  # type: ignore[union-attr]
    assert w.schedule({"cam1", "cam2"}, 100.0 + CFG.pose_recovery.retry_s) == ["cam1"]


def test_refresh_requests_are_rate_limited_per_camera() -> None:
    # anyone who may query the ego could otherwise keep its pose worker estimating (issue 15, item 6)
    w = worker()
    retry = CFG.pose_recovery.retry_s
    assert w.request_refresh("cam1", 1000.0) == "queued cam1"
    for i in range(100):
        assert w.request_refresh("cam1", 1000.0 + i * retry / 200).startswith("refused: cam1 was asked for")
    assert w.request_refresh("cam3", 1000.1) == "queued cam3"  # another camera has its own allowance
    assert w.schedule({"cam1", "cam2", "cam3"}, 0.0) == ["cam1", "cam3"]  # one job each, not 101
    assert w.request_refresh("cam1", 1000.0 + retry) == "queued cam1"
