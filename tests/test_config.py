import time
from pathlib import Path

import pytest

from agent.config import AgentConfig, load_agent_config
from ego.config import EgoConfig, load_ego_config
from shared.config_loader import load_file
from shared.errors import ConfigError
from shared.paths import PROJECT_ROOT
from shared.scenario import Scenario, load_scenario


def write(tmp_path: Path, text: str) -> Path:
    p = tmp_path / "ego.yaml"
    p.write_text(text)
    return p


def test_shipped_configs_load() -> None:
    ego = load_ego_config(PROJECT_ROOT / "configs" / "ego.yaml")
    assert ego.camera == "cam2" and ego.pose_recovery.enabled and ego.poses_from_scenario is None
    for cam in ("cam1", "cam2"):
        agent = load_agent_config(PROJECT_ROOT / "configs" / f"agent-{cam}.yaml")
        assert agent.camera == cam and Path(agent.source.scenario).is_file()
    pets = load_agent_config(PROJECT_ROOT / "configs" / "agent-pets.yaml")  # real footage in the shared data
    assert (pets.camera, pets.source.kind, pets.source.frame, pets.source.fps) == ("pets", "images", "ground", 7)
    assert Path(pets.source.path or "") == PROJECT_ROOT.parent / "shared/data/video/pets2009_s2l1_view001_dev/frames"
    assert len(load_scenario(PROJECT_ROOT / "configs" / "demo_scenario.yaml").cameras) == 2


@pytest.mark.parametrize(
    "text, expect",
    [
        ("fusion: {gate_m: -1}", "fusion.gate_m: expected a value >= 0.05, got -1"),
        ("fusion: {gate_m: fast}", "fusion.gate_m: expected a number, got 'fast'"),
        ("forecaster: {kind: magic}", "forecaster.kind: expected one of"),
        ("camera: cam9", "field 'camera': 'cam9' must be one of agents"),
        ("bogus: 1", "unknown field 'bogus'"),
        ("recording: {enabled: yes please}", "recording.enabled: expected true or false"),
        ("site: 'bad site'", "site name 'bad site' must be"),
        ("poses: {cam1: {rpy_deg: [1, 2]}}", "poses.cam1.rpy_deg: expected a list of 3 items, got 2"),
        ("[1, 2]", "expected a mapping at the top level"),
        ("agents: [cam2, " + "c" * 41 + "]", "field 'agents': agent name '" + "c" * 41 + "' is 41 characters, at most 40"),
        ("a: [", "not valid YAML"),
    ],
)
def test_errors_name_file_field_and_expectation(tmp_path: Path, text: str, expect: str) -> None:
    p = write(tmp_path, text)
    with pytest.raises(ConfigError) as e:
        load_ego_config(p)
    assert str(p) in str(e.value)
    assert expect in str(e.value)


def test_missing_file_is_a_config_error(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="cannot read config file"):
        load_ego_config(tmp_path / "nope.yaml")


def test_relative_paths_resolve_against_the_file(tmp_path: Path) -> None:
    (tmp_path / "sub").mkdir()
    p = tmp_path / "sub" / "ego.yaml"
    p.write_text("recording: {dir: ../rec}\nposes_from_scenario: s.yaml\n")
    cfg = load_ego_config(p)
    assert cfg.recording.dir == str((tmp_path / "rec").resolve())
    assert cfg.poses_from_scenario == str((tmp_path / "sub" / "s.yaml").resolve())


def test_defaults_are_the_builtin_demo() -> None:
    assert AgentConfig().camera == "cam1" and EgoConfig().camera == "cam2"


def test_scenario_needs_two_cameras(tmp_path: Path) -> None:
    p = tmp_path / "s.yaml"
    p.write_text("cameras: [{name: a, position: [0, 0, 1]}]\n")
    with pytest.raises(ConfigError, match="at least two cameras"):
        load_file(Scenario, p)


def _alias_bomb(levels: int) -> str:
    """A "billion laughs" in the typed field `site` (a string): each level lists the one below 10 times, so
    the list stands for 10**levels strings in a few hundred bytes (the error used to repr() them all)."""
    parts = ['&a0 ["lol", "lol", "lol", "lol", "lol", "lol", "lol", "lol", "lol", "lol"]']
    parts += [f"&a{i} [{', '.join([f'*a{i - 1}'] * 10)}]" for i in range(1, levels)]
    return f"site: [{', '.join(parts)}]\n"


@pytest.mark.parametrize("levels", [6, 9])
def test_an_alias_bomb_is_refused_at_once_in_one_line(tmp_path: Path, levels: int) -> None:
    """Issue 15 item 14: 10**9 strings ran the loader out of memory (28 s, 3 GB) and the error repr()'d them."""
    p = write(tmp_path, _alias_bomb(levels))
    t0 = time.monotonic()
    with pytest.raises(ConfigError) as e:
        load_ego_config(p)
    assert time.monotonic() - t0 < 2.0
    message = str(e.value)
    assert "aliases" in message and "expand to more than 100000 values" in message and str(p) in message
    assert len(message) < 300 and "\n" not in message


def test_a_few_aliases_still_load(tmp_path: Path) -> None:
    p = write(tmp_path, "agents: [cam1, cam2]\nposes: {cam1: {rpy_deg: &zero [0.0, 0.0, 0.0], t: *zero}}\n")
    assert load_ego_config(p).poses["cam1"].t == (0.0, 0.0, 0.0)


def test_a_recursive_alias_is_refused(tmp_path: Path) -> None:
    p = write(tmp_path, "agents: &self [cam1, *self]\n")
    with pytest.raises(ConfigError, match="aliases"):
        load_ego_config(p)


def test_a_long_wrong_value_is_shown_cut_short(tmp_path: Path) -> None:
    p = write(tmp_path, f"site: [{', '.join(str(i) for i in range(5000))}]\n")
    with pytest.raises(ConfigError) as e:
        load_ego_config(p)
    assert "site: expected a string, got [0, 1, 2, 3, 4, 5, ...]" in str(e.value) and len(str(e.value)) < 200
