"""The PSM's jaws holding the thread: a constraint made only when the jaws really enclose a link.

The rule (evaluated once per control period by the World, on the measured jaw angle θ):

* **grasp** — when θ falls below ``close_below`` after the jaws were open (above
  ``release_above``: a closing jaw, not a closed one bouncing), every thread link is sampled at five points along
  it; a sample p (in the jaw-pivot frame, DH frame 6: the fingers reach along +y for
  ``jaw_length``, open about z, in the x–y plane) is *enclosed* when it lies

      within the jaw length       0 ≤ p_y ≤ jaw_length,
      across the finger width     |p_z| ≤ finger_half_width + r,
      between the jaw faces       |p_x| ≤ p_y·tan(close_below/2) + r,

  r the thread's radius. The enclosed sample nearest the jaw's mid-plane (smallest |p_x|) picks
  the link that is held: a fixed constraint from the jaw pivot to that link at their relative
  pose of that instant (nothing jumps), its force bounded by the thread's ``grip_force`` (a
  harder pull makes it slip), and the thread is woken.
* **release** — when θ rises above ``release_above`` the constraint is removed.

So the jaws 2–3 mm above the thread (the thread beyond the tips, p_y > jaw_length) or 3 mm
beside it (|p_x| ≫ p_y·tan(θ/2)) miss, and a closed jaw pushed onto the thread does not hold it.
The capture half-width is p_y·tan(close_below/2) + r ≈ 0.8 mm at the tips, in line with paper
002's lateral trial offsets of 1 mm (Alg. 2, l_i = [0, 1, 2, −1, −2] mm).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pybullet as pb
from scipy.spatial.transform import Rotation

from core.geometry.se3 import inv_T, make_T
from core.robots.psm import JAW_LENGTH

#: pybullet link index of the PSM's DH frame 6 (the jaw pivot) in core.sim.arms.SimPSM
JAW_PIVOT_LINK = 5
_SAMPLES = np.linspace(-0.4, 0.4, 5)


@dataclass(frozen=True, kw_only=True)
class GraspRule:
    """Thresholds of the grasp rule (rad, m)."""

    close_below: float = np.radians(8.0)
    release_above: float = np.radians(15.0)
    jaw_length: float = JAW_LENGTH
    finger_half_width: float = 0.0018      # the finger boxes' half extent along z (core.sim.bodies)

    def __post_init__(self) -> None:
        if not 0 < self.close_below < self.release_above:
            raise ValueError("grasp rule: need 0 < close_below < release_above")


@dataclass(frozen=True, kw_only=True)
class GraspEvent:
    t: float
    kind: str                # "grasp" | "miss" | "release"
    link: int | None         # the thread link held (grasp, release)
    detail: str


class JawGrasp:
    """Applies :class:`GraspRule` between one PSM and one thread (see module docstring)."""

    def __init__(self, client: int, psm, thread, rule: GraspRule | None = None):
        self._c = client
        self.psm = psm
        self.thread = thread
        self.rule = rule or GraspRule()
        self.held_link: int | None = None
        self._cid: int | None = None
        self._armed = float(psm.jaw.measured_jp()) >= self.rule.close_below
        self.events: list[GraspEvent] = []

    @property
    def holding(self) -> bool:
        return self.held_link is not None

    def T_world_pivot(self) -> np.ndarray:
        ls = pb.getLinkState(self.psm.uid, JAW_PIVOT_LINK, computeForwardKinematics=True, physicsClientId=self._c)
        return make_T(Rotation.from_quat(ls[5]).as_matrix(), ls[4])

    def enclosed(self, angle: float | None = None) -> list[tuple[int, float]]:
        """(link, |p_x|) of every thread link with a sample enclosed by the jaws at ``angle``
        (default: the measured jaw angle), nearest the mid-plane first."""
        r = self.rule
        angle = float(self.psm.jaw.measured_jp()) if angle is None else float(angle)
        rad = self.thread.radius
        T = inv_T(self.T_world_pivot())
        out = []
        seg = self.thread.link_length
        for k, L in enumerate(self.thread.link_poses()):
            p = (L[:3, 3][None] + _SAMPLES[:, None] * seg * L[:3, 2][None]) @ T[:3, :3].T + T[:3, 3]
            ok = ((p[:, 1] >= 0) & (p[:, 1] <= r.jaw_length) & (np.abs(p[:, 2]) <= r.finger_half_width + rad)
                  & (np.abs(p[:, 0]) <= p[:, 1] * np.tan(max(angle, 0.0) / 2) + rad))
            if ok.any():
                out.append((k, float(np.abs(p[ok, 0]).min())))
        return sorted(out, key=lambda x: x[1])

    def update(self, t: float) -> GraspEvent | None:
        """Once per control period: grasp on closing through the threshold, release on opening."""
        angle = float(self.psm.jaw.measured_jp())
        r = self.rule
        if self._cid is not None:
            if angle > r.release_above:
                self._armed = True
                pb.removeConstraint(self._cid, physicsClientId=self._c)
                ev = GraspEvent(t=t, kind="release", link=self.held_link,
                                detail=f"jaw opened to {np.degrees(angle):.1f}°")
                self._cid, self.held_link = None, None
                self.events.append(ev)
                return ev
            return None
        if angle > r.release_above:
            self._armed = True                 # the jaws are open: the next closing is a grasp attempt
        if not (self._armed and angle < r.close_below):
            return None
        self._armed = False
        inside = self.enclosed(r.close_below)
        if not inside:
            ev = GraspEvent(t=t, kind="miss", link=None, detail="no thread link between the jaws when they closed")
            self.events.append(ev)
            return ev
        k = inside[0][0]
        T_wp = self.T_world_pivot()
        T_wl = self.thread.link_poses()[k]
        T_pl = inv_T(T_wp) @ T_wl
        self._cid = pb.createConstraint(self.psm.uid, JAW_PIVOT_LINK, self.thread.uids[k], -1, pb.JOINT_FIXED,
                                        [0, 0, 0], T_pl[:3, 3].tolist(), [0, 0, 0],
                                        Rotation.from_matrix(T_pl[:3, :3]).as_quat().tolist(), [0, 0, 0, 1],
                                        physicsClientId=self._c)
        pb.changeConstraint(self._cid, maxForce=self.thread.spec.grip_force, physicsClientId=self._c)
        self.thread.wake()
        self.held_link = k
        ev = GraspEvent(t=t, kind="grasp", link=k, detail=f"link {k} between the jaw faces "
                                                           f"({inside[0][1] * 1e3:.2f} mm off the mid-plane)")
        self.events.append(ev)
        return ev


__all__ = ["GraspRule", "GraspEvent", "JawGrasp", "JAW_PIVOT_LINK"]
