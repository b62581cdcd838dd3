"""Plan views (core.tasks.view): primitives refuse bad geometry, serialise without mask pixels; the
retraction plan's view carries its marks in pixels and in 3D; a 3D-view click ray meets the
measured depth at the right pixel."""

from __future__ import annotations

import numpy as np
import pytest

from core.geometry.camera import StereoCameraModel
from core.planning.retraction import plan_retraction
from core.tasks.view import Arrow, Figure, Frame, Mask, PlanView, Point, Polyline, ray_pixel

CAM = StereoCameraModel(width=640, height=480, fx=863.0, fy=863.0, cx=320.0, cy=240.0, baseline=0.005)


@pytest.mark.parametrize("make, why", [
    (lambda: Point(id="p", label="p"), "needs uv or xyz_cam"),
    (lambda: Point(id="p", label="p", uv=[1.0, np.nan]), "finite"),
    (lambda: Point(id="p", label="p", uv=[1, 2, 3]), r"shape \(2,\)"),
    (lambda: Point(id="", label="p", uv=[1, 2]), "non-empty id"),
    (lambda: Point(id="p", label="p", uv=[1, 2], color=(0, 0, 300)), "0–255"),
    (lambda: Point(id="p", label="p", uv=[1, 2], marker="star"), "marker"),
    (lambda: Polyline(id="l", label="l", uv=[[1, 2]]), "N ≥ 2"),
    (lambda: Arrow(id="a", label="a", xyz_cam=[[0, 0, 1], [0, 0, 2], [0, 0, 3]]), r"\(2, 3\)"),
    (lambda: Frame(id="f", label="f", T_cam=np.diag([1.0, 1.0, -1.0, 1.0])), "not a rotation"),
    (lambda: Mask(id="m", label="m", array=np.zeros(5)), "H×W"),
    (lambda: PlanView(primitives=(Point(id="p", label="a", uv=[0, 0]), Point(id="p", label="b", uv=[1, 1]))),
     "repeated: p"),
])
def test_bad_primitives_are_refused_with_the_reason(make, why):
    with pytest.raises(ValueError, match=why):
        make()


def test_to_json_gives_the_page_types_geometry_and_figures_but_not_mask_pixels():
    mask = np.zeros((4, 6), bool)
    mask[:2] = True
    view = PlanView(primitives=(Mask(id="m", label="region", array=mask),
                                Point(id="p", label="P", uv=[10, 20], xyz_cam=[0.0, 0.01, 0.1], color=(1, 2, 3)),
                                Arrow(id="a", label="dir", uv=[[0, 0], [5, 5]]),
                                Frame(id="f", label="grasp", T_cam=np.eye(4), size_m=0.004)),
                    figures=(Figure(label="length", value=12.345, unit="mm"), Figure(label="n/a", value=np.nan)))
    j = view.to_json()
    assert [p["type"] for p in j["primitives"]] == ["mask", "point", "arrow", "frame"]
    assert j["primitives"][0] == {"type": "mask", "id": "m", "label": "region", "color": [80, 200, 255, 110],
                                  "shape": [4, 6], "fraction": 0.5}
    assert j["primitives"][1]["uv"] == [10.0, 20.0] and j["primitives"][1]["xyz_cam"] == [0.0, 0.01, 0.1]
    assert j["figures"] == [{"label": "length", "value": 12.345, "unit": "mm", "digits": 1},
                            {"label": "n/a", "value": None, "unit": "", "digits": 1}]
    assert view.masks()[0].array.sum() == 12 and not view.masks()[0].array.flags.writeable


def test_the_retraction_plan_view_names_its_marks_in_pixels_and_in_3d():
    mask = np.zeros((480, 640), bool)
    mask[:, :250] = True
    plan = plan_retraction(mask, CAM.disparity_from_depth(np.where(mask, 0.09, 0.10)), CAM)
    view = plan.view()
    for k, uv, p in (("CT", plan.CT, plan.p_CT), ("CB", plan.CB, plan.p_CB), ("GP", plan.GP, plan.p_GP),
                     ("approach", plan.approach_px, plan.T_cam_approach[:3, 3]),
                     ("final", plan.final_px, plan.T_cam_final[:3, 3])):
        pt = view.get(k)
        np.testing.assert_allclose(pt.uv, uv)
        np.testing.assert_allclose(pt.xyz_cam, p)
    # the 3D points project where the pixels are (the plan's CT/CB/GP are back-projected pixels)
    for k in ("CT", "CB", "GP"):
        np.testing.assert_allclose(CAM.project(view.get(k).xyz_cam[None])[0], view.get(k).uv, atol=1e-6)
    assert np.array_equal(view.get("flap_mask").array, mask)
    np.testing.assert_allclose(view.get("bounds").uv[[0, 2]], plan.bounds_px.reshape(2, 2))
    np.testing.assert_allclose(view.get("direction").xyz_cam, [plan.T_cam_contact[:3, 3], plan.T_cam_final[:3, 3]])
    figs = {f.label: (f.value, f.unit) for f in view.figures}
    assert figs["depth CT"] == (pytest.approx(90.0, abs=0.1), "mm")
    assert figs["depth CB"] == (pytest.approx(100.0, abs=0.1), "mm")
    assert figs["retraction length"][0] == pytest.approx(plan.retraction_length * 1e3, abs=0.06)


def test_a_click_ray_meets_the_measured_depth_at_the_pixel_it_passes_through():
    depth = np.full((480, 640), 0.10)
    depth[:, 400:] = 0.08                         # a step nearer the camera on the right
    # a ray from a viewpoint beside the camera toward the 3D point behind pixel (500, 300) at 8 cm
    target = CAM.backproject(np.array([[500.0, 300.0]]), 0.08)[0]
    origin = np.array([-0.05, -0.03, 0.0])
    uv = ray_pixel(origin, target - origin, depth, CAM)
    assert uv is not None and np.linalg.norm(uv - [500.0, 300.0]) < 1.0
    # toward the far surface (left part): the hit is there
    target = CAM.backproject(np.array([[200.0, 100.0]]), 0.10)[0]
    uv = ray_pixel(origin, target - origin, depth, CAM)
    assert uv is not None and np.linalg.norm(uv - [200.0, 100.0]) < 1.0
    # a ray that never meets the scene, one from behind the surface, and an unknown depth, give None
    assert ray_pixel(origin, [0.0, 0.0, -1.0], depth, CAM) is None
    assert ray_pixel([0.0, 0.0, 0.2], [0.0, 0.0, -1.0], depth, CAM) is None
    assert ray_pixel(origin, target - origin, np.full((480, 640), np.nan), CAM) is None
