"""The sparse bundle adjuster: residuals and analytic Jacobian of board corners over cameras ×
board instants, the Schur-whitened LSMR solve, the robust covariance of the poses and lenses."""
from __future__ import annotations

import math
import time
from collections.abc import Sequence
from typing import Any

import numpy as np
from scipy.optimize import least_squares
from scipy.sparse import csr_matrix
from scipy.sparse.linalg import aslinearoperator
from scipy.spatial.transform import Rotation

from calibrate.camera import optimal_intrinsics, project

from .records import RigConfig


_LEG_NFEV = 12    # evaluations per whitening before it is renewed
_FTOL = 1e-7      # relative cost change: ~1e-4 of χ² at the solution, far below one σ


def _rotation_derivatives(rotvecs: np.ndarray, h: float = 1e-6) -> np.ndarray:
    """∂R/∂ω_j of R = exp([ω]×) for each row of ``rotvecs`` (K, 3): (K, 3, 3, 3), index j second.
    Central differences on the matrices: error ~h², far below what the solver needs."""
    K = len(rotvecs)
    if K == 0:
        return np.zeros((0, 3, 3, 3))
    steps = np.eye(3) * h
    plus = Rotation.from_rotvec((rotvecs[:, None, :] + steps).reshape(-1, 3)).as_matrix().reshape(K, 3, 3, 3)
    minus = Rotation.from_rotvec((rotvecs[:, None, :] - steps).reshape(-1, 3)).as_matrix().reshape(K, 3, 3, 3)
    return (plus - minus) / (2 * h)


class _Bundle:
    """Reprojection residuals of board corners over cameras × board instants and their sparse
    Jacobian: each residual depends on one camera pose, one board pose and one camera's
    intrinsics, so the pattern is known in advance (``rows``, ``cols``)."""

    def __init__(self, cam: np.ndarray, frame: np.ndarray, X: np.ndarray, uv: np.ndarray,
                 cam_poses: np.ndarray, frame_poses: np.ndarray, intr: np.ndarray,
                 *, fixed_camera: int, refine: Sequence[bool], free_dist: Sequence[Sequence[int]],
                 weight: np.ndarray | None = None):
        self.c, self.f, self.X, self.uv = cam, frame, X, uv
        # per corner 1/σ of its view, relative (see calibrate_rig): residuals in units of noise
        self.weight = None if weight is None else np.asarray(weight, np.float64)
        self.C, self.F = len(cam_poses), len(frame_poses)
        self.cam0 = np.array(cam_poses, np.float64)       # (C, 6) rotvec, t
        self.frame0 = np.array(frame_poses, np.float64)   # (F, 6)
        self.intr0 = np.array(intr, np.float64)           # (C, 12) fx fy cx cy k1 k2 p1 p2 k3 k4 k5 k6
        self.rows_of = [np.flatnonzero(cam == k) for k in range(self.C)]
        # parameter index of each unpacked slot, −1 where fixed
        idx = 0
        self.cam_idx = -np.ones((self.C, 6), int)
        for k in range(self.C):
            if k != fixed_camera:
                self.cam_idx[k] = np.arange(idx, idx + 6)
                idx += 6
        self.frame_idx = np.arange(idx, idx + 6 * self.F).reshape(self.F, 6)
        idx += 6 * self.F
        self.intr_idx = -np.ones((self.C, 12), int)
        for k in range(self.C):
            if refine[k]:
                slots = [0, 1, 2, 3] + [4 + int(i) for i in free_dist[k]]
                self.intr_idx[k, slots] = np.arange(idx, idx + len(slots))
                idx += len(slots)
        self.n_params = idx
        self.n_residuals = 2 * len(cam)
        # Jacobian pattern: for each slot group, the (row, col) pairs it fills
        self.groups = []      # (kind, slot, obs mask, cols per kept obs)
        rows, cols = [], []
        obs = np.arange(len(cam))
        for kind, table, owner in (("cam", self.cam_idx, cam), ("frame", self.frame_idx, frame),
                                   ("intr", self.intr_idx, cam)):
            for s in range(table.shape[1]):
                col = table[owner, s]
                m = col >= 0
                if not m.any():
                    continue
                self.groups.append((kind, s, m))
                o = obs[m]
                rows.append(np.stack([2 * o, 2 * o + 1], 1).ravel())
                cols.append(np.repeat(col[m], 2))
        self.rows = np.concatenate(rows)
        self.cols = np.concatenate(cols)

    # -- packing --------------------------------------------------------------------------
    def pack(self, cam_poses=None, frame_poses=None, intr=None) -> np.ndarray:
        cam_poses = self.cam0 if cam_poses is None else cam_poses
        frame_poses = self.frame0 if frame_poses is None else frame_poses
        intr = self.intr0 if intr is None else intr
        x = np.empty(self.n_params)
        for table, values in ((self.cam_idx, cam_poses), (self.frame_idx, frame_poses), (self.intr_idx, intr)):
            m = table >= 0
            x[table[m]] = values[m]
        return x

    def unpack(self, x: np.ndarray):
        out = []
        for table, base in ((self.cam_idx, self.cam0), (self.frame_idx, self.frame0), (self.intr_idx, self.intr0)):
            v = base.copy()
            m = table >= 0
            v[m] = x[table[m]]
            out.append(v)
        return out

    # -- residuals ------------------------------------------------------------------------
    def _points(self, cam_poses, frame_poses):
        Rf = Rotation.from_rotvec(frame_poses[:, :3]).as_matrix()
        Rc = Rotation.from_rotvec(cam_poses[:, :3]).as_matrix()
        Pw = np.einsum("nij,nj->ni", Rf[self.f], self.X) + frame_poses[self.f, 3:]
        Pc = np.einsum("nij,nj->ni", Rc[self.c], Pw) + cam_poses[self.c, 3:]
        Pc[:, 2] = np.maximum(Pc[:, 2], 1e-6)     # a board flipped behind a camera: huge residual, no NaN
        return Rf, Rc, Pw, Pc

    def _project(self, cam_poses, frame_poses, intr) -> np.ndarray:
        Pc = self._points(cam_poses, frame_poses)[3]
        out = np.empty((len(self.c), 2))
        for k, rows in enumerate(self.rows_of):
            if rows.size:
                fx, fy, cx, cy = intr[k, :4]
                K = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]])
                out[rows] = project(Pc[rows], K, intr[k, 4:])
        return out

    def residuals_unpacked(self, cam_poses, frame_poses, intr) -> np.ndarray:
        r = self._project(cam_poses, frame_poses, intr) - self.uv
        if self.weight is not None:
            r = r * self.weight[:, None]
        return r.ravel()

    def residuals(self, x: np.ndarray) -> np.ndarray:
        return self.residuals_unpacked(*self.unpack(x))

    def jac_values(self, x: np.ndarray) -> np.ndarray:
        """Non-zeros of the Jacobian in the order of ``self.rows``/``self.cols``: analytic through
        the projection and the distortion, rotation derivatives by central differences of the
        3×3 matrices (one set per camera and per board instant, not per residual)."""
        cam_poses, frame_poses, intr = self.unpack(x)
        _, Rc, Pw, Pc = self._points(cam_poses, frame_poses)
        q = intr[self.c]                                    # (n, 12) per-row intrinsics
        fx, fy = q[:, 0], q[:, 1]
        k1, k2, p1, p2, k3, k4, k5, k6 = q[:, 4:].T
        X, Y, Z = Pc.T
        x_, y_ = X / Z, Y / Z
        r2 = x_ * x_ + y_ * y_
        N = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
        D = 1 + r2 * (k4 + r2 * (k5 + r2 * k6))
        rad = N / D
        drad = ((k1 + r2 * (2 * k2 + 3 * k3 * r2)) * D - N * (k4 + r2 * (2 * k5 + 3 * k6 * r2))) / D ** 2
        xd = x_ * rad + 2 * p1 * x_ * y_ + p2 * (r2 + 2 * x_ * x_)
        yd = y_ * rad + p1 * (r2 + 2 * y_ * y_) + 2 * p2 * x_ * y_
        # ∂(xd, yd)/∂(x, y)
        a11 = rad + 2 * x_ * x_ * drad + 2 * p1 * y_ + 6 * p2 * x_
        a12 = 2 * x_ * y_ * drad + 2 * p1 * x_ + 2 * p2 * y_
        a22 = rad + 2 * y_ * y_ * drad + 6 * p1 * y_ + 2 * p2 * x_
        # ∂(u, v)/∂Pc = diag(fx, fy) · ∂(xd, yd)/∂(x, y) · ∂(x, y)/∂Pc
        iz = 1 / Z
        A = np.empty((len(X), 2, 3))
        A[:, 0, 0] = fx * a11 * iz
        A[:, 0, 1] = fx * a12 * iz
        A[:, 0, 2] = -fx * (a11 * x_ + a12 * y_) * iz
        A[:, 1, 0] = fy * a12 * iz
        A[:, 1, 1] = fy * a22 * iz
        A[:, 1, 2] = -fy * (a12 * x_ + a22 * y_) * iz
        dRc = _rotation_derivatives(cam_poses[:, :3])      # (C, 3, 3, 3): ∂R/∂ω_j
        dRf = _rotation_derivatives(frame_poses[:, :3])
        cols: dict[tuple[str, int], np.ndarray] = {}
        for j in range(3):
            cols["cam", j] = np.einsum("nab,nb->na", A, np.einsum("nij,nj->ni", dRc[self.c, j], Pw))
            cols["cam", 3 + j] = A[:, :, j]
            dPw = np.einsum("nij,nj->ni", dRf[self.f, j], self.X)
            cols["frame", j] = np.einsum("nab,nb->na", A, np.einsum("nij,nj->ni", Rc[self.c], dPw))
            cols["frame", 3 + j] = np.einsum("nab,nb->na", A, Rc[self.c][:, :, j])
        zero, one = np.zeros_like(X), np.ones_like(X)
        cols["intr", 0] = np.stack([xd, zero], 1)
        cols["intr", 1] = np.stack([zero, yd], 1)
        cols["intr", 2] = np.stack([one, zero], 1)
        cols["intr", 3] = np.stack([zero, one], 1)
        r4, r6 = r2 * r2, r2 * r2 * r2
        for i, (gx, gy) in enumerate((
                (x_ * r2 / D, y_ * r2 / D), (x_ * r4 / D, y_ * r4 / D),
                (2 * x_ * y_, r2 + 2 * y_ * y_), (r2 + 2 * x_ * x_, 2 * x_ * y_),
                (x_ * r6 / D, y_ * r6 / D),
                (-x_ * N * r2 / D ** 2, -y_ * N * r2 / D ** 2), (-x_ * N * r4 / D ** 2, -y_ * N * r4 / D ** 2),
                (-x_ * N * r6 / D ** 2, -y_ * N * r6 / D ** 2))):
            cols["intr", 4 + i] = np.stack([fx * gx, fy * gy], 1)
        if self.weight is not None:
            cols = {key: v * self.weight[:, None] for key, v in cols.items()}
        return np.concatenate([cols[kind, s][m].ravel() for kind, s, m in self.groups])

    def jac_values_numeric(self, x: np.ndarray, h: float = 1e-6) -> np.ndarray:
        """The same non-zeros by grouped central differences (a check on :meth:`jac_values`)."""
        base = self.unpack(x)
        vals = []
        which = {"cam": 0, "frame": 1, "intr": 2}
        for kind, s, m in self.groups:
            k = which[kind]
            step = h * (1e3 if k == 2 and s < 4 else 1.0)
            plus = [b.copy() for b in base]
            minus = [b.copy() for b in base]
            plus[k][:, s] += step
            minus[k][:, s] -= step
            d = (self.residuals_unpacked(*plus) - self.residuals_unpacked(*minus)) / (2 * step)
            vals.append(d.reshape(-1, 2)[m].ravel())
        return np.concatenate(vals)

    def jac_sparse(self, x: np.ndarray) -> csr_matrix:
        return csr_matrix((self.jac_values(x), (self.rows, self.cols)), shape=(self.n_residuals, self.n_params))

    def jac_dense(self, x: np.ndarray) -> np.ndarray:
        J = np.zeros((self.n_residuals, self.n_params))
        J[self.rows, self.cols] = self.jac_values(x)
        return J


def _param_blocks(bundle: _Bundle) -> list[np.ndarray]:
    blocks = [row for row in bundle.cam_idx if row[0] >= 0]
    blocks += list(bundle.frame_idx)
    blocks += [row[row >= 0] for row in bundle.intr_idx if row[0] >= 0]
    return blocks


def _inv_sqrt(B: np.ndarray, floor: float = 1e-12) -> np.ndarray:
    """Symmetric B^(-1/2) of a (…, k, k) stack, eigenvalues floored at floor × the largest."""
    w, V = np.linalg.eigh(B)
    w = np.maximum(w, floor * np.maximum(w.max(axis=-1, keepdims=True), 1e-300))
    return (V / np.sqrt(w)[..., None, :]) @ np.swapaxes(V, -1, -2)


def _block_jacobi(J: csr_matrix, blocks: list[np.ndarray]) -> csr_matrix:
    """Sparse block-diagonal P making the diagonal blocks of (JP)ᵀ(JP) the identity."""
    Jc = J.tocsc()
    rows, cols, vals = [], [], []
    for idx in blocks:
        Pb = _inv_sqrt((Jc[:, idx].T @ Jc[:, idx]).toarray())
        r, c = np.meshgrid(idx, idx, indexing="ij")
        rows.append(r.ravel()); cols.append(c.ravel()); vals.append(Pb.ravel())
    n = J.shape[1]
    return csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(n, n))


def _schur_parts(J: csr_matrix, bundle: _Bundle):
    """Camera-level indices c, board-pose indices f, and from H = JᵀJ: S = H_cc − H_cf H_ff⁻¹ H_fc
    (the Schur complement), Y = H_ff⁻¹ H_fc of shape (F, 6, nc) and H_ff^(-1/2) (F, 6, 6)."""
    n = bundle.n_params
    f_idx = bundle.frame_idx.ravel()
    is_f = np.zeros(n, bool)
    is_f[f_idx] = True
    c_idx = np.flatnonzero(~is_f)
    F = bundle.F
    Jc, Jf = J[:, c_idx], J[:, f_idx]
    Hcc = (Jc.T @ Jc).toarray()
    Hfc = (Jf.T @ Jc).toarray().reshape(F, 6, len(c_idx))
    Jf = Jf.tocoo()
    frame_of_col, slot = np.divmod(Jf.col, 6)
    compact = np.zeros((J.shape[0], 6))
    compact[Jf.row, slot] = Jf.data
    frame_of_row = np.zeros(J.shape[0], int)
    frame_of_row[Jf.row] = frame_of_col
    Hff = np.zeros((F, 6, 6))
    np.add.at(Hff, frame_of_row, compact[:, :, None] * compact[:, None, :])
    w, V = np.linalg.eigh(Hff)
    w = np.maximum(w, 1e-12 * np.maximum(w.max(axis=-1, keepdims=True), 1e-300))
    Hff_inv = (V / w[..., None, :]) @ np.swapaxes(V, -1, -2)
    Hff_isqrt = (V / np.sqrt(w)[..., None, :]) @ np.swapaxes(V, -1, -2)
    Y = Hff_inv @ Hfc
    S = Hcc - np.einsum("fia,fib->ab", Hfc, Y)
    return c_idx, f_idx, (S + S.T) / 2, Y, Hff_isqrt


def _schur_whitening(J: csr_matrix, bundle: _Bundle) -> csr_matrix:
    """Sparse P with (JP)ᵀ(JP) = I at the point where J was taken.

    With camera-level unknowns c (poses, intrinsics) and board poses f (6×6 blocks of a
    block-diagonal H_ff), Δx = P Δz where Δx_c = S^(-1/2) Δz_c and
    Δx_f = H_ff^(-1/2) Δz_f − H_ff⁻¹ H_fc S^(-1/2) Δz_c, S = H_cc − H_cf H_ff⁻¹ H_fc (the Schur
    complement). LSMR on JP then needs a handful of iterations per step where on J (or a
    block-diagonal scaling of it) it crawls: the camera–board coupling (focal length against
    board distance, principal point against rotation) is what makes the problem ill-conditioned.
    """
    n = bundle.n_params
    c_idx, f_idx, S, Y, Hff_isqrt = _schur_parts(J, bundle)
    F, nc = bundle.F, len(c_idx)
    S_isqrt = _inv_sqrt(S, 1e-14) if nc else np.zeros((0, 0))
    M = -(Y.reshape(6 * F, nc) @ S_isqrt)       # (6F, nc)
    rows = [np.repeat(c_idx, nc), np.repeat(f_idx, nc), np.repeat(f_idx.reshape(F, 6), 6, axis=1).ravel()]
    cols = [np.tile(c_idx, nc), np.tile(c_idx, 6 * F), np.tile(f_idx.reshape(F, 1, 6), (1, 6, 1)).ravel()]
    vals = [S_isqrt.ravel(), M.ravel(), Hff_isqrt.ravel()]
    return csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(n, n))


def _camera_covariance(bundle: _Bundle, x: np.ndarray, sigma_px: float) -> dict[int, np.ndarray]:
    """Covariance σ² S⁺ of the camera-level unknowns (board poses marginalised), as a map
    parameter index → row of the (nc, nc) matrix's index space: returns (c_idx, cov)."""
    c_idx, _, S, _, _ = _schur_parts(bundle.jac_sparse(x), bundle)
    d = np.sqrt(np.maximum(np.diag(S), 1e-300))
    cov = np.linalg.pinv(S / np.outer(d, d), rcond=1e-12, hermitian=True) / np.outer(d, d)
    return c_idx, cov * sigma_px ** 2


def _robust_derivatives(r: np.ndarray, loss: str, f_scale: float) -> tuple[np.ndarray, np.ndarray]:
    """ρ'(z) and ρ''(z), z = (r / f_scale)², of scipy's losses, per residual component: the
    influence of a residual is ψ(r) = ρ'·r and its slope ψ'(r) = ρ' + 2zρ''."""
    z = (r / f_scale) ** 2
    if loss == "linear":
        return np.ones_like(z), np.zeros_like(z)
    if loss == "soft_l1":
        return 1 / np.sqrt(1 + z), -0.5 * (1 + z) ** -1.5
    if loss == "huber":
        big = z > 1
        zz = np.maximum(z, 1)
        return np.where(big, zz ** -0.5, 1.0), np.where(big, -0.5 * zz ** -1.5, 0.0)
    if loss == "cauchy":
        return 1 / (1 + z), -1 / (1 + z) ** 2
    if loss == "arctan":
        return 1 / (1 + z ** 2), -2 * z / (1 + z ** 2) ** 2
    raise ValueError(f"unknown loss {loss!r}")


def _camera_covariance_sandwich(bundle: _Bundle, x: np.ndarray, loss: str, f_scale: float,
                                view_of_obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Covariance of the camera-level unknowns (board poses marginalised) that does not trust
    the residuals to be independent, equal-variance and Gaussian: the cluster-robust sandwich
    S⁻¹ (Σ_views g̃ g̃ᵀ) S⁻¹ of the robust (IRLS-weighted) problem.

    Why: corner errors are neither independent nor alike. Within an image they share the blur,
    the perspective and the detector's bias (a view's residuals are correlated), close single
    views are 2–5× more precise than boards at 3 m, and a robust loss has down-weighted some
    corners. The textbook σ² (JᵀJ)⁻¹ with one σ from the median residual takes the precise
    close views' σ for every view and every corner as independent, which on the held-out rig
    claimed 3–8× too little. Here each view's score g_v = J_vᵀ W_v r_v, reduced by the Schur
    complement to the camera unknowns (g̃_v = g_v,c − Y_fᵀ g_v,f), is the unit of information,
    inflated by its leverage (a view's board pose absorbs 6 of its residual dimensions).
    Returns (camera-level parameter indices, covariance).
    """
    r = bundle.residuals(x)
    rho1, rho2 = _robust_derivatives(r, loss, f_scale)
    w = rho1
    # the curvature of the robust cost is Σ ψ'(r) JᵀJ, not the IRLS Σ ρ' JᵀJ: a corner in the
    # loss's tail moves the solution less than its weight says (ψ' < ρ'), and taking ρ' would
    # understate the covariance
    slope = np.maximum(rho1 + 2 * (r / f_scale) ** 2 * rho2, 0.0)
    J = bundle.jac_sparse(x)
    Jw = csr_matrix(J.multiply(np.sqrt(slope)[:, None]))
    c_idx, f_idx, S, Y, _ = _schur_parts(Jw, bundle)
    # per-view scores, every unknown: rows of J scaled by w·r, summed per view
    obs_of_row = np.repeat(np.arange(len(view_of_obs)), 2)
    V = int(view_of_obs.max()) + 1
    A = csr_matrix((np.ones(len(obs_of_row)), (view_of_obs[obs_of_row], np.arange(len(obs_of_row)))),
                   shape=(V, bundle.n_residuals))
    G = (A @ csr_matrix(J.multiply((w * r)[:, None]))).toarray()
    frame_of_view = np.zeros(V, int)
    frame_of_view[view_of_obs] = bundle.f
    gf = G[:, f_idx].reshape(V, bundle.F, 6)[np.arange(V), frame_of_view]       # (V, 6)
    Gt = G[:, c_idx] - np.einsum("vi,vic->vc", gf, Y[frame_of_view])
    # leverage: a view's residual dimensions minus its share of its board pose's 6
    m_v = np.bincount(view_of_obs, minlength=V) * 2.0
    m_f = np.bincount(frame_of_view, weights=m_v, minlength=bundle.F)
    p_v = 6.0 * m_v / m_f[frame_of_view]
    Gt *= np.sqrt(m_v / np.maximum(m_v - p_v, 1.0))[:, None]
    B = Gt.T @ Gt * (V / max(V - 1, 1))
    d = np.sqrt(np.maximum(np.diag(S), 1e-300))
    S_inv = np.linalg.pinv(S / np.outer(d, d), rcond=1e-12, hermitian=True) / np.outer(d, d)
    cov = S_inv @ B @ S_inv
    return c_idx, (cov + cov.T) / 2


def _view_noise(bundle: _Bundle, x: np.ndarray, view_of_obs: np.ndarray, frame_of_obs: np.ndarray) -> np.ndarray:
    """Robust per-axis σ (px) of each view's corner residuals: 1.4826 × MAD, inflated for the
    residual dimensions its board pose absorbs, floored at half the median view's σ (a view of
    a few lucky corners must not get a huge weight)."""
    cp, fp, ip = bundle.unpack(x)
    r = np.abs(bundle._project(cp, fp, ip) - bundle.uv)
    V = int(view_of_obs.max()) + 1
    sig = np.empty(V)
    m_v = np.bincount(view_of_obs, minlength=V) * 2.0
    frame_of_view = np.zeros(V, int)
    frame_of_view[view_of_obs] = frame_of_obs
    m_f = np.bincount(frame_of_view, weights=m_v)
    order = np.argsort(view_of_obs, kind="stable")
    bounds = np.searchsorted(view_of_obs[order], np.arange(V + 1))
    for v in range(V):
        rv = r[order[bounds[v]:bounds[v + 1]]].ravel()
        p = 6.0 * m_v[v] / m_f[frame_of_view[v]]
        sig[v] = 1.4826 * np.median(rv) * np.sqrt(m_v[v] / max(m_v[v] - p, 1.0))
    floor = max(0.5 * float(np.median(sig)), 1e-4)
    return np.maximum(sig, floor)


def _robust_cost(r: np.ndarray, loss: str, f_scale: float) -> np.ndarray:
    """f² ρ((r / f)²) per residual component: ≈ r² for small r, as scipy minimises (× ½)."""
    z = (r / f_scale) ** 2
    rho = {"linear": lambda z: z, "soft_l1": lambda z: 2 * (np.sqrt(1 + z) - 1), "cauchy": np.log1p,
           "huber": lambda z: np.where(z <= 1, z, 2 * np.sqrt(np.maximum(z, 1)) - 1),
           "arctan": np.arctan}[loss]
    return f_scale ** 2 * rho(z)


def _folds_over(intr_row: np.ndarray, n_terms: int, size) -> bool:
    K = np.array([[intr_row[0], 0, intr_row[2]], [0, intr_row[1], intr_row[3]], [0, 0, 1.0]])
    try:
        optimal_intrinsics(K, intr_row[4:4 + n_terms], int(size[0]), int(size[1]), alpha=0.0)
    except ValueError:
        return True
    return False


def _select_rational(bundle: _Bundle, x: np.ndarray, info: dict, cfg: RigConfig, refine, free_dist,
                     n_terms: list[int], names: list[str], sizes):
    """Per camera whose lens is refined with a polynomial model (4 or 5 terms): keep it, or take
    the 8-term rational model, by the Bayesian information criterion on that camera's robust
    cost (3 more unknowns: k4, k5, k6); a polynomial lens that folds over inside the image takes
    the rational one when that does not.

    Why: the intrinsics stage chooses its model on 15–30 close views, where a 5-term polynomial
    can follow a wide rational lens nearly as well and is chosen for being simpler; the rig then
    extrapolates it to the image corners, and the lens folds over (no undistorted image can
    be made) or bends the far views' rays, which the poses absorb.
    """
    cand = [k for k in range(bundle.C) if refine[k] and n_terms[k] < 8 and free_dist[k]]
    if not cand:
        return bundle, x, info, n_terms, {}
    f_scale = info["f_scale_px"][-1]
    cp, fp, ip = bundle.unpack(x)
    fd8 = [sorted(set(fd) | ({4, 5, 6, 7} if k in cand else set())) for k, fd in enumerate(free_dist)]
    b8 = _Bundle(bundle.c, bundle.f, bundle.X, bundle.uv, cp, fp, ip, fixed_camera=_fixed_camera(bundle),
                 refine=refine, free_dist=fd8, weight=bundle.weight)
    x8, _ = _solve(b8, cfg)
    r_poly = _robust_cost(bundle.residuals(x), cfg.robust_loss, f_scale).reshape(-1, 2).sum(axis=1)
    r_rat = _robust_cost(b8.residuals(x8), cfg.robust_loss, f_scale).reshape(-1, 2).sum(axis=1)
    rw = bundle.residuals(x)
    var = float((1.4826 * np.median(np.abs(rw))) ** 2)
    _, _, ip8 = b8.unpack(x8)
    chosen, report = [], {}
    for k in cand:
        m = bundle.c == k
        gain = float((r_poly[m].sum() - r_rat[m].sum()) / max(var, 1e-30))
        bic = (len(fd8[k]) - len(free_dist[k])) * math.log(2 * m.sum())    # the unknowns the rational lens adds
        fold_poly = _folds_over(ip[k], n_terms[k], sizes[k])
        fold_rat = _folds_over(ip8[k], 8, sizes[k])
        take = (not fold_rat) and (gain > bic or fold_poly)
        report[names[k]] = {"model": "rational" if take else f"{n_terms[k]} terms", "cost_drop_sigma2": gain,
                            "bic_threshold": bic, "polynomial_folds_over": fold_poly, "rational_folds_over": fold_rat}
        if take:
            chosen.append(k)
    if not chosen:
        return bundle, x, info, n_terms, report
    # the chosen models from the rational solution; the others keep k4–k6 at zero
    ip_final = ip8.copy()
    for k in range(bundle.C):
        if k not in chosen:
            ip_final[k] = ip[k]
    cp8, fp8, _ = b8.unpack(x8)
    fd = [fd8[k] if k in chosen else free_dist[k] for k in range(bundle.C)]
    final = _Bundle(bundle.c, bundle.f, bundle.X, bundle.uv, cp8, fp8, ip_final, fixed_camera=_fixed_camera(b8),
                    refine=refine, free_dist=fd, weight=bundle.weight)
    xf, infof = _solve(final, cfg)
    n_terms = [8 if k in chosen else n for k, n in enumerate(n_terms)]
    return final, xf, infof, n_terms, report


def _fixed_camera(b: _Bundle) -> int:
    return int(np.flatnonzero(b.cam_idx[:, 0] < 0)[0])


def _solve(bundle: _Bundle, cfg: RigConfig, *, solver: str | None = None) -> tuple[np.ndarray, dict]:
    """Robust refinement with the loss scale re-estimated from the solution until it settles
    (f_scale = ``robust_scale`` × median corner residual, at most four rounds).

    'sparse' (= 'auto'): the analytic sparse Jacobian, ``tr_solver='lsmr'``, in variables whitened
    by :func:`_schur_whitening` (as a LinearOperator J·P, which is sparser than the product);
    the whitening is renewed every ``_LEG_NFEV`` evaluations. The others are kept for the
    measurements in docs/accuracy.md: 'dense' (``tr_solver='exact'``, an SVD per iteration,
    O(m n²)), 'sparse_raw' (lsmr on J with x_scale='jac': crawls), 'sparse_block' (lsmr on J
    whitened per 6×6 block: converges on poses, crawls with intrinsics).
    """
    solver = solver or cfg.solver
    if solver == "auto":
        solver = "sparse"
    x = bundle.pack()
    t0 = time.perf_counter()
    nfev = njev = 0
    scales = []
    res = None
    blocks = _param_blocks(bundle) if solver == "sparse_block" else None
    for _ in range(4):
        r = bundle.residuals(x).reshape(-1, 2)
        med = float(np.median(np.linalg.norm(r, axis=1)))
        f_scale = max(cfg.robust_scale * med, cfg.min_robust_scale_px)
        if scales and abs(f_scale - scales[-1]) <= 0.2 * scales[-1]:
            break
        scales.append(f_scale)
        kw: dict[str, Any] = dict(loss=cfg.robust_loss, f_scale=f_scale, max_nfev=cfg.max_nfev,
                                  method="trf", xtol=1e-10, ftol=_FTOL, gtol=1e-10)
        if solver == "dense":
            res = least_squares(bundle.residuals, x, jac=bundle.jac_dense, tr_solver="exact", x_scale="jac", **kw)
            x = res.x
        elif solver == "sparse_raw":
            res = least_squares(bundle.residuals, x, jac=bundle.jac_sparse, tr_solver="lsmr", x_scale="jac", **kw)
            x = res.x
        elif solver == "sparse_block":
            x0 = x.copy()
            P = _block_jacobi(bundle.jac_sparse(x0), blocks)
            res = least_squares(lambda z, x0=x0, P=P: bundle.residuals(x0 + P @ z), np.zeros(bundle.n_params),
                                jac=lambda z, x0=x0, P=P: bundle.jac_sparse(x0 + P @ z) @ P, tr_solver="lsmr",
                                **kw)
            x = x0 + P @ res.x
        else:
            # whitened at the start of each leg; a leg that used its budget is restarted from
            # where it got to with a fresh whitening
            budget = cfg.max_nfev
            while True:
                x0 = x.copy()
                P = _schur_whitening(bundle.jac_sparse(x0), bundle)
                kw["max_nfev"] = min(_LEG_NFEV, budget)
                Pop = aslinearoperator(P)
                res = least_squares(lambda z, x0=x0, P=P: bundle.residuals(x0 + P @ z), np.zeros(bundle.n_params),
                                    jac=lambda z, x0=x0, P=P, Pop=Pop: aslinearoperator(bundle.jac_sparse(x0 + P @ z)) @ Pop,
                                    tr_solver="lsmr", **kw)
                x = x0 + P @ res.x
                nfev += res.nfev
                njev += res.njev or 0
                budget -= res.nfev
                if res.status != 0 or budget <= 0:
                    break
            continue
        nfev += res.nfev
        njev += res.njev or 0
    info = {"solver": solver, "tr_solver": "exact" if solver == "dense" else "lsmr",
            "loss": cfg.robust_loss, "f_scale_px": scales, "nfev": int(nfev), "njev": int(njev),
            "n_params": int(bundle.n_params), "n_residuals": int(bundle.n_residuals),
            "status": None if res is None else int(res.status),
            "time_s": round(time.perf_counter() - t0, 3)}
    return x, info


def _centre_of(p: np.ndarray) -> np.ndarray:
    return -Rotation.from_rotvec(p[:3]).as_matrix().T @ p[3:]


def _pose_std(p: np.ndarray, cov6: np.ndarray) -> tuple[float, float]:
    """1-σ rotation (deg, root-sum of the three axes) and camera-centre (mm) uncertainty of a
    world→camera pose (rotvec, t) with covariance cov6, the centre −Rᵀt propagated exactly."""
    G = np.zeros((3, 6))
    for j in range(6):
        h = np.zeros(6)
        h[j] = 1e-7
        G[:, j] = (_centre_of(p + h) - _centre_of(p - h)) / 2e-7
    rot = float(np.degrees(np.sqrt(max(np.trace(cov6[:3, :3]), 0))))
    cen = float(np.sqrt(max(np.trace(G @ cov6 @ G.T), 0)) * 1e3)
    return rot, cen
