import numpy as np

from agent.sim.render import render
from agent.sim.simulator import pedestrian_positions
from shared.config import DEMO_SCENARIO
from shared.scenario import load_scenario, world_to_camera


def test_depth_is_z_depth_of_the_scene_and_people_are_labelled() -> None:
    sc = load_scenario(DEMO_SCENARIO)
    cam = sc.camera("cam1")
    people = pedestrian_positions(sc, 5.0)
    img, depth, labels = render(sc, cam, people)
    k = cam.intrinsics
    assert img.shape == (k.height, k.width, 3) and depth.shape == (k.height, k.width)
    # the ground point straight below the optical axis: a level camera at 1.5 m sees the ground at row
    # v where (v - cy) / fy = 1.5 / z; check the rendered depth of the ground there
    z = 8.0
    v = int(round(k.cy + k.fy * 1.5 / z))
    assert abs(float(depth[v, int(k.cx)]) - z) < 0.15
    # every visible pedestrian's pixels carry its id, and their depth is its distance
    for pid, xy in people.items():
        mask = labels == pid
        if mask.sum() < 50:
            continue
        X = world_to_camera(cam, np.array([[xy[0], xy[1], 1.0]]))[0]
        assert abs(float(np.median(depth[mask])) - X[2]) < 0.4  # the cylinder's near surface, radius 0.25 m
    assert (labels >= 0).sum() > 500


def test_render_is_repeatable() -> None:
    sc = load_scenario(DEMO_SCENARIO)
    a = render(sc, sc.camera("cam2"))[0]
    b = render(sc, sc.camera("cam2"))[0]
    assert np.array_equal(a, b)
