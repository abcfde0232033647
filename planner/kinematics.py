"""Kinematics of the spherical 3-RRR equivalent of the qSPM (docs/planning.md), vectorised over batches.

Conventions: joint readings Q in radians, shape (N, 3), legs (A, B, C); the model angle of
a joint is Q - joint_offset. R is the platform rotation (N, 3, 3); the end effector is
R_E = R @ ZXZ(ee_offset) and its pose P = ZXZ angles of R_E. The working mode of a
configuration is the sign triple of B_ii = (u_i x w_i) . v_i, looked up in the
geometry's mode table.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from planner.geometry import Geometry
from planner.rotations import (
    cross,
    matrix_to_zxz,
    rotate_about,
    rotation_angle,
    rotvec_to_matrix,
    wrap_pi,
    zxz_to_matrix,
)

LEG_C = 2


@dataclass(frozen=True)
class FkSolution:
    """One assembly of the platform for a joint reading."""

    rotation: np.ndarray  # (3, 3)
    mode: int  # 0 when on a serial singularity
    eta: float


class Kinematics:
    """Inverse/forward kinematics, Jacobian and dexterity for one geometry."""

    def __init__(self, geometry: Geometry) -> None:
        g = geometry
        self.geometry = g
        self.u = g.base_axes
        self.w0 = g.intermediate_axes_home
        self.v0 = g.platform_axes
        self.cos_a2 = np.cos(g.alpha2)
        self.offsets = g.joint_offsets
        self.ee_offset = zxz_to_matrix(g.ee_offset_zxz)
        self._mode_lookup = {tuple(int(s) for s in row): k + 1 for k, row in enumerate(g.mode_signs)}
        # Terms of w_i(theta) = w0 cos + (u x w0) sin + u (u.w0)(1 - cos), per leg.
        self.uxw0 = np.cross(self.u, self.w0)
        self.uw0 = np.sum(self.u * self.w0, axis=1)

    # ----- joint-side geometry -------------------------------------------------------
    def model_angles(self, q: np.ndarray) -> np.ndarray:
        return np.asarray(q, dtype=float) - self.offsets

    def intermediate_axes(self, q: np.ndarray) -> np.ndarray:
        """w_i(Q), shape (N, 3 legs, 3)."""
        th = self.model_angles(q)[..., None]
        c, s = np.cos(th), np.sin(th)
        return self.w0 * c + self.uxw0 * s + self.u * self.uw0[:, None] * (1 - c)

    def platform_axes(self, r: np.ndarray) -> np.ndarray:
        """v_i = R v0_i, shape (N, 3 legs, 3)."""
        return np.einsum("nij,kj->nki", r, self.v0)

    def wrap_joints(self, model_angle: np.ndarray) -> np.ndarray:
        """Model angles -> continuous joint readings inside offset +/- 180 deg."""
        return self.offsets + wrap_pi(model_angle)

    # ----- poses ----------------------------------------------------------------------
    def ee_rotation(self, r: np.ndarray) -> np.ndarray:
        return r @ self.ee_offset

    def pose(self, r: np.ndarray) -> np.ndarray:
        """ZXZ pose P of the end effector for platform rotations r."""
        return matrix_to_zxz(self.ee_rotation(r))

    def platform_from_pose(self, p: np.ndarray) -> np.ndarray:
        return zxz_to_matrix(p) @ self.ee_offset.T

    def relative_pose(self, p: np.ndarray) -> np.ndarray:
        """P_r = P - C with the angles wrapped to (-pi, pi] (the paper's relative pose)."""
        return wrap_pi(np.asarray(p) - self.geometry.workspace_centre)

    # ----- inverse kinematics ---------------------------------------------------------
    def ik_platform(self, r: np.ndarray) -> np.ndarray:
        """All 8 working-mode solutions for platform rotations r: Q of shape (N, 8, 3), NaN where none."""
        v = self.platform_axes(r)  # (N, 3, 3)
        uv = np.einsum("kj,nkj->nk", self.u, v)
        pc = np.einsum("kj,nkj->nk", self.w0, v) - self.uw0 * uv
        sc = np.einsum("kj,nkj->nk", self.uxw0, v)
        t = self.cos_a2 - self.uw0 * uv
        rho = np.hypot(pc, sc)
        with np.errstate(invalid="ignore", divide="ignore"):
            ratio = t / rho
        half = np.arccos(np.where(np.abs(ratio) <= 1.0, ratio, np.nan))
        phi0 = np.arctan2(sc, pc)
        signs = self.geometry.mode_signs  # (8, 3)
        # Branch sign s = sign(B_ii) corresponds to theta = phi0 - s * acos(t / rho).
        theta = phi0[:, None, :] - signs[None, :, :] * half[:, None, :]
        return self.wrap_joints(theta)

    def ik(self, p: np.ndarray) -> np.ndarray:
        """IK from ZXZ poses p (N, 3): Q for the 8 modes, (N, 8, 3)."""
        return self.ik_platform(self.platform_from_pose(p))

    # ----- constraint, Jacobian, dexterity --------------------------------------------
    def constraint(self, q: np.ndarray, r: np.ndarray) -> np.ndarray:
        """Loop-closure residual w_i . v_i - cos(alpha2_i), (N, 3)."""
        return np.sum(self.intermediate_axes(q) * self.platform_axes(r), axis=-1) - self.cos_a2

    def jacobian_terms(self, q: np.ndarray, r: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """A (N, 3, 3) with rows (w_i x v_i) and the diagonal of B, (N, 3): A omega = B Qdot."""
        w = self.intermediate_axes(q)
        v = self.platform_axes(r)
        a = cross(w, v)
        b = np.sum(cross(np.broadcast_to(self.u, w.shape), w) * v, axis=-1)
        return a, b

    def jacobian(self, q: np.ndarray, r: np.ndarray) -> np.ndarray:
        """J = A^-1 B (angular velocity of the platform per joint rate). NaN where A is singular."""
        a, b = self.jacobian_terms(q, r)
        det = np.linalg.det(a)
        ok = np.abs(det) > 1e-12
        j = np.full(a.shape, np.nan)
        if np.any(ok):
            j[ok] = np.linalg.solve(a[ok], b[ok][:, :, None] * np.eye(3))
        return j

    def dexterity(self, q: np.ndarray, r: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(eta, sigma_max(J), diag(B)) from one Jacobian evaluation.

        eta = 1/cond_2(J) (paper eq. 1), 0 at either kind of singularity; sigma_max is inf
        where A is singular. A serial singularity (some B_ii = 0) makes J rank-deficient:
        eta = 0 there, even where A is degenerate too and the quotient would be arbitrary."""
        a, b = self.jacobian_terms(q, r)
        det = np.linalg.det(a)
        eta = np.zeros(a.shape[0])
        smax = np.full(a.shape[0], np.inf)
        ok = (np.abs(det) > 1e-12) & np.all(np.abs(b) > 1e-9, axis=-1)
        if np.any(ok):
            j = np.linalg.solve(a[ok], b[ok][:, :, None] * np.eye(3))
            sv = np.linalg.svd(j, compute_uv=False)
            with np.errstate(invalid="ignore", divide="ignore"):
                e = sv[:, -1] / sv[:, 0]
            eta[ok] = np.nan_to_num(e, nan=0.0)
            smax[ok] = sv[:, 0]
        return eta, smax, b

    def eta(self, q: np.ndarray, r: np.ndarray) -> np.ndarray:
        """Dexterity eta = 1/cond_2(J) (paper eq. 1); 0 at either kind of singularity."""
        return self.dexterity(q, r)[0]

    def modes(self, q: np.ndarray, r: np.ndarray, tol: float = 1e-9) -> np.ndarray:
        """Working-mode number per configuration (0 on a serial singularity)."""
        _, b = self.jacobian_terms(q, r)
        sign = np.sign(b).astype(int)
        sign[np.abs(b) < tol] = 0
        return np.array([self._mode_lookup.get(tuple(s), 0) for s in sign.tolist()], dtype=int)

    def mode_sign_mask(self, q: np.ndarray, r: np.ndarray, mode: int) -> np.ndarray:
        """Vectorised `modes(...) == mode` for one mode."""
        _, b = self.jacobian_terms(q, r)
        want = self.geometry.mode_signs[mode - 1]
        return np.all(np.sign(b) == want, axis=-1)

    # ----- forward kinematics ---------------------------------------------------------
    def fk_newton(
        self, q: np.ndarray, r_seed: np.ndarray, iters: int = 8, tol: float = 1e-11
    ) -> tuple[np.ndarray, np.ndarray]:
        """Refine platform rotations satisfying the loop closure for q, from seeds.

        Newton on R <- exp(delta) R with the constraint Jacobian rows (v_i x w_i). Returns
        (R, converged). Seeds decide the assembly branch, which is what continuation needs.
        """
        q = np.atleast_2d(np.asarray(q, dtype=float))
        r = np.array(r_seed, dtype=float, copy=True).reshape(-1, 3, 3)
        w = self.intermediate_axes(q)
        for _ in range(iters):
            v = self.platform_axes(r)
            f = np.sum(w * v, axis=-1) - self.cos_a2
            if np.all(np.abs(f) < tol):
                break
            jac = cross(v, w)
            det = np.linalg.det(jac)
            good = np.abs(det) > 1e-12
            delta = np.zeros_like(f)
            if np.any(good):
                delta[good] = np.linalg.solve(jac[good], -f[good][:, :, None])[..., 0]
            step = np.linalg.norm(delta, axis=-1)
            delta *= np.minimum(1.0, 0.5 / np.maximum(step, 1e-300))[:, None]
            r = rotvec_to_matrix(delta) @ r
        # Updates are exact rotations (exp map), so R stays orthonormal to rounding.
        f = np.sum(w * self.platform_axes(r), axis=-1) - self.cos_a2
        return r, np.all(np.abs(f) < 1e-9, axis=-1)

    def base_platform_axis_c(self, q: np.ndarray) -> np.ndarray:
        """v_C when theta_2C is at its model zero: Rot(u_C, theta_1C) v0_C."""
        th = self.model_angles(q)[..., LEG_C]
        return rotate_about(self.u[LEG_C], th, self.v0[LEG_C])

    def theta2c(self, q: np.ndarray, r: np.ndarray) -> np.ndarray:
        """Passive angle theta_2C (reading, rad) from a configuration."""
        w_c = self.intermediate_axes(q)[:, LEG_C]
        vb = self.base_platform_axis_c(q)
        vc = self.platform_axes(r)[:, LEG_C]
        ang = np.arctan2(np.sum(np.cross(vb, vc) * w_c, axis=-1), np.sum(vb * vc, axis=-1))
        return self.geometry.theta2c_offset + wrap_pi(ang)

    def fk_theta2c(self, q: np.ndarray, theta2c: np.ndarray, mode: int | None = None) -> tuple[np.ndarray, np.ndarray]:
        """FK from Q~ = (Q, theta_2C) in a working mode (default: the operating mode).

        theta_2C fixes v_C; legs A and B then fix the rotation lambda about v_C, solved in
        the least-squares sense because measured readings never close the loop exactly.
        With orthogonal platform axes, lambda + pi closes both loops as well (v_A, v_B flip:
        the other elbow branch of legs A and B), so the working mode picks the solution.
        Returns (R, residual).
        """
        mode = self.geometry.operating_mode if mode is None else mode
        q = np.atleast_2d(np.asarray(q, dtype=float))
        t2 = np.atleast_1d(np.asarray(theta2c, dtype=float)) - self.geometry.theta2c_offset
        w = self.intermediate_axes(q)
        vc = rotate_about(w[:, LEG_C], t2, self.base_platform_axis_c(q))
        r0 = _align(self.v0[LEG_C], vc)  # maps v0_C onto vc
        x = np.einsum("nij,kj->nki", r0, self.v0)  # R0 v0_k
        n = vc[:, None, :]
        nx = np.sum(n * x, axis=-1)
        nw = np.sum(n * w, axis=-1)
        a = np.sum(w * x, axis=-1) - nx * nw
        b = np.sum(w * np.cross(n, x), axis=-1)
        c = nx * nw - self.cos_a2
        # Equation per leg k in (A, B): a cos(l) + b sin(l) + c = 0.
        rho = np.hypot(a, b)
        with np.errstate(invalid="ignore", divide="ignore"):
            half = np.arccos(np.clip(-c / rho, -1.0, 1.0))
        phi = np.arctan2(b, a)
        cands = np.concatenate([phi[:, :2] + half[:, :2], phi[:, :2] - half[:, :2]], axis=1)  # (N, 4)

        def residual(lmb: np.ndarray) -> np.ndarray:
            return a[:, None, :2] * np.cos(lmb)[..., None] + b[:, None, :2] * np.sin(lmb)[..., None] + c[:, None, :2]

        score = np.sum(residual(cands) ** 2, axis=-1)
        nn = len(q)
        r_c = rotate_matrix_about(np.repeat(vc, 4, axis=0), cands.reshape(-1)) @ np.repeat(r0, 4, axis=0)
        in_mode = self.mode_sign_mask(np.repeat(q, 4, axis=0), r_c, mode).reshape(nn, 4)
        score = score + np.where(in_mode, 0.0, 1.0)
        lam = cands[np.arange(nn), np.argmin(score, axis=1)]
        for _ in range(6):  # Gauss-Newton on the two equations
            f = residual(lam[:, None])[:, 0]
            df = -a[:, :2] * np.sin(lam)[:, None] + b[:, :2] * np.cos(lam)[:, None]
            denom = np.sum(df * df, axis=1)
            lam = lam - np.sum(df * f, axis=1) / np.where(denom > 1e-15, denom, 1.0)
        r = rotate_matrix_about(vc, lam) @ r0
        resid = np.abs(self.constraint(q, r)).max(axis=-1)
        return r, resid

    def fk_all(self, q: np.ndarray, samples: int = 360) -> list[FkSolution]:
        """Every assembly of the platform for one joint reading q (3,), by a theta_2C sweep."""
        q = np.asarray(q, dtype=float).reshape(1, 3)
        t2 = self.geometry.theta2c_offset + np.linspace(-np.pi, np.pi, samples, endpoint=False)
        qq = np.repeat(q, samples, axis=0)
        w = self.intermediate_axes(qq)
        vc = rotate_about(w[:, LEG_C], t2 - self.geometry.theta2c_offset, self.base_platform_axis_c(qq))
        r0 = _align(self.v0[LEG_C], vc)
        x = np.einsum("nij,kj->nki", r0, self.v0)
        n = vc[:, None, :]
        nx = np.sum(n * x, axis=-1)
        nw = np.sum(n * w, axis=-1)
        a = np.sum(w * x, axis=-1) - nx * nw
        b = np.sum(w * np.cross(n, x), axis=-1)
        c = nx * nw - self.cos_a2
        seeds = []
        # Solve the rotation about v_C from one leg, watch the other's residual change sign.
        # Both ways round: in the orthogonal layout one leg's equation degenerates at home.
        for solve, watch in ((0, 1), (1, 0)):
            rho = np.hypot(a[:, solve], b[:, solve])
            with np.errstate(invalid="ignore", divide="ignore"):
                half = np.arccos(-c[:, solve] / rho)  # NaN where that leg cannot close
            phi = np.arctan2(b[:, solve], a[:, solve])
            for sgn in (1.0, -1.0):
                lam = phi + sgn * half
                f_w = a[:, watch] * np.cos(lam) + b[:, watch] * np.sin(lam) + c[:, watch]
                nxt, prv = np.roll(f_w, -1), np.roll(f_w, 1)
                finite = np.isfinite(f_w) & np.isfinite(nxt) & np.isfinite(prv)
                cross = finite & (f_w * nxt <= 0.0)
                # Tangent roots do not change sign: seed from small local minima of |f| too.
                dip = finite & (np.abs(f_w) <= np.abs(nxt)) & (np.abs(f_w) <= np.abs(prv)) & (np.abs(f_w) < 0.05)
                for k in np.flatnonzero(cross | dip):
                    seeds.append(rotate_matrix_about(vc[k : k + 1], lam[k : k + 1])[0] @ r0[k])
        if not seeds:
            return []
        seeds_arr = np.array(seeds)
        r, ok = self.fk_newton(np.repeat(q, len(seeds_arr), axis=0), seeds_arr, iters=20)
        sols: list[np.ndarray] = []
        for rk in r[ok]:
            if all(rotation_angle(rk @ s.T) > 1e-6 for s in sols):
                sols.append(rk)
        if not sols:
            return []
        rs = np.array(sols)
        qq = np.repeat(q, len(rs), axis=0)
        modes = self.modes(qq, rs)
        etas = self.eta(qq, rs)
        return [FkSolution(rs[k], int(modes[k]), float(etas[k])) for k in range(len(rs))]

    def fk_mode(self, q: np.ndarray, mode: int) -> FkSolution | None:
        """FK from Q alone in the requested working mode.

        Where several assemblies share the mode, the one nearest the isotropic home (the
        assembly the device is built in) is returned.
        """
        sols = [s for s in self.fk_all(q) if s.mode == mode]
        if not sols:
            return None
        return min(sols, key=lambda s: float(rotation_angle(s.rotation)))


def _align(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Minimal rotations taking unit vector a (3,) onto each unit vector of b (N, 3)."""
    b = np.atleast_2d(b)
    axis = np.cross(a, b)
    s = np.linalg.norm(axis, axis=-1)
    c = b @ a
    ang = np.arctan2(s, c)
    # Antiparallel: any perpendicular axis works.
    perp = np.cross(a, np.array([1.0, 0.0, 0.0]))
    if np.linalg.norm(perp) < 1e-6:
        perp = np.cross(a, np.array([0.0, 1.0, 0.0]))
    perp = perp / np.linalg.norm(perp)
    safe = s > 1e-12
    axis = np.where(safe[:, None], axis / np.where(safe, s, 1.0)[:, None], perp)
    return rotvec_to_matrix(axis * ang[:, None])


def rotate_matrix_about(axis: np.ndarray, angle: np.ndarray) -> np.ndarray:
    """Rotation matrices about unit axes (N, 3) by angles (N,)."""
    return rotvec_to_matrix(np.asarray(axis) * np.asarray(angle)[:, None])
