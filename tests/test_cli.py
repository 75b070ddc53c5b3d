"""Every package's command line answers --help, by console script and by ``python -m``."""
import shutil
import subprocess
import sys

import pytest

PACKAGES = ["capture", "calibrate", "align", "process", "gui", "sim"]


@pytest.mark.parametrize("package", PACKAGES)
def test_python_m_help(package):
    r = subprocess.run([sys.executable, "-m", package, "--help"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and f"station-{package}" in r.stdout


@pytest.mark.parametrize("package", PACKAGES)
def test_console_script_is_installed(package):
    script = shutil.which(f"station-{package}", path=str(__import__("pathlib").Path(sys.executable).parent))
    assert script is not None


def test_capture_info_summarises_a_session_and_rejects_a_broken_one(make_session, tmp_path, capsys):
    from capture.cli import main
    made = make_session(tmp_path)
    assert main(["info", str(made.path)]) == 0
    out = capsys.readouterr().out
    assert made.serials[0] in out and '"framesets_journaled"' in out
    (made.path / "session.json").write_text("{not json")
    assert main(["info", str(made.path)]) == 2
    err = capsys.readouterr().err.strip()
    assert "session.json" in err and "\n" not in err


def _raises(make_error):
    def handler(args):
        make_error()
    return handler


@pytest.mark.parametrize("make_error, rc", [
    (lambda: __import__("calibrate.targets", fromlist=["x"]).parse_board("junk"), 2),   # our raise ValueError
    (lambda: __import__("capture.session", fromlist=["x"]).open_session("/nonexistent/x"), 2),   # SessionError
    (lambda: open("/nonexistent/x"), 2),                                                  # OSError with its path
    (lambda: __import__("json").dumps(float("nan"), allow_nan=False), 1),                # a library's ValueError
    (lambda: {}["cameras"], 1),                                                           # a failed lookup
    (lambda: __import__("numpy").load(__file__), 1),                                      # numpy refusing a file
    (lambda: None + 1, 1),                                                                # TypeError
])
def test_error_policy(make_error, rc, capsys):
    """Input errors are one line and exit 2; anything else keeps its traceback, says it is a
    bug and exits 1."""
    import argparse
    from capture.cliutil import BUG_LINE, run
    p = argparse.ArgumentParser(prog="station-x")
    p.add_subparsers(dest="command").add_parser("go")
    assert run(p, ["go"], {"go": _raises(make_error)}) == rc
    err = capsys.readouterr().err
    if rc == 2:
        assert err.startswith("station-x: error: ") and err.count("\n") == 1, err
    else:
        assert "Traceback" in err and err.rstrip().endswith(BUG_LINE), err
