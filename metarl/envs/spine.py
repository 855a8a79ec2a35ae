"""The lumbar spine: MyoTorso (myo-sim), its 3 virtual DoF and its muscles' torques on them.

MyoTorso is the MuJoCo conversion of the OpenSim "Constrained Lumbar Spine model - 210": 18
joints, of which the 12 intervertebral rotations (L1/L2 ... L4/L5 flexion-extension, lateral
bending, axial rotation) and an abdominal one are tied by linear joint equalities to 3 virtual
DoF, ``flex_extension``, ``lat_bending`` and ``axial_rotation`` — the paper's 3-DoF trunk — and
two abdominal joints are locked. Negative ``flex_extension`` is forward flexion (its range is
-77 ... +43 deg; the rectus abdominis pulls it negative: tested).

Muscles: ``paper162`` (default) is the paper's set, RA 2, EO 12, IO 12, IL 24, LT 52
(LTpT 42 + LTpL 10), QL 36 and MF 24, without the psoas (Ps 22). MyoTorso has 50 multifidus
fascicles (per side and level m1..m5: superficial s, three tendinous t.1-t.3, laminar); the
paper keeps 24 without saying which, and we keep, per side, the 12 of largest extension
capacity F0 |r_FE| (peak force times the moment arm on flex_extension at the neutral posture;
mirrored, so the set is symmetric): that drops the laminar fascicles, most of level m5 and the
weakest superficial ones. ``all210`` keeps every muscle. Unselected muscles stay in the model,
unactivated (their passive forces still act).

The torques of the selected muscles on the virtual DoF are affine in the activations a:
tau = A a + b, A = J^T R^T diag(gain), b = J^T R^T bias (all muscles' passive forces), with R
MuJoCo's actuator moment arms, J = dq/dq_virtual (the equality couplings) and gain, bias the
force-length-velocity gain and passive force of MuJoCo's muscle model at the current state —
obtained from MuJoCo itself (the actuator forces at activation 0 and 1), so the torque model is
exactly MuJoCo's (tested against MuJoCo's qfrc_actuator).
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import mujoco
import numpy as np
from numba import njit

SPINE_DOFS = ("flex_extension", "lat_bending", "axial_rotation")
MUSCLE_SETS = ("paper162", "all210")
PAPER_GROUPS = ("rect_abd", "EO", "IO", "IL", "LTpT", "LTpL", "QL", "MF")
MF_KEPT_PER_SIDE = 12


@dataclass
class SpineModelConfig:
    """Which MyoTorso model to build."""

    muscles: str = "paper162"
    """paper162 (the paper's 162 fibres) or all210"""
    activation_dynamics: bool = False
    """keep MuJoCo's first-order activation dynamics (the action is then the excitation); off:
    the action is the activation itself"""

    def __post_init__(self):
        if self.muscles not in MUSCLE_SETS:
            raise ValueError(f"unknown muscle set {self.muscles!r} (muscles); choose one of {MUSCLE_SETS}")


def muscle_group(name: str) -> str:
    """'MF_m2t.3_r' -> 'MF', 'rect_abd_l' -> 'rect_abd', 'LTpT_T12_r' -> 'LTpT'."""
    if name.startswith("rect_abd"):
        return "rect_abd"
    return re.split(r"[_\d]", name)[0]


def build_spine_model(cfg: SpineModelConfig) -> mujoco.MjModel:
    """The compiled MyoTorso (a fresh MjModel each call: uncertainty sampling edits it)."""
    from myo_sim.build.compose import build_spec

    spec = build_spec("myotorso")
    if not cfg.activation_dynamics:
        for act in spec.actuators:
            act.dyntype = mujoco.mjtDyn.mjDYN_NONE
            act.actdim = 0
    return spec.compile()


def virtual_jacobian(model: mujoco.MjModel) -> np.ndarray:
    """J = dq / dq_virtual (nv, 3) from the joint equalities (linear couplings q_j = c_j q_v)."""
    virt = [int(model.joint(name).dofadr[0]) for name in SPINE_DOFS]
    J = np.zeros((model.nv, 3))
    for v, dof in enumerate(virt):
        J[dof, v] = 1.0
    for i in range(model.neq):
        if model.eq_type[i] != mujoco.mjtEq.mjEQ_JOINT or model.eq_obj2id[i] < 0:
            continue  # a locked joint: no motion
        poly = model.eq_data[i][:5]
        if abs(poly[0]) > 1e-12 or np.abs(poly[2:]).max() > 1e-12:
            raise ValueError(
                f"joint equality {model.eq(i).name!r} is not linear through 0 ({poly}); J would depend on q"
            )
        dof, source = int(model.jnt_dofadr[model.eq_obj1id[i]]), int(model.jnt_dofadr[model.eq_obj2id[i]])
        if source not in virt:
            raise ValueError(f"joint equality {model.eq(i).name!r} couples to a joint that is not a virtual DoF")
        J[dof, virt.index(source)] = float(poly[1])
    return J


def select_muscles(model: mujoco.MjModel, muscle_set: str) -> np.ndarray:
    """Indices of the actuators of the set (sorted)."""
    if muscle_set not in MUSCLE_SETS:
        raise ValueError(f"unknown muscle set {muscle_set!r}; choose one of {MUSCLE_SETS}")
    names = [model.actuator(i).name for i in range(model.nu)]
    if muscle_set == "all210":
        return np.arange(model.nu)
    keep = [i for i, n in enumerate(names) if muscle_group(n) in PAPER_GROUPS and muscle_group(n) != "MF"]
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)  # the neutral posture
    r_fe = moment_arms(model, data) @ virtual_jacobian(model)[:, 0]
    capacity = model.actuator_gainprm[:, 2] * np.abs(r_fe)
    right = [i for i, n in enumerate(names) if muscle_group(n) == "MF" and n.endswith("_r")]
    best = sorted(right, key=lambda i: -capacity[i])[:MF_KEPT_PER_SIDE]
    for i in best:
        keep += [i, names.index(names[i][:-2] + "_l")]
    return np.array(sorted(keep))


def moment_arms(model: mujoco.MjModel, data: mujoco.MjData) -> np.ndarray:
    """MuJoCo's actuator moment arms R (nu, nv) at the state of ``data`` (after mj_forward)."""
    R = np.zeros((model.nu, model.nv))
    mujoco.mju_sparse2dense(R, data.actuator_moment, data.moment_rownnz, data.moment_rowadr, data.moment_colind)
    return R


def muscle_torque_model(
    model: mujoco.MjModel,
    data: mujoco.MjData,
    muscles: np.ndarray,
    J: np.ndarray,
    restore: bool = True,
    out: tuple[np.ndarray, np.ndarray] | None = None,
    coupling: tuple[np.ndarray, np.ndarray] | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """(A (3, m), b (3,)): the virtual-DoF torques tau = A a + b of the selected muscles'
    activations a, every other muscle at zero activation, at the state of ``data`` (its
    positions and velocities must be current: after mj_forward or mj_step1). ``restore=False``
    leaves ``data.ctrl`` at 1 on the selected muscles and 0 elsewhere (for a caller that writes
    the controls next); otherwise ``data`` is left as it was. ``muscles``: sorted actuator indices
    (as :func:`select_muscles` gives them); ``out`` = arrays to write A, b into; ``coupling`` =
    :func:`joint_coupling` of J, for a caller that evaluates the model every step."""
    if model.na:
        raise ValueError("the torque model needs activation_dynamics=False (force = gain * ctrl + bias)")
    ctrl = data.ctrl.copy() if restore else None
    data.ctrl[:] = 0.0
    mujoco.mj_fwdActuation(model, data)
    bias = data.actuator_force.copy()
    data.ctrl[muscles] = 1.0
    mujoco.mj_fwdActuation(model, data)
    full = data.actuator_force  # gain + bias on the selected muscles, bias elsewhere
    A, b = out if out is not None else (np.empty((J.shape[1], len(muscles))), np.empty(J.shape[1]))
    column, weight = coupling if coupling is not None else joint_coupling(J)
    _project_moments(
        data.actuator_moment,
        data.moment_rownnz,
        data.moment_rowadr,
        data.moment_colind,
        column,
        weight,
        np.asarray(muscles),
        full,
        bias,
        A,
        b,
    )
    if restore:
        data.ctrl[:] = ctrl
        mujoco.mj_fwdActuation(model, data)
    return A, b


def joint_coupling(J: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """J (nv, d) as (the virtual DoF of each joint, -1 for none; its coefficient): every joint is
    coupled to at most one virtual DoF, as :func:`virtual_jacobian` builds J (checked)."""
    nonzero = J != 0
    if (nonzero.sum(1) > 1).any():
        raise ValueError("the torque model needs every joint coupled to at most one virtual DoF")
    column = np.where(nonzero.any(1), nonzero.argmax(1), -1).astype(np.int64)
    weight = np.where(column >= 0, J[np.arange(J.shape[0]), np.maximum(column, 0)], 0.0)
    return column, weight


@njit(cache=True)
def _project_moments(moment, rownnz, rowadr, colind, column, weight, muscles, full, bias, A, b):
    """A = (R J)[muscles]^T diag(full - bias), b = (R J)^T bias from MuJoCo's sparse moment arms
    R (nu, nv); J given by each joint's virtual DoF ``column`` (-1: none) and ``weight``."""
    d = A.shape[0]
    b[:] = 0.0
    rj = np.empty(d)
    p = 0
    for r in range(rownnz.shape[0]):
        rj[:] = 0.0
        for k in range(rowadr[r], rowadr[r] + rownnz[r]):
            c = column[colind[k]]
            if c >= 0:
                rj[c] += moment[k] * weight[colind[k]]
        for i in range(d):
            b[i] += rj[i] * bias[r]
        if p < muscles.shape[0] and muscles[p] == r:  # muscles is sorted
            g = full[r] - bias[r]
            for i in range(d):
                A[i, p] = rj[i] * g
            p += 1
