"""The simulator's truth stays in ``ground_truth/``, read by ``sim``, the tests and the benchmarks
alone: a station stage that read it would be judged against the answer it was given."""
from __future__ import annotations

import shutil
import sys
from contextlib import contextmanager
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
STATION_PACKAGES = ("capture", "calibrate", "align", "process", "gui", "geometry")


def test_no_station_package_names_ground_truth():
    offenders = [f"{p.relative_to(REPO)}:{i}" for pkg in STATION_PACKAGES for p in sorted((REPO / pkg).rglob("*.py"))
                 for i, line in enumerate(p.read_text(encoding="utf-8").splitlines(), 1) if "ground_truth" in line]
    assert not offenders, f"station code mentions ground_truth: {offenders}"


@contextmanager
def opened_paths():
    """Every path Python opens inside the block (an audit hook cannot be removed, so it records
    only while the block runs)."""
    seen: list[str] = []
    state = {"active": True}

    def hook(event, args):
        if state["active"] and event == "open" and args and isinstance(args[0], (str, bytes, Path)):
            seen.append(str(args[0]))
    sys.addaudithook(hook)
    try:
        yield seen
    finally:
        state["active"] = False


def test_station_commands_never_open_ground_truth(sim_capture, tmp_path):
    """``info`` and ``finalize`` on a synthetic session touch its files but not the truth
    beside them; the same commands still work once the truth is deleted."""
    from capture.cli import main as capture_main

    session = tmp_path / "s"
    shutil.copytree(sim_capture, session)
    with opened_paths() as seen:
        assert capture_main(["info", str(session)]) == 0
        assert capture_main(["finalize", str(session), "--factory"]) == 0
    assert any(str(session) in p for p in seen)           # the hook does see the session's files
    assert not [p for p in seen if "ground_truth" in Path(p).parts]
    shutil.rmtree(session / "ground_truth")
    assert capture_main(["info", str(session)]) == 0
