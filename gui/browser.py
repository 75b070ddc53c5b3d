"""The session browser: open a session (``capture.session.open_session``), scrub its frames,
read its journal (drops and sync problems, frameset by frameset) and its calibration."""
from __future__ import annotations

from pathlib import Path

import cv2
from PyQt6.QtCore import Qt, QTimer
from PyQt6.QtWidgets import (QCheckBox, QFileDialog, QGridLayout, QGroupBox, QHBoxLayout, QLabel,
                             QLineEdit, QListWidget, QPlainTextEdit, QPushButton, QRadioButton,
                             QSlider, QSplitter, QTableWidget, QTableWidgetItem, QVBoxLayout, QWidget)

from calibrate.calibration import CALIBRATION_NAME, read_calibration
from capture.session import Session, SessionError, open_session

from .previews import bgr_to_pixmap, depth_to_bgr
from .workers import decode_color

__all__ = ["SessionBrowser", "journal_rows", "list_sessions"]

THUMB_SIZE_PX = (400, 225)


def list_sessions(root: Path) -> list[Path]:
    """Folders directly under ``root`` that look like sessions (a manifest or ``rgbd/``)."""
    root = Path(root)
    if not root.is_dir():
        return []
    return sorted(p for p in root.iterdir()
                  if p.is_dir() and ((p / "session.json").exists() or (p / "rgbd").is_dir()))


def journal_rows(journal: list[dict]) -> list[tuple[int, str, str, str]]:
    """(frameset, status, what is missing and why, sync problems / colour spread) per line."""
    rows = []
    for rec in journal:
        missing = "; ".join(f"{c}: {why}" for c, why in (rec.get("missing") or {}).items())
        errors = "; ".join(f"{c}: {e['error']}" for c, e in (rec.get("cameras") or {}).items()
                           if isinstance(e, dict) and e.get("error"))
        ts = [e["color_timestamp_usec"] for e in (rec.get("cameras") or {}).values()
              if isinstance(e, dict) and e.get("color_timestamp_usec") is not None]
        sync = "; ".join(rec.get("sync_problems") or ())
        if not sync and len(ts) > 1:
            sync = f"colour within {max(ts) - min(ts)} µs"
        rows.append((int(rec["index"]), str(rec.get("status", "")), "; ".join(x for x in (missing, errors) if x), sync))
    return rows


class SessionBrowser(QWidget):
    def __init__(self, session_root: Path, parent=None):
        super().__init__(parent)
        self.session_root = Path(session_root)
        self.session: Session | None = None
        self.frames: list[int] = []
        self.from_spool = False
        self.shown_frame: int | None = None
        self.last_images: dict = {}

        left = QVBoxLayout()
        left.addWidget(QLabel(f"Sessions in {self.session_root}"))
        self.session_list = QListWidget()
        self.session_list.itemActivated.connect(lambda item: self.open(self.session_root / item.text()))
        self.session_list.itemClicked.connect(lambda item: self.open(self.session_root / item.text()))
        left.addWidget(self.session_list)
        refresh = QPushButton("Refresh list")
        refresh.clicked.connect(self.refresh_list)
        left.addWidget(refresh)

        opener = QHBoxLayout()
        self.path_edit = QLineEdit()
        self.path_edit.setPlaceholderText("session folder")
        self.path_edit.returnPressed.connect(lambda: self.open(Path(self.path_edit.text().strip())))
        open_button = QPushButton("Open")
        open_button.clicked.connect(lambda: self.open(Path(self.path_edit.text().strip())))
        pick_button = QPushButton("Browse…")
        pick_button.clicked.connect(self._pick)
        opener.addWidget(self.path_edit, 1)
        opener.addWidget(open_button)
        opener.addWidget(pick_button)
        self.view_button = QPushButton("Open in 3D viewer")
        self.view_button.setToolTip("station-view: the cameras, the frame's cloud/mesh/splats, pose variants and "
                                    "a timeline, in the web browser")
        self.view_button.setEnabled(False)
        self.view_button.clicked.connect(self.open_in_viewer)
        opener.addWidget(self.view_button)
        self.viewer_label = QLabel("")
        self.viewer_label.setOpenExternalLinks(True)
        self.viewer = None
        self.open_browser = True
        """Open the viewer's URL in the desktop's web browser (tests turn it off)."""
        self.summary_label = QLabel("No session open.")
        self.summary_label.setWordWrap(True)

        frames_box = QGroupBox("Frames")
        fl = QVBoxLayout(frames_box)
        bar = QHBoxLayout()
        self.frame_slider = QSlider(Qt.Orientation.Horizontal)
        self.frame_slider.valueChanged.connect(self._slider_moved)
        self.frame_label = QLabel("–")
        self.frame_label.setMinimumWidth(140)
        self.depth_button = QRadioButton("depth")
        color_button = QRadioButton("colour")
        color_button.setChecked(True)
        self.depth_button.toggled.connect(lambda _: self.show_frame(self.shown_frame))
        bar.addWidget(self.frame_slider, 1)
        bar.addWidget(self.frame_label)
        bar.addWidget(color_button)
        bar.addWidget(self.depth_button)
        fl.addLayout(bar)
        self._thumb_grid = QGridLayout()
        fl.addLayout(self._thumb_grid)
        self.thumbs: dict[str, QLabel] = {}

        journal_box = QGroupBox("Journal")
        jl = QVBoxLayout(journal_box)
        self.problems_only = QCheckBox("only framesets with problems")
        self.problems_only.toggled.connect(lambda _: self._fill_journal())
        self.journal_table = QTableWidget(0, 4)
        self.journal_table.setHorizontalHeaderLabels(["frameset", "status", "missing / unusable", "sync"])
        self.journal_table.horizontalHeader().setStretchLastSection(True)
        self.journal_table.setWordWrap(False)
        self.journal_table.verticalHeader().setVisible(False)
        self.journal_label = QLabel("")
        jl.addWidget(self.problems_only)
        jl.addWidget(self.journal_table)
        jl.addWidget(self.journal_label)

        calib_box = QGroupBox("Calibration")
        kl = QVBoxLayout(calib_box)
        self.calibration_text = QPlainTextEdit()
        self.calibration_text.setReadOnly(True)
        kl.addWidget(self.calibration_text)

        right = QVBoxLayout()
        right.addLayout(opener)
        right.addWidget(self.summary_label)
        right.addWidget(self.viewer_label)
        right.addWidget(frames_box)
        lower = QSplitter(Qt.Orientation.Horizontal)
        lower.addWidget(journal_box)
        lower.addWidget(calib_box)
        lower.setStretchFactor(0, 3)
        lower.setStretchFactor(1, 2)
        right.addWidget(lower, 1)
        lay = QHBoxLayout(self)
        lw = QWidget()
        lw.setLayout(left)
        lw.setMaximumWidth(260)
        lay.addWidget(lw)
        lay.addLayout(right, 1)
        self.journal: list[dict] = []
        self.refresh_list()

    def refresh_list(self) -> None:
        self.session_list.clear()
        for p in list_sessions(self.session_root):
            self.session_list.addItem(p.name)

    def _pick(self) -> None:
        d = QFileDialog.getExistingDirectory(self, "Open a session", str(self.session_root))
        if d:
            self.open(Path(d))

    def open(self, path: Path) -> bool:
        """Open a session; on failure the summary says why and the previous one stays."""
        try:
            s = open_session(path)
            journal = s.journal() if s.manifest is not None else []
        except (SessionError, OSError, ValueError) as e:
            self.summary_label.setText(f"Cannot open {path}: {e}")
            return False
        self.session = s
        self.journal = journal
        self.view_button.setEnabled(bool(s.frame_numbers))
        self.path_edit.setText(str(path))
        self.from_spool = not s.frame_numbers and s.has_spool
        if self.from_spool:
            self.frames = sorted(set().union(*(s.spool_frames(c) for c in s.camera_names)))
        else:
            self.frames = list(s.frame_numbers)
        m = s.manifest or {}
        complete = sum(1 for r in journal if r.get("status") == "complete")
        parts = [f"<b>{s.name}</b> ({s.root})", f"state {m.get('state', 'published scene')}",
                 f"{len(s.camera_names)} cameras", f"{len(self.frames)} frames "
                 f"({'raw spool, not finalized' if self.from_spool else 'dataset layout'})"]
        if s.manifest is not None:
            parts.append(f"journal: {len(journal)} framesets, {complete} complete, {len(journal) - complete} incomplete")
            if m.get("stop_reason"):
                parts.append(f"stopped: {m['stop_reason']}")
        self.summary_label.setText("; ".join(parts))
        for w in self.thumbs.values():
            w.setParent(None)
        self.thumbs = {}
        for i, cam in enumerate(s.camera_names):
            lab = QLabel(cam)
            lab.setFixedSize(*THUMB_SIZE_PX)
            lab.setAlignment(Qt.AlignmentFlag.AlignCenter)
            lab.setStyleSheet("background: #202020; color: #b0b0b0;")
            self._thumb_grid.addWidget(lab, i // 2, i % 2)
            self.thumbs[cam] = lab
        self.frame_slider.blockSignals(True)
        self.frame_slider.setRange(0, max(0, len(self.frames) - 1))
        self.frame_slider.setValue(0)
        self.frame_slider.blockSignals(False)
        self.show_frame(self.frames[0] if self.frames else None)
        self._fill_journal()
        self._fill_calibration()
        return True

    def open_in_viewer(self) -> None:
        """The open session in ``station-view`` (a child process on a free port), at the frame
        shown here; its URL goes in the label and to the web browser once it serves."""
        from .viewer.launch import ViewerProcess
        self.close_viewer()
        if self.session is None:
            return
        self.viewer = ViewerProcess([self.session.root])
        self.viewer_label.setText(f"starting the 3D viewer on port {self.viewer.port}…")
        self._poll_viewer()

    def _poll_viewer(self) -> None:
        v = self.viewer
        if v is None:
            return
        if not v.ready.is_set():
            QTimer.singleShot(200, self._poll_viewer)
            return
        if v.url is None:
            self.viewer_label.setText(f"The 3D viewer did not start: {v.error}")
            return
        self.viewer_label.setText(f'3D viewer: <a href="{v.url}">{v.url}</a>')
        if self.open_browser:
            import webbrowser
            webbrowser.open(v.url)

    def close_viewer(self) -> None:
        if self.viewer is not None:
            self.viewer.stop()
            self.viewer = None
            self.viewer_label.setText("")

    def _slider_moved(self, i: int) -> None:
        if 0 <= i < len(self.frames):
            self.show_frame(self.frames[i])

    def scrub_to(self, n: int) -> None:
        """Show frame ``n`` (moves the slider) and its journal line."""
        self.frame_slider.setValue(self.frames.index(n))
        for row in range(self.journal_table.rowCount()):
            if self.journal_table.item(row, 0).text() == str(n):
                self.journal_table.selectRow(row)
                self.journal_table.scrollToItem(self.journal_table.item(row, 0),
                                                QTableWidget.ScrollHint.PositionAtCenter)
                break

    def show_frame(self, n: int | None) -> None:
        self.shown_frame = n
        s = self.session
        if s is None or n is None:
            self.frame_label.setText("–")
            return
        self.frame_label.setText(f"frame {n} ({self.frames.index(n) + 1} of {len(self.frames)})")
        depth = self.depth_button.isChecked()
        self.last_images = {}
        for cam, lab in self.thumbs.items():
            try:
                img = self._image(cam, n, depth)
            except (SessionError, OSError, ValueError) as e:
                lab.setText(f"{cam}: {e}")
                continue
            if img is None:
                lab.setText(f"{cam}: no frame {n}")
                continue
            h, w = img.shape[:2]
            scale = min(THUMB_SIZE_PX[0] / w, THUMB_SIZE_PX[1] / h)
            small = cv2.resize(img, (max(1, round(w * scale)), max(1, round(h * scale))), interpolation=cv2.INTER_AREA)
            self.last_images[cam] = small
            shown = small.copy()
            cv2.rectangle(shown, (0, 0), (shown.shape[1], 20), (0, 0, 0), -1)
            cv2.putText(shown, f"{cam}  frame {n}", (6, 15), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1,
                        cv2.LINE_AA)
            lab.setPixmap(bgr_to_pixmap(shown))

    def _image(self, cam: str, n: int, depth: bool):
        s = self.session
        if self.from_spool:
            if n not in s.spool_frames(cam):
                return None
            color, d = s.read_spool(cam, n)
            return depth_to_bgr(d) if depth and d is not None else decode_color(color, reduce=4)
        if n not in s.camera_frames(cam):
            return None
        if depth:
            return depth_to_bgr(s.read_depth(cam, n))
        return s.read_rgb(cam, n)

    def _fill_journal(self) -> None:
        rows = journal_rows(self.journal)
        if self.problems_only.isChecked():
            rows = [r for r in rows if r[1] != "complete" or "µs" not in r[3]]
        self.journal_table.setRowCount(len(rows))
        for i, row in enumerate(rows):
            for j, text in enumerate(row):
                item = QTableWidgetItem(str(text))
                if row[1] != "complete":
                    item.setForeground(Qt.GlobalColor.darkRed)
                self.journal_table.setItem(i, j, item)
        self.journal_table.resizeColumnsToContents()
        missing: dict[str, int] = {}
        for rec in self.journal:
            for cam in rec.get("missing") or {}:
                missing[cam] = missing.get(cam, 0) + 1
        drops = ", ".join(f"{c} {k}" for c, k in sorted(missing.items())) or "none"
        self.journal_label.setText(f"{len(self.journal)} framesets journaled; missing camera-frames: {drops}")

    def _fill_calibration(self) -> None:
        s = self.session
        lines = []
        for cam in s.camera_names:
            c = s.cameras[cam]
            K = c.optimal.K
            lines.append(f"{cam}: serial {c.serial or '–'}, from {c.source}; fx {c.intrinsics.K[0, 0]:.2f} px, "
                         f"undistorted fx {K[0, 0]:.2f} px; pose {'known' if c.world_to_camera is not None else 'unknown'}")
        calib = s.root / CALIBRATION_NAME
        if calib.exists():
            try:
                meta = read_calibration(calib).metadata
                lines.append(f"calibration.json: {meta.get('date', '')}, board {meta.get('board')}, "
                             f"rig RMS {meta.get('rms_px', float('nan')):.3f} px, world {meta.get('world')}")
            except (OSError, ValueError, TypeError) as e:
                lines.append(f"calibration.json: unreadable ({e})")
        self.calibration_text.setPlainText("\n".join(lines))
