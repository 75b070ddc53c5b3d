"""Metrics of captured and processed sessions (issue 7): geometric complexity (GCS), SI/TI of
colour and depth, multi-view SSIM/PSNR, geometry fidelity, V-TI, decimation and calibration
perturbation analyses, and the dataset description (Table 4, Fig. 6, Fig. 8 of the paper).

Modules: :mod:`.gcs`, :mod:`.siti`, :mod:`.ssim`, :mod:`.geometry`, :mod:`.vti`,
:mod:`.render`, :mod:`.decimate`, :mod:`.perturb`, :mod:`.dataset`, :mod:`.plots`; the
command line's functions are in :mod:`.cli`.
"""
from geometry.mesh import Mesh

from ._io import load_mesh, mesh_from_arrays
from .gcs import GcsResult, gcs
from .geometry import GeometryComparison, compare
from .siti import SiTi, depth_si_ti, si_ti
from .ssim import SSIM_VARIANT, multiview_ssim, psnr_db, ssim

__all__ = ["Mesh", "load_mesh", "mesh_from_arrays", "GeometryComparison", "compare", "GcsResult", "gcs", "SiTi", "si_ti", "depth_si_ti", "SSIM_VARIANT", "ssim", "psnr_db", "multiview_ssim"]
