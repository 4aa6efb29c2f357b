"""Each energy's force and Hessian block against float64 finite differences of its energy.

The oracle is the float64 energy of :mod:`newton_vbd.reference` (first checked to equal the
Warp energy at the same configuration), differentiated numerically: central differences for
the force, second differences for the Hessian. Configurations are random and non-degenerate,
stretched and compressed, with damping on and xᵗ ≠ x. Both membrane models are checked
(``triangles``: the default Neo-Hookean, ``triangles_stvk``: StVK).
"""

import numpy as np
import pytest
import warp as wp

from newton_vbd import reference
from newton_vbd.energies import aero, bending, membrane, membrane_nh, spring, tet
from newton_vbd.energies.aero import aero_energy, aero_force_hessian
from newton_vbd.energies.bending import bending_energy, bending_force_hessian
from newton_vbd.energies.membrane import stvk_membrane_energy, stvk_membrane_force_hessian
from newton_vbd.energies.membrane_nh import nh_membrane_energy, nh_membrane_force_hessian
from newton_vbd.energies.spring import spring_energy, spring_force_hessian
from newton_vbd.energies.tet import tet_energy, tet_force_hessian
from newton_vbd.types import AeroData, BendingData, SpringData, TetData, TriangleData

DT = 1.0 / 60.0
FD_STEP = 1.0e-4  # [m] on ~0.1–1 m elements: truncation ~1e-8, float64 rounding ~1e-12 relative
ENERGY_RTOL = 2.0e-5  # float32 kernel vs float64 oracle: ~7 digits, some lost to cancellation in F
FORCE_RTOL = 2.0e-4  # relative to the largest force/Hessian entry of the element, same reason
PSD_TOL = 1.0e-5  # smallest eigenvalue ≥ −PSD_TOL · ‖H‖ counts as PSD in float32

KINDS = {
    "springs": (spring_energy, spring_force_hessian, SpringData, 2),
    "triangles": (nh_membrane_energy, nh_membrane_force_hessian, TriangleData, 3),
    "triangles_stvk": (stvk_membrane_energy, stvk_membrane_force_hessian, TriangleData, 3),
    "bending": (bending_energy, bending_force_hessian, BendingData, 4),
    "tets": (tet_energy, tet_force_hessian, TetData, 4),
}


def _make_eval_kernel(energy_fn, force_hessian_fn, data_type):
    def evaluate(
        data: data_type,
        x: wp.array[wp.vec3],
        x_prev: wp.array[wp.vec3],
        dt: float,
        corner: int,
        energy_out: wp.array[float],
        force_out: wp.array[wp.vec3],
        hessian_out: wp.array[wp.mat33],
    ):
        energy_out[0] = energy_fn(0, -1, wp.vec3(0.0), x, x_prev, data, dt)
        f, h = force_hessian_fn(0, corner, x, x_prev, data, dt)
        force_out[0] = f
        hessian_out[0] = h

    return wp.kernel(evaluate, name=f"test_eval_{energy_fn.key}", module="unique")


EVAL_KERNELS = {kind: _make_eval_kernel(e, fh, d) for kind, (e, fh, d, _) in KINDS.items()}
TERMS = {
    "springs": spring.reference_terms,
    "triangles": membrane_nh.reference_terms,
    "triangles_stvk": membrane.reference_terms,
    "bending": bending.reference_terms,
    "tets": tet.reference_terms,
}


def _device_data(kind: str, corners: int, params: dict):
    """One-element Warp struct for ``kind`` holding ``params`` (float64 NumPy)."""
    f32 = lambda a: wp.array(np.asarray(a, dtype=np.float32), dtype=float)  # noqa: E731
    idx = wp.array(np.arange(corners, dtype=np.int32).reshape(1, corners), dtype=wp.int32)
    if kind == "springs":
        d = SpringData()
        d.indices, d.rest_length = idx, f32(params["rest_length"])
        d.stiffness, d.damping = f32(params["stiffness"]), f32(params["damping"])
    elif kind.startswith("triangles"):
        d = TriangleData()
        d.indices = idx
        d.Dm_inv = wp.array(params["inv_dm"].astype(np.float32), dtype=wp.mat22)
        d.area = f32(params["area"])
        mat = np.zeros((1, 5), np.float32)
        mat[0, :3] = params["mu"][0], params["lam"][0], params["damping"][0]
        d.materials = wp.array(mat, dtype=float)
    elif kind == "bending":
        d = BendingData()
        d.indices, d.rest_angle, d.rest_length = idx, f32(params["rest_angle"]), f32(params["rest_length"])
        d.properties = wp.array(np.array([[params["stiffness"][0], params["damping"][0]]], np.float32), dtype=float)
    else:
        d = TetData()
        d.indices = idx
        d.Dm_inv = wp.array(params["inv_dm"].astype(np.float32), dtype=wp.mat33)
        d.rest_volume = f32(params["volume"])
        d.materials = wp.array(
            np.array([[params["mu"][0], params["lam"][0], params["damping"][0]]], np.float32), dtype=float
        )
    return d


def _warp_eval(kind: str, X: np.ndarray, X_prev: np.ndarray, params: dict):
    """Warp energy, and force and Hessian block of every corner, for one element."""
    _, _, _, corners = KINDS[kind]
    data = _device_data(kind, corners, params)
    x = wp.array(X.astype(np.float32), dtype=wp.vec3)
    x_prev = wp.array(X_prev.astype(np.float32), dtype=wp.vec3)
    energy = wp.full(1, np.nan, dtype=float)  # pre-filled: an unwritten output fails
    forces, hessians = [], []
    for c in range(corners):
        force = wp.full(1, wp.vec3(np.nan), dtype=wp.vec3)
        hessian = wp.full(1, wp.mat33(np.full(9, np.nan)), dtype=wp.mat33)
        wp.launch(EVAL_KERNELS[kind], dim=1, inputs=[data, x, x_prev, DT, c], outputs=[energy, force, hessian])
        forces.append(force.numpy()[0])
        hessians.append(hessian.numpy()[0])
    return float(energy.numpy()[0]), np.array(forces), np.array(hessians)


def _oracle_energy(kind: str, X: np.ndarray, X_prev: np.ndarray, params: dict) -> np.ndarray:
    """float64 energy of a batch of configurations X (b, corners, 3)."""
    b = X.shape[0]
    tiled = {k: np.repeat(np.asarray(v), b, axis=0) for k, v in params.items()}
    return TERMS[kind](X, np.repeat(X_prev[None], b, axis=0), tiled, DT).energy


def _fd_force_hessian(kind, X, X_prev, params, corner):
    """−∂E/∂x_corner and ∂²E/∂x_corner² by central differences of the float64 energy."""
    h = FD_STEP
    e = np.eye(3) * h
    plus = np.array([X + np.outer(np.eye(len(X))[corner], e[a]) for a in range(3)])
    minus = np.array([X - np.outer(np.eye(len(X))[corner], e[a]) for a in range(3)])
    force = -(_oracle_energy(kind, plus, X_prev, params) - _oracle_energy(kind, minus, X_prev, params)) / (2 * h)
    hess = np.zeros((3, 3))
    for a in range(3):
        for b in range(3):
            cfg = []
            for sa, sb in ((1, 1), (1, -1), (-1, 1), (-1, -1)):
                Y = X.copy()
                Y[corner] += sa * e[a] + sb * e[b]
                cfg.append(Y)
            E = _oracle_energy(kind, np.array(cfg), X_prev, params)
            hess[a, b] = (E[0] - E[1] - E[2] + E[3]) / (4 * h * h)
    return force, hess


def _rotation(rng) -> np.ndarray:
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    return q if np.linalg.det(q) > 0 else -q


# ------------------------------------------------------------------ configurations


def _spring_case(rng, stretch: float):
    rest = rng.uniform(0.1, 0.5)
    direction = rng.normal(size=3)
    direction /= np.linalg.norm(direction)
    a = rng.normal(size=3)
    X = np.array([a + direction * rest * stretch, a])
    X_prev = X + rng.normal(scale=0.02, size=X.shape)
    params = {"rest_length": [rest], "stiffness": [rng.uniform(1e2, 1e4)], "damping": [rng.uniform(0.1, 10.0)]}
    return X, X_prev, params


def _triangle_rest(rng):
    """A random rest triangle: its 2-D rest edge matrix Dm and area."""
    Dm = np.array([[rng.uniform(0.1, 0.3), rng.uniform(-0.1, 0.1)], [0.0, rng.uniform(0.1, 0.3)]])
    return Dm, 0.5 * abs(np.linalg.det(Dm))


def _triangle_case(rng, stretch):
    Dm, area = _triangle_rest(rng)
    F = _rotation(rng)[:, :2] @ np.diag(stretch)  # 3×2 with singular values `stretch`
    Ds = F @ Dm
    x0 = rng.normal(size=3)
    X = np.array([x0, x0 + Ds[:, 0], x0 + Ds[:, 1]])
    params = {
        "inv_dm": np.linalg.inv(Dm)[None],
        "area": [area],
        "mu": [rng.uniform(1e2, 1e4)],
        "lam": [rng.uniform(1e2, 1e4)],
        "damping": [rng.uniform(0.1, 1.0)],
    }
    return X, params


def _tet_case(rng, stretch):
    Dm = np.triu(rng.uniform(-0.05, 0.05, size=(3, 3))) + np.diag(rng.uniform(0.1, 0.3, size=3))
    F = _rotation(rng) @ np.diag(stretch) @ _rotation(rng)
    x0 = rng.normal(size=3)
    Ds = F @ Dm
    X = np.array([x0, x0 + Ds[:, 0], x0 + Ds[:, 1], x0 + Ds[:, 2]])
    params = {
        "inv_dm": np.linalg.inv(Dm)[None],
        "volume": [np.linalg.det(Dm) / 6.0],
        "mu": [rng.uniform(1e3, 1e5)],
        "lam": [rng.uniform(1e3, 1e5)],
        "damping": [rng.uniform(1e-3, 1e-2)],
    }
    return X, params


def _bending_case(rng, fold: float):
    """A hinge: edge along a random direction, wings at angle π − fold apart."""
    R = _rotation(rng)
    length = rng.uniform(0.1, 0.3)
    v0, v1 = np.zeros(3), np.array([length, 0.0, 0.0])
    w = rng.uniform(0.1, 0.3)
    o0 = np.array([rng.uniform(0.0, length), w, 0.0])
    o1 = np.array([rng.uniform(0.0, length), -w * np.cos(fold), w * np.sin(fold)])
    X = (np.array([o0, o1, v0, v1]) @ R.T) + rng.normal(size=3)
    params = {
        "rest_angle": [rng.uniform(-0.5, 0.5)],
        "rest_length": [length],
        "stiffness": [rng.uniform(1.0, 10.0)],
        "damping": [rng.uniform(0.01, 0.1)],
    }
    return X, params


# ------------------------------------------------------------------ checks


def _assert_energy_and_force(kind, X, X_prev, params):
    energy, forces, hessians = _warp_eval(kind, X, X_prev, params)
    oracle = _oracle_energy(kind, X[None], X_prev, params)[0]
    assert energy == pytest.approx(oracle, rel=ENERGY_RTOL, abs=1e-9)
    results = []
    for c in range(len(X)):
        force_fd, hess_fd = _fd_force_hessian(kind, X, X_prev, params, c)
        # Near equilibrium forces vanish; measure them against the force of a 1 cm move instead.
        scale = max(np.abs(force_fd).max(), np.abs(hess_fd).max() * 0.01)
        np.testing.assert_allclose(forces[c], force_fd, rtol=0, atol=FORCE_RTOL * scale, err_msg=f"{kind} corner {c}")
        results.append((hessians[c].astype(np.float64), hess_fd))
    return results


def _assert_exact(results, kind):
    for c, (h, h_fd) in enumerate(results):
        scale = np.abs(h_fd).max()
        np.testing.assert_allclose(h, h_fd, rtol=0, atol=FORCE_RTOL * scale, err_msg=f"{kind} Hessian corner {c}")


def _assert_psd(h):
    eig = np.linalg.eigvalsh(0.5 * (h + h.T))
    assert eig.min() >= -PSD_TOL * max(np.abs(eig).max(), 1e-12), eig


def _assert_clamped_above_exact(results, kind, isotropic: bool):
    """Where the exact block may be indefinite: ours is PSD and = exact + a PSD correction."""
    for c, (h, h_fd) in enumerate(results):
        _assert_psd(h)
        diff = h - h_fd
        scale = max(np.abs(h_fd).max(), np.abs(h).max())
        _assert_psd(diff + FORCE_RTOL * scale * np.eye(3))
        if isotropic:  # the clamped term is a multiple of the identity
            np.testing.assert_allclose(
                diff, np.trace(diff) / 3 * np.eye(3), atol=FORCE_RTOL * scale, err_msg=f"{kind} {c}"
            )


@pytest.mark.parametrize("seed", range(3))
def test_spring(seed):
    rng = np.random.default_rng(seed)
    X, X_prev, params = _spring_case(rng, stretch=1.3)
    # xᵗ shorter than x: the damping tension adds to the elastic one, s > 0, no clamp.
    X_prev = np.array([X[1] + (X[0] - X[1]) * 0.9, X[1]])
    _assert_exact(_assert_energy_and_force("springs", X, X_prev, params), "springs")
    X, X_prev, params = _spring_case(rng, stretch=0.6)  # compressed: transverse term clamped
    _assert_clamped_above_exact(_assert_energy_and_force("springs", X, X_prev, params), "springs", isotropic=False)


@pytest.mark.parametrize("seed", range(3))
def test_membrane_stvk(seed):
    rng = np.random.default_rng(10 + seed)
    X, params = _triangle_case(rng, stretch=[1.3, 1.15])
    # Stretched and stretching (G > Gᵗ): S is positive definite, the block is exact.
    X_prev = X[0] + (X - X[0]) * 0.97
    _assert_exact(_assert_energy_and_force("triangles_stvk", X, X_prev, params), "triangles_stvk")
    X, params = _triangle_case(rng, stretch=[0.7, 1.1])  # compressed: (dᵀSd) I clamped
    X_prev = X + rng.normal(scale=0.01, size=X.shape)
    results = _assert_energy_and_force("triangles_stvk", X, X_prev, params)
    _assert_clamped_above_exact(results, "triangles_stvk", isotropic=True)


def _normal(X):
    n = np.cross(X[1] - X[0], X[2] - X[0])
    return n / np.linalg.norm(n)


@pytest.mark.parametrize("seed", range(3))
def test_membrane_neo_hookean(seed):
    """Newton's block (membrane_nh's docstring): exact where the area ratio J ≥ α; below it, the
    exact block plus a PSD term along the triangle's normal; the damping's Gauss–Newton part."""
    rng = np.random.default_rng(60 + seed)
    # Elastic part alone. Stretched past α = 1 + μ/(λ + μ) ≤ 2 in area: exact.
    X, params = _triangle_case(rng, [1.6, 1.4])
    params["damping"] = [0.0]
    _assert_exact(_assert_energy_and_force("triangles", X, X.copy(), params), "triangles")
    indefinite = 0
    for stretch in ([1.3, 1.15], [1.4, 0.9], [0.95, 0.98], [0.6, 0.8], [0.5, 1.4]):
        X, params = _triangle_case(rng, stretch)
        params["damping"] = [0.0]
        n = _normal(X)
        for c, (h, h_fd) in enumerate(_assert_energy_and_force("triangles", X, X.copy(), params)):
            _assert_psd(h)
            diff = h - h_fd  # c n̂ n̂ᵀ with c = −s ‖w‖²/J ≥ 0
            scale = max(np.abs(h_fd).max(), np.abs(h).max())
            along = n @ diff @ n
            assert along >= -FORCE_RTOL * scale
            np.testing.assert_allclose(diff, along * np.outer(n, n), atol=FORCE_RTOL * scale, err_msg=f"corner {c}")
            indefinite += np.linalg.eigvalsh(h_fd).min() < -PSD_TOL * np.abs(h_fd).max()
    assert indefinite  # states whose exact block is indefinite were among them
    # Damping alone (elastic part negligible, element enabled): the exact block less (dᵀ S_d d) I.
    for stretch in ([1.3, 1.15], [0.7, 1.1]):
        X, params = _triangle_case(rng, stretch)
        params["mu"], params["lam"] = [1e-30], [1e-30]
        X_prev = X + rng.normal(scale=0.01, size=X.shape)
        _assert_gauss_newton(_assert_energy_and_force("triangles", X, X_prev, params))


def _assert_gauss_newton(results):
    """Ours is PSD and the exact block minus an isotropic term (a multiple of the identity)."""
    for c, (h, h_fd) in enumerate(results):
        _assert_psd(h)
        diff = h - h_fd
        scale = max(np.abs(h_fd).max(), np.abs(h).max())
        np.testing.assert_allclose(diff, np.trace(diff) / 3 * np.eye(3), atol=FORCE_RTOL * scale, err_msg=f"{c}")


def test_neo_hookean_membrane_rest_and_uniaxial_stretch():
    """Closed form: E = 0 and zero force at rest (any rotation); a sheet stretched by s along one
    side and free across it contracts to the area ratio J = (λ' + μ) s² / (μ + λ' s²)."""
    rng = np.random.default_rng(70)
    X, params = _triangle_case(rng, [1.0, 1.0])
    energy, forces, _ = _warp_eval("triangles", X, X.copy(), params)
    scale = params["area"][0] * params["mu"][0] / 0.1  # a force of μA over a 0.1 m element
    assert abs(energy) < 1e-6 * params["area"][0] * params["mu"][0] and np.abs(forces).max() < 1e-5 * scale
    # Uniaxial: E(t) of F = diag(s, t) in float64 is minimal at the closed-form t.
    mu, lam, s = 1.0e3, 2.5e3, 2.0
    lam_p = lam + mu
    t_star = (lam_p + mu) * s / (mu + lam_p * s * s)
    ts = t_star * (1.0 + np.linspace(-1e-3, 1e-3, 201))
    X = np.zeros((ts.size, 3, 3))
    X[:, 1, 0], X[:, 2, 1] = s, ts
    data = {"inv_dm": np.repeat(np.eye(2)[None], ts.size, 0), "area": np.full(ts.size, 0.5)}
    data |= {"mu": np.full(ts.size, mu), "lam": np.full(ts.size, lam), "damping": np.zeros(ts.size)}
    energy = membrane_nh.reference_terms(X, X, data, DT).energy
    assert abs(ts[np.argmin(energy)] / t_star - 1.0) <= 1e-5  # the grid spacing


@pytest.mark.parametrize("seed", range(3))
def test_tet(seed):
    rng = np.random.default_rng(20 + seed)
    for stretch in ([1.3, 1.2, 1.1], [0.6, 0.8, 1.1], [0.5, 0.5, 0.5]):
        # Elastic part alone: exact in every state, compressed and stretched alike.
        X, params = _tet_case(rng, stretch)
        params["damping"] = [0.0]
        _assert_exact(_assert_energy_and_force("tets", X, X.copy(), params), "tets")
    X, params = _tet_case(rng, [1.3, 1.2, 1.1])
    X_prev = X[0] + (X - X[0]) * 0.97  # stretching: damping stress PD, exact
    _assert_exact(_assert_energy_and_force("tets", X, X_prev, params), "tets")
    X, params = _tet_case(rng, [0.8, 0.9, 1.05])
    X_prev = X + rng.normal(scale=0.01, size=X.shape)
    _assert_clamped_above_exact(_assert_energy_and_force("tets", X, X_prev, params), "tets", isotropic=True)


@pytest.mark.parametrize("seed", range(3))
def test_bending(seed):
    rng = np.random.default_rng(30 + seed)
    for fold in (0.3, -1.0, 2.5):
        X, params = _bending_case(rng, fold)
        X_prev = X + rng.normal(scale=0.01, size=X.shape)
        results = _assert_energy_and_force("bending", X, X_prev, params)
        for h, _ in results:
            _assert_psd(h)
        # At θ = θ₀ = θᵗ the Gauss–Newton block is the exact one.
        theta = reference.dihedral_angle(X[None])[0]
        params["rest_angle"] = [theta]
        _assert_exact(_assert_energy_and_force("bending", X, X.copy(), params), "bending")


def test_disabled_elements_carry_no_energy():
    rng = np.random.default_rng(40)
    X, params = _tet_case(rng, [1.2, 0.9, 1.0])
    params["mu"], params["lam"] = [0.0], [0.0]
    energy, forces, hessians = _warp_eval("tets", X, X + 0.01, params)
    assert energy == 0.0 and not forces.any() and not hessians.any()
    for kind in ("triangles", "triangles_stvk"):
        X, params = _triangle_case(rng, [1.2, 0.9])
        params["mu"], params["lam"] = [0.0], [0.0]
        energy, forces, hessians = _warp_eval(kind, X, X + 0.01, params)
        assert energy == 0.0 and not forces.any() and not hessians.any()


def test_damping_vanishes_for_rigid_motion():
    """xᵗ → x a rigid rotation plus translation: every damping force is zero (paper Sec. 3.3)."""
    rng = np.random.default_rng(50)
    R, t = _rotation(rng), rng.normal(size=3)
    cases = {
        "tets": _tet_case(rng, [1.0, 1.0, 1.0]),
        "triangles": _triangle_case(rng, [1.0, 1.0]),
        "triangles_stvk": _triangle_case(rng, [1.0, 1.0]),
        "bending": _bending_case(rng, 0.4),
    }
    for kind, (X, params) in cases.items():
        for key in ("mu", "lam", "stiffness"):
            if key in params:
                params[key] = [1e-30]  # elastic part negligible, element still enabled
        X_prev = (X - X.mean(0)) @ R.T + X.mean(0) + t
        _, forces, _ = _warp_eval(kind, X, X_prev, params)
        assert np.abs(forces).max() < 1e-5, (kind, forces)


# ------------------------------------------------------------------ aerodynamic drag and lift

AERO_RTOL = 1.0e-5  # float32 D and forces against float64: a few ulps of the largest entry


_eval_aero = _make_eval_kernel(aero_energy, aero_force_hessian, AeroData)


def _newton_aero_force(X, V, drag, lift):
    """Newton's SolverSemiImplicit force on each corner (eval_triangle, written out in float64)."""
    n = np.cross(X[1] - X[0], X[2] - X[0])
    area = 0.5 * np.linalg.norm(n)
    n /= np.linalg.norm(n)
    v = (V[0] + V[1] + V[2]) * 0.3333
    v_hat = v / np.linalg.norm(v)
    f_drag = v * (drag * area * abs(np.dot(n, v)))
    f_lift = n * (lift * area * (0.5 * np.pi - np.arccos(np.clip(np.dot(n, v_hat), -1.0, 1.0)))) * np.dot(v, v)
    return -(f_drag + f_lift)


@pytest.mark.parametrize("flow", ["oblique", "face_on", "edge_on", "grazing"])
def test_aero_is_newtons_force_and_its_energy(flow):
    """energies/aero.py: at the step start D vᵗ is Newton's semi-implicit drag and lift (both signs of
    n·v, face-on flow where asin's slope is infinite, edge-on flow where lift vanishes, and a grazing
    angle below the asin c / c series' switch); at x ≠ xᵗ the Warp force −D v̄ and block (a/h) D are
    the float64 energy's central differences, the block exact and PSD."""
    rng = np.random.default_rng(80)
    X_prev, _ = _triangle_case(rng, [1.1, 0.9])
    n = _normal(X_prev)
    tangent = np.cross(n, rng.normal(size=3))
    tangent /= np.linalg.norm(tangent)
    direction = {"oblique": 0.6 * n + 0.8 * tangent, "face_on": -n, "edge_on": tangent, "grazing": 5e-4 * n + tangent}
    V = 2.5 * direction[flow] / (3 * 0.3333) + rng.normal(scale=0.2, size=(3, 3)) * (flow == "oblique")
    drag, lift = 3.0, 7.0
    dev = {"x_prev": wp.array(X_prev.astype(np.float32), dtype=wp.vec3)}
    data = AeroData()
    data.indices = wp.array(np.arange(3, dtype=np.int32).reshape(1, 3), dtype=wp.int32)
    data.materials = wp.array(np.array([[0.0, 0.0, 0.0, drag, lift]], np.float32), dtype=float)
    data.coefficients = wp.full(1, wp.mat33(np.full(9, np.nan)), dtype=wp.mat33)
    aero.begin_step(data, dev["x_prev"], wp.array(V.astype(np.float32), dtype=wp.vec3), "cpu")
    D = data.coefficients.numpy()[0].astype(np.float64)
    # Newton's force at the step start (in float64 from the float32 inputs the kernel saw).
    X32, V32 = X_prev.astype(np.float32).astype(np.float64), V.astype(np.float32).astype(np.float64)
    force = _newton_aero_force(X32, V32, drag, lift)
    v_bar = 0.3333 * V32.sum(axis=0)
    # Forces against their face-on size A (k_d + k_l) |v̄|² (edge-on flow has almost none).
    area = 0.5 * np.linalg.norm(np.cross(X32[1] - X32[0], X32[2] - X32[0]))
    scale = area * (drag + lift) * (v_bar @ v_bar)
    np.testing.assert_allclose(-D @ v_bar, force, rtol=0.0, atol=AERO_RTOL * scale)
    params = {"drag": np.array([drag]), "lift": np.array([lift])}
    D64 = aero.reference_matrix(X32[None], V32[None], params)[0]
    np.testing.assert_allclose(D, D64, rtol=0.0, atol=AERO_RTOL * np.abs(D64).max())
    assert np.linalg.eigvalsh(D64).min() >= -1e-12 * np.abs(D64).max()
    if flow == "edge_on":
        assert np.abs(force).max() < AERO_RTOL * scale  # no drag (|n·v̄| = 0) and no lift (asin 0)
    # The term at an iterate x: energy, force and block against the float64 energy.
    # (float32 values: v̄(x) = a Σ (x − xᵗ)/h cancels, so the oracle takes the kernel's own inputs)
    X = (X_prev + DT * V + rng.normal(scale=0.003, size=(3, 3))).astype(np.float32).astype(np.float64)
    prev = aero.reference_prev(X32[None], params, V32[None])
    prev["D"] = D[None]  # the device's D (checked above): the rest checks the term given D

    def energy(Y):
        return aero.reference_terms(Y, None, params, DT, prev={k: np.repeat(v, Y.shape[0], 0) for k, v in prev.items()})

    x = wp.array(X.astype(np.float32), dtype=wp.vec3)
    e_out = wp.full(1, np.nan, dtype=float)
    for c in range(3):
        f_out = wp.full(1, wp.vec3(np.nan), dtype=wp.vec3)
        h_out = wp.full(1, wp.mat33(np.full(9, np.nan)), dtype=wp.mat33)
        wp.launch(_eval_aero, dim=1, inputs=[data, x, dev["x_prev"], DT, c], outputs=[e_out, f_out, h_out])
        e = np.eye(3) * FD_STEP
        plus = energy(np.array([X + np.outer(np.eye(3)[c], e[a]) for a in range(3)])).energy
        minus = energy(np.array([X - np.outer(np.eye(3)[c], e[a]) for a in range(3)])).energy
        f_fd = -(plus - minus) / (2 * FD_STEP)
        np.testing.assert_allclose(f_out.numpy()[0], f_fd, rtol=0.0, atol=FORCE_RTOL * np.abs(f_fd).max())
        np.testing.assert_allclose(h_out.numpy()[0], (0.3333 / DT) * D, rtol=0.0, atol=AERO_RTOL * np.abs(D).max() / DT)
    assert float(e_out.numpy()[0]) == pytest.approx(float(energy(X[None]).energy[0]), rel=ENERGY_RTOL)
