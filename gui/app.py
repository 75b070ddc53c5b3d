"""The operator's main window: live previews and recording, the calibration assistant, the
lights and the session browser, one tab each.

Threads: the rig is read by a :class:`gui.workers.RigStream` (previews only) or, while
recording, by ``capture.record.record``'s own reader thread inside a
:class:`gui.workers.Recording`; both publish to one :class:`gui.workers.LiveFeed`, which the
window's timer polls. Nothing on the GUI thread waits for the rig, and the rig never waits for
the GUI.
"""
from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

from PyQt6.QtCore import QTimer
from PyQt6.QtWidgets import (QApplication, QCheckBox, QGroupBox, QHBoxLayout, QLabel, QMainWindow, QSpinBox,
                             QTabWidget, QVBoxLayout, QWidget)

from capture.device import Rig

from .browser import SessionBrowser
from .calib_panel import CalibrationPanel
from .lights_panel import LightsPanel
from .previews import PreviewGrid
from .record_panel import RecordPanel
from .workers import LiveFeed, Recording, RigStream

__all__ = ["GuiConfig", "MainWindow", "make_rig", "run", "TABS", "LIVE_LENGTH_FRAMESETS"]

#: The tabs, by the names ``--tab`` takes.
TABS = ("live", "calibration", "lights", "sessions")
#: The sim rig loops its source session this many framesets for the previews (a year at 30 fps).
LIVE_LENGTH_FRAMESETS = 10**9


@dataclass
class GuiConfig:
    """Everything ``station-gui`` is started with.

    Attributes
    ----------
    rig : str
        "sim" (a session replayed as live cameras) or "kinect".
    source : Path or None
        ``rig="sim"``: the session to replay.
    session_root : Path
        Where recordings go (one folder per session) and, under ``calibrations/``, one folder
        per calibration.
    board : str or None
        Calibration board spec (``calibrate.targets.parse_board``); default the lab's A0
        ChArUco board, ``sim.scene.CHARUCO_SPEC``, which the simulator renders.
    kinect_config : Path or None
        ``rig="kinect"``: a station config JSON (its ``kinect`` section: master serial, exposure…).
    dmx_port : str or None
        The DMX widget's serial port; the lights tab can connect later.
    panels : int
        LED panels, on DMX channels 1…panels.
    tab : str
        The tab shown first (one of :data:`TABS`).
    previous_calibration : Path or None
        The calibration a new one is compared with; default the newest under
        ``session_root/calibrations``.
    finalize_workers : int or None
        Processes for finalize (default every core).
    refresh_ms : int
        How often the window polls the rig's state and redraws, ms.
    preview_port : int
        The port the live tab's 3D preview is offered on (the operator turns it on).
    """
    rig: str = "sim"
    source: Path | None = None
    session_root: Path = Path("sessions")
    board: str | None = None
    kinect_config: Path | None = None
    dmx_port: str | None = None
    panels: int = 4
    tab: str = "live"
    previous_calibration: Path | None = None
    finalize_workers: int | None = None
    refresh_ms: int = 100
    preview_port: int = 8081

    @property
    def board_spec(self) -> str:
        if self.board is not None:
            return self.board
        from sim.scene import CHARUCO_SPEC
        return CHARUCO_SPEC


def make_rig(config: GuiConfig) -> Rig:
    """The rig ``config`` names, not opened yet. ``capture.kinect`` is imported only for
    ``rig="kinect"`` (it needs pyk4a)."""
    if config.rig == "sim":
        if config.source is None:
            raise ValueError("--rig sim needs --source SESSION (a session to replay, e.g. from station-sim make)")
        from sim.replay import ReplayRig
        return ReplayRig(config.source, realtime=True, length=LIVE_LENGTH_FRAMESETS)
    if config.rig == "kinect":
        from capture.kinect import discover, rig_from_config
        discover()          # fails first, in one line, when pyk4a or the SDK is missing
        return rig_from_config(config.kinect_config)
    raise ValueError(f"unknown rig {config.rig!r}: use sim or kinect")


class MainWindow(QMainWindow):
    """The station's window around an opened ``rig``. ``lights_opener`` goes to
    :class:`capture.lights.Lights` (tests pass a fake port)."""

    def __init__(self, config: GuiConfig, rig: Rig, *, lights_opener=None):
        super().__init__()
        self.config = config
        self.rig = rig
        self.feed = LiveFeed()
        self.session_root = Path(config.session_root)
        self.stream: RigStream | None = None
        self.recording: Recording | None = None
        self.stream_error = ""
        self._last_disk_s = 0.0
        self._closed = False
        self.setWindowTitle(f"station — {config.rig} rig")

        self.tabs = QTabWidget()
        live = QWidget()
        ll = QHBoxLayout(live)
        self.previews = PreviewGrid()
        self.record_panel = RecordPanel(self.session_root)
        self.record_panel.setMaximumWidth(460)
        ll.addWidget(self.previews, 1)
        side = QVBoxLayout()
        side.addWidget(self.record_panel, 1)
        side.addWidget(self._preview_box())
        ll.addLayout(side)
        self.preview = None
        self._preview_seq = -1
        self._preview_note = ""
        self.calibration = CalibrationPanel(self.feed, config.board_spec, self.session_root / "calibrations",
                                            previous=config.previous_calibration,
                                            set_ir=getattr(self.rig, "set_ir", None))
        self.lights = LightsPanel(config.dmx_port, panels=config.panels, opener=lights_opener)
        self.browser = SessionBrowser(self.session_root)
        self.tabs.addTab(live, "Live && record")
        self.tabs.addTab(self.calibration, "Calibration")
        self.tabs.addTab(self.lights, "Lights")
        self.tabs.addTab(self.browser, "Sessions")
        self.setCentralWidget(self.tabs)
        self.record_panel.start_requested.connect(self.start_recording)
        self.record_panel.stop_requested.connect(self.stop_recording)
        self.tabs.currentChanged.connect(self._tab_changed)
        self.resize(1500, 940)

        self.start_stream()
        self.show_tab(config.tab)
        self.timer = QTimer(self)
        self.timer.timeout.connect(self.tick)
        self.timer.start(config.refresh_ms)

    def _preview_box(self) -> QGroupBox:
        box = QGroupBox("3D preview in the browser")
        lay = QHBoxLayout(box)
        self.preview_check = QCheckBox("serve on port")
        self.preview_port = QSpinBox()
        self.preview_port.setRange(1, 65535)
        self.preview_port.setValue(self.config.preview_port)
        self.preview_label = QLabel("")
        self.preview_label.setOpenExternalLinks(True)
        self.preview_label.setWordWrap(True)
        self.preview_check.toggled.connect(lambda on: self.start_preview() if on else self.stop_preview())
        lay.addWidget(self.preview_check)
        lay.addWidget(self.preview_port)
        lay.addWidget(self.preview_label, 1)
        box.setMaximumWidth(460)
        return box

    def start_preview(self, port: int | None = None):
        """The live 3D preview (:class:`capture.preview.LivePreview`, a child process) of the
        newest frameset, placed by the calibration in use; a port in use is said in the box."""
        from capture.preview import LivePreview, PreviewError
        self.stop_preview()
        port = port or self.preview_port.value()
        poses = {}
        cal = self._calibration_in_use()
        if cal is not None:
            from calibrate.calibration import read_calibration
            try:
                poses = read_calibration(cal).require_poses()
            except (OSError, ValueError) as e:
                self.preview_label.setText(f"{cal}: {e}; cameras drawn in their own frames")
        try:
            # Not waiting for the child to start: tick() shows the URL, or why it failed.
            self.preview = LivePreview(self.feed.info, port, poses, wait=False)
        except PreviewError as e:
            self._preview_failed(str(e))
            return None
        self._preview_note = "" if poses else " (no calibration yet: each camera in its own frame)"
        self.preview_label.setText(f"starting the preview on port {port}…")
        return self.preview

    def _preview_failed(self, why: str) -> None:
        self.preview_label.setText(why)
        self.preview_check.blockSignals(True)
        self.preview_check.setChecked(False)
        self.preview_check.blockSignals(False)

    def _preview_tick(self) -> None:
        p = self.preview
        state = p.state
        if state == "starting":
            return
        if state != "ok":
            self.preview = None
            p.close()
            self._preview_failed(state)
            return
        if "starting" in self.preview_label.text():
            self.preview_label.setText(f'<a href="{p.url}">{p.url}</a>{self._preview_note}')
        # Whatever the tab, streaming or recording: offer() returns at once and takes only
        # what the preview has time for.
        seq, fs, _ = self.feed.snapshot()
        if fs is not None and seq != self._preview_seq:
            self._preview_seq = seq
            p.offer(fs)

    def stop_preview(self) -> None:
        if self.preview is not None:
            self.preview.close()
            self.preview = None
            self.preview_label.setText("")

    # ---- tabs -------------------------------------------------------------------------------

    def show_tab(self, name: str) -> None:
        if name not in TABS:
            raise ValueError(f"unknown tab {name!r}: one of {', '.join(TABS)}")
        self.tabs.setCurrentIndex(TABS.index(name))
        self._tab_changed(self.tabs.currentIndex())

    def current_tab(self) -> str:
        return TABS[self.tabs.currentIndex()]

    def _tab_changed(self, index: int) -> None:
        recording = self.recording is not None and self.recording.running
        self.calibration.activate(TABS[index] == "calibration", ir=not recording)

    # ---- the rig ----------------------------------------------------------------------------

    def start_stream(self) -> None:
        self.stream = RigStream(self.rig, self.feed).start()
        info = self.feed.info
        self.previews.set_rig(info)
        self.record_panel.set_rig(info)
        self.calibration.set_rig(info)

    def start_recording(self, name: str, seconds: float, finalize: bool) -> Recording | None:
        if self.recording is not None and self.recording.running:
            return None
        if self.stream is not None:
            self.stream.stop()
            self.stream = None
        config = getattr(self.rig, "config", None)
        settings = dict(config.capture_settings()) if hasattr(config, "capture_settings") else {}
        # a take started from the calibration assistant is a calibration take: it keeps the IR
        # frames the depth side is calibrated from and says which board it shows
        calibration_take = self.current_tab() == "calibration"
        if calibration_take:
            settings["calibration_board"] = self.config.board_spec
        self.session_root.mkdir(parents=True, exist_ok=True)
        self.recording = Recording(self.rig, self.feed, self.session_root / name, seconds=seconds, name=name,
                                   finalize=finalize, finalize_workers=self.config.finalize_workers,
                                   capture_settings=settings or None,
                                   ir=calibration_take or bool(getattr(config, "ir", False)),
                                   check_calibration=None if calibration_take else self._calibration_in_use()).start()
        self.record_panel.show_recording(self.recording)
        return self.recording

    def _calibration_in_use(self) -> Path | None:
        """The calibration a capture is checked against while it records: the configured one,
        else the newest the assistant made."""
        from .workers import latest_calibration
        return self.config.previous_calibration or latest_calibration(self.session_root / "calibrations")

    def stop_recording(self) -> None:
        if self.recording is not None:
            self.recording.stop()

    # ---- polling ----------------------------------------------------------------------------

    def tick(self) -> None:
        now = time.monotonic()
        tab = self.current_tab()
        if self.preview is not None:
            self._preview_tick()
        if tab == "live":
            seq, fs, stats = self.feed.snapshot()
            self.previews.update_from(seq, fs, stats, now_s=now)
            if self.stream is not None and self.stream.error is not None:
                self.previews.warnings_label.setText(f"The rig stopped: {self.stream.error}")
            if now - self._last_disk_s > 2.0:
                self._last_disk_s = now
                self.record_panel.refresh_disk()
        rec = self.recording
        if rec is not None:
            self.record_panel.show_recording(rec)
            if not rec.running and self.stream is None and not self._closed:
                self.browser.refresh_list()
                try:
                    self.start_stream()
                except Exception as e:      # the rig would not reopen: say so, keep the window
                    self.stream_error = str(e)
                    self.previews.warnings_label.setText(f"The rig did not restart after recording: {e}")
        self.calibration.refresh(visible=tab == "calibration")

    # ---- shutting down ----------------------------------------------------------------------

    def shutdown(self) -> None:
        """Stop everything cleanly: a recording in progress is stopped and its session closed
        (never abandoned), then the rig, the detector and the lights port."""
        if self._closed:
            return
        self._closed = True
        self.timer.stop()
        if self.recording is not None and self.recording.running:
            self.recording.stop()
            self.recording.join()
        if self.stream is not None:
            self.stream.stop()
            self.stream = None
        self.rig.close()
        self.calibration.shutdown()
        self.lights.close_port()
        self.stop_preview()
        self.browser.close_viewer()

    def closeEvent(self, event) -> None:
        self.shutdown()
        super().closeEvent(event)

    def screenshot(self, path: Path) -> Path:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        QApplication.processEvents()        # widgets added since the last event loop turn show up
        if not self.grab().save(str(path)):
            raise OSError(f"{path}: could not write the screenshot")
        return path


def run(config: GuiConfig, *, screenshot: Path | None = None, quit_after_s: float | None = None) -> int:
    """Open the rig (errors surface here, before any window), show the window, run Qt."""
    rig = make_rig(config)
    rig.open()
    app = QApplication.instance() or QApplication(["station-gui"])
    window = MainWindow(config, rig)
    window.show()
    failure: list[BaseException] = []

    def finish():
        try:
            if screenshot is not None:
                window.tick()
                window.screenshot(screenshot)
        except OSError as e:
            failure.append(e)
        window.close()
        app.quit()

    if quit_after_s is not None:
        QTimer.singleShot(int(quit_after_s * 1000), finish)
    app.exec()
    window.shutdown()
    if failure:
        raise failure[0]
    return 0
