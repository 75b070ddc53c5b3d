"""capture.lights: Enttec DMX USB Pro frames, checked byte for byte over loop:// and a pty."""
from __future__ import annotations

import argparse
import os
import select

import pytest
import serial

from capture.cliutil import run
from capture.device import DeviceError
from capture.lights import (
    Lights,
    add_lights_parser,
    dmx_frame,
    parse_levels,
    percent_to_dmx,
    run_lights,
)


def _frame_by_hand(channels: list[int]) -> bytes:
    """Label-6 message as the Enttec API spells it, padded to the 24-channel minimum."""
    data = channels + [0] * (24 - len(channels)) if len(channels) < 24 else channels
    n = len(data) + 1                                     # start code counts
    return bytes([0x7E, 0x06, n % 256, n // 256, 0x00] + data + [0xE7])


FRAME_80_80 = bytes.fromhex(
    "7E 06 19 00"          # start, label 6, length 25 = start code + 24 channels (LSB, MSB)
    "00"                   # DMX start code
    "CC CC" + " 00" * 22 +  # channels 1, 2 = 204 (80 %), channels 3 … 24 padding
    " E7")                 # end of message


def _read_exactly(fd: int, n: int, timeout: float = 2.0) -> bytes:
    buf = b""
    while len(buf) < n:
        r, _, _ = select.select([fd], [], [], timeout)
        assert r, f"timed out after {len(buf)} of {n} bytes"
        buf += os.read(fd, n - len(buf))
    return buf


@pytest.fixture
def pty_port():
    master, slave = os.openpty()
    try:
        yield master, os.ttyname(slave)
    finally:
        os.close(master)
        os.close(slave)


# -- pure frame code -------------------------------------------------------------------------

def test_known_frame_exact_bytes():
    assert len(FRAME_80_80) == 30
    assert dmx_frame([204, 204]) == FRAME_80_80
    assert dmx_frame(b"\xcc\xcc") == FRAME_80_80
    assert _frame_by_hand([204, 204]) == FRAME_80_80


def test_frame_sizes_and_limits():
    assert dmx_frame([]) == _frame_by_hand([])                      # 24 zeros
    full = [i % 256 for i in range(512)]
    f = dmx_frame(full)
    assert f[:4] == bytes([0x7E, 6, 0x01, 0x02])                    # 513 = 0x0201
    assert f == _frame_by_hand(full) and len(f) == 518
    assert dmx_frame(list(range(30)))[2:4] == bytes([31, 0])        # no padding above 24
    with pytest.raises(ValueError, match="512"):
        dmx_frame([0] * 513)
    with pytest.raises(ValueError, match="256"):
        dmx_frame([1, 256])
    with pytest.raises(ValueError):
        dmx_frame([1.5])


def test_percent_rounding():
    assert [percent_to_dmx(p) for p in (0, 50, 80, 100, 0.2, 0.1)] == [0, 128, 204, 255, 1, 0]
    for bad in (-1, 100.5, float("nan"), "80", True):
        with pytest.raises(ValueError):
            percent_to_dmx(bad)


def test_parse_levels():
    assert parse_levels("1=80,2=80") == {1: 80, 2: 80}
    assert parse_levels(" 3 = 12.5 , 512=0") == {3: 12.5, 512: 0}
    for bad, token in [("1=120", "1=120"), ("x=5", "x=5"), ("1=abc", "1=abc"), ("0=5", "0=5"),
                       ("513=5", "513=5"), ("1=80,1=50", "1=50"), ("1", "1"), ("1=", "1="),
                       ("1=-3", "1=-3"), ("1=nan", "1=nan")]:
        with pytest.raises(ValueError, match=f"'{token}'"):
            parse_levels(bad)
    with pytest.raises(ValueError, match="no levels"):
        parse_levels("")


# -- over a port -----------------------------------------------------------------------------

def test_loop_round_trip():
    with Lights("loop://", timeout=1) as lights:
        assert lights.set({1: 80, 2: 80}) == FRAME_80_80
        assert lights._serial.read(len(FRAME_80_80)) == FRAME_80_80
        assert lights.levels == bytes([204, 204] + [0] * 22)


def test_pty_real_tty_path(pty_port):
    master, path = pty_port
    assert path.startswith("/dev/")
    with Lights(path, timeout=1) as lights:
        lights.set({1: 80, 2: 80})
        assert _read_exactly(master, 30) == FRAME_80_80
        lights.set({5: 100})                                        # others keep their levels
        assert _read_exactly(master, 30) == _frame_by_hand([204, 204, 0, 0, 255])


def test_blackout_all_zeros():
    with Lights("loop://", timeout=1) as lights:
        lights.set({1: 100, 30: 50})                                # grows universe to 30
        lights._serial.read(36)
        f = lights.blackout()
        assert f == bytes([0x7E, 6, 31, 0, 0] + [0] * 30 + [0xE7])
        assert lights._serial.read(len(f)) == f


def test_ramp_sequence_ends_at_target():
    slept = []
    with Lights("loop://", timeout=1) as lights:
        lights.set({1: 0, 2: 100, 3: 40})
        lights._serial.read(30)
        frames = lights.ramp({1: 100, 2: 0}, seconds=0.2, steps_per_s=20, sleep=slept.append)
        # n = 4 frames at 0.05 s: ch1 = 255·k/4, ch2 = 255 − 255·k/4, half up; ch3 untouched (102)
        expected = [_frame_by_hand([64, 191, 102]), _frame_by_hand([128, 128, 102]),
                    _frame_by_hand([191, 64, 102]), _frame_by_hand([255, 0, 102])]
        assert frames == expected
        assert slept == pytest.approx([0.05] * 4)
        assert lights._serial.read(4 * 30) == b"".join(expected)
        assert lights.levels[:3] == bytes([255, 0, 102])


def test_ramp_float_steps_and_zero_time():
    slept = []
    with Lights("loop://", timeout=1) as lights:
        frames = lights.ramp({1: 50}, seconds=0.1, steps_per_s=30, sleep=slept.append)
        assert len(frames) == 3 and len(slept) == 3                 # 0.1 × 30 is 3, not 4
        assert [f[5] for f in frames] == [43, 85, 128]              # 128/3, 256/3, 128
        frames = lights.ramp({1: 10}, seconds=0, sleep=slept.append)
        assert len(frames) == 1 and frames[0][5] == 26 and len(slept) == 3
        with pytest.raises(ValueError):
            lights.ramp({1: 10}, seconds=-1)
        with pytest.raises(ValueError):
            lights.ramp({1: 10}, seconds=1, steps_per_s=0)


def test_invalid_level_changes_nothing():
    with Lights("loop://", timeout=1) as lights:
        lights.set({1: 50})
        lights._serial.read(30)
        for bad in ({2: 101}, {0: 5}, {513: 5}, {2: "80"}):
            with pytest.raises(ValueError):
                lights.set({1: 10, **bad})
        assert lights.levels[0] == 128 and lights.frames_sent == 1
        assert lights._serial.in_waiting == 0


def test_missing_port_names_it(tmp_path):
    port = str(tmp_path / "ttyUSB-nope")
    with pytest.raises(DeviceError, match="no such port") as e:
        Lights(port)
    assert port in str(e.value) and "\n" not in str(e.value)


def test_busy_port(pty_port):
    _, path = pty_port
    with Lights(path):
        with pytest.raises(DeviceError, match="port is busy") as e:
            Lights(path)                                            # exclusive lock held
        assert path in str(e.value)


def test_busy_ebusy_from_driver():
    import errno

    def opener(port, **kw):
        raise serial.SerialException(errno.EBUSY, f"could not open port {port}: [Errno 16] busy")
    with pytest.raises(DeviceError, match="port is busy.*ttyUSB7"):
        Lights("/dev/ttyUSB7", opener=opener)


def test_write_failure_is_device_error():
    class Broken:
        def write(self, b):
            raise serial.SerialTimeoutException("Write timeout")

        def flush(self):
            pass

        def close(self):
            pass
    with Lights("/dev/ttyUSB3", opener=lambda port, **kw: Broken()) as lights:
        with pytest.raises(DeviceError, match="ttyUSB3.*Write timeout"):
            lights.blackout()


# -- command line ----------------------------------------------------------------------------

def _cli(argv):
    p = argparse.ArgumentParser(prog="station-capture")
    add_lights_parser(p.add_subparsers(dest="command", metavar="COMMAND"))
    return run(p, argv, {"lights": lambda a: run_lights(a, sleep=lambda s: None)})


def test_cli_set_over_pty(pty_port, capsys):
    master, path = pty_port
    assert _cli(["lights", "--port", path, "--set", "1=80,2=80"]) == 0
    assert _read_exactly(master, 30) == FRAME_80_80
    assert '"levels": {"1": 204, "2": 204}' in capsys.readouterr().out


def test_cli_ramp_and_blackout_over_pty(pty_port):
    master, path = pty_port
    assert _cli(["lights", "--port", path, "--ramp", "1=100", "--seconds", "0.1",
                 "--steps-per-s", "20", "--from", "1=0"]) == 0
    got = _read_exactly(master, 3 * 30)                             # --from frame + 2 ramp frames
    assert got == _frame_by_hand([0]) + _frame_by_hand([128]) + _frame_by_hand([255])
    assert _cli(["lights", "--port", path, "--blackout"]) == 0
    assert _read_exactly(master, 30) == _frame_by_hand([])


def test_cli_errors_one_line(tmp_path, capsys):
    port = str(tmp_path / "nope")
    assert _cli(["lights", "--port", port, "--set", "1=80"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "no such port" in err and port in err
    assert _cli(["lights", "--port", port, "--set", "1=800"]) == 2      # parsed before opening
    assert "'1=800'" in capsys.readouterr().err
    assert _cli(["lights", "--port", port, "--ramp", "1=5"]) == 2
    assert "--seconds" in capsys.readouterr().err
