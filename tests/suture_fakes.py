"""A small Raven-pair suturing rig for tests (a fake, not a mock: no pybullet, real kinematics).

:class:`FakeSutureRig` has the attributes of the suturing rig contract (``robots`` raven_left /
raven_right, ``camera`` 644×482, ``spec.suture.inserting``, ``control_period``, ``time``, ``step``,
``snapshot``, ``make_renderer``, ``needle_holder``, ``truth``):

- each arm is a :class:`core.robots.raven.RavenArm` behind :class:`core.robots.cable_error.CableDrivenRaven`
  (encoder offsets, cable stretch, backlash, base error: what the encoders read is not where the
  tool is); the base is placed so that the arm's mid pose reaches the tissue;
- the needle (CTX) is attached to a grasper when its jaws close with the slot on the needle
  (within 2 mm), follows the first holder, stays where it is when released (no tissue forces);
- the camera renders a marked tissue phantom (nine red dots, a wound on a crest, viewed at 45°
  along the wound) once, and each frame draws the needle, its yellow tip and both graspers with
  their markers on it (core.sim.needle_images' drawing), then blur and pixel noise.

Test hooks: ``slip()`` drops the needle; ``occluded`` (set of arm names) hides an arm's markers;
``disturb((across, along))`` slides the phantom (m, redrawn with the same seed).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from types import SimpleNamespace

import numpy as np
from scipy.spatial.transform import Rotation

from core.geometry.se3 import inv_T, make_T, transform_points
from core.perception.needle_pose import GrasperGeometry
from core.robots.cable_error import CableDrivenRaven
from core.robots.raven import RavenArm
from core.sim import needle_images as ni
from core.tasks.suturing import R_FLIP, T_E_GR_DEFAULT, T_Gr_NC_at

GEOMETRY = GrasperGeometry()
Q_MID = np.array([0.0, np.radians(90.0), 0.36, 0.0, 0.0, 0.0])


class FakeJaw:
    def __init__(self, arm: "FakeRaven") -> None:
        self.arm = arm

    def measured_jp(self) -> np.ndarray:
        return np.array([self.arm.opening])

    def open(self) -> None:
        self.arm.jaw_open()

    def close(self) -> None:
        self.arm.jaw_close()


class FakeRaven:
    """One cable-driven Raven arm (CRTK names); jaws open/closed instantly, the rig reacts."""

    def __init__(self, name: str, arm: RavenArm, T_C_B_nominal: np.ndarray, rng: np.random.Generator, rig: "FakeSutureRig",
                 q0: np.ndarray) -> None:
        self.name, self.arm, self.rig = name, arm, rig
        self.cable = CableDrivenRaven(arm, T_C_B_nominal, rng, q0=q0)
        self.T_cam_base_estimate = np.asarray(T_C_B_nominal, dtype=float)
        self.T_E_Gr = T_E_GR_DEFAULT
        self.opening = 0.6
        self.jaw = FakeJaw(self)
        self.operating_state, self.fault_reason = "ENABLED", None
        self.servos = 0

    def measured_jp(self) -> np.ndarray:
        return self.cable.measured_jp()

    def setpoint_jp(self) -> np.ndarray:
        return self.cable.measured_jp()

    def measured_cp(self) -> np.ndarray:
        return self.arm.fk(self.cable.measured_jp())

    def servo_jp(self, q) -> np.ndarray:
        if self.operating_state != "ENABLED":
            raise RuntimeError(f"{self.name} is {self.operating_state}")
        self.servos += 1
        return self.cable.command(np.asarray(q, dtype=float))

    def hold(self) -> None:
        """The fake arm reaches each command at once: holding only counts (tests read it)."""
        self.holds = getattr(self, "holds", 0) + 1

    def jaw_open(self) -> None:
        self.opening = 0.6
        self.rig._jaws_changed(self.name)

    def jaw_close(self) -> None:
        self.opening = 0.0
        self.rig._jaws_changed(self.name)

    def T_C_Gr_true(self) -> np.ndarray:
        return self.cable.T_C_E() @ self.T_E_Gr


@dataclass(frozen=True)
class FakeSutureState:
    t: float
    graspers: dict
    T_C_NC: np.ndarray
    occluded: frozenset
    joints: dict = field(default_factory=dict)
    link_poses: dict = field(default_factory=dict)
    T_world_cam: np.ndarray = field(default_factory=lambda: np.eye(4))


class FakeTruth:
    def __init__(self, rig: "FakeSutureRig") -> None:
        self.rig = rig

    def T_cam_needle(self) -> np.ndarray:
        return self.rig.needle_T_C_NC()

    def needle_tip_cam(self) -> np.ndarray:
        return transform_points(self.rig.needle_T_C_NC(), np.array([GEOMETRY.needle_radius, 0.0, 0.0]))

    def T_cam_grasper(self, name: str) -> np.ndarray:
        return self.rig.robots[name].T_C_Gr_true()

    def T_cam_base(self, name: str) -> np.ndarray:
        return self.rig.robots[name].cable.T_C_B_true

    def q_true(self, name: str) -> np.ndarray:
        return self.rig.robots[name].cable.actual_jp()

    def tissue(self) -> dict:
        return self.rig.phantom


class FakeRenderer:
    def __init__(self, rig: "FakeSutureRig") -> None:
        self.rig, self.renders = rig, 0

    def render(self, state: FakeSutureState):
        self.renders += 1
        rng = np.random.default_rng([self.rig.seed, self.renders])
        cam = self.rig.camera
        images = []
        arc = transform_points(state.T_C_NC, ni.needle_arc_NC(GEOMETRY.needle_radius))
        tip = transform_points(state.T_C_NC, np.array([GEOMETRY.needle_radius, 0.0, 0.0]))
        for right, bg in ((False, self.rig.tissue_images[0]), (True, self.rig.tissue_images[1])):
            v = ni._View(cam, right, bg)
            v.polyline(arc, ni.NEEDLE_RGB, 0.0004)
            v.disc(tip, 0.0007, ni.YELLOW_RGB)
            for name, T in state.graspers.items():
                R = T[:3, :3]
                for corners, n in ni._box(GEOMETRY.body_min, GEOMETRY.body_max):
                    c = transform_points(T, corners)
                    f = v.facing(R @ n, c.mean(axis=0))
                    if f > 0:
                        v.poly(c, ni.BODY_RGB, 0.6 + 0.4 * f)
                if name in state.occluded:
                    continue
                for centre, rgb in zip(np.vstack([GEOMETRY.green, GEOMETRY.blue]),
                                       (ni.GREEN_RGB, ni.GREEN_RGB, ni.BLUE_RGB, ni.BLUE_RGB)):
                    sq = transform_points(T, ni._square(centre, GEOMETRY.marker_side))
                    v.poly(sq, rgb, 0.75 + 0.25 * max(v.facing(R[:, 2], sq.mean(axis=0)), 0.0))
            images.append(ni._finish(v.result(), rng, ni.RenderConfig()))
        return ni.StereoFrame(left=images[0], right=images[1], camera=cam, t=state.t)

    def close(self) -> None:
        self.closed = True


def _phantom(camera, rng: np.random.Generator, shift=(0.0, 0.0)) -> tuple[dict, tuple[np.ndarray, np.ndarray]]:
    """A crest phantom 0.15 m away seen at 45° along its wound (entry side on the image's left),
    its nine red dots and wound drawn in both views (tissue_tracking's conventions); ``shift``: slid
    by (across, along) the wound (m)."""
    gamma, w_w, b = np.radians(rng.uniform(150, 170)), rng.uniform(0.004, 0.005), rng.uniform(0.004, 0.005)
    beta = (np.pi - gamma) / 2
    u_in, u_out = np.array([np.cos(beta), -np.sin(beta), 0.0]), np.array([-np.cos(beta), -np.sin(beta), 0.0])
    ez = np.array([0.0, 0.0, 1.0])
    a = np.radians(45.0)
    Y = np.array([0.0, -np.sin(a), -np.cos(a)])
    Z = np.array([0.0, -np.cos(a), np.sin(a)])
    T_C_T = make_T(np.column_stack([np.cross(Y, Z), Y, Z]), [camera.baseline / 2 + rng.uniform(-0.003, 0.003),
                                                               0.01 + rng.uniform(-0.003, 0.003), 0.15])
    T_C_T[:3, 3] += shift[0] * T_C_T[:3, 0] + shift[1] * T_C_T[:3, 2]
    s_edge = w_w / (2 * np.cos(beta))
    half_len, z_edge, zs, s_max = 0.015, -0.021, np.array([-0.006, 0.006]), 0.024

    def on(u, s, z):
        return np.outer(np.atleast_1d(s), u) + np.outer(np.atleast_1d(z), ez)

    tc = lambda P: transform_points(T_C_T, P)  # noqa: E731
    s_wk = ni._wound_half_width(zs, s_edge, half_len)
    I_d, O_d = on(u_in, s_edge + b, zs), on(u_out, s_edge + b, zs)
    E_i = np.vstack([on(u_in, s, z) for s, z in zip(s_wk, zs)])
    E_o = np.vstack([on(u_out, s, z) for s, z in zip(s_wk, zs)])
    truth = {"gamma": gamma, "T_C_T": T_C_T, "I_d": tc(I_d), "O_d": tc(O_d), "E_i": tc(E_i), "E_o": tc(E_o)}
    zz = np.linspace(-half_len, half_len, 121)
    s_w = ni._wound_half_width(zz, s_edge, half_len)
    circle = np.column_stack([np.cos(np.linspace(0, 2 * np.pi, 32)), np.sin(np.linspace(0, 2 * np.pi, 32))])
    r_dot = 0.0008
    bg = ni.tissue_background(camera, rng)
    dark = np.clip(bg.astype(np.float32).mean(axis=2, keepdims=True).repeat(3, axis=2) - 70, 0, 255).astype(np.uint8)
    images = []
    for right in (False, True):
        v = ni._View(camera, right, dark, ss=2)
        for u in (u_in, u_out):
            n = T_C_T[:3, :3] @ np.cross(ez, u) * (1 if u is u_in else -1)
            quad = tc(np.vstack([on(u, 0.0, -0.024), on(u, s_max, -0.024), on(u, s_max, 0.024), on(u, 0.0, 0.024)]))
            v.poly(quad, ni.TISSUE_RGB, 0.8 + 0.2 * max(v.facing(n, quad.mean(axis=0)), 0.0))
        for u in (u_in, u_out):
            v.poly(tc(np.vstack([on(u, s_w, zz), on(u, np.zeros_like(zz), zz)[::-1]])), ni.WOUND_RGB)
        for s, z, k in [(0.014, z_edge, 1), (0.007, z_edge, 1), (0.007, z_edge, 0), (0.014, z_edge, 0)] + \
                       [(s_edge + b, z, k) for z in zs for k in (0, 1)]:
            u = (u_in, u_out)[k]
            v.poly(tc(on(u, s + r_dot * circle[:, 0], z + r_dot * circle[:, 1])), ni.RED_RGB)
        for u in (u_in, u_out):
            half = circle[circle[:, 0] >= -1e-9]
            half = half[np.argsort(np.arctan2(half[:, 1], half[:, 0]))]
            v.poly(tc(np.vstack([on(u, r_dot * half[:, 0], z_edge + r_dot * half[:, 1]), on(u, 0.0, z_edge)])), ni.RED_RGB)
        images.append(v.result())
    return truth, (images[0], images[1])


class FakeSutureRig:
    """Two cable-driven Raven arms, a CTX needle held by raven_left, a marked phantom, a stereo camera."""

    def __init__(self, seed: int = 0, control_period: float = 0.01) -> None:
        self.seed = int(seed)
        rng = np.random.default_rng([self.seed, 0x5A7])
        self.camera = ni.paper_camera()
        self.control_period, self.time = control_period, 0.0
        self.spec = SimpleNamespace(name="fake-suture", task="suturing", suture=SimpleNamespace(inserting="raven_left"))
        self.phantom, self.tissue_images = _phantom(self.camera, rng)
        T = self.phantom["T_C_T"]
        x, y = T[:3, 0], T[:3, 1]
        mid = (self.phantom["I_d"][0] + self.phantom["O_d"][0]) / 2
        # the needle starts 14 mm above the first stitch, its plane that of the stitch (z_NC = −z_S)
        T_C_S = make_T(np.column_stack([x, y, np.cross(x, y)]), mid)
        T_C_NC0 = T_C_S @ make_T(Rotation.from_euler("z", -0.3).as_matrix(), [0.0, 0.026, 0.0]) @ make_T(R_FLIP)
        psi_ins = -np.pi + 0.5                                   # near the rear end
        self.robots: dict[str, FakeRaven] = {}
        starts = {"raven_left": T_C_NC0 @ inv_T(T_Gr_NC_at(psi_ins, GEOMETRY)),
                  # oriented as it will be halfway through the extraction (tip at −240° in S, grasp near
                  # the tip), so that its tool roll has room for the whole sweep
                  "raven_right": make_T((T_C_S @ make_T(Rotation.from_euler("z", -4.2).as_matrix()) @ make_T(R_FLIP)
                                         @ inv_T(T_Gr_NC_at(-0.3, GEOMETRY)))[:3, :3], mid + 0.02 * y - 0.045 * x)}
        for name, side in (("raven_left", "left"), ("raven_right", "right")):
            arm = RavenArm(side=side)
            T_C_B = starts[name] @ inv_T(T_E_GR_DEFAULT) @ inv_T(arm.fk(Q_MID))
            self.robots[name] = FakeRaven(name, arm, T_C_B, np.random.default_rng([self.seed, len(self.robots)]), self,
                                          Q_MID)
        self._holders: list[str] = ["raven_left"]
        self._T_Gr_NC = {"raven_left": T_Gr_NC_at(psi_ins, GEOMETRY)}
        self._T_C_NC_free = self.robots["raven_left"].T_C_Gr_true() @ self._T_Gr_NC["raven_left"]
        self.occluded: set[str] = set()
        self.truth = FakeTruth(self)

    # the needle
    def needle_T_C_NC(self) -> np.ndarray:
        if self._holders:
            h = self._holders[0]
            return self.robots[h].T_C_Gr_true() @ self._T_Gr_NC[h]
        return self._T_C_NC_free

    def needle_holder(self) -> str | None:
        return self._holders[0] if self._holders else None

    def disturb(self, offset) -> None:
        """Slide the phantom by ``offset`` (m: across, along the wound), redrawn with the same seed."""
        self._shift = np.asarray(getattr(self, "_shift", np.zeros(2)), dtype=float) + np.asarray(offset, dtype=float)
        self.phantom, self.tissue_images = _phantom(self.camera, np.random.default_rng([self.seed, 0x5A7]), self._shift)

    def slip(self) -> None:
        self._T_C_NC_free = self.needle_T_C_NC()
        self._holders = []

    def _jaws_changed(self, name: str) -> None:
        robot = self.robots[name]
        T_NC = self.needle_T_C_NC()
        if robot.opening > 0.05:
            if name in self._holders:
                self._T_C_NC_free = T_NC
                self._holders.remove(name)
            return
        if name in self._holders:
            return
        T_Gr = robot.T_C_Gr_true()
        slot = transform_points(T_Gr, np.array([GEOMETRY.slot_x, 0.0, -GEOMETRY.d_z]))
        rel = transform_points(inv_T(T_NC), slot[None])[0]
        off = abs(np.hypot(rel[0], rel[1]) - GEOMETRY.needle_radius) + abs(rel[2])
        tilt = np.degrees(np.arccos(np.clip(T_Gr[:3, 2] @ T_NC[:3, 2], -1, 1)))
        if off < 0.002 and tilt < 15:
            # the slot seats the needle: its plane and circle become the grasper's (eq. 10 geometry)
            psi = float(np.arctan2(rel[1], rel[0]))
            self._T_Gr_NC[name] = T_Gr_NC_at(psi, GEOMETRY)
            self._holders.append(name)

    # the rig contract
    def step(self, n: int = 1) -> None:
        self.time += n * self.control_period

    def snapshot(self) -> FakeSutureState:
        return FakeSutureState(t=self.time, graspers={n: r.T_C_Gr_true() for n, r in self.robots.items()},
                               T_C_NC=self.needle_T_C_NC(), occluded=frozenset(self.occluded),
                               joints={n: r.measured_jp() for n, r in self.robots.items()})

    def make_renderer(self, process: bool = False) -> FakeRenderer:
        return FakeRenderer(self)

    def render(self):
        return FakeRenderer(self).render(self.snapshot())

    def visuals(self) -> list:
        return []

    def close(self) -> None:
        self.closed = True


def answer_suture(sup, s) -> None:
    """One look at the console ``s`` (a snapshot) as a surgeon answering the suturing gesture: deep
    suture and one throw when asked, every *acknowledge* step acknowledged with the digest shown
    (hold-to-run steps are left alone). Call before each ``tick``."""
    if s.input and not s.input["pending"]:
        sup.submit_input("choice", "deep" if "deep" in s.input["options"] else "1", "test")
    cur = next((st for st in s.steps if st["id"] == s.current_step), None)
    if cur and cur["state"] == "awaiting_ack" and cur["kind"] == "acknowledge":
        sup.acknowledge(cur["id"], cur["digest"], "test")


def edit_shown_plan(sup, value, max_ticks: int):
    """The surgeon's edit of the plan shown, ticking until the console answers (its Future's result)."""
    fut = sup.edit_plan(sup.plan.digest, value, "surgeon")
    for _ in range(max_ticks):
        if fut.done():
            break
        sup.tick()
    return fut.result(timeout=0)
