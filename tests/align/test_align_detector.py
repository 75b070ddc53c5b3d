"""The AprilTag detector wrapper: finds tags, and frees the detector before its tag families
(pupil-apriltags 1.0.4 does the reverse, a use-after-free that corrupts the heap)."""
import gc

import cv2
import numpy as np

from align.detector import Detector


class _RecordingLib:
    """Passes every call through to the real library and records the destroy calls' order."""

    def __init__(self, lib):
        self._lib, self.calls = lib, []

    def __getattr__(self, name):
        fn = getattr(self._lib, name)
        outer = self

        class _Call:
            restype = None

            def __call__(self, *args):
                outer.calls.append(name)
                fn.restype = self.restype
                return fn(*args)
        return _Call()


def test_detects_a_generated_tag():
    d = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_APRILTAG_36h11)
    img = np.full((300, 300), 255, np.uint8)
    img[70:230, 70:230] = cv2.aruco.generateImageMarker(d, 42, 160, borderBits=1)
    (tag,) = Detector(families="tag36h11").detect(img)
    assert tag.tag_id == 42 and tag.hamming == 0


def test_detector_is_destroyed_before_its_families():
    det = Detector(families="tag36h11")
    rec = _RecordingLib(det.libc)
    det.libc = rec
    del det
    gc.collect()
    assert [c for c in rec.calls if c.endswith("_destroy")] == ["apriltag_detector_destroy", "tag36h11_destroy"]
