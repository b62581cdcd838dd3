"""The simulated retraction world: scenes, renderer, physics of the flap push, arms, determinism.

A scripted tool push (paper 003 Alg. 1 from ground-truth masks): CT/CB are the flap/background
centroids, GP the last flap pixel on CT→CB, the approach point is 25 % of the way from GP to CB;
the tool goes above it, opens, descends to the background depth and moves along CB→CT until
the image bounds cropped by 5 %. Targets are sent through the PSM's hand-eye *estimate*.
"""

from __future__ import annotations

import threading

import cv2
import numpy as np
import pytest

from core.geometry.se3 import inv_T, transform_points
from core.robots.base import Jaw, Robot
from core.robots.psm import JAW_LENGTH, tip_pose_from_direction
from core.sim.bodies import rest_state
from core.sim.render import StereoRenderer
from core.sim.scenes import PLACEMENTS, SceneSpec, list_scenes, load_scene, sample_flap_scene
from core.sim.world import TRIAL_FLAP_SHIFT, TRIAL_FLAP_TURN, World, trial_spec

SCENES = ("flap-left", "flap-right", "flap-bottom")


def test_scene_files_load_and_unknown_names_are_refused():
    assert set(SCENES) <= set(list_scenes())
    for name in SCENES:
        spec = load_scene(name)
        assert spec.name == name and spec.camera.fx == 863.0 and spec.camera.baseline == 0.005
        assert SceneSpec.from_dict(spec.to_dict()) == spec
    with pytest.raises(ValueError, match="flap-left"):
        load_scene("no-such-scene")
    bad = load_scene("flap-left").to_dict()
    bad["flap"]["length"] = -1.0
    with pytest.raises(ValueError, match="length"):
        SceneSpec.from_dict(bad)
    bad = load_scene("flap-left").to_dict()
    bad["flap"]["colour"] = 3
    with pytest.raises(ValueError, match="unknown field"):
        SceneSpec.from_dict(bad)


def test_sample_flap_scene_is_seeded_and_varied():
    a = [sample_flap_scene(np.random.default_rng(4)) for _ in range(2)]
    assert a[0] == a[1]
    rng = np.random.default_rng(11)
    specs = [sample_flap_scene(rng) for _ in range(40)]
    assert {s.flap.placement for s in specs} == set(PLACEMENTS)
    assert {s.psm.in_view for s in specs} == {True, False}
    assert len({s.flap_rgb for s in specs}) == 40
    with pytest.raises(ValueError):
        sample_flap_scene(7)


@pytest.fixture(scope="module")
def rest_frames():
    out = {}
    for name in SCENES:
        r = StereoRenderer(load_scene(name))
        out[name] = (r.render(), r.backend)
        r.close()
    return out


@pytest.mark.parametrize("name", SCENES)
def test_scene_visible_background_starts_between_40_and_55_percent(rest_frames, name):
    frame, backend = rest_frames[name]
    assert backend in ("egl", "tiny")
    assert frame.left.shape == (480, 640, 3) and frame.left.dtype == np.uint8
    visible = frame.mask("background").mean()
    assert 0.40 <= visible <= 0.55, visible
    assert frame.mask("flap").mean() > 0.4


def test_depth_is_metric_z_depth(rest_frames):
    frame, _ = rest_frames["flap-left"]
    bg = frame.mask("background")
    # the background plane is 0.12 m below a camera looking straight down
    assert np.median(frame.depth[bg]) == pytest.approx(0.12, abs=1e-4)
    # flap top ≈ 12 mm above the background
    assert np.percentile(frame.depth[frame.mask("flap")], 5) == pytest.approx(0.108, abs=1.5e-3)


def test_pixels_backproject_onto_the_scene_through_the_reported_pose(rest_frames):
    """Intrinsics and extrinsics agree with OpenCV conventions: a background pixel, back-projected
    with its depth and mapped through T_world_cam, lands on the plane z = 0; the image corner
    (0, 0) of the straight-down camera at 0.12 m sees world (−319.5, +239.5)·0.12/863."""
    frame, _ = rest_frames["flap-right"]
    cam = frame.camera
    assert (cam.fx, cam.fy, cam.cx, cam.cy, cam.baseline) == (863.0, 863.0, 319.5, 239.5, 0.005)
    v, u = np.nonzero(frame.mask("background"))
    pick = np.linspace(0, len(u) - 1, 500).astype(int)
    uv = np.stack([u[pick], v[pick]], axis=1)
    P_cam = cam.backproject(uv, frame.depth[v[pick], u[pick]])
    P_w = transform_points(frame.T_world_cam, P_cam)
    assert np.abs(P_w[:, 2]).max() < 1e-4
    corner = transform_points(frame.T_world_cam, cam.backproject(np.array([[0.0, 0.0]]), frame.depth[0, 0])[0])
    np.testing.assert_allclose(corner[:2], [-319.5 * 0.12 / 863, 239.5 * 0.12 / 863], atol=2e-5)
    # and a world point projects onto the pixel whose depth is its depth
    p_cam = transform_points(inv_T(frame.T_world_cam), np.array([-0.03, -0.02, 0.0]))   # on the background
    (pu, pv), = cam.project(p_cam)
    assert frame.depth[int(round(pv)), int(round(pu))] == pytest.approx(p_cam[2], abs=1e-4)


def test_stereo_pair_is_textured_enough_for_sgbm(rest_frames):
    frame, _ = rest_frames["flap-left"]
    cam = frame.camera
    sgbm = cv2.StereoSGBM_create(minDisparity=16, numDisparities=48, blockSize=5, P1=8 * 25, P2=32 * 25,
                                 uniquenessRatio=5, speckleWindowSize=100, speckleRange=2)
    d = sgbm.compute(cv2.cvtColor(frame.left, cv2.COLOR_RGB2GRAY),
                     cv2.cvtColor(frame.right, cv2.COLOR_RGB2GRAY)).astype(float) / 16.0
    gt = cam.disparity_from_depth(frame.depth)
    inner = np.zeros_like(d, bool)
    inner[10:-10, 70:-10] = True
    for label in ("flap", "background"):
        m = frame.mask(label) & inner
        ok = m & (d > 0)
        assert ok.sum() / m.sum() > 0.9, label
        assert np.median(np.abs(d - gt)[ok]) < 0.3, label


def test_trial_layout_is_seeded_and_small():
    spec = load_scene("flap-bottom")
    assert trial_spec(spec, 4) == trial_spec(spec, 4) and trial_spec(spec, 4) != trial_spec(spec, 5)
    for seed in range(50):
        t = trial_spec(spec, seed)
        assert np.hypot(*np.subtract(t.flap.root_xy, spec.flap.root_xy)) <= TRIAL_FLAP_SHIFT + 1e-12
        assert abs(t.flap.yaw - spec.flap.yaw) <= TRIAL_FLAP_TURN + 1e-12
        assert t.flap.length == spec.flap.length and t.camera == spec.camera
    for seed in (0, 1):
        with World.from_scene(spec, seed=seed) as w:
            assert w.scene_spec == spec and w.spec == trial_spec(spec, seed)
            assert 0.40 <= w.render().mask("background").mean() <= 0.55


def scripted_push(world: World, push_speed: float = 0.02):
    """Paper 003 Alg. 1 with ground-truth masks; returns (frame before, frame after, commands)."""
    f0 = world.render()
    cam = f0.camera
    flap, bg = f0.mask("flap"), f0.mask("background")
    vs, us = np.nonzero(flap)
    CT = np.array([us.mean(), vs.mean()])
    vb, ub = np.nonzero(bg)
    CB = np.array([ub.mean(), vb.mean()])
    d = (CB - CT) / np.linalg.norm(CB - CT)
    GP = CT.copy()
    for k in range(4000):
        p = CT + d * k * 0.25
        u, v = int(round(p[0])), int(round(p[1]))
        if not (0 <= u < cam.width and 0 <= v < cam.height):
            break
        if flap[v, u]:
            GP = p
    A = GP + 0.25 * (CB - GP)
    Z_bg = float(np.median(f0.depth[bg]))
    lo, hi = np.array([0.05 * cam.width, 0.05 * cam.height]), np.array([0.95 * cam.width, 0.95 * cam.height])
    t = min(((lo[i] - A[i]) / -d[i]) if -d[i] < 0 else ((hi[i] - A[i]) / -d[i]) for i in range(2) if abs(d[i]) > 1e-9)
    F = A - d * t
    T_base_cam = inv_T(world.psm.T_cam_base_estimate)

    def target(px, Z):
        return tip_pose_from_direction(transform_points(T_base_cam, cam.backproject(px, Z)[0]))

    cmds = [world.psm.move_cp(target(A, 0.8 * Z_bg), speed=0.05)]
    cmds[-1].wait(5.0)
    world.psm.jaw.open().wait(1.0)
    cmds.append(world.psm.move_cp(target(A, Z_bg), speed=0.03))
    cmds[-1].wait(5.0)
    cmds.append(world.psm.move_cp(target(F, Z_bg), speed=push_speed))
    cmds[-1].wait(10.0)
    world.step(20)
    return f0, world.render(), cmds


@pytest.mark.parametrize("name", SCENES)
def test_scripted_push_raises_visible_background_by_25_points(name):
    with World.from_scene(name, seed=3) as world:
        f0, f1, cmds = scripted_push(world)
        gain = f1.mask("background").mean() - f0.mask("background").mean()
        assert gain >= 0.25, f"{name}: visible background +{100 * gain:.1f} pp"
        # the descent to the background depth was limited by the floor, and that was reported
        assert cmds[1].command.workspace_clamped and cmds[1].command.limited
        tip_w = world.psm.T_world_base @ world.psm.measured_cp()
        assert tip_w[2, 3] + JAW_LENGTH * tip_w[2, 2] > 0.0        # the jaws never went into the background
        # the flap was pushed (moved as a body), not teleported: its root segment moved ≥ 5 mm
        root = world.snapshot().link_poses["flap/seg0"][:3, 3]
        assert np.linalg.norm(root - rest_state(world.spec).link_poses["flap/seg0"][:3, 3]) > 0.005


def test_same_scene_and_seed_give_identical_images():
    frames, states = [], []
    for _ in range(2):
        with World.from_scene("flap-right", seed=5) as w:
            w.psm.move_cp(tip_pose_from_direction(w.psm.measured_cp()[:3, 3] + [0.01, 0.0, -0.01])).wait(2.0)
            w.step(10)
            frames.append(w.render())
            states.append(w.snapshot())
    assert np.array_equal(frames[0].left, frames[1].left) and np.array_equal(frames[0].right, frames[1].right)
    assert np.array_equal(frames[0].depth, frames[1].depth)
    for k, T in states[0].link_poses.items():
        assert np.array_equal(T, states[1].link_poses[k]), k


def test_snapshot_rendered_on_another_thread_equals_render_in_thread():
    with World.from_scene("flap-bottom", seed=2) as w:
        p_base = transform_points(inv_T(w.psm.T_world_base), np.array([0.0, 0.01, 0.03]))
        w.psm.move_cp(tip_pose_from_direction(p_base, roll=0.4), speed=0.1).wait(3.0)
        w.psm.jaw.open().wait(1.0)
        here = w.render()
        state = w.snapshot()
        visuals = w.visuals()
        out = {}

        def other():
            r = StereoRenderer(w.spec, visuals=visuals)
            out["frame"] = r.render(state)
            out["again"] = r.render(state)       # (a client's first render differs slightly from later ones)
            out["left"] = r.render_left(state)   # the live view while a step moves: the left image only
            r.close()

        th = threading.Thread(target=other)
        th.start()
        th.join()
        there = out["frame"]
        assert np.array_equal(here.left, there.left) and np.array_equal(here.segmentation, there.segmentation)
        # the live view's left image is the same picture under the display noise (a window of a fixed
        # field, not a fresh draw): the two differ by two independent noises of σ each, nothing else
        diff = out["left"].left.astype(float) - out["again"].left.astype(float)
        sigma = w.spec.lighting.noise
        assert abs(diff.mean()) < 0.1 and 0.8 * np.sqrt(2) * sigma < diff.std() < 1.2 * np.sqrt(2) * sigma, diff.std()
        assert out["left"].right is None
        assert np.array_equal(out["left"].T_world_cam, here.T_world_cam)
        assert here.mask("tool").any()
        with pytest.raises(RuntimeError):
            err = {}
            t2 = threading.Thread(target=lambda: err.setdefault("e", _try(w.step)))
            t2.start()
            t2.join()
            raise err["e"]


def _try(fn):
    try:
        fn()
    except Exception as e:   # noqa: BLE001 - re-raised by the caller
        return e
    return None


def test_renderer_switches_scenes_and_hides_a_tool_not_in_view():
    rng = np.random.default_rng(21)
    specs = [sample_flap_scene(rng) for _ in range(8)]
    with_tool = next(s for s in specs if s.psm.in_view)
    without = next(s for s in specs if not s.psm.in_view)
    r = StereoRenderer(without)
    f_without = r.render()
    r.set_scene(with_tool)
    f_with = r.render()
    r.close()
    assert not f_without.mask("tool").any()
    fresh = StereoRenderer(with_tool)
    assert np.array_equal(fresh.render().left, f_with.left)    # reusing the client changes nothing
    fresh.close()


def test_snapshots_are_frozen_and_do_not_follow_the_world():
    with World.from_scene("flap-left", seed=0) as w:
        s0 = w.snapshot()
        T = s0.link_poses["psm/jaw1"].copy()
        w.psm.move_jp(w.psm.measured_jp() + [0.1, 0.0, 0.0, 0.0, 0.0, 0.0]).wait(2.0)
        assert np.array_equal(s0.link_poses["psm/jaw1"], T)                  # the old snapshot kept its data
        assert not np.array_equal(w.snapshot().link_poses["psm/jaw1"], T)
        with pytest.raises(ValueError):
            s0.link_poses["psm/jaw1"][0, 3] = 1.0                            # read-only arrays
        with pytest.raises(TypeError):
            s0.link_poses["psm/jaw1"] = np.eye(4)                            # read-only mapping
        keys = {v.key for v in w.visuals()}
        assert keys <= set(s0.link_poses) and {"flap/seg0", "psm/shaft", "psm/jaw2", "background/plane"} <= keys
        assert w.render_backend is None
        w.render()
        assert w.render_backend in ("egl", "tiny")


def test_psm_commands_are_clamped_and_reported():
    with World.from_scene("flap-left", seed=0) as w:
        psm = w.psm
        assert isinstance(psm, Robot) and isinstance(w.ecm, Robot) and isinstance(psm.jaw, Jaw)
        # joint limits: pitch beyond 0.925 rad is clamped and reported
        q = psm.measured_jp()
        q[1] = 1.4
        cmd = psm.servo_jp(q)
        assert cmd.limited and cmd.clamped[1] and cmd.sent[1] == pytest.approx(0.925)
        # workspace floor: a target 5 mm under the background is lifted above it
        T_w = np.eye(4)
        T_w[:3, :3] = (w.psm.T_world_base @ psm.measured_cp())[:3, :3]
        T_w[:3, 3] = [0.0, 0.0, -0.005]
        cmd = psm.servo_cp(inv_T(psm.T_world_base) @ T_w)
        sent_w = psm.T_world_base @ cmd.sent
        assert cmd.workspace_clamped and sent_w[2, 3] + JAW_LENGTH * min(sent_w[2, 2], 0) >= 0.0
        assert cmd.position_change > 0.005
        # a malformed command is refused and nothing changes
        before = psm.setpoint_jp()
        with pytest.raises(ValueError):
            psm.servo_cp(np.eye(3))
        with pytest.raises(ValueError):
            psm.move_jp([0.0, 0.0])
        assert np.array_equal(before, psm.setpoint_jp())
        # jaw limits
        assert psm.jaw.move_jp(np.radians(120)).command.sent[0] == pytest.approx(np.radians(80))
        # disabled arms refuse commands
        psm.disable()
        with pytest.raises(RuntimeError):
            psm.move_jp(psm.measured_jp())
        psm.enable()


def test_velocity_limited_motion_and_hold_stops_within_one_period():
    with World.from_scene("flap-left", seed=0) as w:
        psm = w.psm
        T0 = psm.measured_cp()
        goal = T0.copy()
        goal[:3, 3] += [0.0, 0.02, 0.0]
        h = psm.move_cp(goal, speed=0.02)
        w.step(40)                                     # 0.2 s at 20 mm/s → ≈ 4 mm
        moved = np.linalg.norm(psm.measured_cp()[:3, 3] - T0[:3, 3])
        assert 0.003 < moved < 0.005 and h.is_busy()
        psm.hold()
        assert not h.is_busy()
        w.step(1)
        p1 = psm.measured_cp()[:3, 3]
        w.step(20)
        assert np.linalg.norm(psm.measured_cp()[:3, 3] - p1) < 1e-4   # stopped after one period
        h2 = psm.move_cp(goal, speed=0.02)
        assert h2.wait(5.0) and not h2.is_busy()
        assert np.linalg.norm(psm.measured_cp()[:3, 3] - goal[:3, 3]) < 5e-4


def test_hand_eye_estimate_differs_from_truth_by_the_documented_error():
    errs = []
    for seed in range(5):
        with World.from_scene("flap-left", seed=seed) as w:
            T_true = w.T_cam_psm_base_true()
            T_est = w.psm.T_cam_base_estimate
            D = T_est @ inv_T(T_true)
            ang = np.degrees(np.arccos(np.clip((np.trace(D[:3, :3]) - 1) / 2, -1, 1)))
            errs.append((np.linalg.norm(D[:3, 3]) * 1e3, ang))
            np.testing.assert_allclose(T_true[:3, 3], (inv_T(w.T_world_cam()) @ w.psm.T_world_base)[:3, 3])
    for mm, deg in errs:
        assert 1.0 <= mm <= 2.0 and deg == pytest.approx(0.5, abs=1e-6)
    assert len({round(mm, 6) for mm, _ in errs}) == 5          # seeded: each seed its own error


def test_a_thread_world_earlier_in_the_process_leaves_the_flap_worlds_unchanged():
    """Bullet keeps some settings per process, not per client (the contact breaking threshold): a
    thread world built first must not change how a flap world steps."""
    import json
    from pathlib import Path

    from tests.sim._flap_fingerprint import compare, fingerprint

    with World.from_scene("thread-110-curved", seed=1) as w:
        w.step(10)
    recorded = json.loads((Path(__file__).parent / "data" / "flap_fingerprint.json").read_text())
    now = fingerprint()
    assert compare(now, recorded[now["backend"]]) == []


def test_flap_scenes_render_and_step_as_before_thread_scenes():
    """The retraction figures stand on these worlds: rest renders of the three scene files hash
    exactly, and flap-left seed 0 after a scripted motion matches within float noise, as recorded
    with the code before the scene format grew rigs and threads (tests/sim/_flap_fingerprint.py,
    commit 35f2b86; the World part recorded again for the two-PSM rig, issue 16)."""
    import json
    from pathlib import Path

    from tests.sim._flap_fingerprint import compare, fingerprint

    recorded = json.loads((Path(__file__).parent / "data" / "flap_fingerprint.json").read_text())
    now = fingerprint()
    assert now["backend"] in recorded, f"no fingerprint recorded for the {now['backend']} renderer"
    assert compare(now, recorded[now["backend"]]) == []
