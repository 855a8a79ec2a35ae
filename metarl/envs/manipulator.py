"""The 2-DoF planar manipulator of the paper (eq5.1111, Tables 1-2), after Lewis et al. 2003.

Links of lengths l1, l2 and masses m1, m2 moving in a vertical plane; the joint angles x_1, x_2
are measured from the horizontal (x_1) and from link 1 (x_2), positive upwards. The paper's arm
has point masses at the link ends (``com1 = com2 = 1``, ``gyr1 = gyr2 = 0``, the defaults), so
gravity enters as eta4 eta1 cos(x1) + eta3 eta4 cos(x1 + x2) with eta1 = (m1 + m2) l1^2,
eta2 = m2 l2^2, eta3 = m2 l1 l2, eta4 = g / l1.

Rigid links in general (the standard arms of ``metarl/conf/plant``): link i's centre of mass at com_i l_i from its joint
and its inertia about it m_i (gyr_i l_i)^2 (radius of gyration gyr_i l_i), the same equation with eta1 = (m1 (com1^2 +
gyr1^2) + m2) l1^2, eta2 = m2 (com2^2 + gyr2^2) l2^2, eta3 = m2 com2 l1 l2, and the gravity coefficients (m1 com1 + m2)
l1 g of cos(x1) and m2 com2 l2 g of cos(x1 + x2) (Spong, Hutchinson & Vidyasagar 2006, sec. 7.4, with lc_i = com_i l_i,
I_i = m_i (gyr_i l_i)^2). For the paper's arm these are eq5.1111's constants, to the bit.
"""

from __future__ import annotations

import math

import torch
from numba import cfunc

from metarl.envs.compiled_step import _coulomb
from metarl.envs.friction import coulomb_term
from metarl.envs.plant import (
    ACCEL_JACOBIAN_SIGNATURE,
    ACCEL_SIGNATURE,
    KERNEL_PARAMS_JACOBIAN_SIGNATURE,
    KERNEL_PARAMS_SIGNATURE,
    MOMENTUM_REGRESSOR_SIGNATURE,
    REGRESSOR_SIGNATURE,
    REMAINDER_REGRESSOR_SIGNATURE,
    EulerLagrangePlant,
)

TABLE_2 = {"m1": 7.0, "m2": 4.0, "l1": 0.5, "l2": 0.5, "fs1": 0.8, "fs2": 0.8, "fv1": 4.0, "fv2": 4.0, "g": 9.8}
POINT_MASSES_AT_ENDS = {"com1": 1.0, "com2": 1.0, "gyr1": 0.0, "gyr2": 0.0}  # the paper's links (Table 1's figure)


@cfunc(ACCEL_SIGNATURE, cache=True)
def manipulator_accel(q, qd, tau, pp, qdd):
    """Manipulator2DoF.forward_dynamics for one plant, compiled: q_ddot = M^-1 (tau - h), the closed-form
    2x2 inverse. ``pp`` = [fs1, fs2, fv1, fv2, eta1, eta2, eta3, g1, g12] (kernel_params)."""
    eta1, eta2, eta3, g1, g12c = pp[4], pp[5], pp[6], pp[7], pp[8]
    q1, q2, v1, v2 = q[0], q[1], qd[0], qd[1]
    s2 = eta3 * math.sin(q2)
    g12 = g12c * math.cos(q1 + q2)
    r1 = tau[0] - (g1 * math.cos(q1) + g12 - s2 * (2 * v1 + v2) * v2)
    r2 = tau[1] - (s2 * v1 * v1 + g12)
    c2 = math.cos(q2)
    b = eta2 + eta3 * c2
    a = eta1 + b + eta3 * c2
    inv_det = 1.0 / (a * eta2 - b * b)
    qdd[0] = (eta2 * r1 - b * r2) * inv_det
    qdd[1] = (a * r2 - b * r1) * inv_det


@cfunc(ACCEL_JACOBIAN_SIGNATURE, cache=True)
def manipulator_accel_jacobian(q, qd, tau, pp, qdd, jac):
    """:func:`manipulator_accel` and its analytic Jacobian d q_ddot / d [q1, q2, v1, v2, tau1, tau2, pp_0..8]
    (2 x 15, row-major): with M = [[a, b], [b, eta2]] and r = tau - h, M q_ddot = r gives
    d q_ddot / dx = M^-1 (dr/dx - (dM/dx) q_ddot) for each column x."""
    eta1, eta2, eta3, g1, g12c = pp[4], pp[5], pp[6], pp[7], pp[8]
    q1, q2, v1, v2 = q[0], q[1], qd[0], qd[1]
    sq, cq, c1 = math.sin(q2), math.cos(q2), math.cos(q1)
    s12, c12 = math.sin(q1 + q2), math.cos(q1 + q2)
    s2 = eta3 * sq
    r1 = tau[0] - (g1 * c1 + g12c * c12 - s2 * (2 * v1 + v2) * v2)
    r2 = tau[1] - (s2 * v1 * v1 + g12c * c12)
    b = eta2 + eta3 * cq
    a = eta1 + b + eta3 * cq
    inv_det = 1.0 / (a * eta2 - b * b)
    a1 = (eta2 * r1 - b * r2) * inv_det
    a2 = (a * r2 - b * r1) * inv_det
    qdd[0], qdd[1] = a1, a2
    # (dr1/dx - (dM q_ddot)_1, dr2/dx - (dM q_ddot)_2) per column
    v = (
        (g1 * math.sin(q1) + g12c * s12, g12c * s12),  # q1
        (
            g12c * s12 + eta3 * cq * (2 * v1 + v2) * v2 + 2 * eta3 * sq * a1 + eta3 * sq * a2,
            -eta3 * cq * v1 * v1 + g12c * s12 + eta3 * sq * a1,
        ),  # q2: da = -2 eta3 sin, db = -eta3 sin
        (2 * s2 * v2, -2 * s2 * v1),  # v1
        (s2 * (2 * v1 + 2 * v2), 0.0),  # v2
        (1.0, 0.0),
        (0.0, 1.0),  # tau1, tau2
        (0.0, 0.0),
        (0.0, 0.0),
        (0.0, 0.0),
        (0.0, 0.0),  # fs1, fs2, fv1, fv2: friction is the engine's
        (-a1, 0.0),  # eta1: da = 1
        (-(a1 + a2), -(a1 + a2)),  # eta2: da = db = d(M22) = 1
        (sq * (2 * v1 + v2) * v2 - 2 * cq * a1 - cq * a2, -sq * v1 * v1 - cq * a1),  # eta3: da = 2 cos, db = cos
        (-c1, 0.0),  # g1
        (-c12, -c12),
    )  # g12
    for c in range(15):
        x1, x2 = v[c]
        jac[c] = (eta2 * x1 - b * x2) * inv_det
        jac[15 + c] = (a * x2 - b * x1) * inv_det


@cfunc(REGRESSOR_SIGNATURE, cache=True)
def manipulator_regressor(q, qd, v, a, friction, Y):
    """Manipulator2DoF.regressor of one plant, compiled: Y (2 x 9, row-major) with Y pi = M a + C v + G + tau_f(v),
    pi = [fs1, fs2, fv1, fv2, eta1, eta2, eta3, g1, g12]; ``friction`` = (law code, eps, Stribeck ratio, velocity)."""
    law, eps, ratio, vs = int(friction[0]), friction[1], friction[2], friction[3]
    q1, q2, w1, w2, v1, v2, a1, a2 = q[0], q[1], qd[0], qd[1], v[0], v[1], a[0], a[1]
    c2, s2, c1, c12 = math.cos(q2), math.sin(q2), math.cos(q1), math.cos(q1 + q2)
    for i in range(18):
        Y[i] = 0.0
    Y[0], Y[9 + 1] = _coulomb(v1, 1.0, law, eps, ratio, vs), _coulomb(v2, 1.0, law, eps, ratio, vs)
    Y[2], Y[9 + 3] = v1, v2
    Y[4] = a1
    Y[5] = Y[9 + 5] = a1 + a2
    Y[6] = 2 * c2 * a1 + c2 * a2 - s2 * (w2 * v1 + (w1 + w2) * v2)
    Y[9 + 6] = c2 * a1 + s2 * w1 * v1
    Y[7] = c1
    Y[8] = Y[9 + 8] = c12


@cfunc(MOMENTUM_REGRESSOR_SIGNATURE, cache=True)
def manipulator_momentum_regressor(q, qd, Y):
    """Manipulator2DoF.momentum_regressor of one plant: Y_p pi = M(q) q_dot (2 x 9, row-major)."""
    c2, w1, w2 = math.cos(q[1]), qd[0], qd[1]
    for i in range(18):
        Y[i] = 0.0
    Y[4] = w1
    Y[5] = Y[9 + 5] = w1 + w2
    Y[6] = 2 * c2 * w1 + c2 * w2
    Y[9 + 6] = c2 * w1


@cfunc(REMAINDER_REGRESSOR_SIGNATURE, cache=True)
def manipulator_remainder_regressor(q, qd, friction, Y):
    """Manipulator2DoF.remainder_regressor of one plant: Y_r pi = -C^T q_dot + G + tau_f(q_dot) (2 x 9, row-major)."""
    law, eps, ratio, vs = int(friction[0]), friction[1], friction[2], friction[3]
    q1, q2, w1, w2 = q[0], q[1], qd[0], qd[1]
    for i in range(18):
        Y[i] = 0.0
    Y[0], Y[9 + 1] = _coulomb(w1, 1.0, law, eps, ratio, vs), _coulomb(w2, 1.0, law, eps, ratio, vs)
    Y[2], Y[9 + 3] = w1, w2
    Y[9 + 6] = math.sin(q2) * w1 * (w1 + w2)
    Y[7] = math.cos(q1)
    Y[8] = Y[9 + 8] = math.cos(q1 + q2)


@cfunc(KERNEL_PARAMS_SIGNATURE, cache=True)
def manipulator_kernel_params(params, pp):
    """One kernel_params row [fs1, fs2, fv1, fv2, eta1, eta2, eta3, g1, g12] of :meth:`Manipulator2DoF.prepare`'s
    constants, in its order of operations."""
    m1, m2, l1, l2, g, com1, com2, gyr1, gyr2 = (
        params[0],
        params[1],
        params[2],
        params[3],
        params[8],
        params[9],
        params[10],
        params[11],
        params[12],
    )
    for j in range(4):  # fs1, fs2, fv1, fv2 are params 4..7
        pp[j] = params[4 + j]
    eta3 = m2 * l1 * l2 * com2
    pp[4] = (m1 * (com1 * com1 + gyr1 * gyr1) + m2) * (l1 * l1)
    pp[5] = m2 * (com2 * com2 + gyr2 * gyr2) * (l2 * l2)
    pp[6] = eta3
    eta4 = g / l1
    pp[7] = eta4 * ((m1 * com1 + m2) * (l1 * l1))
    pp[8] = eta3 * eta4


@cfunc(KERNEL_PARAMS_JACOBIAN_SIGNATURE, cache=True)
def manipulator_kernel_params_jacobian(params, dpp):
    """d kernel_params row / d params row (9 x 13, row-major) of :meth:`Manipulator2DoF.prepare`'s constants."""
    m1, m2, l1, l2, g, com1, com2, gyr1, gyr2 = (
        params[0],
        params[1],
        params[2],
        params[3],
        params[8],
        params[9],
        params[10],
        params[11],
        params[12],
    )
    for i in range(9 * 13):
        dpp[i] = 0.0
    for j in range(4):  # fs1, fs2, fv1, fv2 are params 4..7
        dpp[j * 13 + 4 + j] = 1.0
    k1, k2 = com1 * com1 + gyr1 * gyr1, com2 * com2 + gyr2 * gyr2
    r = 4 * 13  # eta1 = (m1 k1 + m2) l1^2
    dpp[r + 0], dpp[r + 1], dpp[r + 2] = k1 * l1 * l1, l1 * l1, 2 * (m1 * k1 + m2) * l1
    dpp[r + 9], dpp[r + 11] = 2 * m1 * com1 * l1 * l1, 2 * m1 * gyr1 * l1 * l1
    r = 5 * 13  # eta2 = m2 k2 l2^2
    dpp[r + 1], dpp[r + 3], dpp[r + 10], dpp[r + 12] = (
        k2 * l2 * l2,
        2 * m2 * k2 * l2,
        2 * m2 * com2 * l2 * l2,
        2 * m2 * gyr2 * l2 * l2,
    )
    r = 6 * 13  # eta3 = m2 l1 l2 com2
    dpp[r + 1], dpp[r + 2], dpp[r + 3], dpp[r + 10] = l1 * l2 * com2, m2 * l2 * com2, m2 * l1 * com2, m2 * l1 * l2
    r = 7 * 13  # g1 = g (m1 com1 + m2) l1
    dpp[r + 0], dpp[r + 1], dpp[r + 2], dpp[r + 8], dpp[r + 9] = (
        g * com1 * l1,
        g * l1,
        g * (m1 * com1 + m2),
        (m1 * com1 + m2) * l1,
        g * m1 * l1,
    )
    r = 8 * 13  # g12 = eta3 g / l1 = g m2 l2 com2
    dpp[r + 1], dpp[r + 3], dpp[r + 8], dpp[r + 10] = g * l2 * com2, g * m2 * com2, m2 * l2 * com2, g * m2 * l2


class Manipulator2DoF(EulerLagrangePlant):
    """eq5.1111: M(x) x_ddot + h(x, x_dot) + d + tau_f = u."""

    name = "manipulator2dof"
    n_dof = 2
    param_names = ("m1", "m2", "l1", "l2", "fs1", "fs2", "fv1", "fv2", "g", "com1", "com2", "gyr1", "gyr2")
    nominal = {**TABLE_2, **POINT_MASSES_AT_ENDS}
    uncertain = ("m1", "m2", "l1", "l2", "fs1", "fs2", "fv1", "fv2")
    positive = ("m1", "m2", "l1", "l2")

    def validate_params(self, params):
        super().validate_params(params)
        p = self.unpack(params)
        for i in (1, 2):
            com, gyr = p[f"com{i}"], p[f"gyr{i}"]
            if not ((com >= 0) & (gyr >= 0) & (com + gyr > 0)).all():
                raise ValueError(
                    f"link {i} needs com{i} >= 0 and gyr{i} >= 0, not both 0 (a link with no inertia about its "
                    f"joint makes M singular), got com{i}={com.tolist()}, gyr{i}={gyr.tolist()}"
                )

    def prepare(self, params):
        # eq5.1111's constants; for rigid links the general ones of the module docstring, written so that
        # com = 1, gyr = 0 gives the paper's to the bit
        p = super().prepare(params)
        p["eta1"] = (p["m1"] * (p["com1"] ** 2 + p["gyr1"] ** 2) + p["m2"]) * p["l1"] ** 2
        p["eta2"] = p["m2"] * (p["com2"] ** 2 + p["gyr2"] ** 2) * p["l2"] ** 2
        p["eta3"] = p["m2"] * p["l1"] * p["l2"] * p["com2"]
        eta4 = p["g"] / p["l1"]
        p["g1"] = eta4 * ((p["m1"] * p["com1"] + p["m2"]) * p["l1"] ** 2)  # gravity coefficient of cos(x1)
        p["g12"] = p["eta3"] * eta4  # gravity coefficient of cos(x1 + x2)
        return p

    compiled_accel = manipulator_accel
    compiled_accel_jacobian = manipulator_accel_jacobian
    compiled_kernel_params = manipulator_kernel_params
    compiled_kernel_params_jacobian = manipulator_kernel_params_jacobian
    compiled_regressor = manipulator_regressor
    compiled_momentum_regressor = manipulator_momentum_regressor
    compiled_remainder_regressor = manipulator_remainder_regressor

    def kernel_constants(self, p):
        return torch.stack([p["eta1"], p["eta2"], p["eta3"], p["g1"], p["g12"]], -1)

    def mass_matrix(self, q, p):
        eta2, eta3 = p["eta2"], p["eta3"]
        c2 = torch.cos(q[..., 1])
        m12 = eta2 + eta3 * c2
        m11 = p["eta1"] + m12 + eta3 * c2
        return torch.stack([torch.stack([m11, m12], -1), torch.stack([m12, eta2.expand_as(m12)], -1)], -2)

    def bias_forces(self, q, qd, p):
        q1, q2 = q.unbind(-1)
        v1, v2 = qd.unbind(-1)
        s2 = p["eta3"] * torch.sin(q2)
        g12 = p["g12"] * torch.cos(q1 + q2)
        h1 = p["g1"] * torch.cos(q1) + g12 - s2 * (2 * v1 + v2) * v2
        h2 = s2 * v1 * v1 + g12
        return torch.stack([h1, h2], -1)

    # the base parameters pi = [fs1, fs2, fv1, fv2, eta1, eta2, eta3, g1, g12] (kernel_params): M = [[eta1 + eta2 + 2
    # eta3 c2,
    # eta2 + eta3 c2], [eta2 + eta3 c2, eta2]], C = eta3 s2 [[-q2_dot, -(q1_dot + q2_dot)], [q1_dot, 0]], G = [g1 c1 +
    # g12 c12, g12 c12]
    def _friction_columns(self, w, Y):
        ones = torch.ones_like(w)
        coulomb = coulomb_term(w, ones, self.friction_cfg)
        for j in range(2):
            Y[..., j, j] = coulomb[..., j]
            Y[..., j, 2 + j] = w[..., j]

    def regressor(self, q, qd, v, a):
        q1, q2 = q.unbind(-1)
        w1, w2 = qd.unbind(-1)
        v1, v2 = v.unbind(-1)
        a1, a2 = a.unbind(-1)
        c2, s2, c1, c12 = torch.cos(q2), torch.sin(q2), torch.cos(q1), torch.cos(q1 + q2)
        Y = q.new_zeros((*q.shape[:-1], 2, 9))
        self._friction_columns(v, Y)
        Y[..., 0, 4] = a1
        Y[..., 0, 5] = Y[..., 1, 5] = a1 + a2
        Y[..., 0, 6] = 2 * c2 * a1 + c2 * a2 - s2 * (w2 * v1 + (w1 + w2) * v2)
        Y[..., 1, 6] = c2 * a1 + s2 * w1 * v1
        Y[..., 0, 7] = c1
        Y[..., 0, 8] = Y[..., 1, 8] = c12
        return Y

    def momentum_regressor(self, q, qd):
        c2 = torch.cos(q[..., 1])
        w1, w2 = qd.unbind(-1)
        Y = q.new_zeros((*q.shape[:-1], 2, 9))
        Y[..., 0, 4] = w1
        Y[..., 0, 5] = Y[..., 1, 5] = w1 + w2
        Y[..., 0, 6] = 2 * c2 * w1 + c2 * w2
        Y[..., 1, 6] = c2 * w1
        return Y

    def remainder_regressor(self, q, qd):
        q1, q2 = q.unbind(-1)
        w1, w2 = qd.unbind(-1)
        Y = q.new_zeros((*q.shape[:-1], 2, 9))
        self._friction_columns(qd, Y)
        Y[..., 1, 6] = torch.sin(q2) * w1 * (w1 + w2)  # -C^T q_dot
        Y[..., 0, 7] = torch.cos(q1)
        Y[..., 0, 8] = Y[..., 1, 8] = torch.cos(q1 + q2)
        return Y

    def forward_dynamics(self, q, qd, u, p, disturbance=None):
        # the closed-form 2x2 inverse: several times faster than linalg.solve for small batches
        rhs = u - self.bias_forces(q, qd, p) - self.friction(qd, p)
        if disturbance is not None:
            rhs = rhs - disturbance
        eta2, eta3 = p["eta2"], p["eta3"]
        c2 = torch.cos(q[..., 1])
        b = eta2 + eta3 * c2
        a = p["eta1"] + b + eta3 * c2
        r1, r2 = rhs.unbind(-1)
        inv_det = 1.0 / (a * eta2 - b * b)
        return torch.stack([(eta2 * r1 - b * r2) * inv_det, (a * r2 - b * r1) * inv_det], -1)

    def mjcf(self, p):
        """Each link's mass at its centre of mass com_i l_i along it, its inertia m_i (gyr_i l_i)^2 (tiny for the
        paper's point masses), hinges about -y so that the arm moves in the vertical x-z plane with positive
        angles upwards; viscous friction is the joint damping (explicit: Euler with eulerdamp disabled),
        Coulomb friction is applied by the backend as a generalised force."""
        l1, l2, m1, m2 = p["l1"], p["l2"], p["m1"], p["m2"]
        c1, c2 = p["com1"] * l1, p["com2"] * l2
        tiny = 1e-9
        i1, i2 = max(m1 * (p["gyr1"] * l1) ** 2, tiny), max(m2 * (p["gyr2"] * l2) ** 2, tiny)
        return f"""
<mujoco model="manipulator2dof">
  <compiler angle="radian" inertiafromgeom="false"/>
  <option timestep="0.001" integrator="Euler" gravity="0 0 {-p["g"]!r}">
    <flag eulerdamp="disable" contact="disable"/>
  </option>
  <worldbody>
    <body name="link1">
      <joint name="shoulder" type="hinge" axis="0 -1 0" damping="{p["fv1"]!r}"/>
      <geom name="link1" type="capsule" fromto="0 0 0 {l1!r} 0 0" size="0.02" mass="0" contype="0" conaffinity="0"/>
      <inertial pos="{c1!r} 0 0" mass="{m1!r}" diaginertia="{i1!r} {i1!r} {i1!r}"/>
      <body name="link2" pos="{l1!r} 0 0">
        <joint name="elbow" type="hinge" axis="0 -1 0" damping="{p["fv2"]!r}"/>
        <geom name="link2" type="capsule" fromto="0 0 0 {l2!r} 0 0" size="0.02" mass="0" contype="0" conaffinity="0"/>
        <inertial pos="{c2!r} 0 0" mass="{m2!r}" diaginertia="{i2!r} {i2!r} {i2!r}"/>
        <site name="tip" pos="{l2!r} 0 0"/>
      </body>
    </body>
  </worldbody>
  <actuator>
    <motor name="shoulder" joint="shoulder" gear="1"/>
    <motor name="elbow" joint="elbow" gear="1"/>
  </actuator>
</mujoco>
"""
