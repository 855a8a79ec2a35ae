"""The trunk markers' forward and inverse kinematics on MyoTorso, with pytorch-kinematics.

pytorch-kinematics (0.10) builds a chain from MJCF but rejects bodies with several joints ("composite joints"), and
MyoTorso's lumbar bodies carry three hinges each. MuJoCo composes the joints of a body one after the other in the body's
frame, so the same kinematics is a chain of nested bodies at zero offset, one joint each: :func:`single_joint_mjcf`
rewrites the MJCF that way (the original body keeps its first joint and its inertia; the other joints, each in a nested
body of negligible mass, and everything else the body held move inward), which leaves every frame where it was (tested
against MuJoCo's site positions).

The markers then follow the 3 virtual DoF through the joint couplings q = J q_v, and
:class:`MarkerIK` finds q_v for desired marker positions by damped Gauss-Newton on the
differentiable forward kinematics, batched — how the P2POSC/P2PREG plans turn desired marker
positions (start, final point, obstacle) into joint space.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET

import numpy as np
import torch

MOVABLE = ("joint", "freejoint")


def single_joint_mjcf(xml: str) -> str:
    """The MJCF with every multi-joint body split into nested single-joint bodies."""
    root = ET.fromstring(xml)
    for body in list(root.iter("body")):
        joints = [c for c in body if c.tag in MOVABLE]
        if len(joints) < 2:
            continue
        content = [c for c in body if c.tag not in MOVABLE and c.tag != "inertial"]
        parent = body
        for k, joint in enumerate(joints[1:], start=2):
            body.remove(joint)
            child = ET.SubElement(parent, "body", {"name": f"{body.get('name', 'body')}__joint{k}", "pos": "0 0 0"})
            ET.SubElement(
                child, "inertial", {"pos": "0 0 0", "mass": "1e-6", "diaginertia": "1e-9 1e-9 1e-9"}
            )  # MuJoCo compiles only bodies with mass
            child.append(joint)
            parent = child
        for c in content:  # geoms, sites, child bodies: into the innermost body
            body.remove(c)
            parent.append(c)
    return ET.tostring(root, encoding="unicode")


class MarkerKinematics:
    """Positions (B, k, 3) of the named sites for virtual-DoF angles q_v (B, 3), differentiable."""

    def __init__(self, model_xml: str, J: np.ndarray, joint_names: list[str], sites: list[str], dtype=torch.float64):
        import mujoco
        import pytorch_kinematics as pk
        from pytorch_kinematics import mjcf as pk_mjcf

        # pytorch-kinematics 0.10 keys its joint-type map by mujoco.mjtJoint members, which under
        # mujoco 4 do not compare equal to the np.int32 joint types MjModel returns: add those keys
        for kind, name in ((mujoco.mjtJoint.mjJNT_HINGE, "revolute"), (mujoco.mjtJoint.mjJNT_SLIDE, "prismatic")):
            pk_mjcf.JOINT_TYPE_MAP[np.int32(int(kind))] = name
        self.chain = pk.build_chain_from_mjcf(single_joint_mjcf(model_xml)).to(dtype=dtype)
        names = self.chain.get_joint_parameter_names()
        missing = [n for n in names if n not in joint_names]
        if missing:
            raise ValueError(f"the chain has joints the model does not: {missing[:4]}")
        index = [joint_names.index(n) for n in names]
        self.J = torch.tensor(J[index], dtype=dtype)  # (chain joints, 3): q_chain = J q_v
        self.sites = list(sites)
        self.dtype = dtype

    def __call__(self, q_v: torch.Tensor) -> torch.Tensor:
        fk = self.chain.forward_kinematics(q_v.to(self.dtype) @ self.J.T, frame_indices=None)
        return torch.stack([fk[s].get_matrix()[:, :3, 3] for s in self.sites], 1)


class MarkerIK:
    """q_v (B, 3) whose markers sit at the desired positions (B, k, 3): Levenberg-Marquardt with
    per-plant damping (a step is taken only where it lowers the residual), batched."""

    def __init__(
        self, kinematics: MarkerKinematics, iterations: int = 100, damping: float = 1e-3, tolerance: float = 1e-11
    ):
        if iterations < 1 or not damping > 0 or not tolerance > 0:
            raise ValueError(
                f"marker IK needs iterations >= 1, damping > 0 and tolerance > 0, got {iterations}, {damping}, "
                f"{tolerance}"
            )
        self.fk, self.iterations, self.damping, self.tolerance = kinematics, iterations, damping, tolerance

    def _jacobian(self, q: torch.Tensor) -> torch.Tensor:
        """d markers / d q_v per plant by reverse mode, one output component at a time (the plants
        are independent, so the batch sum's gradient is each plant's own row)."""
        with torch.enable_grad():
            x = q.detach().requires_grad_(True)
            out = self.fk(x).reshape(q.shape[0], -1)
            rows = [torch.autograd.grad(out[:, j].sum(), x, retain_graph=True)[0] for j in range(out.shape[1])]
        return torch.stack(rows, 1)

    def __call__(self, target: torch.Tensor, q0: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """(q_v, residual |markers - target| per plant (B,))."""
        B = target.shape[0]
        q = torch.zeros(B, 3, dtype=self.fk.dtype) if q0 is None else q0.to(self.fk.dtype).clone()
        mu = torch.full((B, 1, 1), self.damping, dtype=q.dtype)
        eye = torch.eye(3, dtype=q.dtype)
        with torch.no_grad():
            r = (self.fk(q) - target).reshape(B, -1)
            cost = (r * r).sum(-1)
            for _ in range(self.iterations):
                if float(r.abs().max()) < self.tolerance:
                    break
                Jq = self._jacobian(q)  # (B, 3k, 3)
                JtJ = Jq.transpose(1, 2) @ Jq
                step = torch.linalg.solve(
                    JtJ + mu * (eye + torch.diag_embed(torch.diagonal(JtJ, dim1=1, dim2=2))),
                    (Jq.transpose(1, 2) @ r.unsqueeze(-1)),
                ).squeeze(-1)
                q_new = q - step
                r_new = (self.fk(q_new) - target).reshape(B, -1)
                cost_new = (r_new * r_new).sum(-1)
                better = cost_new < cost
                q = torch.where(better.unsqueeze(-1), q_new, q)
                r = torch.where(better.unsqueeze(-1), r_new, r)
                cost = torch.where(better, cost_new, cost)
                mu = torch.where(better.view(B, 1, 1), mu / 3, mu * 10)
        return q, r.norm(dim=-1)
