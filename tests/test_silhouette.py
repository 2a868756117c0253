"""The silhouette test of limb hypotheses (workers/tracker/silhouette.py).

The kernels are compared with slow, obviously correct references: every pixel centre tested
against every triangle by its barycentric coordinates, every pixel against every square.
The limb scoring (fixed faces drawn once, the moving ones per pose) is compared with drawing
the whole mesh at the scored pose; the hull's projection with the mesh's own silhouette.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest

from service import skeleton as sk
from service.calibration import Camera
from workers.tracker.model import BodyModel
from workers.tracker.silhouette import (
    FaceSplit,
    PartSilhouette,
    SilhouetteView,
    fill_squares,
    fill_triangles,
    hull_silhouettes,
    spread_cameras,
    vertices_moved_by,
    view_shape,
)
from workers.tracker.tracker import LIMBS

VOXEL = 0.04


@pytest.fixture(scope="module")
def model() -> BodyModel:
    return BodyModel()


def ring(n: int = 4, radius: float = 3.5, size: tuple[int, int] = (320, 240)) -> list[Camera]:
    """Cameras on a circle around the origin, 1.6 m up, looking at the body's middle."""
    cams = []
    for k in range(n):
        a = 2 * math.pi * k / n + 0.3
        cams.append(Camera.look_at(f"cam{k}", (radius * math.cos(a), radius * math.sin(a), 1.6),
                                   (0.0, 0.0, 0.9), size=size, focal=0.9 * size[0]))
    return cams


def reference_triangles(pixels: np.ndarray, faces: np.ndarray, shape: tuple[int, int]
                        ) -> np.ndarray:
    out = np.zeros(shape, dtype=bool)
    for a, b, c in faces:
        (x0, y0), (x1, y1), (x2, y2) = pixels[a], pixels[b], pixels[c]
        if not np.all(np.isfinite([x0, y0, x1, y1, x2, y2])):
            continue
        area = (x1 - x0) * (y2 - y0) - (x2 - x0) * (y1 - y0)
        if area == 0:
            continue
        for y in range(shape[0]):
            for x in range(shape[1]):
                w0 = ((x1 - x) * (y2 - y) - (x2 - x) * (y1 - y)) / area
                w1 = ((x2 - x) * (y0 - y) - (x0 - x) * (y2 - y)) / area
                w2 = 1.0 - w0 - w1
                if w0 >= 0 and w1 >= 0 and w2 >= -1e-12:
                    out[y, x] = True
    return out


def test_triangles_match_the_per_pixel_reference() -> None:
    rng = np.random.default_rng(3)
    shape = (23, 31)
    pixels = rng.uniform(-8.0, 38.0, size=(40, 2))
    pixels[5] = np.nan                                   # behind the camera
    pixels[7] = pixels[8]                                # a degenerate triangle below
    faces = rng.integers(0, 40, size=(25, 3))
    faces[0] = (5, 1, 2)
    faces[1] = (7, 8, 3)
    faces[2] = (7, 8, 8)
    got = fill_triangles(pixels, faces, np.zeros(shape, dtype=bool))
    np.testing.assert_array_equal(got, reference_triangles(pixels, faces, shape))
    assert 0 < got.sum() < got.size
    # Pixels already set stay set; integer vertices on pixel centres include the edges.
    out = np.zeros((5, 5), dtype=bool)
    out[4, 4] = True
    fill_triangles([[0.0, 0.0], [3.0, 0.0], [0.0, 3.0]], [[0, 1, 2]], out)
    assert out[4, 4] and out[0, 0] and out[0, 3] and out[3, 0] and out[1, 2]
    assert not out[2, 2] and out.sum() == 11


def test_squares_match_the_per_pixel_reference() -> None:
    rng = np.random.default_rng(4)
    shape = (20, 26)
    centres = rng.uniform(-4.0, 30.0, size=(30, 2))
    half = rng.uniform(0.0, 4.0, size=30)
    centres[3] = (np.inf, 2.0)
    got = fill_squares(centres, half, np.zeros(shape, dtype=bool))
    ys, xs = np.mgrid[0:shape[0], 0:shape[1]]
    want = np.zeros(shape, dtype=bool)
    for (cx, cy), r in zip(centres, half, strict=True):
        if np.isfinite(cx + cy):
            want |= (np.abs(xs - cx) <= r) & (np.abs(ys - cy) <= r)
    np.testing.assert_array_equal(got, want)


def test_inputs_are_validated() -> None:
    image = np.zeros((4, 4), dtype=bool)
    with pytest.raises(ValueError, match="pixels must have shape"):
        fill_triangles(np.zeros((3, 3)), [[0, 1, 2]], image)
    with pytest.raises(ValueError, match="faces index outside"):
        fill_triangles(np.zeros((3, 2)), [[0, 1, 3]], image)
    with pytest.raises(ValueError, match="faces must be integers"):
        fill_triangles(np.zeros((3, 2)), [[0.0, 1.0, 2.0]], image)
    with pytest.raises(ValueError, match="2-D bool"):
        fill_triangles(np.zeros((3, 2)), [[0, 1, 2]], np.zeros((4, 4), np.uint8))
    with pytest.raises(ValueError, match="C-contiguous"):
        fill_squares(np.zeros((1, 2)), [1.0], np.zeros((4, 8), dtype=bool)[:, ::2])
    with pytest.raises(ValueError, match="half_sizes must have shape"):
        fill_squares(np.zeros((2, 2)), [1.0], image)
    with pytest.raises(ValueError, match=">= 0 pixels"):
        fill_squares(np.zeros((1, 2)), [-1.0], image)
    with pytest.raises(ValueError, match="voxel_size"):
        hull_silhouettes(ring(1), np.zeros((1, 3)), 0.0)
    with pytest.raises(ValueError, match="voxels must be finite"):
        hull_silhouettes(ring(1), [[0.0, 0.0, np.nan]], VOXEL)
    with pytest.raises(ValueError, match="max_width"):
        view_shape(ring(1)[0], 0)


def test_projection_kernel_equals_the_camera_s_own() -> None:
    rng = np.random.default_rng(5)
    base = ring(1)[0]
    for distortions in ((0.0,) * 5, (-0.21, 0.07, 0.001, -0.002, 0.01),
                        (0.1, -0.05, 0.002, 0.001, 0.003, 0.02, -0.01, 0.004)):
        cam = Camera(base.name, base.size, base.matrix, distortions, base.rotation,
                     base.translation)
        view = SilhouetteView(cam, 0.25, np.zeros((60, 80), dtype=bool))
        points = rng.uniform(-1.5, 1.5, size=(200, 3)) + np.array([0.0, 0.0, 1.0])
        points[:3] = cam.center + 2.0 * (cam.center - (0.0, 0.0, 0.9))   # behind it
        pixels, depth = view.project(points)
        want = cam.project(points)
        np.testing.assert_allclose(pixels, (want + 0.5) * 0.25 - 0.5, rtol=0, atol=1e-9)
        np.testing.assert_allclose(depth, cam.world_to_camera(points)[:, 2], atol=1e-12)
        assert np.isnan(pixels[:3]).all() and (depth[:3] < 0).all()
    with pytest.raises(ValueError, match="points_world must have shape"):
        view.project(np.zeros((3, 2)))


def test_view_scale_keeps_pixel_centres() -> None:
    cam = ring(1, size=(320, 240))[0]
    scale, shape = view_shape(cam, 160)
    assert scale == 0.5 and shape == (120, 160)
    view = SilhouetteView(cam, scale, np.zeros(shape, dtype=bool))
    point = np.array([[0.1, -0.2, 1.0]])
    full = cam.project(point)
    # Image pixels 0 and 1 are silhouette pixel 0: their centres sit at -0.25 and +0.25.
    np.testing.assert_allclose(view.pixels(point), (full + 0.5) * 0.5 - 0.5)
    assert view_shape(cam, 1000) == (1.0, (240, 320))


def _draw(views: list[SilhouetteView] | tuple[SilhouetteView, ...], model: BodyModel,
          params: np.ndarray) -> list[np.ndarray]:
    posed = model.skin(params)
    return [fill_triangles(v.pixels(posed), model.faces, np.zeros_like(v.mask)) for v in views]


def test_hull_projection_covers_the_body_it_was_voxelised_from(model: BodyModel) -> None:
    params = sk.spread_arms_params((0.0, 0.0, 0.4))
    surface = model.skin(params)
    cells = np.unique(np.floor(surface / VOXEL).astype(np.int64), axis=0)
    voxels = (cells + 0.5) * VOXEL
    views = hull_silhouettes(ring(), voxels, VOXEL, max_width=160)
    assert [v.mask.shape for v in views] == [(120, 160)] * 4
    for view, drawn in zip(views, _draw(views, model, params), strict=True):
        # Every pixel of the mesh's own silhouette is in the hull's (the voxels hold the
        # surface), and the hull's adds no more than its half-voxel rim.
        assert np.count_nonzero(drawn & ~view.mask) <= 0.01 * drawn.sum()
        iou = np.count_nonzero(drawn & view.mask) / np.count_nonzero(drawn | view.mask)
        assert 0.6 < iou < 0.95
    assert not hull_silhouettes(ring(), np.zeros((0, 3)), VOXEL)[0].mask.any()


def test_moved_vertices_are_the_limbs(model: BodyModel) -> None:
    params = sk.spread_arms_params((0.0, 0.0, 0.0))
    arm = next(limb for limb in LIMBS if limb.name == "l_arm")
    moving = vertices_moved_by(model, params, arm.free)
    rest = model.skin(params)
    hand = model.vertices_of_part("l_hand")
    assert moving[hand].all() and not moving[model.vertices_of_part("r_hand")].any()
    assert not moving[model.vertices_of_part("head")].any()
    # The definition: the others stay where they are under any change of the arm.
    moved = params.copy()
    moved[arm.free] += np.random.default_rng(0).uniform(-0.7, 0.7, size=arm.free.sum())
    np.testing.assert_allclose(model.skin(moved)[~moving], rest[~moving], atol=1e-9)
    with pytest.raises(ValueError, match="shape"):
        vertices_moved_by(model, params[:5], arm.free)


def test_part_scoring_equals_drawing_the_whole_mesh(model: BodyModel) -> None:
    params = sk.spread_arms_params((0.1, -0.2, 0.3))
    arm = next(limb for limb in LIMBS if limb.name == "r_arm")
    rng = np.random.default_rng(7)
    silhouettes = [SilhouetteView(c, 0.5, rng.random((120, 160)) < 0.3) for c in ring()]
    drawn = PartSilhouette(silhouettes, model, params,
                           FaceSplit.of(model, vertices_moved_by(model, params, arm.free)))
    for _ in range(3):
        pose = params.copy()
        pose[arm.free] += rng.uniform(-0.8, 0.8, size=arm.free.sum())
        want = sum(int(np.count_nonzero(image != view.mask))
                   for image, view in zip(_draw(silhouettes, model, pose), silhouettes,
                                          strict=True))
        assert drawn.mismatch(pose) == want
    # Counted within the sphere the arm stays in, the scores differ from the whole
    # image's by one constant (the pixels outside it are the same for every pose).
    joints = model.joint_array(params)
    shoulder = joints[sk.ALL_JOINTS.index("r_shoulder")]
    windowed = PartSilhouette(silhouettes, model, params, drawn.split, (shoulder, 1.0))
    offsets = set()
    for _ in range(4):
        pose = params.copy()
        pose[arm.free] += rng.uniform(-1.2, 1.2, size=arm.free.sum())
        offsets.add(drawn.mismatch(pose) - windowed.mismatch(pose))
    assert len(offsets) == 1 and offsets.pop() > 0
    # A pose scored before is answered from memory, the same as a fresh instance's count.
    pose = params.copy()
    pose[arm.free] += 0.3
    first = windowed.mismatch(pose)
    fresh = PartSilhouette(silhouettes, model, params, drawn.split, (shoulder, 1.0))
    assert windowed.mismatch(pose.copy()) == first == fresh.mismatch(pose)
    with pytest.raises(ValueError, match="one flag per vertex"):
        FaceSplit.of(model, np.zeros(3, dtype=bool))


def test_window_holds_the_sphere_s_image() -> None:
    rng = np.random.default_rng(12)
    for cam in ring(4):
        view = SilhouetteView(cam, 0.5, np.zeros((120, 160), dtype=bool))
        for _ in range(5):
            centre = rng.uniform(-0.6, 0.6, size=3) + np.array([0.0, 0.0, 1.0])
            radius = rng.uniform(0.2, 1.0)
            x_lo, x_hi, y_lo, y_hi = view.window(centre, radius)
            directions = rng.normal(size=(500, 3))
            surface = centre + radius * directions / np.linalg.norm(directions, axis=1,
                                                                    keepdims=True)
            uv = view.pixels(surface)
            inside = ((uv[:, 0] >= 0) & (uv[:, 0] <= 159) & (uv[:, 1] >= 0) & (uv[:, 1] <= 119))
            u, v = uv[inside].T
            assert np.all((u >= x_lo) & (u <= x_hi) & (v >= y_lo) & (v <= y_hi))
            assert 0 <= x_lo <= x_hi <= 159 and 0 <= y_lo <= y_hi <= 119
    # A sphere around the camera: the whole image.
    view = SilhouetteView(ring(1)[0], 0.5, np.zeros((120, 160), dtype=bool))
    assert list(view.window(view.camera.center, 0.5)) == [0, 159, 0, 119]


def test_one_sided_drawing_of_the_closed_mesh_is_its_silhouette(model: BodyModel) -> None:
    # Half the faces (one winding in the image) draw the same silhouette as all of them,
    # in any pose and view: the mesh is closed and consistently wound.
    rng = np.random.default_rng(11)
    for k in range(3):
        params = sk.spread_arms_params((0.2 * k, -0.1, 1.0 * k))
        params[6:] += rng.uniform(-0.5, 0.5, size=18)
        posed = model.skin(params)
        for cam in ring(3, size=(320, 240)):
            view = SilhouetteView(cam, 1.0, np.zeros((240, 320), dtype=bool))
            pixels = view.pixels(posed)
            both = fill_triangles(pixels, model.faces, np.zeros_like(view.mask))
            one = fill_triangles(pixels, model.faces, np.zeros_like(view.mask), one_sided=True)
            assert both.sum() > 1000
            np.testing.assert_array_equal(one, both)
    # On an arbitrary triangle soup it is the positively wound triangles only.
    pixels = rng.uniform(-2.0, 22.0, size=(30, 2))
    faces = rng.integers(0, 30, size=(20, 3))
    a, b, c = pixels[faces[:, 0]], pixels[faces[:, 1]], pixels[faces[:, 2]]
    positive = ((b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1])
                - (c[:, 0] - a[:, 0]) * (b[:, 1] - a[:, 1])) > 0
    np.testing.assert_array_equal(
        fill_triangles(pixels, faces, np.zeros((20, 20), dtype=bool), one_sided=True),
        reference_triangles(pixels, faces[positive], (20, 20)))


def test_tracker_warm_up_draws_silhouettes(monkeypatch: pytest.MonkeyPatch) -> None:
    # The tracker process warms up before its first hull; with the rig that includes the
    # twist starts' drawing, so its first bent-arm frame does not pay numba's loading.
    from service.calibration import Rig
    from workers.tracker import tracker as tracker_module
    from workers.tracker.pipeline import PipelineSettings
    from workers.tracker.process import warm_up

    drawn: list[int] = []
    original = tracker_module.hull_silhouettes

    def spy(cameras: Any, *args: Any, **kwargs: Any) -> Any:
        drawn.append(len(cameras))
        return original(cameras, *args, **kwargs)

    monkeypatch.setattr(tracker_module, "hull_silhouettes", spy)
    warm_up(PipelineSettings(), VOXEL)
    assert drawn == []
    warm_up(PipelineSettings(), VOXEL, Rig(ring()))
    assert drawn and set(drawn) == {4}


def test_tracker_keeps_a_limb_silhouette_while_the_hull_stays(model: BodyModel) -> None:
    # The hull proposals and then the twist starts score a limb at the same pose: drawn
    # once. A new hull (the next frame's) draws again.
    from workers.tracker.tracker import Tracker

    params = sk.spread_arms_params((0.0, 0.0, 0.0))
    tracker = Tracker(model, params, rng=np.random.default_rng(0))
    cells = np.unique(np.floor(model.skin(params) / VOXEL).astype(np.int64), axis=0)
    voxels = (cells + 0.5) * VOXEL
    arm, other = LIMBS[0], LIMBS[1]
    first = tracker._limb_silhouette(voxels, VOXEL, ring(), params, arm)
    assert tracker._limb_silhouette(voxels, VOXEL, ring(), params.copy(), arm) is first
    moved = params.copy()
    moved[arm.free] += 0.2
    assert tracker._limb_silhouette(voxels, VOXEL, ring(), moved, arm) is not first
    assert tracker._limb_silhouette(voxels, VOXEL, ring(), params, other) is not first
    again = tracker._limb_silhouette(voxels.copy(), VOXEL, ring(), params, arm)
    assert again is not first and again.mismatch(moved) == first.mismatch(moved)


def test_tracker_warm_up_runs_the_arm_cluster_trigger(monkeypatch: pytest.MonkeyPatch) -> None:
    # The cluster trigger runs on rigs of 6 cameras or more only, which the warm-up's
    # tracking does not use: it is called on its own, when it is switched on.
    from dataclasses import replace

    from workers.tracker import tracker as tracker_module
    from workers.tracker.pipeline import PipelineSettings
    from workers.tracker.process import warm_up

    sizes: list[dict[str, int]] = []
    original = tracker_module.Tracker.arm_clusters

    def spy(self: Any, *args: Any, **kwargs: Any) -> dict[str, int]:
        sizes.append(original(self, *args, **kwargs))
        return sizes[-1]

    monkeypatch.setattr(tracker_module.Tracker, "arm_clusters", spy)
    warm_up(PipelineSettings(), VOXEL)       # off by default
    assert sizes == []
    on = PipelineSettings()
    on = replace(on, tracker=replace(on.tracker, arm_search_cluster_fraction=0.26))
    warm_up(on, VOXEL)
    # The warm-up's hull is the model's own: nothing unexplained.
    assert sizes == [{"l_arm": 0, "r_arm": 0}]


def test_tracker_warm_up_reaches_the_output_average_and_the_colour_selection(
        monkeypatch: pytest.MonkeyPatch) -> None:
    # Their kernels are outside what tracking a model-coloured hull calls.
    from dataclasses import replace

    from workers.tracker import colour as colour_module
    from workers.tracker import tracker as tracker_module
    from workers.tracker.pipeline import PipelineSettings
    from workers.tracker.process import warm_up

    called: list[str] = []
    mean, selection = tracker_module.mean_pose, colour_module.ColourModel.selection

    def mean_spy(*args: Any) -> Any:
        called.append("mean_pose")
        return mean(*args)

    def selection_spy(self: Any, *args: Any) -> Any:
        called.append("selection")
        return selection(self, *args)

    monkeypatch.setattr(tracker_module, "mean_pose", mean_spy)
    monkeypatch.setattr(colour_module.ColourModel, "selection", selection_spy)
    warm_up(PipelineSettings(), VOXEL)
    assert called == ["mean_pose", "selection"]
    called.clear()
    warm_up(replace(PipelineSettings(), colour=False), VOXEL)
    assert called == ["mean_pose"]


def test_spread_cameras_pick_the_most_different_directions() -> None:
    eight = ring(8)
    # Every other camera of a ring of 8 is the most spread set of 4 (any such set is).
    chosen = spread_cameras(eight, 4)
    assert [c.name for c in chosen] == ["cam0", "cam2", "cam4", "cam6"]
    assert [c.name for c in spread_cameras(eight, 2)] == ["cam0", "cam4"]
    assert spread_cameras(eight[:3], 4) == eight[:3]
    # A camera beside another adds least: of three close ones and one opposite, the
    # opposite one is taken second.
    near = [Camera.look_at(f"n{k}", (3.0, 0.1 * k, 1.6), (0.0, 0.0, 0.9)) for k in range(3)]
    far = Camera.look_at("far", (-3.0, 0.0, 1.6), (0.0, 0.0, 0.9))
    assert [c.name for c in spread_cameras([*near, far], 2)] == ["n0", "far"]
    with pytest.raises(ValueError, match="count"):
        spread_cameras(eight, 0)


def test_the_drawn_mesh_is_the_same_body_coarser(model: BodyModel) -> None:
    # The tracker draws a coarser mesh of its body (7k faces for 37k): the same skeleton,
    # and a silhouette that differs only along its rim.
    from workers.tracker.tracker import SILHOUETTE_RESOLUTION

    coarse = model.at_resolution(SILHOUETTE_RESOLUTION)
    params = sk.spread_arms_params((0.1, 0.0, 0.5))
    params[6:] += np.random.default_rng(2).uniform(-0.4, 0.4, size=18)
    np.testing.assert_allclose(coarse.joint_array(params), model.joint_array(params))
    assert len(coarse.faces) < len(model.faces) / 4
    for cam in ring(3):
        view = SilhouetteView(cam, 1.0, np.zeros((240, 320), dtype=bool))
        fine_image, coarse_image = (
            fill_triangles(view.pixels(m.skin(params)), m.faces, np.zeros_like(view.mask))
            for m in (model, coarse))
        assert np.count_nonzero(fine_image != coarse_image) < 0.02 * fine_image.sum()
