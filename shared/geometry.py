"""Rotations and quaternions (w, x, y, z), shared by the follower's kinematics and sensors."""

from __future__ import annotations

import math

import numpy as np


def quat_from_matrix(rot: np.ndarray) -> np.ndarray:
    """Unit quaternion (w, x, y, z) of a rotation matrix, w ≥ 0 (Shepperd's method)."""
    (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = np.asarray(rot, dtype=float).tolist()
    trace = r00 + r11 + r22
    if trace > 0:
        s = 2.0 * math.sqrt(trace + 1.0)
        q = (0.25 * s, (r21 - r12) / s, (r02 - r20) / s, (r10 - r01) / s)
    elif r00 > r11 and r00 > r22:
        s = 2.0 * math.sqrt(1.0 + r00 - r11 - r22)
        q = ((r21 - r12) / s, 0.25 * s, (r01 + r10) / s, (r02 + r20) / s)
    elif r11 > r22:
        s = 2.0 * math.sqrt(1.0 + r11 - r00 - r22)
        q = ((r02 - r20) / s, (r01 + r10) / s, 0.25 * s, (r12 + r21) / s)
    else:
        s = 2.0 * math.sqrt(1.0 + r22 - r00 - r11)
        q = ((r10 - r01) / s, (r02 + r20) / s, (r12 + r21) / s, 0.25 * s)
    norm = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    sign = 1.0 / norm if q[0] >= 0 else -1.0 / norm
    return np.array([q[0] * sign, q[1] * sign, q[2] * sign, q[3] * sign])


def matrix_from_quat(quat_wxyz: np.ndarray) -> np.ndarray:
    q = np.asarray(quat_wxyz, dtype=float)
    n = math.sqrt(q.dot(q))  # np.linalg.norm's own arithmetic, without its overhead (twice a sample)
    w, x, y, z = (c / n for c in q.tolist())
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def frame_with_z_axis(z_axis: np.ndarray) -> np.ndarray:
    """A rotation whose third column is ``z_axis`` (normalised), its x axis as close to world x
    as possible: the frame of a sensor whose z axis runs along a tool shaft."""
    z0, z1, z2 = np.asarray(z_axis, dtype=float).tolist()
    n = math.sqrt(z0 * z0 + z1 * z1 + z2 * z2)
    z0, z1, z2 = z0 / n, z1 / n, z2 / n
    if abs(z0) < 0.9:  # x = ref − (ref · z) z for ref = world x, else world y
        x0, x1, x2 = 1.0 - z0 * z0, -z0 * z1, -z0 * z2
    else:
        x0, x1, x2 = -z1 * z0, 1.0 - z1 * z1, -z1 * z2
    n = math.sqrt(x0 * x0 + x1 * x1 + x2 * x2)
    x0, x1, x2 = x0 / n, x1 / n, x2 / n
    y0, y1, y2 = z1 * x2 - z2 * x1, z2 * x0 - z0 * x2, z0 * x1 - z1 * x0  # z × x
    return np.array([[x0, y0, z0], [x1, y1, z1], [x2, y2, z2]])


# --------------------------------------------------------------------------- IMU angles, quaternion
# continuity, frame calibration (thesis §2.3.2 eq. 1–2 = §3.3.3 eq. 24–25; §3.3.4 eq. 32–37)


def imu_roll_pitch(acc: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Roll α and pitch β [rad] from an accelerometer reading at rest (thesis eq. 24–25).

    α = atan2(a_y, a_z), β = atan2(−a_x, √(a_y² + a_z²)). ``acc`` has shape (..., 3); the result
    has shape (...) each (floats for a single reading). At rest an accelerometer measures the
    specific force −g, i.e. +9.81 m/s² *up* in its own frame; for a frame with yaw–pitch–roll
    R = R_z(γ) R_y(β) R_x(α) that reading is |g| (−sin β, sin α cos β, cos α cos β), which the two
    formulas invert exactly (β ∈ [−π/2, π/2]). Yaw is not observable from gravity.
    """
    a = np.asarray(acc, dtype=float)
    if a.shape[-1] != 3:
        raise ValueError(f"accelerations must have shape (..., 3), got {a.shape}")
    ax, ay, az = a[..., 0], a[..., 1], a[..., 2]
    roll = np.arctan2(ay, az)
    pitch = np.arctan2(-ax, np.sqrt(ay * ay + az * az))
    if a.ndim == 1:
        return float(roll), float(pitch)
    return roll, pitch


def continuous_quaternions(quats: np.ndarray) -> np.ndarray:
    """Quaternions (n, 4) of a recording with the sign ambiguity q ≡ −q resolved along it.

    Each quaternion is negated as a whole when its dot product with the previous, already fixed
    one is negative, so consecutive samples are on the same hemisphere and a network or filter
    fed with them sees no artificial jumps. (The thesis' appendix flips component by component,
    which does not give a quaternion of the same rotation; this keeps every rotation unchanged.)
    The first quaternion keeps its sign. A zero dot product (a 180° step) keeps the sign.
    """
    q = np.array(quats, dtype=float)
    if q.ndim != 2 or q.shape[1] != 4:
        raise ValueError(f"quaternions must have shape (n, 4), got {q.shape}")
    if len(q) < 2:
        return q
    # sign of q_i·q_{i-1} on the raw data; the fixed q_i = q_i · Π_{j≤i} s_j (the product keeps
    # the already-applied flips of the predecessors), so no Python loop is needed.
    dots = np.einsum("ij,ij->i", q[1:], q[:-1])
    signs = np.where(dots < 0.0, -1.0, 1.0)
    q[1:] *= np.cumprod(signs)[:, None]
    return q


def kabsch(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The proper rotation R minimising Σ |R a_i − b_i|², and the RMS residual per axis of R a − b.

    ``a`` and ``b`` are (n, 3) pairs of the same vectors (e.g. forces) seen in two frames, so that
    b ≈ R a: with a = forces of the tip sensor S_T and b = the same forces seen by the robot's
    sensor S_R, R is ^{S_R}R_{S_T} of thesis eq. 33 (which the thesis finds by optimising three
    Euler angles, eq. 35–37; the SVD gives the global optimum in closed form). No centring: the
    vectors are free forces, not points. The determinant correction makes det R = +1 even when
    the best orthogonal fit would be a reflection. Needs at least two non-parallel vectors.
    """
    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float)
    if a.ndim != 2 or a.shape[1] != 3 or a.shape != b.shape:
        raise ValueError(f"kabsch needs two (n, 3) arrays of the same shape, got {a.shape} and {b.shape}")
    if len(a) < 2:
        raise ValueError("kabsch needs at least two vector pairs")
    h = a.T @ b  # Σ a_i b_i^T
    u, _, vt = np.linalg.svd(h)
    d = 1.0 if np.linalg.det(vt.T @ u.T) >= 0.0 else -1.0
    rot = vt.T @ np.diag([1.0, 1.0, d]) @ u.T
    residual = np.sqrt(np.mean((a @ rot.T - b) ** 2, axis=0))
    return rot, residual


def rotation_angle(rot: np.ndarray) -> float:
    """Angle [rad] of a rotation matrix (e.g. of R_est R_trueᵀ, to compare two rotations)."""
    c = (np.trace(np.asarray(rot, dtype=float)) - 1.0) / 2.0
    return float(np.arccos(np.clip(c, -1.0, 1.0)))


def gravity_in_sensor_frame(quat_wxyz: np.ndarray) -> np.ndarray:
    """Unit vector of gravity (world −z) in the frame whose orientation is ``quat_wxyz``.

    Accepts (4,) or (n, 4) and returns (3,) or (n, 3). The accelerometer of an IMU in that frame
    reads −|g| times this vector at rest.
    """
    q = np.asarray(quat_wxyz, dtype=float)
    if q.ndim == 1:
        return -matrix_from_quat(q)[2, :]
    return np.array([-matrix_from_quat(qi)[2, :] for qi in q])


def rot_x(angle_rad: float) -> np.ndarray:
    """The rotation by ``angle_rad`` about x."""
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_y(angle_rad: float) -> np.ndarray:
    """The rotation by ``angle_rad`` about y."""
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rot_z(angle_rad: float) -> np.ndarray:
    """The rotation by ``angle_rad`` about z."""
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def quat_multiply(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product a ⊗ b (w, x, y, z): the rotation b followed by a."""
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return np.array([
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    ])


def quat_conjugate(q: np.ndarray) -> np.ndarray:
    return np.array([q[0], -q[1], -q[2], -q[3]])


def rotation_vector(current_wxyz: np.ndarray, target_wxyz: np.ndarray) -> np.ndarray:
    """Axis × angle [rad] (3,), in the base frame, of the shortest rotation taking the current
    orientation to the target: q_target = exp(r) ⊗ q_current, |r| ≤ π."""
    q_err = quat_multiply(np.asarray(target_wxyz, dtype=float), quat_conjugate(np.asarray(current_wxyz, dtype=float)))
    if q_err[0] < 0.0:
        q_err = -q_err  # q ≡ −q: take the short way round
    sin_half = math.sqrt(float(q_err[1:] @ q_err[1:]))
    if sin_half < 1e-12:
        return np.zeros(3)
    angle = 2.0 * math.atan2(sin_half, float(q_err[0]))
    return q_err[1:] * (angle / sin_half)


def quat_from_rotation_vector(rotvec: np.ndarray) -> np.ndarray:
    r = np.asarray(rotvec, dtype=float)
    angle = math.sqrt(float(r @ r))
    if angle < 1e-12:
        return np.array([1.0, 0.0, 0.0, 0.0])
    half = 0.5 * angle
    return np.concatenate(([math.cos(half)], r * (math.sin(half) / angle)))
