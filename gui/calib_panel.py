"""The calibration assistant: the board found live in every camera, where on each image it
has been seen (coverage), which pairs of cameras have seen it together (co-visibility), and
the rig calibration run in the background, its result and its comparison with the previous
calibration.

Detection is ``calibrate.targets.detect`` (in :class:`gui.workers.BoardWatcher`), the
coverage picture ``calibrate.plots.coverage_image``, how many more views each camera needs
before its lens and its depth→colour are refined ``calibrate.needs`` (in
:class:`gui.workers.ViewNeeds`), the solve ``calibrate.rig.calibrate_rig``
+ ``write_calibration`` and the comparison ``calibrate.compare.compare`` (in
:class:`gui.workers.CalibrationJob`).
"""
from __future__ import annotations

import math
import time
from pathlib import Path

import cv2
import numpy as np
from PyQt6.QtCore import Qt
from PyQt6.QtGui import QBrush, QColor, QFont
from PyQt6.QtWidgets import (QCheckBox, QGridLayout, QGroupBox, QHBoxLayout, QLabel,
                             QPlainTextEdit, QProgressBar, QPushButton, QTableWidget,
                             QTableWidgetItem, QVBoxLayout, QWidget)

from capture.device import RigInfo

from .previews import bgr_to_pixmap
from .workers import (BoardWatcher, CalibrationJob, LiveFeed, Observations, ViewNeeds, calibration_dir_name,
                      latest_calibration)

__all__ = ["CalibrationPanel", "lens_model_text"]

#: Size of each camera's overlay and coverage picture, (width, height) px.
THUMB_SIZE_PX = (384, 216)


def lens_model_text(cam, config) -> str:
    """Which lens model the rig calibration used for a camera, in words."""
    names = ("k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6")
    if not cam.intrinsics_refined:
        more = max(0, config.min_views_for_intrinsics - cam.n_views)
        return (f"given, kept ({cam.n_views} views; needs {more} more to refine it)" if more
                else f"given, kept ({cam.n_views} views)")
    n = min(8, cam.dist.size)
    spec = config.refine_distortion
    if spec == "radial":
        free = [i for i in (0, 1, 4) if i < n]
    elif spec == "all":
        free = list(range(n))
    elif spec == "none":
        free = []
    else:
        free = [i for i in spec if i < n]
    return "refined fx fy cx cy" + (" + " + " ".join(names[i] for i in free) if free else "")


class CalibrationPanel(QWidget):
    """See the module docstring. ``calibrations_root`` is where each calibration gets its own
    folder; ``previous`` overrides which calibration the result is compared with; ``set_ir``
    (the rig's ``set_ir``, when it can deliver IR) is switched on while the assistant is on
    screen, so its views carry IR images for depth→colour."""

    def __init__(self, feed: LiveFeed, board_spec: str, calibrations_root: Path, *,
                 previous: Path | None = None, set_ir=None, parent=None):
        super().__init__(parent)
        from calibrate.rig import RigConfig
        from calibrate.targets import parse_board

        self.feed = feed
        self.board_spec = board_spec
        self.board = parse_board(board_spec)
        self.rig_config = RigConfig()
        self.calibrations_root = Path(calibrations_root)
        self.previous_override = previous
        self.set_ir = set_ir
        self.info: RigInfo | None = None
        self.observations: Observations | None = None
        self.watcher: BoardWatcher | None = None
        self.job: CalibrationJob | None = None
        self.view_needs: ViewNeeds | None = None
        self.needs: dict = {}               # camera → calibrate.needs.CameraNeeds, as shown
        self._shown_job: CalibrationJob | None = None
        self._counts_key = None

        top = QHBoxLayout()
        top.addWidget(QLabel(f"Board: <b>{board_spec}</b>"))
        self.collect_check = QCheckBox("collect views")
        self.collect_check.setChecked(True)
        self.collect_check.toggled.connect(self._collect_toggled)
        self.clear_button = QPushButton("Clear views")
        self.clear_button.clicked.connect(self.clear)
        self.calibrate_button = QPushButton("Calibrate")
        self.calibrate_button.clicked.connect(self.calibrate)
        top.addWidget(self.collect_check)
        top.addWidget(self.clear_button)
        top.addStretch(1)
        top.addWidget(self.calibrate_button)

        self.overlay_box = QGroupBox("Board detection (newest frameset)")
        self._overlay_grid = QGridLayout(self.overlay_box)
        self.coverage_box = QGroupBox("Coverage: corners seen per image cell")
        self._coverage_grid = QGridLayout(self.coverage_box)
        self.overlays: dict[str, QLabel] = {}
        self.coverages: dict[str, QLabel] = {}

        side = QVBoxLayout()
        covis_box = QGroupBox("Co-visibility: board instants seen by both cameras")
        cl = QVBoxLayout(covis_box)
        self.covis_table = QTableWidget()
        self.covis_table.setMaximumHeight(150)
        cl.addWidget(self.covis_table)
        self.counts_label = QLabel("")
        self.counts_label.setWordWrap(True)
        cl.addWidget(self.counts_label)
        self.needs_label = QLabel("")
        self.needs_label.setWordWrap(True)
        cl.addWidget(self.needs_label)
        side.addWidget(covis_box)
        result_box = QGroupBox("Calibration")
        rl = QVBoxLayout(result_box)
        self.progress = QProgressBar()
        self.progress.setRange(0, 1)
        self.progress.setValue(0)
        self.status_label = QLabel("Collect views of the board, then press Calibrate.")
        self.status_label.setWordWrap(True)
        self.camera_table = QTableWidget(0, 7)
        self.camera_table.setHorizontalHeaderLabels(
            ["camera", "views", "RMS px", "σ rot °", "σ centre mm", "fx px", "lens model"])
        self.pair_table = QTableWidget(0, 4)
        self.pair_table.setHorizontalHeaderLabels(["pair", "frames", "RMS px", "in pose tree"])
        self.compare_text = QPlainTextEdit()
        self.compare_text.setReadOnly(True)
        mono = QFont("monospace")
        mono.setStyleHint(QFont.StyleHint.Monospace)
        self.compare_text.setFont(mono)
        rl.addWidget(self.progress)
        rl.addWidget(self.status_label)
        rl.addWidget(self.camera_table)
        rl.addWidget(self.pair_table)
        rl.addWidget(QLabel("Compared with the previous calibration:"))
        rl.addWidget(self.compare_text)
        side.addWidget(result_box)

        left = QVBoxLayout()
        left.addWidget(self.overlay_box)
        left.addWidget(self.coverage_box)
        body = QHBoxLayout()
        body.addLayout(left, 3)
        body.addLayout(side, 2)
        lay = QVBoxLayout(self)
        lay.addLayout(top)
        lay.addLayout(body)

    # ---- set-up -----------------------------------------------------------------------------

    def set_rig(self, info: RigInfo) -> None:
        names = [c.name for c in info.cameras]
        same = self.info is not None and [c.name for c in self.info.cameras] == names
        self.info = info
        if same:
            return
        if self.watcher is not None:
            self.watcher.stop()
        self.observations = Observations(names)
        self.watcher = BoardWatcher(self.feed, self.board, self.observations,
                                    min_corners=self.rig_config.min_corners,
                                    factory={c.name: c.factory for c in info.cameras})
        self.watcher.collecting = self.collect_check.isChecked()
        self.view_needs = ViewNeeds(self.board, {c.name: c.factory.color for c in info.cameras},
                                    min_views_for_intrinsics=self.rig_config.min_views_for_intrinsics)
        self.needs = {}
        for grid, labels in ((self._overlay_grid, self.overlays), (self._coverage_grid, self.coverages)):
            for w in labels.values():
                w.setParent(None)
            labels.clear()
            for i, name in enumerate(names):
                lab = QLabel(name)
                lab.setFixedSize(*THUMB_SIZE_PX)
                lab.setAlignment(Qt.AlignmentFlag.AlignCenter)
                lab.setStyleSheet("background: #202020; color: #b0b0b0;")
                grid.addWidget(lab, i // 2, i % 2)
                labels[name] = lab
        self.covis_table.setRowCount(len(names))
        self.covis_table.setColumnCount(len(names))
        self.covis_table.setHorizontalHeaderLabels(names)
        self.covis_table.setVerticalHeaderLabels(names)
        self._counts_key = None

    def activate(self, on: bool, *, ir: bool = True) -> None:
        """Detect only while the assistant is on screen (it costs a core); ``ir=False`` leaves
        the rig's IR as it is (a recording owns it while it runs)."""
        if ir and self.set_ir is not None:
            self.set_ir(on)
        if self.watcher is None:
            return
        if on:
            self.watcher.start()
        else:
            self.watcher.stop()

    def _collect_toggled(self, on: bool) -> None:
        if self.watcher is not None:
            self.watcher.collecting = on

    def clear(self) -> None:
        if self.observations is not None:
            self.observations.clear()
        if self.watcher is not None:
            self.watcher.forget_kept()
        if self.view_needs is not None:
            self.view_needs.clear()
        self._counts_key = None

    def add_observations(self, obs) -> int:
        """Add board views found elsewhere (``calibrate.rig`` observations: camera → frame →
        (ids, corners)); returns the number of board instants added."""
        n = self.observations.add_observations(obs)
        self._counts_key = None
        return n

    def shutdown(self) -> None:
        if self.watcher is not None:
            self.watcher.stop()
        if self.job is not None:
            self.job.join(60)

    # ---- calibrating ------------------------------------------------------------------------

    def calibrate(self) -> CalibrationJob | None:
        if self.info is None or self.observations is None or (self.job is not None and self.job.running):
            return None
        obs = self.observations.copy()
        name = calibration_dir_name()
        out = self.calibrations_root / name
        n = 1
        while out.exists():                 # two calibrations within one second
            out = self.calibrations_root / f"{name}_{n}"
            n += 1
        previous = self.previous_override or latest_calibration(self.calibrations_root, before=out.name)
        intrinsics = {c.name: c.factory.color for c in self.info.cameras}
        serials = {c.name: c.serial for c in self.info.cameras}
        views, _, _, instants = self.observations.counts()
        self.job = CalibrationJob(obs, intrinsics, self.board, self.board_spec, out, serials=serials,
                                  previous=previous, config=self.rig_config,
                                  source=f"station-gui: {instants} board instants seen live by the {self.info.backend} rig")
        self.progress.setRange(0, 0)            # busy: the solver reports no fraction
        self.job.start()
        return self.job

    # ---- refresh ----------------------------------------------------------------------------

    def refresh(self, *, visible: bool = True) -> None:
        if self.info is None:
            return
        if visible:
            self._refresh_overlays()
            self._refresh_counts()
        self._refresh_job()

    def _refresh_overlays(self) -> None:
        for cam, view in self.watcher.views().items():
            lab = self.overlays.get(cam)
            if lab is None:
                continue
            img = view.image.copy()
            for u, v in view.corners_px * view.scale:
                cv2.circle(img, (int(round(u)), int(round(v))), 3, (0, 255, 0), -1, cv2.LINE_AA)
            n = len(view.ids)
            text = f"{cam}: {n} corners" if n else f"{cam}: no board"
            cv2.rectangle(img, (0, 0), (img.shape[1], 22), (0, 0, 0), -1)
            cv2.putText(img, text, (6, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.5,
                        (0, 255, 0) if n else (180, 180, 180), 1, cv2.LINE_AA)
            lab.setPixmap(bgr_to_pixmap(_fit_width(img, THUMB_SIZE_PX)))

    def _refresh_counts(self) -> None:
        from calibrate.plots import coverage_image

        views, corners, covis, instants = self.observations.counts()
        key = (instants, tuple(views.values()), tuple(sorted(self.observations.ir_delivered)))
        if key == self._counts_key:
            return
        self._counts_key = key
        names = list(views)
        need = self.rig_config.min_covisible_frames
        for i, a in enumerate(names):
            for j, b in enumerate(names):
                item = QTableWidgetItem(str(covis[i, j]))
                item.setTextAlignment(Qt.AlignmentFlag.AlignCenter)
                if i != j:
                    item.setBackground(QBrush(QColor("#bfe3bf" if covis[i, j] >= need else "#f0c8c8")))
                self.covis_table.setItem(i, j, item)
        self.covis_table.resizeColumnsToContents()
        for cam in names:
            size = self.info.camera(cam).factory.color.size
            img = coverage_image(self.observations.corners_of(cam), size, title=cam, width_px=THUMB_SIZE_PX[0])
            self.coverages[cam].setPixmap(bgr_to_pixmap(img))
        per_cam = "; ".join(f"{c}: {views[c]} views, {corners[c]} corners" for c in names)
        text = f"{instants} board instants collected ({per_cam}). " + readiness_text(names, views, covis, need)
        if self.watcher.error:
            text += f" Detector: {self.watcher.error}"
        self.counts_label.setText(text)
        # Cameras whose frames carry no IR image cannot have depth→colour refined from board views.
        self.needs = self.view_needs.update(self.observations, ir_views=self.observations.ir_views())
        self.needs_label.setText("\n".join(n.text() for n in self.needs.values()))

    def _refresh_job(self) -> None:
        job = self.job
        if job is None:
            return
        st = job.snapshot()
        running = job.running
        self.calibrate_button.setEnabled(not running)
        if running:
            elapsed = time.monotonic() - st.started_s if math.isfinite(st.started_s) else 0.0
            what = {"solving": "solving: per-view poses, pairs, joint bundle adjustment",
                    "writing": "writing calibration.json, camera_pose files and plots",
                    "comparing": "comparing with the previous calibration"}.get(st.phase, st.phase)
            self.status_label.setText(f"Calibrating ({what})… {elapsed:.0f} s")
            return
        if self._shown_job is job:
            return
        self._shown_job = job
        self.progress.setRange(0, 1)
        self.progress.setValue(1)
        if st.phase == "failed":
            self.status_label.setText(f"Calibration failed: {st.error}")
            return
        self.show_result(st)

    def show_result(self, st) -> None:
        r = st.result
        took = st.ended_s - st.started_s
        lc = r.loop_closure_rotation_deg
        loop = (f"loop closure {lc:.3f}° / {r.loop_closure_translation_mm:.2f} mm" if lc is not None
                else "no loop among the pairs")
        self.status_label.setText(
            f"Rig RMS {r.rms_px:.3f} px over {len(r.view_errors)} views, world = {r.world}; {loop}; "
            f"{took:.1f} s. Wrote {st.written['calibration']}")
        self.camera_table.setRowCount(len(r.cameras))
        for i, c in enumerate(r.cameras):
            cells = [c.name, str(c.n_views), f"{c.rms_px:.3f}", f"{c.rotation_std_deg:.4f}",
                     f"{c.translation_std_mm:.2f}", f"{c.K[0, 0]:.1f}", lens_model_text(c, r.config)]
            for j, text in enumerate(cells):
                self.camera_table.setItem(i, j, QTableWidgetItem(text))
        rows = [(f"{p.a}–{p.b}", str(p.n_frames), f"{p.rms_px:.3f}", "yes" if p.in_tree else "")
                for p in r.pairs]
        rows += [(f"{u['a']}–{u['b']}", str(u["n_frames"]), "not estimated", "") for u in r.unlinked_pairs]
        self.pair_table.setRowCount(len(rows))
        for i, row in enumerate(rows):
            for j, text in enumerate(row):
                self.pair_table.setItem(i, j, QTableWidgetItem(text))
        for t in (self.camera_table, self.pair_table):
            t.resizeColumnsToContents()
        if st.comparison is not None:
            self.compare_text.setPlainText(f"previous: {st.previous}\n{st.comparison.format_table()}")
        elif st.compare_error:
            self.compare_text.setPlainText(f"previous: {st.previous}\ncannot compare: {st.compare_error}")
        else:
            self.compare_text.setPlainText(f"no previous calibration under {self.calibrations_root}")


def readiness_text(names: list[str], views: dict[str, int], covis: np.ndarray, need: int) -> str:
    """Whether the views collected can link every camera, in words (a pair counts once it has
    ``need`` board instants in common, as ``calibrate.rig.RigConfig.min_covisible_frames``)."""
    blind = [c for c in names if views[c] == 0]
    if blind:
        return f"Not ready: {', '.join(blind)} {'has' if len(blind) == 1 else 'have'} not seen the board yet."
    linked = {0}
    grew = True
    while grew:
        grew = False
        for i in range(len(names)):
            if i not in linked and any(covis[i, j] >= need for j in linked):
                linked.add(i)
                grew = True
    if len(linked) < len(names):
        apart = [names[i] for i in range(len(names)) if i not in linked]
        return (f"Not ready: {', '.join(apart)} {'shares' if len(apart) == 1 else 'share'} fewer than {need} "
                f"board instants with the others; show the board where they see it together.")
    return "Ready: every camera is linked to the others through shared views."


def _fit_width(img: np.ndarray, size_px: tuple[int, int]) -> np.ndarray:
    W, H = size_px
    h, w = img.shape[:2]
    s = min(W / w, H / h)
    return cv2.resize(img, (max(1, round(w * s)), max(1, round(h * s))), interpolation=cv2.INTER_AREA)
