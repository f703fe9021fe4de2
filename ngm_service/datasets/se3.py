"""Small numpy SE(3) helpers for the readers and the SLAM simulator (no scipy, no torch).

Quaternions are scalar-last ``(qx, qy, qz, qw)`` as in TUM files and scipy.
"""

from __future__ import annotations

import numpy as np


def quat_to_matrix(q_xyzw: np.ndarray) -> np.ndarray:
    """Rotation matrices from unit quaternions (normalised first).

    Args:
        q_xyzw: ``[..., 4]`` quaternions, scalar last.

    Returns:
        ``[..., 3, 3]`` float64 rotation matrices.
    """
    q = np.asarray(q_xyzw, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    x, y, z, w = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    R = np.empty((*q.shape[:-1], 3, 3), dtype=np.float64)
    R[..., 0, 0] = 1 - 2 * (y * y + z * z)
    R[..., 0, 1] = 2 * (x * y - z * w)
    R[..., 0, 2] = 2 * (x * z + y * w)
    R[..., 1, 0] = 2 * (x * y + z * w)
    R[..., 1, 1] = 1 - 2 * (x * x + z * z)
    R[..., 1, 2] = 2 * (y * z - x * w)
    R[..., 2, 0] = 2 * (x * z - y * w)
    R[..., 2, 1] = 2 * (y * z + x * w)
    R[..., 2, 2] = 1 - 2 * (x * x + y * y)
    return R


def matrix_to_quat(R: np.ndarray) -> np.ndarray:
    """Unit quaternions ``[..., 4]`` (scalar last, ``qw >= 0``) from rotation matrices."""
    R = np.asarray(R, dtype=np.float64)
    flat = R.reshape(-1, 3, 3)
    out = np.empty((len(flat), 4))
    for i, m in enumerate(flat):
        tr = m[0, 0] + m[1, 1] + m[2, 2]
        if tr > 0:
            s = 2.0 * np.sqrt(tr + 1.0)
            out[i] = [
                (m[2, 1] - m[1, 2]) / s,
                (m[0, 2] - m[2, 0]) / s,
                (m[1, 0] - m[0, 1]) / s,
                0.25 * s,
            ]
        else:
            k = int(np.argmax([m[0, 0], m[1, 1], m[2, 2]]))
            a, b = (k + 1) % 3, (k + 2) % 3
            s = 2.0 * np.sqrt(1.0 + m[k, k] - m[a, a] - m[b, b])
            q = np.empty(4)
            q[k] = 0.25 * s
            q[a] = (m[a, k] + m[k, a]) / s
            q[b] = (m[b, k] + m[k, b]) / s
            q[3] = (m[b, a] - m[a, b]) / s
            out[i] = q
        if out[i, 3] < 0:
            out[i] = -out[i]
    return out.reshape(*R.shape[:-2], 4)


def pose_from_tq(t_xyz: np.ndarray, q_xyzw: np.ndarray) -> np.ndarray:
    """4x4 poses ``[..., 4, 4]`` from translations ``[..., 3]`` and quaternions ``[..., 4]``."""
    t = np.asarray(t_xyz, dtype=np.float64)
    T = np.zeros((*t.shape[:-1], 4, 4), dtype=np.float64)
    T[..., :3, :3] = quat_to_matrix(q_xyzw)
    T[..., :3, 3] = t
    T[..., 3, 3] = 1.0
    return T


def inv(T: np.ndarray) -> np.ndarray:
    """Inverse of rigid transforms ``[..., 4, 4]``."""
    T = np.asarray(T, dtype=np.float64)
    R = T[..., :3, :3]
    out = np.zeros_like(T)
    Rt = np.swapaxes(R, -1, -2)
    out[..., :3, :3] = Rt
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", Rt, T[..., :3, 3])
    out[..., 3, 3] = 1.0
    return out


def nearest_rotation(R: np.ndarray) -> np.ndarray:
    """The rotations nearest (Frobenius norm) to ``[..., 3, 3]`` matrices: ``U Vᵀ`` of their SVD.

    The sign of the last singular direction is chosen so that every result has ``det = +1``.
    A matrix ``R (I + E)`` with symmetric ``E`` maps back to ``R`` itself: the projection
    removes the scale and shear that round-off or loosely normalised files leave, not rotation.

    Args:
        R: ``[..., 3, 3]`` matrices, e.g. rotations that drifted from orthonormal.

    Returns:
        ``[..., 3, 3]`` float64 rotations, orthonormal to round-off (about 1e-15).
    """
    R = np.asarray(R, dtype=np.float64)
    U, _, Vt = np.linalg.svd(R)
    sign = np.sign(np.linalg.det(U @ Vt))  # -1 only where R is (near) a reflection
    U[..., :, 2] *= sign[..., None]
    return U @ Vt


def orthonormalize(T: np.ndarray) -> np.ndarray:
    """Nearest rigid transforms to ``[..., 4, 4]`` poses: rotation re-orthonormalised
    (:func:`nearest_rotation`), translation kept, last row ``[0, 0, 0, 1]``.

    Apply it to the result of every composition that is kept and composed again (odometry,
    tracking, optimiser output): a product of rotations is orthonormal only to the precision
    of its factors, so without it the error grows with the length of the chain, and
    :func:`inv` (a transpose) is then no longer the inverse.
    """
    T = np.asarray(T, dtype=np.float64)
    out = np.zeros_like(T)
    out[..., :3, :3] = nearest_rotation(T[..., :3, :3])
    out[..., :3, 3] = T[..., :3, 3]
    out[..., 3, 3] = 1.0
    return out


def skew(w: np.ndarray) -> np.ndarray:
    """``[..., 3, 3]`` cross-product matrices of ``[..., 3]`` vectors."""
    w = np.asarray(w, dtype=np.float64)
    S = np.zeros((*w.shape[:-1], 3, 3))
    S[..., 0, 1], S[..., 0, 2] = -w[..., 2], w[..., 1]
    S[..., 1, 0], S[..., 1, 2] = w[..., 2], -w[..., 0]
    S[..., 2, 0], S[..., 2, 1] = -w[..., 1], w[..., 0]
    return S


def so3_exp(w: np.ndarray) -> np.ndarray:
    """Rotation matrices ``[..., 3, 3]`` from axis-angle vectors ``[..., 3]`` (Rodrigues)."""
    w = np.asarray(w, dtype=np.float64)
    theta = np.linalg.norm(w, axis=-1)[..., None, None]
    K = skew(w)
    small = theta < 1e-8
    th = np.where(small, 1.0, theta)
    a = np.where(small, 1.0, np.sin(th) / th)
    b = np.where(small, 0.5, (1.0 - np.cos(th)) / (th * th))
    return np.eye(3) + a * K + b * (K @ K)


def so3_log(R: np.ndarray) -> np.ndarray:
    """Axis-angle vectors ``[..., 3]`` of rotation matrices ``[..., 3, 3]`` (angle in [0, pi])."""
    R = np.asarray(R, dtype=np.float64)
    q = matrix_to_quat(R)  # robust near pi, qw >= 0
    v = q[..., :3]
    s = np.linalg.norm(v, axis=-1, keepdims=True)
    angle = 2.0 * np.arctan2(s, q[..., 3:4])
    scale = np.where(s < 1e-12, 2.0, angle / np.where(s < 1e-12, 1.0, s))
    return v * scale


def rotation_angle_deg(R: np.ndarray) -> np.ndarray:
    """Rotation angle in degrees of ``[..., 3, 3]`` rotation matrices."""
    R = np.asarray(R, dtype=np.float64)
    c = (np.trace(R, axis1=-2, axis2=-1) - 1.0) / 2.0
    return np.degrees(np.arccos(np.clip(c, -1.0, 1.0)))


def look_at_W_C(eye_W: np.ndarray, target_W: np.ndarray, up_W=(0.0, 0.0, 1.0)) -> np.ndarray:
    """OpenCV camera-to-world pose at ``eye_W`` looking at ``target_W`` (image y along -up).

    Args:
        eye_W: Camera centre ``[3]``.
        target_W: A point the optical axis passes through ``[3]``.
        up_W: World up direction; must not be parallel to the viewing direction.

    Returns:
        4x4 float64 ``T_W_C``.
    """
    eye = np.asarray(eye_W, dtype=np.float64)
    z = np.asarray(target_W, dtype=np.float64) - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, np.asarray(up_W, dtype=np.float64))  # right = forward x up
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = x, y, z, eye
    return T
