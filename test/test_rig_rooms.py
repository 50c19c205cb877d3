"""The rooms of the rig model package (``core.rig``): each piece against its definition."""

import numpy as np
import pytest

from visuomotor_ros import synthetic
from visuomotor_ros.core import visuomotor
from visuomotor_ros.core.rig import camera, change, observability, start
from visuomotor_ros.core.rig import RigModel
from visuomotor_ros.core.rig.prior import InformationPrior

FAMILY = np.array([[-0.25, 0.05, 0.001, 0.001, 0.0]] * 2)


@pytest.fixture(scope='module')
def observable_model():
    """Return a rig model observable on a seeded synthetic rig with distortion, and states."""
    rng = np.random.default_rng(5)
    rig = synthetic.SyntheticRig(noise=0.1, distortion=FAMILY)
    E_home = synthetic.home_pose()
    targets = synthetic.scene_targets(rng, E_home, rig, n=6)
    model = RigModel()
    for E in synthetic.explore_poses(rng, E_home, 60):
        features = rig.observe(E, targets, rng)
        model.observe(features, E)
    assert model.observable, model.status()
    return model, np.array(list(features.values()))


def test_parameters_from_camera_of_a_stack_equals_one_by_one():
    rng = np.random.default_rng(0)
    M = rng.normal(size=(20, 3, 4))
    P = rng.normal(size=(20, 3))
    many = visuomotor.parameters_from_camera(M, P)
    assert many.shape == (20, 36)
    for n in range(20):
        assert np.array_equal(many[n], visuomotor.parameters_from_camera(M[n], P[n]))
    M[7, 2, 3] = 0.0
    with pytest.raises(ValueError, match='c4'):
        visuomotor.parameters_from_camera(M, P)
    with pytest.raises(ValueError, match='shape'):
        visuomotor.parameters_from_camera(M, P[:5])


def test_parameters_of_all_states_equal_eq11_state_by_state(observable_model):
    """Batched Eq. 11 through the local affine lens map, bit for bit."""
    model, states = observable_model
    cams = model._cams
    P = model.triangulate(states)
    M = camera.pinhole(cams)
    theta = model.parameters(states)
    for c in range(2):
        A = camera.local_affine(cams, c, P)
        for n in range(len(P)):
            one = visuomotor.parameters_from_camera(A[n] @ M[c], P[n])
            assert np.array_equal(theta[n, c], one)


def test_point_jacobian_alone_equals_the_full_one(observable_model):
    model, states = observable_model
    P = model.triangulate(states)
    uv, _, JP = camera.stereo(model._cams, P, jacobian=True)
    uv_point, JP_point = camera.stereo(model._cams, P, jacobian='point')
    assert np.array_equal(uv, uv_point) and np.array_equal(JP, JP_point)


def _stereo_reference(cams, P):
    """Numpy projection of points P (n, 3) with both Jacobians: the compiled stereo's reference.

    Returns uv (n, 4), the camera Jacobian (n, 4, 30) and the point Jacobian (n, 4, 3).
    """
    k, R, t, d = cams
    n = len(P)
    RP = P @ np.swapaxes(R, -1, -2)                        # (2, n, 3)
    Pc = RP + t[:, None, :]
    z = Pc[..., 2]
    xn = Pc[..., :2] / z[..., None]
    xd, J_x, J_d = camera.distort(xn, d)
    K2 = np.zeros((2, 1, 2, 2))
    K2[:, 0, 0, 0], K2[:, 0, 0, 1], K2[:, 0, 1, 1] = k[:, 0], k[:, 2], k[:, 1]
    J_proj = np.zeros((2, n, 2, 3))
    J_proj[..., 0, 0] = J_proj[..., 1, 1] = 1.0 / z
    J_proj[..., :, 2] = -xn / z[..., None]
    J_Pc = (K2 @ J_x) @ J_proj                                 # (2, n, 2, 3)
    uv = np.empty_like(xd)
    uv[..., 0] = k[:, None, 0] * xd[..., 0] + k[:, None, 2] * xd[..., 1] + k[:, None, 3]
    uv[..., 1] = k[:, None, 1] * xd[..., 1] + k[:, None, 4]
    J = np.zeros((2, n, 2, camera.N_CAMERA))
    J[..., 0, 0], J[..., 1, 1], J[..., 0, 2] = xd[..., 0], xd[..., 1], xd[..., 1]
    J[..., 0, 3] = J[..., 1, 4] = 1.0
    a = RP[..., None, :]
    J[..., 5:8] = np.cross(a, J_Pc)     # d P_C / d dw = -[R P]x
    J[..., camera.T_SLICE] = J_Pc
    J[..., camera.D_SLICE] = K2 @ J_d
    Jc = np.zeros((n, 4, 2 * camera.N_CAMERA))
    Jc[:, :2, :camera.N_CAMERA], Jc[:, 2:, camera.N_CAMERA:] = J[0], J[1]
    JP = (J_Pc @ R[:, None]).transpose(1, 0, 2, 3).reshape(n, 4, 3)
    return uv.transpose(1, 0, 2).reshape(n, 4), Jc, JP


def _sigma_reference(cams, covariance, references, P, ok):
    """Numpy predicted pixel std (n, 2) at the reference motions: the compiled one's reference."""
    n = len(P)
    _, Jt, JP = _stereo_reference(cams, P)
    JPt = JP.transpose(0, 2, 1)
    dP = -np.linalg.solve(JPt @ JP + 1e-12 * np.eye(3), JPt @ Jt)  # (n, 3, 30)
    H = references
    m = len(H)
    Q = (P @ np.swapaxes(H[:, :3, :3], 1, 2) + H[:, None, :3, 3]).reshape(-1, 3)
    _, Jq, JQ = _stereo_reference(cams, Q)
    HR = np.repeat(H[:, None, :3, :3], n, axis=1).reshape(-1, 3, 3)
    total = Jq + (JQ @ HR) @ np.tile(dP, (m, 1, 1))
    variance = np.maximum(np.sum((total @ covariance) * total, axis=2), 0.0)
    sigma = np.sqrt(variance.reshape(m, n, 2, 2).mean(axis=(0, 3)))
    sigma[~ok] = np.inf
    return sigma


def test_compiled_sigma_equals_the_numpy_reference(observable_model):
    """The model's own cameras and covariance, and random ones; invalid points are inf."""
    model, states = observable_model
    rng = np.random.default_rng(13)
    references = observability.reference_transforms()
    cases = [(model._cams, model._fit.covariance, model.triangulate(states))]
    for _ in range(20):
        F = rng.normal(0.0, 1e-3, (30, 30))
        cases.append((_random_cams(rng), F @ F.T,
                      rng.uniform([-0.2, -0.2, 0.3], [0.2, 0.2, 1.2], (5, 3))))
    for cams, covariance, P in cases:
        ok = rng.random(len(P)) > 0.2
        got = observability.sigma_of(cams, covariance, references, P, ok)
        want = _sigma_reference(cams, covariance, references, P, ok)
        assert np.array_equal(np.isinf(got).all(axis=1), ~ok) and np.isfinite(got[ok]).all()
        assert np.all(np.abs(got[ok] - want[ok]) <= 1e-10 * want[ok])
    assert sum(int(np.sum(np.isfinite(observability.sigma_of(
        cams, covariance, references, P)))) for cams, covariance, P in cases) == 2 * sum(
        len(P) for _, _, P in cases)


def _local_affine_reference(cams, c, P):
    """Numpy lens linearisation (n, 3, 3) of camera c at P: the compiled one's reference."""
    k, R, t, d = (a[c] for a in cams)
    Pc = P @ R.T + t
    xn = Pc[:, :2] / Pc[:, 2:3]
    xd, J_x = camera.distort(xn, d, jacobian='x')
    K2 = np.array([[k[0], k[2]], [0.0, k[1]]])
    Jh = K2 @ J_x @ np.linalg.inv(K2)
    A = np.zeros((len(P), 3, 3))
    A[:, :2, :2] = Jh
    A[:, :2, 2] = xd @ K2.T + k[3:5] - np.einsum('nij,nj->ni', Jh, xn @ K2.T + k[3:5])
    A[:, 2, 2] = 1.0
    return A


def _random_cams(rng):
    """Return a random rig in the model's distortion family (the compiled kernels' tests)."""
    k = np.array([[500.0, 490.0, 0.5, 320.0, 240.0], [510.0, 505.0, -0.3, 330.0, 235.0]])
    k = k + rng.normal(0.0, 5.0, k.shape)
    w = rng.normal(0.0, 0.1, (2, 3))
    R = np.array([np.linalg.qr(np.eye(3) + np.cross(np.eye(3), v))[0] for v in w])
    R *= np.sign(np.linalg.det(R))[:, None, None]
    t = np.array([[0.06, 0.0, 0.02], [-0.06, 0.0, 0.02]]) + rng.normal(0.0, 0.01, (2, 3))
    d = FAMILY[:, :4] * rng.uniform(0.0, 1.5)
    return k, R, t, d


def test_compiled_stereo_and_lens_maps_equal_the_numpy_references():
    """Random rigs, points in front: pixels, both Jacobians and the lens maps to 1e-10."""
    rng = np.random.default_rng(12)
    compared = 0
    for trial in range(40):
        cams = _random_cams(rng)
        P = rng.uniform([-0.2, -0.2, 0.3], [0.2, 0.2, 1.2], (7, 3))
        reference = _stereo_reference(cams, P)
        full = camera.stereo(cams, P, jacobian=True)
        for got, want in zip(full, reference):
            assert got.shape == want.shape
            assert np.all(np.abs(got - want) <= 1e-10 * np.maximum(np.abs(want).max(), 1.0))
        assert np.array_equal(camera.stereo(cams, P), full[0])
        uv, z, J, JP = camera.project(*cams, P, jacobian=True)       # both cameras at once
        assert uv.shape == (2, 7, 2) and J.shape == (2, 7, 2, 15) and JP.shape == (2, 7, 2, 3)
        for c in range(2):
            rows = slice(2 * c, 2 * c + 2)
            one = camera.project(*(a[c] for a in cams), P, jacobian=True)
            assert np.array_equal(one[0], full[0][:, rows]) and np.array_equal(one[0], uv[c])
            assert np.array_equal(one[2], full[1][:, rows, 15 * c:15 * c + 15])
            assert np.array_equal(one[3], full[2][:, rows]) and np.array_equal(one[3], JP[c])
            assert np.allclose(one[1], P @ cams[1][c, 2] + cams[2][c, 2], rtol=1e-12)
        A = camera.local_affines(cams, P)
        for c in range(2):
            want = _local_affine_reference(cams, c, P)
            assert np.all(np.abs(A[c] - want) <= 1e-10 * np.maximum(np.abs(want), 1.0))
            assert np.array_equal(camera.local_affine(cams, c, P), A[c])
        compared += len(P)
    print('points compared: %d' % compared)
    assert compared == 40 * 7


def _triangulate_reference(cams, states, iterations=10):
    """Numpy triangulation (SVD DLT, batched Gauss-Newton): the compiled one's reference."""
    n = len(states)
    _, R, t, d = cams
    x = camera.undistort(camera.normalised(cams, states), d)
    E = np.concatenate([R, t[:, :, None]], axis=2)
    A = np.empty((n, 4, 4))
    A[:, 0::2] = x[..., 0:1].transpose(1, 0, 2) * E[None, :, 2] - E[None, :, 0]
    A[:, 1::2] = x[..., 1:2].transpose(1, 0, 2) * E[None, :, 2] - E[None, :, 1]
    h = np.linalg.svd(A / np.linalg.norm(A, axis=2, keepdims=True))[2][:, -1]
    P = h[:, :3] / h[:, 3:4]
    for _ in range(iterations):
        uv, J = camera.stereo(cams, P, jacobian='point')
        Jt = J.transpose(0, 2, 1)
        P = P + np.linalg.solve(Jt @ J, -(Jt @ (uv - states)[..., None]))[..., 0]
    depth = (P @ np.swapaxes(R, 1, 2) + t[:, None, :])[..., 2]
    return P, np.all(depth > 0.0, axis=0)


def test_compiled_triangulation_equals_the_numpy_reference():
    """Random rigs in the model's distortion family, noisy states, some points behind."""
    rng = np.random.default_rng(11)
    compared = behind = 0
    for trial in range(60):
        cams = _random_cams(rng)
        P_true = rng.uniform([-0.2, -0.2, 0.3], [0.2, 0.2, 1.2], (8, 3))
        P_true[0, 2] = -0.6 if trial % 6 == 0 else P_true[0, 2]
        states = camera.stereo(cams, P_true) + rng.normal(0.0, 0.3, (8, 4))
        P, ok = camera.triangulate(cams, states)
        P_ref, ok_ref = _triangulate_reference(cams, states)
        assert np.array_equal(ok, ok_ref)
        behind += int(np.sum(~ok))
        scale = np.linalg.norm(P_ref[ok], axis=1)[:, None]
        assert np.all(np.abs(P[ok] - P_ref[ok]) <= 1e-10 * scale)
        compared += int(ok.sum())
    print('points compared %d of %d, behind a camera %d' % (compared, 60 * 8, behind))
    assert compared >= 0.9 * 60 * 8 and behind >= 10


def test_triangulation_refuses_what_it_cannot_place():
    cams = (np.array([[500.0, 500.0, 0.0, 320.0, 240.0]] * 2), np.array([np.eye(3)] * 2),
            np.array([[0.05, 0.0, 0.0], [-0.05, 0.0, 0.0]]), np.zeros((2, 4)))
    states = np.array([[320.0, 240.0, 320.0, 240.0],      # parallel rays: at infinity
                       [np.nan, 240.0, 300.0, 240.0],
                       [345.0, 240.0, 295.0, 240.0]])     # 1 m ahead
    P, ok = camera.triangulate(cams, states)
    assert ok.tolist() == [False, False, True] and np.all(np.isfinite(P))
    assert np.allclose(P[2], [0.0, 0.0, 1.0])


def test_last_triangulation_is_triangulate_and_hands_out_copies(observable_model):
    model, states = observable_model
    memo = camera.LastTriangulation()
    P, ok = camera.triangulate(model._cams, states)
    first, first_ok = memo(model._cams, states)
    first[:] = 0.0  # the caller's copy
    again, again_ok = memo(model._cams, states)
    assert np.array_equal(again, P) and np.array_equal(again_ok, ok) and ok.all()
    moved = (model._cams[0], model._cams[1], model._cams[2] + 0.01, model._cams[3])
    assert np.array_equal(memo(moved, states)[0], camera.triangulate(moved, states)[0])
    assert not np.array_equal(memo(moved, states)[0], P)


def test_sigma_px_after_parameters_equals_a_fresh_model(observable_model):
    model, states = observable_model
    fresh = RigModel(model.config)
    fresh.set_state(model.get_state())
    model.parameters(states)
    assert np.array_equal(model.sigma_px(states), fresh.sigma_px(states))


def test_dropping_a_point_from_the_prior_marginalises_it():
    """Schur complement: the kept block of the inverse is the inverse of the result."""
    rng = np.random.default_rng(3)
    cams = (np.ones((2, 5)), np.tile(np.eye(3), (2, 1, 1)), np.zeros((2, 3)), np.zeros((2, 4)))
    prior = InformationPrior(cams)
    size = 30 + 3 * 3
    root = rng.normal(size=(size + 5, size))
    prior.H, prior.g = root.T @ root, rng.normal(size=size)
    prior.ids, prior.points = np.array([2, 5, 9]), rng.normal(size=(3, 3))
    covariance = np.linalg.inv(prior.H)
    prior.drop(5)
    keep = np.r_[np.arange(33), np.arange(36, 39)]
    assert prior.ids.tolist() == [2, 9] and prior.H.shape == (36, 36)
    assert np.allclose(np.linalg.inv(prior.H), covariance[np.ix_(keep, keep)], rtol=1e-9)


def test_monitor_counters_round_trip():
    monitor = change.Monitor()
    values = np.arange(1, 11)
    values[6:8] = (1, 0)  # trusted, observable
    monitor.set_counters(values)
    assert monitor.trusted is True and monitor.observable is False
    assert monitor.counters().tolist() == values.tolist()


def test_start_candidates_in_order():
    kinds = start.candidates(None, 9, 640.0)
    assert [k for k, _ in kinds] == ['hand-eye'] * 3 + ['lifted'] * 6
    assert [a for _, a in kinds[:3]] == [320.0, 640.0, 1280.0]
    assert kinds[3][1].tolist() == list(range(9))
    assert all(len(a) < 9 for _, a in kinds[4:])
    assert start.candidates(object(), 9, 640.0)[0][0] == 'previous'
