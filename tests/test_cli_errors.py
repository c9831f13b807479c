"""Errors a user can cause on the command line end in one line naming the thing and what was expected, with
exit status 2 (deploy/README.md): missing or folder paths, bad names, bus errors of coop-ego (caught before
the forecaster loads torch), `coop track-eval` inputs. Every case runs the real program as a process."""

from __future__ import annotations

import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest


def _run(args: list[str], cwd: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, *args], cwd=cwd, capture_output=True, text=True, timeout=120)


def _one_line_error(done: subprocess.CompletedProcess[str], *wanted: str) -> str:
    """The single line the program printed (stderr, or a log line on stdout); asserts exit 2 and no traceback."""
    text = (done.stderr + done.stdout).strip()
    assert done.returncode == 2, text
    assert "Traceback" not in text and len(text.splitlines()) == 1, text
    for w in wanted:
        assert w in text, text
    return text


COOP = ["-m", "shared.cli"]
EGO = ["-m", "ego.daemon"]
AGENT = ["-m", "agent.daemon"]


@pytest.fixture
def where(tmp_path: Path) -> Path:
    (tmp_path / "a_folder").mkdir()
    (tmp_path / "a_file").write_text("not a folder\n")
    return tmp_path


@pytest.mark.parametrize("args, wanted", [
    (COOP + ["replay", "missing.mcap"], ["missing.mcap", "no such file"]),
    (COOP + ["replay", "a_folder"], ["a_folder", "is a folder, expected a file"]),
    (COOP + ["inspect", "missing.mcap"], ["missing.mcap"]),
    (COOP + ["inspect", "a_folder"], ["a_folder"]),
    (EGO + ["--replay", "missing.mcap", "--out", "out.mcap"], ["--replay missing.mcap: no such file"]),
    (EGO + ["--replay", "a_folder", "--out", "out.mcap"], ["--replay a_folder: is a folder"]),
    (EGO + ["--replay", "a_file", "--out", "a_folder"], ["--out a_folder: is a folder, expected a file name"]),
    (EGO + ["--replay", "a_file", "--out", "nowhere/out.mcap"], ["--out nowhere/out.mcap: folder nowhere does not exist"]),
    (AGENT + ["--camera", "cam 1", "--duration", "1"], ["--camera", "'cam 1'", "[A-Za-z0-9_-]"]),
    (AGENT + ["--site", "my site", "--duration", "1"], ["--site", "'my site'"]),
], ids=["replay-missing", "replay-folder", "inspect-missing", "inspect-folder", "ego-replay-missing",
        "ego-replay-folder", "ego-out-folder", "ego-out-no-folder", "agent-camera-name", "agent-site-name"])
def test_paths_and_names_given_on_the_command_line(where: Path, args: list[str], wanted: list[str]) -> None:
    _one_line_error(_run(args, where), *wanted)


def _ego_fails_before_torch(args: list[str], cwd: Path, *wanted: str) -> None:
    """coop-ego's main with `args` in a fresh interpreter: one line, exit 2, and torch never imported."""
    code = ("import sys, ego.daemon\n"
            f"rc = ego.daemon.main({args!r})\n"
            "print('torch loaded' if 'torch' in sys.modules else 'torch not loaded', file=sys.stderr)\n"
            "sys.exit(rc)\n")
    done = subprocess.run([sys.executable, "-c", code], cwd=cwd, capture_output=True, text=True, timeout=120)
    lines = done.stderr.strip().splitlines()
    assert lines and lines[-1] == "torch not loaded", done.stderr
    _one_line_error(subprocess.CompletedProcess(done.args, done.returncode, "", "\n".join(lines[:-1])), *wanted)


def test_ego_bus_errors_are_one_line_before_torch_loads(where: Path) -> None:
    _ego_fails_before_torch(["--listen", "tcp/127.0.0.1:notaport", "--duration", "1"], where,
                            "bus: cannot open Zenoh session", "invalid port")
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        _ego_fails_before_torch(["--listen", f"tcp/127.0.0.1:{port}", "--duration", "1"], where,
                                "Address already in use")
    (where / "no_json5.yaml").write_text("bus:\n  zenoh_config: missing.json5\n")
    _ego_fails_before_torch(["--config", "no_json5.yaml", "--duration", "1"], where,
                            "bus.zenoh_config", "missing.json5", "does not exist")
    (where / "no_ca.yaml").write_text("bus:\n  tls_root_ca: missing-ca.pem\n")
    _ego_fails_before_torch(["--config", "no_ca.yaml", "--duration", "1"], where, "bus.tls_root_ca", "missing-ca.pem")
    _ego_fails_before_torch(["--record-dir", "a_file", "--duration", "1"], where,
                            "recording.dir a_file: is a file, expected a folder")


def test_ego_zenoh_errors_carry_no_rust_source_paths(where: Path) -> None:
    done = _run(EGO + ["--listen", "tcp/127.0.0.1:notaport", "--duration", "1"], where)
    assert ".rs:" not in _one_line_error(done)


@pytest.fixture(scope="module")
def footage(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A folder of 3 real images, a real homography and one ground-truth row: enough to reach each check."""
    import cv2

    d = tmp_path_factory.mktemp("footage")
    (d / "rgb").mkdir()
    for i in range(3):
        cv2.imwrite(str(d / "rgb" / f"{i:04d}.png"), np.full((48, 64, 3), 40 * i, np.uint8))
    np.savetxt(d / "H.txt", np.diag([0.01, 0.01, 1.0]))
    (d / "gt.txt").write_text("1,1,0,0,1,1,1,2.0,3.0,0\n")
    (d / "a_folder").mkdir()
    return d


@pytest.mark.parametrize("extra, wanted", [
    (["--homography", "missing.txt"], ["--homography missing.txt: no such file"]),
    (["--homography", "a_folder"], ["--homography a_folder: is a folder"]),
    (["--gt", "missing.txt"], ["--gt missing.txt: no such file"]),
    (["--background", "missing.png"], ["--background missing.png: no such file"]),
    (["--roi", "missing.png"], ["--roi missing.png: no such file"]),
    (["--detector", "silhouette", "--roi", "H.txt"], ["--roi", "--detector background"]),
    (["--roi", "H.txt"], ["roi", "H.txt", "not a readable image"]),
    (["--scale", "0"], ["--scale: expected an image scale in [0.05, 1], got 0.0"]),
    (["--foot-to-centre", "-1"], ["--foot-to-centre: expected 0 to 2 m"]),
    (["--threshold", "-5"], ["--threshold: expected a grey level 0 to 255, got -5.0"]),
    (["--low-threshold", "300"], ["--low-threshold: expected a grey level 0 to 255, got 300.0"]),
    (["--threads", "0"], ["--threads"]),
    (["--start", "-1"], ["--start"]),
], ids=["h-missing", "h-folder", "gt-missing", "background-missing", "roi-missing", "roi-silhouette", "roi-not-image",
        "scale", "foot-to-centre", "threshold", "low-threshold", "threads", "start"])
def test_track_eval_input_errors(footage: Path, extra: list[str], wanted: list[str]) -> None:
    base = {"--homography": "H.txt", "--gt": "gt.txt"}
    given = dict(zip(extra[::2], extra[1::2], strict=True))
    args = ["track-eval", "rgb"] + [x for k, v in {**base, **given}.items() for x in (k, v)]
    _one_line_error(_run(COOP + args, footage), *wanted)


def test_track_eval_missing_video(footage: Path) -> None:
    done = _run(COOP + ["track-eval", "missing", "--homography", "H.txt", "--gt", "gt.txt"], footage)
    _one_line_error(done, "VIDEO missing: no such file or folder")
