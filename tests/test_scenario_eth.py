from pathlib import Path

import numpy as np

from agent.sim.simulator import load_eth_ucy_tracks, pedestrian_positions
from shared.scenario import load_scenario


def test_scenario_with_eth_ucy_pedestrians(eth_ucy_dir: Path, tmp_path: Path) -> None:
    f = eth_ucy_dir / "zara1" / "test" / "crowds_zara01.txt"
    p = tmp_path / "s.yaml"
    p.write_text(
        "cameras:\n  - {name: a, position: [0, 0, 1.5]}\n  - {name: b, position: [0, 3, 1.5]}\n"
        f"eth_ucy: {{file: {f}, offset: [2.0, -1.0], rotation_deg: 90, max_pedestrians: 5}}\n"
    )
    sc = load_scenario(p)
    eth = load_eth_ucy_tracks(sc)
    assert eth is not None and len(eth.ids) == 5
    rows = np.loadtxt(f, ndmin=2)
    first = rows[rows[:, 1] == eth.ids[0]]
    t0 = eth.times[0][0]
    pos = pedestrian_positions(sc, t0, eth)[1000 + eth.ids[0]]
    # rotated by 90 degrees then offset: (x, y) -> (-y, x) + (2, -1)
    np.testing.assert_allclose(pos, [-first[0, 3] + 2.0, first[0, 2] - 1.0], atol=1e-9)
    # 10 frame ids are 0.4 s
    assert np.allclose(np.diff(eth.times[0])[:3], 0.4)
