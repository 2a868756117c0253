"""The tracker's body model: kinematics, skinning, Jacobian, mesh and joint limits.

References written independently here: a chained-4x4 kinematic chain with
OpenCV's Rodrigues, central finite differences, Gallego and Yezzi's formula
for the derivative of a rotation, and a quaternion swing-twist decomposition
with a brute-force ellipse projection for the joint limits.
"""

from __future__ import annotations

import math
from dataclasses import replace

import cv2
import numpy as np
import pytest

from service import skeleton as sk
from workers.tracker import _kernels
from workers.tracker import limits as lim
from workers.tracker.mesh import (
    PARTS,
    SEGMENTS,
    TUBES,
    BodyShape,
    MeshResolution,
    vertex_normals,
)
from workers.tracker.model import BodyModel


@pytest.fixture(scope="module")
def model() -> BodyModel:
    return BodyModel()


def _random_params(rng: np.random.Generator, scale: float = 1.0) -> np.ndarray:
    p = rng.normal(0.0, scale, 24)
    p[:3] = rng.normal(0.0, 1.0, 3)
    return p


def _rod(r: np.ndarray) -> np.ndarray:
    return np.asarray(cv2.Rodrigues(np.asarray(r, dtype=np.float64).reshape(3, 1))[0])


def _h(R: np.ndarray, t: np.ndarray | tuple[float, ...]) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T


def _chain(p: np.ndarray, d: sk.BodyDimensions) -> dict[str, np.ndarray]:
    """World 4x4 transforms of the ten segments by a naive chain of local transforms."""
    def rx(a: float) -> np.ndarray:
        return _rod(np.array([a, 0.0, 0.0]))

    def ry(a: float) -> np.ndarray:
        return _rod(np.array([0.0, a, 0.0]))

    torso = _h(_rod(p[3:6]), p[0:3])
    out = {"torso": torso,
           "head": torso @ _h(rx(-p[18]) @ ry(p[19]), (0.0, 0.0, d.spine))}
    for side, sign, sh, el, hp, kn in (("l", -1.0, 6, 20, 12, 22), ("r", 1.0, 9, 21, 15, 23)):
        upper = torso @ _h(_rod(p[sh:sh + 3]),
                           (sign * d.shoulder_half_width, 0.0, d.spine - d.shoulder_drop))
        out[f"{side}_upper_arm"] = upper
        out[f"{side}_forearm"] = upper @ _h(rx(p[el]), (0.0, 0.0, -d.upper_arm))
        thigh = torso @ _h(_rod(p[hp:hp + 3]), (sign * d.hip_half_width, 0.0, 0.0))
        out[f"{side}_thigh"] = thigh
        out[f"{side}_shank"] = thigh @ _h(rx(-p[kn]), (0.0, 0.0, -d.thigh))
    return out


def _skin_reference(model: BodyModel, p: np.ndarray) -> np.ndarray:
    """Linear blend skinning with G_s = M_s(p) M_s(build)^-1 applied to build vertices."""
    posed = _chain(p, model.dims)
    build = _chain(model.build_params, model.dims)
    G = np.stack([posed[s] @ np.linalg.inv(build[s]) for s in SEGMENTS])
    vh = np.c_[model.build_vertices, np.ones(model.n_vertices)]
    out = np.zeros((model.n_vertices, 3))
    for k in range(model.skin_segments.shape[1]):
        moved = np.einsum("vij,vj->vi", G[model.skin_segments[:, k]], vh)[:, :3]
        out += model.skin_weights[:, k:k + 1] * moved
    return out


def _finite_difference(model: BodyModel, p: np.ndarray, ids: np.ndarray,
                       h: float = 1e-6) -> np.ndarray:
    jac = np.empty((len(ids), 3, 24))
    for j in range(24):
        e = np.zeros(24)
        e[j] = h
        jac[:, :, j] = (model.skin(p + e, ids) - model.skin(p - e, ids)) / (2.0 * h)
    return jac


# ------------------------------------------------------------------------- kinematics


def test_rodrigues_kernel_matches_opencv() -> None:
    rng = np.random.default_rng(1)
    out = np.empty((3, 3))
    for r in [*rng.normal(0.0, 2.0, (50, 3)), np.zeros(3), np.array([1e-13, 0.0, 0.0]),
              np.array([0.0, math.pi, 0.0])]:
        _kernels.rodrigues(float(r[0]), float(r[1]), float(r[2]), out)
        np.testing.assert_allclose(out, _rod(r), atol=1e-12)


def test_left_jacobian_matches_gallego_yezzi_and_finite_differences() -> None:
    rng = np.random.default_rng(2)
    J = np.empty((3, 3))
    for r in [*rng.normal(0.0, 1.5, (30, 3)), np.array([0.0, 0.0, math.pi - 1e-6])]:
        _kernels.left_jacobian(float(r[0]), float(r[1]), float(r[2]), J)
        R = _rod(r)
        theta2 = float(r @ r)
        for i in range(3):
            e = np.zeros(3)
            e[i] = 1.0
            # Gallego & Yezzi (2015): dR/dr_i = (r_i [r]x + [r x (I - R) e_i]x) R / |r|^2
            omega = (r[i] * r + np.cross(r, (np.eye(3) - R) @ e)) / theta2
            np.testing.assert_allclose(J[:, i], omega, atol=1e-10)
            h = 1e-6
            dR = (_rod(r + h * e) - _rod(r - h * e)) / (2.0 * h)
            W = dR @ R.T  # = [omega]_x
            np.testing.assert_allclose(J[:, i], [W[2, 1], W[0, 2], W[1, 0]], atol=1e-7)
    # At and near zero the series must give the identity and the first-order term.
    _kernels.left_jacobian(0.0, 0.0, 0.0, J)
    np.testing.assert_array_equal(J, np.eye(3))
    r = np.array([0.03, -0.02, 0.01])
    _kernels.left_jacobian(float(r[0]), float(r[1]), float(r[2]), J)
    t = math.sqrt(r @ r)
    K = np.array([[0, -r[2], r[1]], [r[2], 0, -r[0]], [-r[1], r[0], 0]])
    exact = np.eye(3) + (1 - math.cos(t)) / t**2 * K + (t - math.sin(t)) / t**3 * K @ K
    np.testing.assert_allclose(J, exact, atol=1e-12)


def test_segment_transforms_and_joints_match_service_skeleton(model: BodyModel) -> None:
    rng = np.random.default_rng(3)
    dims_list = [sk.BodyDimensions(), sk.BodyDimensions().scaled(1.55),
                 replace(sk.BodyDimensions(), upper_arm=0.33, thigh=0.4, spine=0.6)]
    for dims in dims_list:
        m = model if dims == model.dims else model.with_shape(dims=dims)
        for _ in range(20):
            p = _random_params(rng, 1.5)
            pose = sk.forward_kinematics(p, dims)
            T = m.segment_transforms(p)
            for i, name in enumerate(SEGMENTS):
                R, o = pose.segments[name]
                np.testing.assert_allclose(T[i, :, :3], R, atol=1e-12)
                np.testing.assert_allclose(T[i, :, 3], o, atol=1e-12)
            joints = m.joints(p)
            assert set(joints) == set(sk.ALL_JOINTS)
            for name in sk.ALL_JOINTS:
                np.testing.assert_allclose(joints[name], pose.joints[name], atol=1e-12)


def test_skinning_matches_chained_4x4_reference(model: BodyModel) -> None:
    rng = np.random.default_rng(4)
    for p in (np.zeros(24), model.build_params, sk.spread_arms_params(),
              _random_params(rng, 1.0), _random_params(rng, 2.0)):
        np.testing.assert_allclose(model.skin(p), _skin_reference(model, p), atol=1e-12)
    ids = rng.integers(0, model.n_vertices, 300)
    p = _random_params(rng)
    np.testing.assert_allclose(model.skin(p, ids), model.skin(p)[ids], atol=0.0)
    np.testing.assert_allclose(model.skin_with_jacobian(p, ids)[0], model.skin(p)[ids],
                               atol=1e-15)


def test_build_pose_reproduces_build_vertices_and_rest_is_zero_params(model: BodyModel) -> None:
    np.testing.assert_allclose(model.skin(model.build_params), model.build_vertices, atol=1e-12)
    np.testing.assert_array_equal(model.rest_vertices, model.skin(np.zeros(24)))
    # Rest pose translated: every vertex moves with the pelvis.
    p = np.zeros(24)
    p[:3] = (0.5, -1.0, 1.0)
    np.testing.assert_allclose(model.skin(p), model.rest_vertices + p[:3], atol=1e-12)


@pytest.mark.parametrize("case", ["random", "tiny", "zero", "near_pi", "beyond_pi", "bent"])
def test_jacobian_matches_central_differences(model: BodyModel, case: str) -> None:
    rng = np.random.default_rng(5)
    p = _random_params(rng, 0.8)
    if case == "tiny":
        for k in (3, 6, 9, 12, 15):
            p[k:k + 3] = rng.normal(0.0, 1e-9, 3)
    elif case == "zero":
        p[3:] = 0.0
    elif case == "near_pi":
        for k in (3, 6, 9, 12, 15):
            axis = rng.normal(size=3)
            p[k:k + 3] = axis / np.linalg.norm(axis) * (math.pi - 1e-7)
    elif case == "beyond_pi":
        for k in (3, 6, 9, 12, 15):
            axis = rng.normal(size=3)
            p[k:k + 3] = axis / np.linalg.norm(axis) * (math.pi + 0.3)
    elif case == "bent":
        p[20:24] = (2.0, 1.0, 2.2, 0.3)
    # Vertices of every part, including the blended bands at the joints.
    ids = np.concatenate([rng.choice(model.vertices_of_part(part), 15) for part in PARTS])
    blended = np.flatnonzero(model.skin_weights[:, 1] > 0.0)
    ids = np.concatenate([ids, rng.choice(blended, 60)])
    jac = model.jacobian(p, ids)
    np.testing.assert_allclose(jac, _finite_difference(model, p, ids), atol=2e-7)


def test_jacobian_structure(model: BodyModel) -> None:
    rng = np.random.default_rng(6)
    p = _random_params(rng)
    hand = model.vertices_of_part("l_hand")
    jac = model.jacobian(p, hand)
    # Translation is the identity; right-side and leg joints do not move the left hand.
    np.testing.assert_allclose(jac[:, :, :3], np.broadcast_to(np.eye(3), (len(hand), 3, 3)),
                               atol=1e-15)
    for j in (9, 10, 11, 12, 13, 14, 15, 16, 17, 18, 19, 21, 22, 23):
        assert np.all(jac[:, :, j] == 0.0)
    assert np.all(np.linalg.norm(jac[:, :, 20], axis=1) > 0.0)


# ------------------------------------------------------------------------- mesh


def test_vertex_count_and_closed_tubes(model: BodyModel) -> None:
    assert 10_000 <= model.n_vertices <= 25_000
    faces = model.faces
    assert faces.dtype == np.int32 and faces.min() == 0 and faces.max() == model.n_vertices - 1
    for ti, name in enumerate(TUBES):
        verts = np.flatnonzero(model.tube_of_vertex == ti)
        tri = faces[np.isin(faces[:, 0], verts)]
        assert np.all(np.isin(tri, verts)), f"{name}: triangles cross tubes"
        edges = np.sort(np.concatenate([tri[:, [0, 1]], tri[:, [1, 2]], tri[:, [2, 0]]]), axis=1)
        _, counts = np.unique(edges, axis=0, return_counts=True)
        assert np.all(counts == 2), f"{name}: not a closed manifold"
        assert len(verts) - len(counts) + len(tri) == 2, f"{name}: not a sphere"
        # Directed edges each appear once: consistently oriented.
        directed = np.concatenate([tri[:, [0, 1]], tri[:, [1, 2]], tri[:, [2, 0]]])
        assert len(np.unique(directed, axis=0)) == len(directed)
        v = model.build_vertices
        volume = np.einsum("ij,ij->", v[tri[:, 0]], np.cross(v[tri[:, 1]], v[tri[:, 2]])) / 6
        assert volume > 0.0, f"{name}: inward-facing"


def test_normals_point_outward(model: BodyModel) -> None:
    v = model.rest_vertices
    n = vertex_normals(v, model.faces)
    np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1.0, atol=1e-12)
    head = model.vertices_of_part("head")
    top = head[np.argmax(v[head, 2])]
    assert n[top, 2] > 0.99
    torso = model.vertices_of_part("torso")
    chest = torso[(np.abs(v[torso, 2] - 0.4) < 0.01) & (np.abs(v[torso, 0]) < 0.01)]
    front, back = chest[v[chest, 1] > 0], chest[v[chest, 1] < 0]
    assert np.all(n[front, 1] > 0.9) and np.all(n[back, 1] < -0.9)
    sole = model.vertices_of_part("l_foot")
    low = sole[v[sole, 2] < v[sole, 2].min() + 0.003]
    assert np.all(n[low, 2] < -0.5)


def test_skin_weights_sum_to_one_and_blend_smoothly(model: BodyModel) -> None:
    w = model.skin_weights
    assert w.shape == (model.n_vertices, 2)
    assert np.all(w >= 0.0)
    np.testing.assert_allclose(w.sum(axis=1), 1.0, atol=1e-15)
    assert model.skin_segments.min() >= 0 and model.skin_segments.max() < len(SEGMENTS)
    dense = np.zeros((model.n_vertices, len(SEGMENTS)))
    for k in range(2):
        np.add.at(dense, (np.arange(model.n_vertices), model.skin_segments[:, k]), w[:, k])
    f = model.faces
    edges = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    jump = np.abs(dense[edges[:, 0]] - dense[edges[:, 1]]).max()
    assert jump <= 0.3
    # Every joint is blended over some band, not switched.
    for parent, child in (("torso", "head"), ("torso", "l_upper_arm"),
                          ("l_upper_arm", "l_forearm"), ("torso", "r_thigh"),
                          ("r_thigh", "r_shank")):
        a, b = SEGMENTS.index(parent), SEGMENTS.index(child)
        both = (dense[:, a] > 0.05) & (dense[:, b] > 0.05)
        assert both.sum() >= 3 * 20, f"{parent}-{child} not blended"
    # Hands move with the forearms, feet with the shanks, rigidly.
    for part, seg in (("l_hand", "l_forearm"), ("r_foot", "r_shank")):
        ids = model.vertices_of_part(part)
        assert np.all(dense[ids, SEGMENTS.index(seg)] == 1.0)


def test_parts_labelled_where_they_belong(model: BodyModel) -> None:
    v = model.rest_vertices
    joints = model.joints(np.zeros(24))
    for part in PARTS:
        assert len(model.vertices_of_part(part)) >= 200, part
    for part in PARTS:
        ids = model.vertices_of_part(part)
        if part.startswith("l_"):
            assert np.all(v[ids, 0] < 0.0), part
        if part.startswith("r_"):
            assert np.all(v[ids, 0] > 0.0), part
    for side in "lr":
        hand = v[model.vertices_of_part(f"{side}_hand")]
        wrist, tip = joints[f"{side}_wrist"], joints[f"{side}_hand"]
        assert hand[:, 2].max() <= wrist[2] + 0.01 and hand[:, 2].min() >= tip[2] - 0.01
        foot = v[model.vertices_of_part(f"{side}_foot")]
        sole = joints[f"{side}_ankle"][2] - model.dims.ankle_height
        assert abs(foot[:, 2].min() - sole) < 0.002
        np.testing.assert_allclose(foot[:, 1].max(), model.dims.foot_forward, atol=0.003)
        fore = v[model.vertices_of_part(f"{side}_forearm")]
        assert fore[:, 2].min() >= joints[f"{side}_wrist"][2] - 1e-9
    head = v[model.vertices_of_part("head")]
    assert head[:, 2].min() > joints["neck"][2]
    np.testing.assert_allclose(head[:, 2].max(), joints["head_top"][2], atol=1e-9)
    assert np.all((model.part_fraction >= 0.0) & (model.part_fraction <= 1.0))
    # Hidden vertices: the caps of the thighs inside the pelvis are not surface
    # (but for the outer rim, the greater trochanter, which shows).
    thigh = model.vertices_of_part("l_thigh")
    top = thigh[model.part_fraction[thigh] == 0.0]
    assert len(top) > 100 and model.surface_mask[top].mean() < 0.2
    mid = thigh[np.abs(model.part_fraction[thigh] - 0.5) < 0.1]
    assert model.surface_mask[mid].all()
    assert model.surface_mask.mean() > 0.8


def test_girths_change_radii_and_keep_topology(model: BodyModel) -> None:
    thick = model.with_shape(shape=replace(model.shape, arm_girth=1.2, torso_girth=0.9))
    assert thick.n_vertices == model.n_vertices
    np.testing.assert_array_equal(thick.faces, model.faces)
    np.testing.assert_array_equal(thick.part_of_vertex, model.part_of_vertex)

    def forearm_radius(m: BodyModel) -> float:
        ids = m.vertices_of_part("l_forearm")
        ids = ids[np.abs(m.part_fraction[ids] - 0.5) < 0.15]
        v = m.rest_vertices[ids]
        elbow = m.joints(np.zeros(24))["l_elbow"]
        return float(np.max(np.hypot(v[:, 0] - elbow[0], v[:, 1] - elbow[1])))

    def chest_half_width(m: BodyModel) -> float:
        ids = m.vertices_of_part("torso")
        v = m.rest_vertices[ids]
        return float(np.max(np.abs(v[np.abs(v[:, 2] - 0.4) < 0.01, 0])))

    assert forearm_radius(thick) / forearm_radius(model) == pytest.approx(1.2, rel=0.02)
    assert chest_half_width(thick) / chest_half_width(model) == pytest.approx(0.9, rel=0.02)
    legs = model.vertices_of_part("l_shank")
    np.testing.assert_allclose(thick.rest_vertices[legs], model.rest_vertices[legs], atol=1e-12)
    # Taller dimensions: the same vertices, a taller body, joints still right.
    tall = model.with_shape(dims=sk.BodyDimensions().scaled(1.95))
    assert tall.n_vertices == model.n_vertices
    assert tall.rest_vertices[:, 2].max() == pytest.approx(
        tall.joints(np.zeros(24))["head_top"][2], abs=1e-9)
    assert tall.shape.neck_radius == model.shape.neck_radius  # shape kept by with_shape
    default_tall = BodyModel(sk.BodyDimensions().scaled(1.95))
    assert default_tall.shape.neck_radius == pytest.approx(
        BodyShape().neck_radius * 1.95 / sk.BodyDimensions().height)


def test_mesh_resolution_sets_vertex_count() -> None:
    small = BodyModel(resolution=MeshResolution(torso_rings=20, torso_around=16, arm_rings=12,
                                                arm_around=8, leg_rings=12, leg_around=8,
                                                foot_rings=6, foot_around=8))
    assert small.n_vertices == 20 * 16 + 2 * 12 * 8 + 2 * 12 * 8 + 2 * 6 * 8 + 7 * 2


def test_bad_input_raises_clear_errors(model: BodyModel) -> None:
    with pytest.raises(ValueError, match="shape \\(24,\\)"):
        model.skin(np.zeros(23))
    with pytest.raises(ValueError, match="finite"):
        model.skin(np.full(24, np.nan))
    with pytest.raises(ValueError, match="lie in"):
        model.skin(np.zeros(24), [0, model.n_vertices])
    with pytest.raises(ValueError, match="lie in"):
        model.jacobian(np.zeros(24), [-1])
    with pytest.raises(ValueError, match="integers"):
        model.jacobian(np.zeros(24), [0.5])
    with pytest.raises(ValueError, match="1-D"):
        model.jacobian(np.zeros(24), [[0, 1]])
    with pytest.raises(ValueError, match="unknown body part"):
        model.vertices_of_part("tail")
    with pytest.raises(ValueError, match="positive"):
        BodyShape(neck_radius=-0.01)
    with pytest.raises(ValueError, match="integer >= 3"):
        MeshResolution(arm_around=2)
    with pytest.raises(ValueError, match="BodyDimensions"):
        BodyModel(replace(sk.BodyDimensions(), thigh=0.0))
    assert model.skin(np.zeros(24), np.array([], dtype=np.int64)).shape == (0, 3)
    assert model.jacobian(np.zeros(24), []).shape == (0, 3, 24)


# ------------------------------------------------------------------------- joint limits


def _quat(R: np.ndarray) -> np.ndarray:
    """Unit quaternion (w, x, y, z) of a rotation matrix (Shepperd's method)."""
    t = np.trace(R)
    if t > 0:
        s = math.sqrt(t + 1.0) * 2
        return np.array([0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s,
                         (R[1, 0] - R[0, 1]) / s])
    i = int(np.argmax(np.diag(R)))
    j, k = (i + 1) % 3, (i + 2) % 3
    s = math.sqrt(1.0 + R[i, i] - R[j, j] - R[k, k]) * 2
    q = np.empty(4)
    q[0] = (R[k, j] - R[j, k]) / s
    q[1 + i] = 0.25 * s
    q[1 + j] = (R[j, i] + R[i, j]) / s
    q[1 + k] = (R[k, i] + R[i, k]) / s
    return q


def _reference_swing_twist(r: np.ndarray, side: str) -> tuple[float, float, float]:
    """Swing-twist about z by quaternion projection (an independent method)."""
    q = _quat(_rod(r))
    twist = np.array([q[0], 0.0, 0.0, q[3]])
    twist /= np.linalg.norm(twist)
    tau = 2.0 * math.atan2(twist[3], twist[0])
    tau = (tau + math.pi) % (2 * math.pi) - math.pi
    d = _rod(r) @ np.array([0.0, 0.0, -1.0])
    theta = math.acos(max(-1.0, min(1.0, -d[2])))
    h = math.hypot(d[0], d[1])
    sx, sy = (theta * d[0] / h, theta * d[1] / h) if h > 0 else (0.0, 0.0)
    lateral = -1.0 if side == "l" else 1.0
    return lateral * sx, sy, -lateral * tau


def _reference_project(sa: float, sf: float, a: float, b: float) -> tuple[float, float]:
    """Closest point of the ellipse quadrant by dense sampling plus golden-section refinement."""
    if (sa / a) ** 2 + (sf / b) ** 2 <= 1.0:
        return sa, sf
    t = np.linspace(0.0, math.pi / 2, 20001)
    x, y = a * np.cos(t), b * np.sin(t)
    i = int(np.argmin((x - abs(sa)) ** 2 + (y - abs(sf)) ** 2))
    lo, hi = t[max(i - 1, 0)], t[min(i + 1, len(t) - 1)]
    g = (math.sqrt(5) - 1) / 2

    def f(u: float) -> float:
        return (a * math.cos(u) - abs(sa)) ** 2 + (b * math.sin(u) - abs(sf)) ** 2

    for _ in range(80):
        c, d = hi - g * (hi - lo), lo + g * (hi - lo)
        if f(c) < f(d):
            hi = d
        else:
            lo = c
    u = 0.5 * (lo + hi)
    return math.copysign(a * math.cos(u), sa), math.copysign(b * math.sin(u), sf)


def test_rest_and_spread_arms_are_feasible() -> None:
    for p in (sk.rest_params(), sk.spread_arms_params(), sk.spread_arms_params(heading=2.0),
              np.zeros(24)):
        assert lim.is_feasible(p)
        np.testing.assert_array_equal(lim.constrain(p), p)


def test_swing_twist_matches_quaternion_reference() -> None:
    rng = np.random.default_rng(7)
    for _ in range(300):
        r = rng.normal(0.0, 1.0, 3)
        side = "l" if rng.random() < 0.5 else "r"
        got = lim.swing_twist(r, side)
        np.testing.assert_allclose(got, _reference_swing_twist(r, side), atol=1e-9)
        back = lim.from_swing_twist(*got, side)
        np.testing.assert_allclose(_rod(back), _rod(r), atol=1e-9)
    # Anatomical signs: spreading the arms is abduction, raising them forward is
    # flexion, and turning a flexed forearm outward is external rotation.
    p = sk.spread_arms_params()
    assert lim.swing_twist(p[6:9], "l") == pytest.approx((math.radians(60), 0.0, 0.0), abs=1e-12)
    assert lim.swing_twist(p[9:12], "r") == pytest.approx((math.radians(60), 0.0, 0.0), abs=1e-12)
    assert lim.swing_twist([0.5, 0.0, 0.0], "l") == pytest.approx((0.0, 0.5, 0.0), abs=1e-12)
    for side, k, el in (("l", 6, 20), ("r", 9, 21)):
        q = np.zeros(24)
        q[el] = math.pi / 2
        q[k:k + 3] = lim.from_swing_twist(0.0, 0.0, 0.4, side)
        j = sk.forward_kinematics(q).joints
        outward = -1.0 if side == "l" else 1.0
        assert (j[f"{side}_wrist"][0] - j[f"{side}_elbow"][0]) * outward > 0.1


def test_from_swing_twist_matches_the_product_near_half_turns() -> None:
    # Rotations of angle near and at pi exercise the log map's half-turn branch.
    cases = [(0.0, math.pi - 1e-5, 0.0), (0.0, 0.0, math.pi), (0.3, -0.2, math.pi - 1e-7),
             (1e-9, 0.0, -math.pi + 1e-8), (2.0, 2.0, 1.0), (0.0, 0.0, 0.0), (1e-8, 0.0, 0.0)]
    for sa, sf, tw in cases:
        for side, lateral in (("l", -1.0), ("r", 1.0)):
            r = lim.from_swing_twist(sa, sf, tw, side)
            assert np.linalg.norm(r) <= math.pi + 1e-12
            swing = _rod(np.array([sf, -lateral * sa, 0.0]))
            twist = _rod(np.array([0.0, 0.0, -lateral * tw]))
            np.testing.assert_allclose(_rod(r), swing @ twist, atol=1e-9)


def test_feasible_points_are_unchanged() -> None:
    rng = np.random.default_rng(8)
    limits = lim.JointLimits()
    for _ in range(200):
        p = _random_params(rng, 0.3)
        for side, k, base in (("l", 6, "shoulder"), ("r", 9, "shoulder"), ("l", 12, "hip"),
                              ("r", 15, "hip")):
            angle = rng.uniform(0, 2 * math.pi)
            sa, sf = math.cos(angle), math.sin(angle)
            a = getattr(limits, f"{base}_abduction" if sa >= 0 else f"{base}_adduction")
            b = getattr(limits, f"{base}_flexion" if sf >= 0 else f"{base}_extension")
            rho = rng.uniform(0.0, 0.98) / math.hypot(sa / math.radians(a), sf / math.radians(b))
            tw = rng.uniform(-math.radians(getattr(limits, f"{base}_internal_rotation")),
                             math.radians(getattr(limits, f"{base}_external_rotation"))) * 0.98
            p[k:k + 3] = lim.from_swing_twist(rho * sa, rho * sf, tw, side)
        p[18] = rng.uniform(-0.7, 0.7)
        p[19] = rng.uniform(-0.7, 0.7)
        p[20:24] = rng.uniform(0.0, 2.5, 4)
        assert lim.is_feasible(p)
        np.testing.assert_array_equal(lim.constrain(p), p)


def test_infeasible_points_are_projected_to_the_boundary() -> None:
    rng = np.random.default_rng(9)
    limits = lim.JointLimits()
    bounds = {"shoulder": [math.radians(getattr(limits, f"shoulder_{n}")) for n in
                           ("flexion", "extension", "abduction", "adduction",
                            "internal_rotation", "external_rotation")],
              "hip": [math.radians(getattr(limits, f"hip_{n}")) for n in
                      ("flexion", "extension", "abduction", "adduction",
                       "internal_rotation", "external_rotation")]}
    n_moved = 0
    for _ in range(300):
        p = _random_params(rng, 1.3)
        c = lim.constrain(p)
        assert lim.is_feasible(c)
        np.testing.assert_array_equal(lim.constrain(c), c)  # idempotent
        np.testing.assert_array_equal(c[:6], p[:6])
        for side, k, kind in (("l", 6, "shoulder"), ("r", 9, "shoulder"), ("l", 12, "hip"),
                              ("r", 15, "hip")):
            fl, ex, ab, ad, internal, external = bounds[kind]
            sa, sf, tw = _reference_swing_twist(p[k:k + 3], side)
            a = ab if sa >= 0 else ad
            b = fl if sf >= 0 else ex
            want_sa, want_sf = _reference_project(sa, sf, a, b)
            d_lo = min(abs(tw + internal), 2 * math.pi - abs(tw + internal))
            d_hi = min(abs(tw - external), 2 * math.pi - abs(tw - external))
            in_range = -internal <= tw <= external
            want_tw = tw if in_range else (-internal if d_lo < d_hi else external)
            got = lim.swing_twist(c[k:k + 3], side)
            np.testing.assert_allclose(got, (want_sa, want_sf, want_tw), atol=1e-7)
            if not np.array_equal(c[k:k + 3], p[k:k + 3]):
                n_moved += 1
                # On the boundary: the swing on its ellipse or the twist at a bound.
                on_ellipse = abs((got[0] / a) ** 2 + (got[1] / b) ** 2 - 1.0) < 1e-7
                at_twist = min(abs(got[2] + internal), abs(got[2] - external)) < 1e-9
                assert on_ellipse or at_twist
                # The representation nearest the input is kept.
                alt = [c[k:k + 3] * (1 + 2 * math.pi * m / np.linalg.norm(c[k:k + 3]))
                       for m in (-1, 1)]
                assert all(np.linalg.norm(c[k:k + 3] - p[k:k + 3])
                           <= np.linalg.norm(x - p[k:k + 3]) + 1e-12 for x in alt)
        for i, lo, hi in ((18, -45, 45), (19, -45, 45), (20, 0, 150), (21, 0, 150),
                          (22, 0, 150), (23, 0, 150)):
            assert c[i] == pytest.approx(min(max(p[i], math.radians(lo)), math.radians(hi)),
                                         abs=1e-15)
    assert n_moved > 300


def test_projection_of_a_large_twist_keeps_the_nearby_representation() -> None:
    p = np.zeros(24)
    # The left arm twisted by -3.6 rad about z, which is +2.68 rad: 154 degrees of
    # external rotation, clamped to 90. The canonical vector of the result is
    # (0, 0, pi / 2), but (0, 0, -3 pi / 2) is the same rotation next to the input.
    p[6:9] = (0.0, 0.0, -3.6)
    c = lim.constrain(p)
    np.testing.assert_allclose(_rod(c[6:9]), _rod(np.array([0.0, 0.0, math.pi / 2])),
                               atol=1e-12)
    np.testing.assert_allclose(c[6:9], [0.0, 0.0, -1.5 * math.pi], atol=1e-12)
    # Twisted the other way by 3.0 rad (172 degrees external): +90 is also nearer.
    p[6:9] = (0.0, 0.0, 3.0)
    np.testing.assert_allclose(lim.constrain(p)[6:9], [0.0, 0.0, math.pi / 2], atol=1e-12)


def test_constrain_validates_and_limits_are_configurable() -> None:
    with pytest.raises(ValueError, match="shape"):
        lim.constrain(np.zeros(5))
    with pytest.raises(ValueError, match="below 180"):
        lim.JointLimits(shoulder_flexion=180.0)
    with pytest.raises(ValueError, match="side"):
        lim.swing_twist([0, 0, 0], "x")
    p = np.zeros(24)
    p[20] = math.radians(160)
    assert not lim.is_feasible(p)
    assert lim.is_feasible(p, lim.JointLimits().widened(15.0))
    assert lim.constrain(p, lim.JointLimits(elbow_max=120.0))[20] == pytest.approx(
        math.radians(120))


def test_skin_linearised_matches_a_chained_reference_with_other_lengths(model: BodyModel) -> None:
    rng = np.random.default_rng(7)
    p = _random_params(rng)
    other = replace(model.dims, spine=0.5, thigh=0.47, forearm=0.23, shoulder_half_width=0.2)
    local = model.local_coordinates + rng.normal(0.0, 0.01, model.local_coordinates.shape)
    points, jac = model.skin_linearised(p, other, local, jacobian=True)
    # Reference: sum_k w_k M_s(p; other lengths) [l_k; 1] with the chained 4x4 transforms.
    posed = _chain(p, other)
    expected = np.zeros((model.n_vertices, 3))
    for k in range(model.skin_segments.shape[1]):
        M = np.stack([posed[SEGMENTS[s]] for s in model.skin_segments[:, k]])
        lh = np.c_[local[:, k], np.ones(model.n_vertices)]
        expected += model.skin_weights[:, k:k + 1] * np.einsum("vij,vj->vi", M, lh)[:, :3]
    np.testing.assert_allclose(points, expected, atol=1e-10)
    # With the model's own lengths and coordinates it is skin() and skin_with_jacobian().
    own, own_jac = model.skin_linearised(p, model.dims, model.local_coordinates, True)
    np.testing.assert_allclose(own, model.skin(p), atol=1e-12)
    ids = np.arange(0, model.n_vertices, 97)
    assert jac is not None and own_jac is not None
    np.testing.assert_allclose(own_jac[ids], model.jacobian(p, ids), atol=1e-12)
    # The Jacobian with other lengths against central differences.
    h = 1e-6
    for j in (2, 4, 8, 13, 20, 23):
        dp = np.zeros(24)
        dp[j] = h
        fd = (model.skin_linearised(p + dp, other, local)[0]
              - model.skin_linearised(p - dp, other, local)[0]) / (2 * h)
        np.testing.assert_allclose(jac[:, :, j], fd, atol=2e-7)
    with pytest.raises(ValueError, match="local"):
        model.skin_linearised(p, model.dims, np.zeros((3, 2, 3)))
    with pytest.raises(ValueError, match="finite"):
        model.skin_linearised(p, model.dims, np.full(model.local_coordinates.shape, np.nan))
