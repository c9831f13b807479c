"""The features an agent serves the pose registry: `source.orb_features` caps their keypoints, end to end
through a real coop-agent answering on its `features` queryable."""

from __future__ import annotations

import time
from pathlib import Path

import pytest
import yaml

from agent.config import AgentConfig, load_agent_config
from shared import keys
from shared.bus import free_loopback_port, open_session
from shared.config import DEMO_SCENARIO, BusConfig
from shared.config_loader import load_dataclass
from shared.errors import ConfigError
from shared.features import DEFAULT_N_FEATURES
from shared.wire.features import decode_features
from tests.daemons import Site

pytestmark = pytest.mark.slow


def _served_keypoints(session: object, camera: str, site: Site, timeout: float = 20.0) -> int:
    """The keypoints of the features `camera`'s agent answers with (asked again until the agent is linked)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        replies = [r.ok.payload.to_bytes() for r in session.get(keys.features("demo", camera), timeout=5.0)  # type: ignore[attr-defined]
                   if r.ok is not None]
        if replies:
            assert len(replies) == 1
            return len(decode_features(replies[0]).keypoints)
        time.sleep(0.5)
    raise AssertionError(f"no features from {camera}:\n{site.log(camera)[-2000:]}")


def test_orb_features_caps_what_the_agent_serves(tmp_path: Path) -> None:
    """Two agents connect to this test's session (it listens on the site's port); cam1's config caps its
    features at 300 keypoints, cam2 runs the default."""
    cfg = tmp_path / "cam1.yaml"
    cfg.write_text(yaml.safe_dump({"site": "demo", "camera": "cam1",
                                   "source": {"kind": "simulated", "scenario": str(DEMO_SCENARIO),
                                              "orb_features": 300}}))
    assert load_agent_config(cfg).source.orb_features == 300
    site = Site(free_loopback_port(), tmp_path)
    with open_session(BusConfig(listen=[site.endpoint])) as session:
        try:
            site.start_agent("cam1", "--config", str(cfg))
            site.start_agent("cam2")
            capped, default = _served_keypoints(session, "cam1", site), _served_keypoints(session, "cam2", site)
        finally:
            codes = site.stop()
    assert codes == {"cam1": 0, "cam2": 0}, {k: site.log(k)[-2000:] for k in codes}
    assert 200 < capped <= 300
    assert 300 < default <= DEFAULT_N_FEATURES


def test_orb_features_out_of_range_names_the_field(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="orb_features"):
        load_dataclass(AgentConfig, {"source": {"kind": "simulated", "orb_features": 5}}, tmp_path / "a.yaml")
