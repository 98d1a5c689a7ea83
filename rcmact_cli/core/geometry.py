"""Rigid transforms as small pure functions named after the math.

Convention (paper Sec. III-B): an episode's robot frame C_tau relates to the common
frame C0 by p(tau) = R p(0) + d. Positions in mm. Inputs are never modified.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from rcmact_cli.core import formats as F
from rcmact_cli.core.errors import GeometryError, InputError


def apply(R: np.ndarray, d: np.ndarray, p: np.ndarray) -> np.ndarray:
    """p -> R p + d for points p of shape (..., 3)."""
    return np.asarray(p) @ np.asarray(R).T + np.asarray(d)


def apply_inverse(R: np.ndarray, d: np.ndarray, p: np.ndarray) -> np.ndarray:
    """p -> R^T (p - d): the paper's remap into C0 (eq. 3)."""
    return (np.asarray(p) - np.asarray(d)) @ np.asarray(R)


def inverse(R: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(R, d)^-1 = (R^T, -R^T d)."""
    R = np.asarray(R)
    return R.T.copy(), -R.T @ np.asarray(d)


def compose(R1, d1, R2, d2) -> tuple[np.ndarray, np.ndarray]:
    """(R1, d1) o (R2, d2): p -> R1 (R2 p + d2) + d1."""
    return np.asarray(R1) @ np.asarray(R2), np.asarray(R1) @ np.asarray(d2) + np.asarray(d1)


def rotate_xy(v: np.ndarray, angle: np.ndarray) -> np.ndarray:
    """In-plane vectors v (..., 2) rotated by Rz(angle) (rad; broadcast over the leading axes)."""
    v, angle = np.asarray(v, dtype=np.float64), np.asarray(angle, dtype=np.float64)
    c, s = np.cos(angle), np.sin(angle)
    return np.stack([c * v[..., 0] - s * v[..., 1], s * v[..., 0] + c * v[..., 1]], axis=-1)


def so3_exp(rotvec: np.ndarray) -> np.ndarray:
    """Rotation matrix of an axis-angle vector (Rodrigues)."""
    w = np.asarray(rotvec, dtype=np.float64)
    th = float(np.linalg.norm(w))
    if th < 1e-15:
        return np.eye(3)
    k = w / th
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(th) * K + (1 - np.cos(th)) * K @ K


def so3_log(R: np.ndarray) -> np.ndarray:
    """Axis-angle vector of a rotation matrix."""
    R = np.asarray(R, dtype=np.float64)
    c = np.clip((np.trace(R) - 1) / 2, -1.0, 1.0)
    th = float(np.arccos(c))
    if th < 1e-12:
        return np.zeros(3)
    if np.pi - th < 1e-6:  # near pi: axis from the symmetric part
        M = (R + np.eye(3)) / 2
        k = np.sqrt(np.clip(np.diag(M), 0, None))
        i = int(np.argmax(k))
        k = M[i] / k[i]
        return th * k / np.linalg.norm(k)
    w = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    return th * w / (2 * np.sin(th))


def rotation_angle_deg(R: np.ndarray) -> float:
    """Angle of a rotation in degrees."""
    return float(np.degrees(np.linalg.norm(so3_log(R))))


def random_rotation(rng: np.random.Generator, max_deg: float) -> np.ndarray:
    """A rotation about a uniformly random axis by an angle uniform in [0, max_deg]."""
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    return so3_exp(axis * np.radians(rng.uniform(0.0, max_deg)))


def rotation_between(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """The smallest rotation taking direction u onto direction v."""
    u = np.asarray(u, float) / np.linalg.norm(u)
    v = np.asarray(v, float) / np.linalg.norm(v)
    axis = np.cross(u, v)
    s, c = np.linalg.norm(axis), float(np.dot(u, v))
    if s < 1e-12:
        if c > 0:
            return np.eye(3)
        perp = np.cross(u, [1.0, 0, 0] if abs(u[0]) < 0.9 else [0, 1.0, 0])
        return so3_exp(np.pi * perp / np.linalg.norm(perp))
    return so3_exp(axis / s * np.arctan2(s, c))


def check_configuration(x: np.ndarray, min_separation: float = 0.5,
                        min_height_ratio: float = 0.05) -> None:
    """Refuse point sets a rigid fit cannot use.

    Raises GeometryError if two points lie closer than `min_separation` (mm), or, for
    three or more points, if they are nearly collinear: the spread across the best line
    (second singular value of the centred points) is below `min_height_ratio` of the
    spread along it. The test is relative, unlike an absolute float-eps rank test, which
    lets near-collinear fiducials through (see docs/pipeline.md).
    """
    x = np.asarray(x, dtype=np.float64)
    n = len(x)
    for i in range(n):
        for j in range(i + 1, n):
            dist = float(np.linalg.norm(x[i] - x[j]))
            if dist < min_separation:
                raise GeometryError(f"points {i} and {j} are {dist:.3f} mm apart "
                                    f"(need >= {min_separation} mm)")
    if n >= 3:
        s = np.linalg.svd(x - x.mean(0), compute_uv=False)
        if s[1] < min_height_ratio * s[0]:
            raise GeometryError(f"points are collinear (spread ratio {s[1] / s[0]:.4f} "
                                f"< {min_height_ratio})")


def kabsch(x: np.ndarray, y: np.ndarray, w: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Least-squares rigid (R, d) with y ~ R x + d (Kabsch/Umeyama, no scale); with weights
    w (n,), the minimiser of sum_i w_i |R x_i + d - y_i|^2.

    The reflection fix (S = diag(1, 1, -1) when det(U V^T) < 0) is routine for three
    points, whose centred covariance is always rank 2; it returns the nearest proper
    rotation rather than signalling an error.
    """
    x = np.asarray(x, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    if w is None:
        mx, my = x.mean(0), y.mean(0)
        H = (y - my).T @ (x - mx)  # (3, 3) cross-covariance
    else:
        w = np.asarray(w, dtype=np.float64) / np.sum(w)  # (n,)
        mx, my = w @ x, w @ y
        H = ((y - my) * w[:, None]).T @ (x - mx)  # (3, 3) weighted cross-covariance
    U, _, Vt = np.linalg.svd(H)
    S = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        S[2, 2] = -1.0
    R = U @ S @ Vt
    return R, my - R @ mx


def skew(v: np.ndarray) -> np.ndarray:
    """[v]x (..., 3, 3) of vectors v (..., 3): the matrix of the cross product v x ."""
    v = np.asarray(v, dtype=np.float64)
    out = np.zeros(v.shape + (3,))
    out[..., 0, 1], out[..., 0, 2], out[..., 1, 2] = -v[..., 2], v[..., 1], -v[..., 0]
    out[..., 1, 0], out[..., 2, 0], out[..., 2, 1] = v[..., 2], -v[..., 1], v[..., 0]
    return out


def kabsch_cov(x: np.ndarray, y: np.ndarray, info: np.ndarray, R: np.ndarray, d: np.ndarray,
               steps: int = 10) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Rigid (R, d) with y ~ R x + d where each x_i has its own error covariance: the minimiser of
    sum_i e_i^T W_i e_i, e_i = R^T (y_i - d) - x_i (the residual in x's frame), W_i = info[i]
    (n, 3, 3), by Gauss-Newton from (R, d). Returns (R, d, cov): cov (6, 6) is the inverse of
    the normal matrix for the step (rotation delta, translation tau) with R <- R exp([delta]x),
    d <- d + R tau, the covariance of that step when info is the inverse error covariance.

    The problem is nearly linear near a Kabsch start, so a few steps converge; with isotropic
    W_i = w_i I it has the weighted Kabsch minimiser.
    """
    x = np.asarray(x, dtype=np.float64).reshape(-1, 3)
    y = np.asarray(y, dtype=np.float64).reshape(-1, 3)
    W = np.asarray(info, dtype=np.float64).reshape(-1, 3, 3)
    R, d = np.asarray(R, dtype=np.float64).copy(), np.asarray(d, dtype=np.float64).copy()
    def residual(R, d):
        u = (y - d) @ R  # (n, 3) R^T (y - d)
        return u, u - x

    def cost(e):
        return float(np.einsum("ni,nij,nj->", e, W, e))

    u, e = residual(R, d)
    H = np.eye(6)
    for _ in range(steps):
        # de/d(delta) = [u]x (e ~ exp(-[delta]x) u - x), de/d(tau) = -I
        J = np.concatenate([skew(u), np.broadcast_to(-np.eye(3), (len(u), 3, 3))],
                           axis=2)  # (n, 3, 6)
        JtW = np.einsum("nki,nkl->nil", J, W)  # (n, 6, 3)
        H = np.einsum("nil,nlj->ij", JtW, J)  # (6, 6)
        step = -np.linalg.solve(H, np.einsum("nil,nl->i", JtW, e))  # (6,)
        # A step that does not lower the cost (far from the minimum, a few gross outliers among
        # pairs of tiny covariance) is halved until it does: the fit cannot run away.
        c0 = cost(e)
        for _ in range(20):
            R_new, d_new = R @ so3_exp(step[:3]), d + R @ step[3:]
            u_new, e_new = residual(R_new, d_new)
            if cost(e_new) <= c0:
                break
            step = step / 2
        else:
            break
        R, d, u, e = R_new, d_new, u_new, e_new
        if np.abs(step).max() < 1e-13:
            break
    return R, d, np.linalg.inv(H)


def fit_rigid(x: np.ndarray, y: np.ndarray, R_prior: np.ndarray | None = None
              ) -> tuple[np.ndarray, np.ndarray]:
    """Rigid (R, d) with y ~ R x + d from 1, 2 or >= 3 point pairs.

    1 point: translation only; R = R_prior (identity by default).
    2 points: R is fixed except for the rotation about the line through the points;
    that free rotation is taken from the prior: R = rotation_between(R_prior a, b) R_prior,
    a and b the point-to-point directions.
    >= 3 points: Kabsch.
    """
    x = np.asarray(x, dtype=np.float64).reshape(-1, 3)
    y = np.asarray(y, dtype=np.float64).reshape(-1, 3)
    if x.shape != y.shape or len(x) == 0:
        raise GeometryError(f"need matching non-empty point sets, got {x.shape} and {y.shape}")
    R0 = np.eye(3) if R_prior is None else np.asarray(R_prior, dtype=np.float64)
    if len(x) == 1:
        return R0.copy(), y[0] - R0 @ x[0]
    check_configuration(x)
    if len(x) == 2:
        R = rotation_between(R0 @ (x[1] - x[0]), y[1] - y[0]) @ R0
        return R, y.mean(0) - R @ x.mean(0)
    return kabsch(x, y)


def residuals(R: np.ndarray, d: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Per-point residual vectors y - (R x + d), shape (n, 3)."""
    return np.asarray(y) - apply(R, d, x)


def distance_mismatch(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """|‖x_i - x_j‖ - ‖y_i - y_j‖| for all pairs i < j: what 3 points can say about fit quality."""
    x, y = np.asarray(x), np.asarray(y)
    n = len(x)
    return np.array([abs(np.linalg.norm(x[i] - x[j]) - np.linalg.norm(y[i] - y[j]))
                     for i in range(n) for j in range(i + 1, n)])


def scale_projection(P: np.ndarray, src_wh: tuple[int, int], dst_wh: tuple[int, int]) -> np.ndarray:
    """A 3x4 (or 3x3) camera matrix in pixel-edge coordinates (origin at the image's top-left
    corner) for frames resized from src_wh to dst_wh (W, H): its u and v rows scale."""
    P = np.array(P, dtype=np.float64)
    P[0] *= dst_wh[0] / src_wh[0]
    P[1] *= dst_wh[1] / src_wh[1]
    return P


def floor_mm_per_px(P: np.ndarray, wh: tuple[int, int]) -> np.ndarray:
    """The 2x2 map M from an image shift (du, dv) px to the move (dx, dy) mm in the plane z = 0
    that the shift shows, at the floor point seen at the image centre: the inverse of the
    projection's Jacobian there. P is 3x4, C0 mm to pixel-edge coordinates (u right, v down)."""
    P = np.asarray(P, dtype=np.float64)
    H = P[:, [0, 1, 3]]  # the plane z = 0: [x, y, 1] -> pixels (homogeneous)
    c = np.linalg.solve(H, [wh[0] / 2, wh[1] / 2, 1.0])
    if abs(c[2]) < 1e-12:
        raise GeometryError("the camera does not see the plane z = 0 at its image centre")
    x, y = c[0] / c[2], c[1] / c[2]
    h = H @ [x, y, 1.0]
    # d(u, v)/d(x, y) of u = h0/h2, v = h1/h2
    J = (H[:2, :2] * h[2] - np.outer(h[:2], H[2, :2])) / h[2] ** 2
    return np.linalg.inv(J)


def calibrate_points(ref: dict[int, np.ndarray], meas: dict[int, np.ndarray], n: int,
                     path: Path) -> dict:
    """Fit (R, d) from the first n shared fiducial ids; residuals and diagnostics."""
    ids = sorted(set(ref) & set(meas))
    if len(ids) < n:
        raise InputError(f"only {len(ids)} fiducial id(s) shared with the reference "
                         f"({sorted(meas)} vs {sorted(ref)}), need {n}", path, "/" + F.FID_IDS)
    ids = ids[:n]
    x = np.stack([ref[i] for i in ids])  # C0
    y = np.stack([meas[i] for i in ids])  # robot frame
    try:
        check_configuration(x)
        check_configuration(y)
        R, d = fit_rigid(x, y)
    except GeometryError as e:
        raise InputError(f"fiducials unusable for a rigid fit: {e}", path, "/" + F.FID_P) from None
    res = residuals(R, d, x, y)
    out = {"ids": ids, "R": R, "d": d, "residuals": res,
           "fre_rms_mm": float(np.sqrt((res ** 2).sum(1).mean())),
           "offset_mm": float(np.linalg.norm(d)), "offset_deg": rotation_angle_deg(R),
           "distance_mismatch_mm": distance_mismatch(x, y).tolist(), "loo_mm": []}
    if n == 3:  # leave one out under the 2-point reduced model
        for k in range(3):
            keep = [j for j in range(3) if j != k]
            Rk, dk = fit_rigid(x[keep], y[keep])
            out["loo_mm"].append(float(np.linalg.norm(apply(Rk, dk, x[k]) - y[k])))
    return out
