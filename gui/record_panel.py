"""The record panel: session name, planned duration, free disk and the time it holds,
start/stop, elapsed time, framesets written and the finalize progress.

The panel only shows and asks: the main window owns the rig and starts the
:class:`gui.workers.Recording` when the operator presses Start.
"""
from __future__ import annotations

import math
import re
import time
from datetime import datetime
from pathlib import Path

from PyQt6.QtCore import pyqtSignal
from PyQt6.QtWidgets import (QCheckBox, QDoubleSpinBox, QFormLayout, QGroupBox, QHBoxLayout,
                             QLabel, QLineEdit, QProgressBar, QPushButton, QVBoxLayout, QWidget)

from capture.device import RigInfo

from .workers import Recording, disk_status

__all__ = ["RecordPanel", "default_session_name", "check_session_name"]

_NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]*$")


def default_session_name(now: datetime | None = None) -> str:
    return (now or datetime.now()).strftime("session_%Y%m%d_%H%M%S")


def check_session_name(name: str, root: Path) -> str | None:
    """Why ``name`` cannot be a new session under ``root``, or None."""
    if not _NAME_RE.match(name):
        return "a session name is letters, digits, '.', '_' or '-', starting with a letter or digit"
    if (Path(root) / name).exists():
        return f"{Path(root) / name} exists already: choose another name"
    return None


def _hms(seconds: float) -> str:
    if not math.isfinite(seconds):
        return "–"
    s = int(seconds)
    return f"{s // 3600}:{s // 60 % 60:02d}:{s % 60:02d}" if s >= 3600 else f"{s // 60}:{s % 60:02d}"


class RecordPanel(QWidget):
    """Emits ``start_requested(name, seconds, finalize)`` and ``stop_requested()``."""

    start_requested = pyqtSignal(str, float, bool)
    stop_requested = pyqtSignal()

    def __init__(self, session_root: Path, parent=None):
        super().__init__(parent)
        self.session_root = Path(session_root)
        self.info: RigInfo | None = None
        box = QGroupBox("Record")
        form = QFormLayout(box)
        self.name_edit = QLineEdit(default_session_name())
        self.seconds_spin = QDoubleSpinBox()
        self.seconds_spin.setRange(0.1, 24 * 3600)
        self.seconds_spin.setDecimals(1)
        self.seconds_spin.setValue(60.0)
        self.seconds_spin.setSuffix(" s")
        self.finalize_check = QCheckBox("finalize when done (dataset PNGs)")
        self.finalize_check.setChecked(True)
        self.root_label = QLabel(str(self.session_root))
        self.root_label.setWordWrap(True)
        self.disk_label = QLabel("")
        form.addRow("Session name", self.name_edit)
        form.addRow("Planned duration", self.seconds_spin)
        form.addRow("", self.finalize_check)
        form.addRow("Sessions go to", self.root_label)
        form.addRow("Free disk", self.disk_label)
        buttons = QHBoxLayout()
        self.start_button = QPushButton("Start recording")
        self.stop_button = QPushButton("Stop")
        self.stop_button.setEnabled(False)
        self.start_button.clicked.connect(self._start_clicked)
        self.stop_button.clicked.connect(self.stop_requested.emit)
        buttons.addWidget(self.start_button)
        buttons.addWidget(self.stop_button)
        form.addRow(buttons)
        self.elapsed_label = QLabel("–")
        self.written_label = QLabel("–")
        self.written_label.setWordWrap(True)
        self.disk_label.setWordWrap(True)
        self.record_bar = QProgressBar()
        self.finalize_bar = QProgressBar()
        self.finalize_bar.setFormat("%v of %m camera-frames")
        self.message_label = QLabel("")
        # a knocked camera, as the recorder's background check finds it
        self.calibration_label = QLabel("")
        self.calibration_label.setStyleSheet("color: #b00020; font-weight: bold")
        self.calibration_label.setWordWrap(True)
        self.calibration_label.setVisible(False)
        self.message_label.setWordWrap(True)
        form.addRow("Elapsed", self.elapsed_label)
        form.addRow("Framesets written", self.written_label)
        form.addRow("Recording", self.record_bar)
        form.addRow("Finalize", self.finalize_bar)
        form.addRow(self.message_label)
        form.addRow(self.calibration_label)
        lay = QVBoxLayout(self)
        lay.addWidget(box)
        lay.addStretch(1)
        self.disk_free_bytes = 0
        self.disk_seconds_left = float("inf")

    def set_rig(self, info: RigInfo | None) -> None:
        self.info = info

    def _start_clicked(self) -> None:
        name = self.name_edit.text().strip()
        why = check_session_name(name, self.session_root)
        if why:
            self.message_label.setText(why)
            return
        self.start_requested.emit(name, float(self.seconds_spin.value()), self.finalize_check.isChecked())

    def refresh_disk(self) -> None:
        free, seconds = disk_status(self.session_root, self.info)
        self.disk_free_bytes, self.disk_seconds_left = free, seconds
        planned = float(self.seconds_spin.value())
        warn = " — not enough for the planned duration" if seconds < planned else ""
        self.disk_label.setText(f"{free / 1e9:.1f} GB, about {_hms(seconds)} of recording{warn}")

    def show_recording(self, rec: Recording | None) -> None:
        """Update from a running (or finished) recording; None: idle."""
        busy = rec is not None and rec.running
        self.start_button.setEnabled(not busy)
        self.stop_button.setEnabled(busy and rec.snapshot().phase == "recording")
        self.name_edit.setEnabled(not busy)
        self.seconds_spin.setEnabled(not busy)
        if rec is None:
            return
        st = rec.snapshot()
        warnings = list(getattr(rec, "calibration_warnings", ()))
        self.calibration_label.setText("\n".join(f"⚠ {w} — the calibration no longer holds for it" for w in warnings))
        self.calibration_label.setVisible(bool(warnings))
        rec.journal.poll()
        j = rec.journal
        end = st.ended_s if math.isfinite(st.ended_s) else time.monotonic()
        if st.result is not None:
            end = st.started_s + st.result.seconds
        elapsed = end - st.started_s if math.isfinite(st.started_s) else 0.0
        self.elapsed_label.setText(f"{_hms(elapsed)} of {_hms(rec.seconds)} planned")
        drops = ", ".join(f"{c}: {n}" for c, n in sorted(j.missing.items())) or "none"
        self.written_label.setText(f"{j.framesets} ({j.complete} complete; missing frames {drops}; "
                                   f"{j.sync_problems} sync problems)")
        target = max(1, round(rec.seconds * (self.info.fps if self.info else 30.0)))
        self.record_bar.setRange(0, target)
        self.record_bar.setValue(min(j.framesets, target))
        if st.phase in ("finalizing", "done") and st.finalize_total:
            self.finalize_bar.setRange(0, st.finalize_total)
            done = st.finalize_result.written if st.finalize_result is not None else rec.finalize_written()
            self.finalize_bar.setValue(min(done, st.finalize_total))
        msg = {"starting": "starting…", "recording": f"recording to {rec.session_dir}",
               "finalizing": "finalizing: decoding, undistorting and writing the dataset PNGs…"}.get(st.phase, "")
        if st.phase == "failed":
            msg = f"recording failed: {st.error}"
        elif st.phase == "done" and st.result is not None:
            r = st.result
            msg = (f"{rec.session_dir}: {r.framesets} framesets, {r.complete} complete, "
                   f"{r.dropped_by_host} dropped by the host; {r.stop_reason}")
            if j.last_problem:
                msg += f". Last problem: {j.last_problem}"
            fin = st.finalize_result
            if fin is not None:
                msg += ("; finalized" if fin.finalized else
                        f"; finalize left {len(fin.missing)} camera-frame(s) missing, the session stays 'recorded'")
        self.message_label.setText(msg)
