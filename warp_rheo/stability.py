"""The largest stable time step of a scene, estimated before running (docs/model.md §6).

``warp-rheo check SCENE`` prints the estimate and one line per term; ``warp-rheo run`` calls
:func:`check_dt` and refuses a step above the estimate (exit code 2) unless ``--force``.

How the estimate is made (semi-implicit Euler, every force from the start of the step):

* **Penalty and lattice oscillation.** A mode with ``w^2 = k / m`` and ``gamma = c / m`` is stable for
  ``w^2 dt^2 + 2 gamma dt < 4`` (docs/model.md §6), i.e. ``dt < (sqrt(gamma^2 + 4 w^2) - gamma) / w^2``.
  For the floor, the contact and the pointer coupling, ``w^2`` and ``gamma`` are those of one point (the
  lightest) or of the two-body mode sphere/point. For the lattice, ``w^2`` is the largest eigenvalue of the
  mass-weighted linearised stiffness ``M^-1/2 K M^-1/2`` (edges ``kv cd / (cv + cd)``, area and volume at
  rest; the unit-vector forms are not symmetric and their symmetric part is used) and ``gamma`` the largest
  of the damping ``M^-1/2 C M^-1/2``, both by power iteration (or a dense eigen-solve for small lattices).
  Above ``POWER_MAX_POINTS`` points they are the Gershgorin bound, computed on the sub-lattice of
  :func:`representative_dims` (every local configuration of the lattice, a few hundred points): the same
  bound as on the full lattice, in milliseconds and without its arrays (150^3 took 79 s and 13.4 GB before).
  The *combined* term adds the floor (on every surface point), the contact and the spheres to the lattice
  with the triangle inequality, so it bounds the whole system. Every oscillation term is ``OSCILLATION_MARGIN``
  (0.75) times its linear limit: a penalty contact is one-sided, and near the linear limit each impact leaves
  with more energy than it came with (stress suite: the floor at 10x-1000x its paper stiffness gains energy at
  1.0x the linear limit, not at 0.75x).
* **Edge state.** ``a`` is advanced with the start-of-step ``Xdot``. Linearised about rest (``u = a X - L``,
  ``rho = cd / (cv + cd)``), ``u_{n+1} - u_n = dt (a Xdot_{n+1} + (rho - a) Xdot_n - kv u_n / (cv + cd))``:
  a fraction ``beta = rho - a`` of the edge's elastic state is integrated explicitly, which acts on the
  points as a damping ``-dt beta K_e`` (``K_e`` the edge stiffness). A mode ``phi`` of the stiffness grows
  when ``dt beta phi^T K_e phi > phi^T C phi``, so ``dt < min_phi (phi^T C phi) / (beta phi^T K_e phi)``.
  With ``axial`` damping ``C = (cv / kv) K_e`` and the limit is ``cv / (beta kv)`` for every mode; the paper's
  form adds ``cv a`` on the transverse relative velocity, which raises it by ``1 + a t_phi / rho`` with
  ``t_phi`` the mode's transverse-to-axial share. ``cv / (beta kv)`` is a rigorous bound for both forms
  (``C - dt beta K_e`` stays positive semi-definite); the modal minimum is computed densely for lattices of up
  to ``MODAL_MAX_POINTS`` points. ``beta`` is taken at ``EDGE_STRAIN_MARGIN`` (10 %) compression, where it is
  largest (``1 - a`` grows as ``1 / (1 + strain)``). This is the instability that a plain stiffness eigenvalue
  misses: it does not depend on the mass or the stiffness, only on ``cv / kv`` (paper scene: 2.06e-3 s with
  the paper's damping, 1.44e-3 s axial; at rest, without the margin, 2.29e-3 s and 1.60e-3 s; the stress suite
  measures energy gain from 2.40e-3 s and 1.67e-3 s). It vanishes with ``edge_state_update = "end_of_step"``.
* **Edge relaxation.** ``u' = -kv u / (cv + cd)`` by explicit Euler: ``dt < 2 (cv + cd) / kv``.

The estimate is the smallest of these. Not covered: several simultaneous contacts on one point (each adds its
stiffness), the paper force clamp (it switches damping off), large rotations of the lattice.
"""

from __future__ import annotations

import argparse
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .errors import UserError
from .scene import Scene

__all__ = ["StabilityError", "Term", "StabilityEstimate", "estimate_dt", "check_dt", "register",
           "mechanical_energy", "single_mode_dt", "EDGE_STRAIN_MARGIN", "OSCILLATION_MARGIN", "MODAL_MAX_POINTS"]

EDGE_STRAIN_MARGIN = 0.1  # compression at which beta = rho - a is evaluated (beta grows as 1 / (1 - strain))
MODAL_MAX_POINTS = 343  # dense modal analysis of the edge-state term up to this many points (7 x 7 x 7)
POWER_ITERATIONS = 80
POWER_MAX_POINTS = 20_000  # above this the lattice terms use the Gershgorin bound (one pass) instead
MODAL_LIMIT_POINTS = 3_000  # `--method modal` above this would need gigabytes for its dense matrices
POWER_MARGIN = 1.05  # power iteration approaches the largest eigenvalue from below
RK4_HALF_DISK = 2.6156  # radius of the largest left half-disk inside RK4's stability region
RK4_REAL_AXIS = 2.7853  # RK4's stability interval on the negative real axis
OSCILLATION_MARGIN = 0.75  # of the linear limit: near it a one-sided penalty contact pumps energy at every impact


class StabilityError(UserError):
    """A time step above the stable estimate; the message gives the estimate, the limit and a suggestion."""


@dataclass(frozen=True)
class Term:
    """One stability limit: ``dt_max`` [s] (``inf``: no limit), what it is, and the numbers behind it."""

    key: str
    name: str
    dt_max: float
    detail: str


@dataclass
class StabilityEstimate:
    """The stable-step estimate of one scene: the smallest ``Term.dt_max``, and every term."""

    terms: list[Term]
    dt: float  # the scene's step [s]
    substeps: int
    method: str  # "modal" (dense eigen-solve of the edge-state term) or "bound"
    extra: dict = field(default_factory=dict)

    @property
    def dt_max(self) -> float:
        """Largest stable (sub)step [s]."""
        return min((t.dt_max for t in self.terms), default=math.inf)

    @property
    def limiting(self) -> Term:
        return min(self.terms, key=lambda t: t.dt_max)

    @property
    def dt_step(self) -> float:
        """The step the integrator takes: ``dt / substeps`` [s]."""
        return self.dt / self.substeps

    @property
    def stable(self) -> bool:
        return self.dt_step <= self.dt_max

    def suggested_dt(self) -> float:
        """A round step at or below the estimate (two significant digits, rounded down) [s]."""
        return _round_down(self.dt_max)

    def suggested_substeps(self) -> int | None:
        """Substeps that bring ``dt / substeps`` under the estimate (None if no finite count does)."""
        if not self.dt_max > 0 or not math.isfinite(self.dt / self.dt_max):
            return None
        return max(1, math.ceil(self.dt / self.dt_max * (1 + 1e-12)))

    def message(self) -> str:
        """One line: the step, the estimate, the limiting term and what to do."""
        lim = self.limiting
        step = f"simulation.dt = {self.dt:.3g} s" + (f" / {self.substeps} substeps" if self.substeps > 1 else "")
        if not self.dt_max > 0:
            return (f"{step} is unstable at any time step: {lim.name} ({lim.detail}); set "
                    f"simulation.edge_state_update=\"end_of_step\" or give the edges damping (material.cv > 0), "
                    f"or --force to run anyway")
        n = self.suggested_substeps()
        alt = " or simulation.edge_state_update=\"end_of_step\"" if lim.key == "edge_state" else ""
        return (f"{step} exceeds the stable estimate {self.dt_max:.3g} s, limited by {lim.name} "
                f"({lim.detail}); use --dt {self.suggested_dt():.3g} or --set simulation.substeps={n}{alt}, "
                f"or --force to run anyway")

    def lines(self) -> list[str]:
        """The report of ``warp-rheo check``: the estimate, then one line per term."""
        verdict = "ok" if self.stable else "ABOVE the estimate"
        out = [f"stable time step estimate: {self.dt_max:.4g} s (limited by {self.limiting.name}; method "
               f"{self.method})",
               f"scene step: {self.dt_step:.4g} s (dt {self.dt:.4g} s / {self.substeps} substeps): {verdict}"]
        if not self.stable and self.dt_max > 0:
            out.append(f"suggested: dt <= {self.suggested_dt():.3g} s, or {self.suggested_substeps()} substeps")
        w = max(len(t.name) for t in self.terms)
        for t in sorted(self.terms, key=lambda t: t.dt_max):
            dtxt = "no limit" if not math.isfinite(t.dt_max) else f"{t.dt_max:.4g} s"
            out.append(f"  {t.name:<{w}}  dt < {dtxt:<11} {t.detail}")
        return out

    def to_dict(self) -> dict:
        return {"dt_max": self.dt_max, "dt": self.dt, "substeps": self.substeps, "dt_step": self.dt_step,
                "stable": self.stable, "limiting": self.limiting.key, "method": self.method,
                "suggested_dt": self.suggested_dt() if self.dt_max > 0 else None,
                "suggested_substeps": self.suggested_substeps(),
                "terms": [{"key": t.key, "name": t.name, "dt_max": t.dt_max if math.isfinite(t.dt_max) else None,
                           "detail": t.detail} for t in self.terms], **self.extra}


def _round_down(x: float) -> float:
    if not (x > 0 and math.isfinite(x)):
        return x
    e = math.floor(math.log10(x)) - 1
    return math.floor(x / 10.0**e * (1 + 1e-9)) * 10.0**e


def single_mode_dt(w2: float, gamma: float) -> float:
    """Largest ``dt`` with ``w2 dt^2 + 2 gamma dt < 4`` (one mode of semi-implicit Euler) [s]."""
    if w2 <= 0.0:
        return 2.0 / gamma if gamma > 0.0 else math.inf
    return (math.sqrt(gamma * gamma + 4.0 * w2) - gamma) / w2


# ---- the linearised lattice ------------------------------------------------------------------------------

def _shape_vectors(grad: np.ndarray, gradient: bool) -> np.ndarray:
    """The per-vertex shape vectors G of MODEL.md's area and volume forces from the measure's gradient
    [elements, vertices, 3]: grad / mean |grad| (gradient form), or each unit gradient less the mean of the
    other vertices' (unit form)."""
    if gradient:
        return grad / np.linalg.norm(grad, axis=2).mean(1)[:, None, None]
    u = grad / np.linalg.norm(grad, axis=2, keepdims=True)
    return u - (u.sum(1, keepdims=True) - u) / (grad.shape[1] - 1)


def _estimate_objects(scene: Scene, method: str, integrator: str) -> StabilityEstimate:
    """Several objects (``[[objects]]``): each estimated as the scene's only object (its lattice, masses and own
    material; the sphere and floor as given), the terms of all of them, each named by its object. The
    object-object contact is taken as the sphere contact's penalty is (not added on top: a known limit)."""
    from .scene import OBJECT_ENTRY_KEYS, scene_from_dict

    terms, extra, first = [], {}, None
    for i, o in enumerate(scene.objects):
        tables = scene.to_dict()
        tables.pop("objects", None)
        entry = {k: (str(v) if isinstance(v, Path) else v) for k, v in o.as_dict().items()
                 if k not in OBJECT_ENTRY_KEYS and v is not None}
        tables["object"] = entry
        tables["material"].update(o.material)
        est = estimate_dt(scene_from_dict(tables, scene.path), method=method, integrator=integrator)
        first = first or est
        terms += [Term(t.key, f"objects[{i}]: {t.name}", t.dt_max, t.detail) for t in est.terms]
        extra[f"objects[{i}]"] = est.extra
    return StabilityEstimate(terms, first.dt, first.substeps, first.method, extra)


def object_points(scene: Scene) -> int:
    """The object's point count: the box's, or a mesh object's lattice's."""
    if scene.object.mesh is None:
        return math.prod(int(d) for d in scene.object.points_per_side)
    from .model import object_lattice

    return object_lattice(scene).point_count


class _Linearised:
    """Stiffness ``K`` and damping ``C`` of the lattice linearised about its rest state, as products with
    [N, 3] arrays (NumPy scatter-adds), and as dense matrices for small lattices."""

    def __init__(self, scene: Scene, dims=None):
        from .builder import build_lattice, point_masses, surface_adjacency

        o, mat = scene.object, scene.material
        if o.mesh is not None:  # a mesh object: its own lattice, whole (docs/shapes.md)
            from .model import object_lattice

            lat = object_lattice(scene)
            share = 1.0
        else:
            full = tuple(int(d) for d in o.points_per_side)
            dims = full if dims is None else tuple(int(d) for d in dims)
            lat = build_lattice(dims, o.spacing, o.center)
            # a sub-lattice carries the full lattice's point masses: equal shares of M, or M by lumped tet volume
            cells = math.prod(d - 1 for d in dims) / math.prod(d - 1 for d in full)
            share = lat.point_count / math.prod(full) if o.mass_distribution == "equal" else cells
        self.lattice = lat
        self.n = lat.point_count
        self.mass = point_masses(lat, o.mass * share, o.mass_distribution)
        x = lat.points
        self.edges = lat.edges.astype(np.int64)
        d = x[self.edges[:, 1]] - x[self.edges[:, 0]]
        self.e1 = d / np.linalg.norm(d, axis=1)[:, None]
        kv, cv, cd, a = mat.kv, mat.cv, mat.cd, mat.a0
        self.rho = cd / (cv + cd)
        self.k_axial = kv * self.rho
        self.c_axial = cv * self.rho
        self.c_transverse = cv * a if mat.voigt_damping == "paper" else 0.0
        gradient = mat.shape_forces == "gradient"
        # volume: F = -(k / |V0|) G (grad V . dx); G = unit-vector combination, or grad V / g0 (gradient form)
        t = x[lat.tets]
        ra, rb, rc = t[:, 0] - t[:, 3], t[:, 1] - t[:, 3], t[:, 2] - t[:, 3]
        gv = np.stack([np.cross(rb, rc), np.cross(rc, ra), np.cross(ra, rb)], 1) / 6.0
        gv = np.concatenate([gv, -gv.sum(1, keepdims=True)], 1)
        v0 = np.abs(np.einsum("ij,ij->i", ra, gv[:, 0]))
        self.tet = (lat.tets.astype(np.int64), mat.k_volume / v0, _shape_vectors(gv, gradient), gv)
        # area: the same with the area gradient of each surface triangle
        p = x[lat.tris]
        nrm = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
        a0 = 0.5 * np.linalg.norm(nrm, axis=1)
        nhat = nrm / (2.0 * a0)[:, None]
        opp = np.stack([p[:, 2] - p[:, 1], p[:, 0] - p[:, 2], p[:, 1] - p[:, 0]], 1)  # edge opposite each vertex
        ga = 0.5 * np.cross(opp, nhat[:, None, :])  # dArea/dx_k: in-plane, away from the opposite edge
        self.tri = (lat.tris.astype(np.int64), mat.k_area / a0, _shape_vectors(ga, gradient), ga)
        self.surface = surface_adjacency(lat)["svert"].astype(np.int64)

    # matrix-free products ------------------------------------------------------------------------
    def _scatter(self, idx: np.ndarray, vals: np.ndarray) -> np.ndarray:
        out = np.zeros((self.n, 3))
        for c in range(3):
            out[:, c] = np.bincount(idx.ravel(), weights=vals[..., c].ravel(), minlength=self.n)
        return out

    def _edge_op(self, v: np.ndarray, k_par: float, k_perp: float) -> np.ndarray:
        i, j = self.edges[:, 0], self.edges[:, 1]
        dv = v[j] - v[i]
        par = np.einsum("ij,ij->i", dv, self.e1)[:, None] * self.e1
        f = k_par * par + k_perp * (dv - par)
        return self._scatter(np.concatenate([i, j]), np.concatenate([-f, f]))

    def _shape_op(self, v: np.ndarray, elems, transpose: bool) -> np.ndarray:
        idx, coef, gshape, grad = elems
        left, right = (grad, gshape) if transpose else (gshape, grad)
        s = coef * np.einsum("tkc,tkc->t", right, v[idx])
        return self._scatter(idx, s[:, None, None] * left)

    def stiffness(self, v: np.ndarray, symmetric: bool = True) -> np.ndarray:
        """``K v`` (or its symmetric part) of edges, area and volume [N/m * m]."""
        out = self._edge_op(v, self.k_axial, 0.0)
        for elems in (self.tet, self.tri):
            if elems[1].size and elems[1][0] > 0:
                kv = self._shape_op(v, elems, False)
                out += 0.5 * (kv + self._shape_op(v, elems, True)) if symmetric else kv
        return out

    def damping(self, v: np.ndarray) -> np.ndarray:
        return self._edge_op(v, self.c_axial, self.c_transverse)

    def floor_diag(self, k: float) -> np.ndarray:
        """Floor penalty on every surface point, along Y: diagonal of ``K`` or ``C``, shape [N, 3]."""
        d = np.zeros((self.n, 3))
        d[self.surface, 1] = k
        return d

    # dense -----------------------------------------------------------------------------------------
    def dense_edges(self, k_par: float, k_perp: float) -> np.ndarray:
        n3 = 3 * self.n
        out = np.zeros((n3, n3))
        par = np.einsum("ei,ej->eij", self.e1, self.e1)
        blk = k_par * par + k_perp * (np.eye(3)[None] - par)
        i, j = self.edges[:, 0], self.edges[:, 1]
        r = np.arange(3)
        for a, b, s in ((i, i, 1.0), (j, j, 1.0), (i, j, -1.0), (j, i, -1.0)):
            rows = (3 * a[:, None, None] + r[None, :, None]).repeat(3, 2)
            cols = (3 * b[:, None, None] + r[None, None, :]).repeat(3, 1)
            np.add.at(out, (rows.ravel(), cols.ravel()), s * blk.ravel())
        return out

    def dense_shapes(self) -> np.ndarray:
        n3 = 3 * self.n
        out = np.zeros((n3, n3))
        for idx, coef, gshape, grad in (self.tet, self.tri):
            if not idx.size or coef[0] == 0:
                continue
            k = idx.shape[1]
            dofs = (3 * idx[:, :, None] + np.arange(3)[None, None, :]).reshape(len(idx), 3 * k)
            blk = coef[:, None, None] * np.einsum("ta,tb->tab", gshape.reshape(len(idx), -1),
                                                  grad.reshape(len(idx), -1))
            blk = 0.5 * (blk + blk.transpose(0, 2, 1))
            rows = np.repeat(dofs[:, :, None], 3 * k, 2)
            cols = np.repeat(dofs[:, None, :], 3 * k, 1)
            np.add.at(out, (rows.ravel(), cols.ravel()), blk.ravel())
        return out


def representative_dims(dims) -> tuple[int, int, int]:
    """Points per side of the smallest lattice that holds every local configuration of a lattice of ``dims``.

    A point's row of ``K`` (and of ``C``, and the floor's diagonal) depends only on the elements around it: on
    which faces of the box it lies and on the parity of ``x + y + z`` (the alternating 5-tet split). A side of
    more than 8 points is cut to 6 or 7, the same parity (so the far face keeps its parity), which leaves interior
    points of both parities next to every face. Its Gershgorin row sums are then those of the full lattice: the
    same maximum, computed on a few hundred points instead of millions.
    """
    return tuple(int(d) if d <= 8 else 6 + (int(d) % 2) for d in dims)


def _gershgorin(lin: _Linearised, k_par: float, k_perp: float, shapes: bool, diag=None) -> float:
    """Gershgorin bound of the largest eigenvalue of ``M^-1 K`` (rigorous, one pass: for large lattices).

    ``K`` = the edges (``k_par`` along, ``k_perp`` across) + the symmetric part of the area and volume terms
    (if ``shapes``) + a diagonal ``diag`` [N, 3] (the floor)."""
    rows = np.zeros((lin.n, 3))
    par = np.einsum("ei,ej->eij", lin.e1, lin.e1)
    blk = np.abs(k_par * par + k_perp * (np.eye(3)[None] - par)).sum(2)  # [E, 3]: |block| row sums
    for c in range(3):
        for end in range(2):
            rows[:, c] += np.bincount(lin.edges[:, end], weights=2.0 * blk[:, c], minlength=lin.n)
    if shapes:
        for idx, coef, gshape, grad in (lin.tet, lin.tri):
            if not idx.size or coef[0] == 0:
                continue
            g, d = np.abs(gshape.reshape(len(idx), -1)), np.abs(grad.reshape(len(idx), -1))
            # row sums of |sym(G grad^T)|: (|g_i| sum|d| + |d_i| sum|g|) / 2
            el = 0.5 * coef[:, None] * (g * d.sum(1, keepdims=True) + d * g.sum(1, keepdims=True))
            el = el.reshape(len(idx), idx.shape[1], 3)
            for c in range(3):
                rows[:, c] += np.bincount(idx.ravel(), weights=el[:, :, c].ravel(), minlength=lin.n)
    if diag is not None:
        rows += np.abs(diag)
    return float(np.max(rows / lin.mass[:, None]))


def _power_max(op, n: int, inv_sqrt_m: np.ndarray, iterations: int = POWER_ITERATIONS) -> float:
    """Largest eigenvalue of ``M^-1/2 op M^-1/2`` (a symmetric, positive semi-definite operator) by power
    iteration from a fixed pseudo-random start; the Rayleigh quotient of the last iterate."""
    rng = np.random.default_rng(12345)
    y = rng.standard_normal((n, 3))
    y /= np.linalg.norm(y)
    lam = 0.0
    for _ in range(iterations):
        z = inv_sqrt_m[:, None] * op(inv_sqrt_m[:, None] * y)
        lam = float(np.sum(z * y))
        nz = np.linalg.norm(z)
        if nz == 0.0:
            return 0.0
        y = z / nz
    return max(lam, 0.0)


# ---- the estimate ----------------------------------------------------------------------------------------

def estimate_dt(scene: Scene, method: str = "auto", integrator: str = "euler") -> StabilityEstimate:
    """Estimate the largest stable step of ``scene`` (see the module docstring).

    Args:
        method: "auto" (dense modal edge-state term when the lattice has at most ``MODAL_MAX_POINTS``
            points, else the bound), "modal" (always dense), or "bound" (cheap, never above "modal").
        integrator: "euler" (semi-implicit Euler, docs/model.md §6: what ``warp-rheo run`` uses) or "rk4"
            (``warp_rheo.integrators.RungeKuttaSimulator``): every oscillation mode ``|lambda| <= max(w, gamma)``
            must lie in RK4's stability region, which holds the left half-disk ``|h lambda| <= 2.6156``; the
            Voigt fraction has no lag; the relaxation needs ``dt kv / (cv + cd) <= 2.785``.
    """
    if method not in ("auto", "modal", "bound"):
        raise ValueError(f"method must be auto, modal or bound, got {method!r}")
    if len(scene.objects) > 1:
        return _estimate_objects(scene, method, integrator)
    if integrator not in ("euler", "rk4"):
        raise ValueError(f"integrator must be euler or rk4 (RK2 is unstable for undamped oscillation at any dt), "
                         f"got {integrator!r}")
    rk4 = integrator == "rk4"

    def _osc(w2, gamma):
        if rk4:
            return OSCILLATION_MARGIN * RK4_HALF_DISK / max(math.sqrt(max(w2, 0.0)), gamma, 1e-300)
        return OSCILLATION_MARGIN * single_mode_dt(w2, gamma)

    def _lin(w2, gamma):
        lim = _osc(w2, gamma) / OSCILLATION_MARGIN
        return f"{OSCILLATION_MARGIN:g} x linear limit {lim:.3g} s" + (" (RK4)" if rk4 else "")

    mat, fl, c, sim = scene.material, scene.floor, scene.contact, scene.simulation
    n_points = object_points(scene)
    if method == "modal" and n_points > MODAL_LIMIT_POINTS:
        raise StabilityError(f"--method modal: a dense eigen-solve of {n_points:,} points needs about "
                             f"{(3 * n_points) ** 2 * 8 * 3 / 1e9:.3g} GB; use --method auto or bound (at most "
                             f"{MODAL_LIMIT_POINTS:,} points for modal)")
    modal = (method == "modal" or (method == "auto" and n_points <= MODAL_MAX_POINTS))
    big = n_points > POWER_MAX_POINTS and not modal and scene.object.mesh is None
    # a large lattice: the Gershgorin bound on the sub-lattice that holds all its local configurations
    lin = _Linearised(scene, representative_dims(scene.object.points_per_side) if big else None)
    m_min = float(lin.mass.min())
    inv_sqrt_m = 1.0 / np.sqrt(lin.mass)
    terms: list[Term] = []
    extra: dict = {}

    # -- single penalties
    if fl.enabled:
        w2, g = fl.stiffness / m_min, fl.damping / m_min
        terms.append(Term("floor", "floor penalty (lightest point)", _osc(w2, g),
                          f"k_floor/m = {w2:.3g} 1/s^2, c_floor/m = {g:.3g} 1/s, m = {m_min:.3g} kg; "
                          f"{_lin(w2, g)}"))
    bodies = []  # (label, mass, own w2, own gamma)
    if scene.sphere.enabled:
        s = scene.sphere
        bodies.append(("sphere", s.mass, fl.stiffness / s.mass if fl.enabled else 0.0,
                       fl.damping / s.mass if fl.enabled else 0.0))
    if scene.pointer.enabled:
        p = scene.pointer
        bodies.append(("pointer", p.mass, (p.coupling_stiffness + (fl.stiffness if fl.enabled else 0.0)) / p.mass,
                       (p.coupling_damping + (fl.damping if fl.enabled else 0.0)) / p.mass))
    contact_w2 = contact_g = 0.0
    for label, mb, w2_own, g_own in bodies:
        w2c, gc = c.stiffness * (1.0 / mb + 1.0 / m_min), c.damping * (1.0 / mb + 1.0 / m_min)
        contact_w2 += w2c
        contact_g += gc
        terms.append(Term(f"contact_{label}", f"contact penalty ({label} vs lightest point)",
                          _osc(w2c, gc), f"k_contact (1/m_{label} + 1/m) = {w2c:.3g} 1/s^2, "
                          f"c_contact (...) = {gc:.3g} 1/s; {_lin(w2c, gc)}"))
        if w2_own > 0 or g_own > 0:
            what = "floor" if label == "sphere" else "coupling + floor"
            terms.append(Term(f"{label}_own", f"{label} {what} penalty", _osc(w2_own, g_own),
                              f"w^2 = {w2_own:.3g} 1/s^2, gamma = {g_own:.3g} 1/s; {_lin(w2_own, g_own)}"))

    # -- lattice stiffness and damping; the dense eigen-solve only where the edge-state term needs its modes
    need_modes = (modal and lin.c_transverse > 0 and mat.cv > 0 and mat.kv > 0 and not rk4
                  and sim.edge_state_update == "start_of_step")
    if need_modes:
        dense_k = lin.dense_edges(lin.k_axial, 0.0) + lin.dense_shapes()
        w3 = inv_sqrt_m.repeat(3)
        lam, vecs = np.linalg.eigh(w3[:, None] * dense_k * w3[None, :])
        w2_lat = float(max(lam[-1], 0.0))
    elif big:
        w2_lat = _gershgorin(lin, lin.k_axial, 0.0, True)
    else:
        w2_lat = POWER_MARGIN * _power_max(lin.stiffness, lin.n, inv_sqrt_m)
    g_lat = (_gershgorin(lin, lin.c_axial, lin.c_transverse, False) if big
             else POWER_MARGIN * _power_max(lin.damping, lin.n, inv_sqrt_m))
    terms.append(Term("lattice", "lattice stiffness eigenvalue (edges, area, volume)",
                      _osc(w2_lat, g_lat),
                      f"lambda_max(M^-1 K) = {w2_lat:.4g} 1/s^2, lambda_max(M^-1 C) = {g_lat:.3g} 1/s"
                      + (" (dense)" if need_modes else " (Gershgorin)" if big else " (power iteration)")
                      + f"; {_lin(w2_lat, g_lat)}"))

    # -- combined: lattice + floor on the surface points + contact + spheres (triangle inequality)
    if fl.enabled:
        fk, fc = lin.floor_diag(fl.stiffness), lin.floor_diag(fl.damping)
        if big:
            w2_obj = _gershgorin(lin, lin.k_axial, 0.0, True, fk)
            g_obj = _gershgorin(lin, lin.c_axial, lin.c_transverse, False, fc)
        else:
            w2_obj = POWER_MARGIN * _power_max(lambda v: lin.stiffness(v) + fk * v, lin.n, inv_sqrt_m)
            g_obj = POWER_MARGIN * _power_max(lambda v: lin.damping(v) + fc * v, lin.n, inv_sqrt_m)
    else:
        w2_obj, g_obj = w2_lat, g_lat
    w2_all = max([w2_obj] + [b[2] for b in bodies]) + contact_w2
    g_all = max([g_obj] + [b[3] for b in bodies]) + contact_g
    parts = [("lattice", w2_lat)] + ([("floor", fl.stiffness / m_min)] if fl.enabled else []) + (
        [("contact", contact_w2)] if bodies else [])
    main = max(parts, key=lambda p: p[1])[0]
    terms.append(Term("combined", "combined oscillation (lattice + floor + contact)", _osc(w2_all, g_all),
                      f"w^2 <= {w2_all:.4g} 1/s^2, gamma <= {g_all:.3g} 1/s, mostly {main}; {_lin(w2_all, g_all)}"))

    # -- edge state: the Voigt fraction integrated with the start-of-step Xdot
    if mat.kv > 0 and rk4:
        terms.append(Term("edge_state", "edge state (Voigt fraction lags the velocities)", math.inf,
                          "RK4 integrates a with the stage velocities: no lag"))
    elif mat.kv > 0 and sim.edge_state_update == "start_of_step":
        eps = EDGE_STRAIN_MARGIN
        a_eff = (mat.a0 - eps) / (1.0 - eps)  # a of a fast compression by eps (u follows X, L fixed)
        beta = lin.rho - a_eff
        ratio_bound = mat.cv / mat.kv
        ratio = ratio_bound
        how = "cv/kv (exact: C = (cv/kv) K_e)" if lin.c_transverse == 0 else "cv/kv (bound)"
        if need_modes:
            # per mode of the lattice stiffness: phi^T C phi / phi^T K_e phi, from the edges' relative motions
            phi = (inv_sqrt_m.repeat(3)[:, None] * vecs).reshape(lin.n, 3, -1)
            rel = phi[lin.edges[:, 1]] - phi[lin.edges[:, 0]]  # [E, 3, modes]
            par2 = np.einsum("ec,ecm->em", lin.e1, rel) ** 2
            perp2 = np.einsum("ecm,ecm->em", rel, rel) - par2
            ke_w = lin.k_axial * par2.sum(0)
            ce_w = lin.c_axial * par2.sum(0) + lin.c_transverse * perp2.sum(0)
            sel = ke_w > 1e-6 * ke_w.max()
            r = ce_w[sel] / ke_w[sel]
            k = int(np.argmin(r))
            ratio, how = float(r[k]), f"modal min (cv/kv) x {float(r[k]) / ratio_bound:.3f}"
            extra["edge_state_mode_w2"] = float(lam[sel][k])
            extra["edge_state_factor"] = float(r[k]) / ratio_bound
        if beta <= 0:
            dt_e, det = math.inf, f"beta = rho - a = {beta:.3g} <= 0: the lag adds damping"
        else:
            dt_e = ratio / beta
            det = (f"dt < {how} / beta, cv/kv = {ratio_bound:.3g} s, beta = rho - a = {beta:.3g} "
                   f"(a0 = {mat.a0:g} at {eps:.0%} compression)")
        terms.append(Term("edge_state", "edge state (Voigt fraction lags the velocities)", dt_e, det))
        extra["edge_state_beta"] = beta
    elif mat.kv > 0:
        terms.append(Term("edge_state", "edge state (Voigt fraction lags the velocities)", math.inf,
                          "edge_state_update = end_of_step: no lag"))
    if mat.kv > 0:
        relax = (RK4_REAL_AXIS if rk4 else 2.0) * (mat.cv + mat.cd) / mat.kv
        terms.append(Term("edge_relaxation", f"edge relaxation {'2.785' if rk4 else '2'} (cv + cd) / kv", relax,
                          f"cv = {mat.cv:g}, cd = {mat.cd:g}, kv = {mat.kv:g}"))
    extra["integrator"] = integrator
    return StabilityEstimate(terms, sim.dt, sim.substeps, "modal" if need_modes else "bound", extra)


def check_dt(scene: Scene) -> StabilityEstimate | None:
    """Raise :class:`StabilityError` if ``dt / substeps`` of ``scene`` exceeds the estimate; return it.

    Cheap first: the bound (power iteration, no dense solve) accepts most scenes; only a step above it pays for
    the dense modal term (small lattices).
    """
    # forward-compatible with a `simulation.integrator` scene key (not in the schema yet): RK2 has no estimate
    integrator = getattr(scene.simulation, "integrator", "euler")
    if integrator not in ("euler", "rk4"):
        return None
    est = estimate_dt(scene, method="bound", integrator=integrator)
    if est.stable:
        return est
    if est.limiting.key == "edge_state":
        finer = estimate_dt(scene, method="auto", integrator=integrator)
        if finer.method == "modal":
            est = finer
    if not est.stable:
        raise StabilityError(est.message())
    return est


# ---- diagnostics: energy -----------------------------------------------------------------------------------

def mechanical_energy(sim, world: int = 0) -> dict:
    """Mechanical energy of one world of a Simulator [J], by part.

    Kinetic (points and spheres), gravity, the Voigt springs ``kv (a X - L)^2 / 2``, the floor penalty, and
    the area and volume terms through the potential of the gradient form ``k (A - A0)^2 / (2 |A0| g0)`` (the
    unit-vector form has no potential, so this part is approximate for it). The sphere contact penalty is not
    included: ``contact_possible`` tells whether a sphere lies within its radius plus ``h_max`` of the object's
    bounding box, where the total misses it.
    """
    m = sim.model
    scene = m.scenes[world]
    x, v = sim.points(world), sim.velocities(world)
    mass = 1.0 / m.particle_inv_mass.numpy()[world % m.particle_inv_mass.shape[0]].astype(np.float64)
    g = np.asarray(scene.simulation.gravity)
    out = {"kinetic": 0.5 * float(np.sum(mass[:, None] * v * v)), "gravity": -float(np.sum(mass * (x @ g)))}
    lat = m.lattice
    mat = scene.material
    a = sim.voigt_fraction(world)
    e = lat.edges
    length = np.linalg.norm(x[e[:, 1]] - x[e[:, 0]], axis=1)
    rest = m.element_rest("edge_rest_voigt_length")  # a lean model's: recomputed on demand
    rest = rest[world % rest.shape[0]].astype(np.float64)
    out["edges"] = 0.5 * mat.kv * float(np.sum((a * length - rest) ** 2))
    fl = scene.floor
    out["floor"] = 0.0
    if fl.enabled:
        depth = np.maximum(fl.y - x[:, 1], 0.0)
        out["floor"] = 0.5 * fl.stiffness * float(np.sum(depth ** 2))
    t = x[lat.tris]
    area = 0.5 * np.linalg.norm(np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0]), axis=1)
    a0 = m.tri_rest_area.numpy()[world % m.tri_rest_area.shape[0]].astype(np.float64)
    ga0 = m.tri_rest_grad.numpy()[world % m.tri_rest_grad.shape[0]].astype(np.float64)
    out["area"] = 0.5 * mat.k_area * float(np.sum((area - a0) ** 2 / (np.abs(a0) * ga0)))
    from .builder import tet_signed_volumes

    vol = tet_signed_volumes(x, lat.tets)
    v0, gv0 = (m.element_rest(k) for k in ("tet_rest_volume", "tet_rest_grad"))
    v0, gv0 = v0[world % v0.shape[0]].astype(np.float64), gv0[world % gv0.shape[0]].astype(np.float64)
    out["volume"] = 0.5 * mat.k_volume * float(np.sum((vol - v0) ** 2 / (np.abs(v0) * gv0)))
    near = False
    if m.sphere_names:
        sq = m_state(sim, "sphere_q")[world].astype(np.float64)
        sqd = m_state(sim, "sphere_qd")[world].astype(np.float64)
        sp = m.sphere_params_np[world % m.sphere_params_np.shape[0]]
        lo, hi = x.min(0), x.max(0)
        reach = scene.texture.height_scale if scene.texture.enabled else 0.0
        for k in range(len(m.sphere_names)):
            r, inv_m, grav_on = sp[k, 0], sp[k, 1], sp[k, 2]
            ms = 1.0 / inv_m
            out["kinetic"] += 0.5 * ms * float(sqd[k] @ sqd[k])
            out["gravity"] -= grav_on * ms * float(sq[k] @ g)
            if fl.enabled:
                out["floor"] += 0.5 * fl.stiffness * max(fl.y - (sq[k, 1] - r), 0.0) ** 2
            gap = np.maximum(np.maximum(lo - sq[k], sq[k] - hi), 0.0)
            near = near or float(np.linalg.norm(gap)) < r + reach
    out["total"] = sum(out.values())
    out["contact_possible"] = near
    out["volume_total"] = float(np.abs(vol).sum())
    return out


def m_state(sim, name: str) -> np.ndarray:
    return getattr(sim.state, name).numpy()


# ---- command line ------------------------------------------------------------------------------------------

def register(subparsers) -> None:
    """Add ``warp-rheo check`` to the CLI."""
    p = subparsers.add_parser(
        "check", formatter_class=argparse.ArgumentDefaultsHelpFormatter,
        help="estimate the largest stable time step of a scene and print the terms that limit it",
        description="Estimate the largest stable dt of SCENE before running (floor and contact penalties, the "
                    "lattice stiffness eigenvalue, the edge-state lag and relaxation) and print it with one line "
                    "per term. Exit code 0 if the scene's dt / substeps is within the estimate, 2 if not.")
    p.add_argument("scene", help="scene file (TOML)")
    p.add_argument("--dt", type=float, help="time step to check [s] (default simulation.dt)")
    p.add_argument("--set", action="append", metavar="KEY=VALUE", help="override a scene key, e.g. material.cv=8")
    p.add_argument("--method", choices=("auto", "modal", "bound"), default="auto",
                   help=f"edge-state term: dense modal analysis (auto: up to {MODAL_MAX_POINTS} points) or the bound")
    p.add_argument("--integrator", choices=("euler", "rk4"),
                   help="semi-implicit Euler (what `warp-rheo run` uses; default) or RK4 (warp_rheo.integrators)")
    p.add_argument("--json", action="store_true", help="print the estimate as JSON")
    p.set_defaults(func=cmd_check)


def cmd_check(args) -> int:
    import json
    import sys

    from .cli_common import EXIT_BAD_INPUT, load_scene_args

    scene = load_scene_args(args)
    integrator = args.integrator or getattr(scene.simulation, "integrator", "euler")
    est = estimate_dt(scene, method=args.method, integrator=integrator)
    if args.json:
        print(json.dumps(est.to_dict(), indent=2))
    else:
        o = scene.object
        shape = (f"{len(scene.objects)} objects" if len(scene.objects) > 1 else
                 f"{o.mesh.name} ({object_points(scene):,} points)" if o.mesh is not None else
                 "x".join(str(int(d)) for d in o.points_per_side) + " points")
        print(f"{scene.name}: {shape}, {scene.simulation.precision}, "
              f"voigt_damping={scene.material.voigt_damping}, edge_state_update={scene.simulation.edge_state_update}")
        for line in est.lines():
            print(line)
    if not est.stable:
        print(f"error: {est.message()}", file=sys.stderr)
        return EXIT_BAD_INPUT
    return 0
