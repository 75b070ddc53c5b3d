"""Rig extrinsics from board observations: every camera's pose in one world, jointly refined.

Pure functions on observation arrays; images and detection live elsewhere
(:func:`run_rig` ties them together for ``station-calibrate rig``).

The package, one concept a module: :mod:`.records` (the configuration and the result),
:mod:`.pnp` (per-view board poses), :mod:`.bundle` (the sparse bundle adjuster), :mod:`.pairs`
(the pair graph, the pose tree, loop closures), :mod:`.pipeline` (:func:`calibrate_rig`),
:mod:`.writer` (``calibration.json``, ``camera_pose/``, plots) and :mod:`.command`
(``station-calibrate rig``'s work from a session or image folders, returned as a
:class:`RigRun`; :mod:`calibrate.cli` prints it).

Conventions (those of :mod:`calibrate.camera`): poses are world→camera 4×4 in metres, OpenCV
axes; ``b_to_a`` maps camera b's coordinates into camera a's; the world is the first camera
(or ``RigConfig.reference``); pixel centres at integer coordinates; distortion in OpenCV order.

Pipeline (:func:`calibrate_rig`):

1. per camera and view, the board pose by ``solvePnPGeneric`` (IPPE, both planar solutions)
   and ``solvePnPRefineLM``; gross corner outliers dropped, views with a large PnP RMS rejected;
2. for every pair with at least ``min_covisible_frames`` views of the same board instant, the
   relative pose: robust average of the per-frame relative poses, then a two-camera bundle
   adjustment (intrinsics fixed, robust loss) whose RMS is the pair's ``rms_px``;
3. a pose tree from the world camera along the cheapest pairs (cost = pair RMS / √frames);
4. a joint bundle adjustment of all camera poses, board poses (rig instants and, when given,
   single-camera views) and (per camera, when it has enough views) fx, fy, cx, cy and the
   radial distortion terms, with ``scipy.optimize.least_squares``: Cauchy loss at
   ``robust_scale`` × the median corner residual, re-scaled until stable, each view's
   residuals divided by its own robust noise; analytic sparse Jacobian, LSMR in variables
   whitened by the Schur complement of the board poses (poses first with the given lenses,
   then everything); per camera, the 8-term rational lens instead of a polynomial one when its
   residuals call for it;
5. diagnostics: per-camera and per-view RMS, pose and lens standard deviations from a
   cluster-robust (per view) sandwich with the board poses and lenses marginalised, and
   loop closure: pairs re-estimated with the refined intrinsics, composed around every cycle
   of the pair graph.
"""
from calibrate.calibration import CALIBRATION_NAME

from .command import (RigRun, format_run, format_summary, initial_intrinsics, load_intrinsics_json,
                      observations_from_images, run_rig)
from .pipeline import calibrate_rig, single_view_frame
from .pnp import board_point_lookup, pose_from_rvec_tvec
from .records import LoopClosure, Observations, RigCalibration, RigCamera, RigConfig, RigPair, ViewError
from .writer import calibration_dict, write_calibration

__all__ = [
    "CALIBRATION_NAME",
    "LoopClosure",
    "Observations",
    "RigCalibration",
    "RigCamera",
    "RigConfig",
    "RigPair",
    "RigRun",
    "ViewError",
    "board_point_lookup",
    "calibrate_rig",
    "calibration_dict",
    "format_run",
    "format_summary",
    "initial_intrinsics",
    "load_intrinsics_json",
    "observations_from_images",
    "pose_from_rvec_tvec",
    "run_rig",
    "single_view_frame",
    "write_calibration",
]
