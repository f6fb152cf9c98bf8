"""Pure numpy kernels of the weigh-in-motion (WIM) analyzer (thesis ch. 5).

Quasi-linearity hypothesis (QLH, thesis §5.1.1): the signal of every sensor
is a linear combination of *basis functions* — the response of that sensor to
one fictitious wheel load moving on the left rail, and one on the right rail —
one pair per axle, each placed where that axle is at every sample. The
coefficients, times the fictitious load, are the wheel loads (eq. 5.6–5.8).

Conventions used by the kernels
-------------------------------
* ``u`` is the along-travel coordinate: ``u = direction * x`` (m). A train
  always moves towards increasing ``u``.
* Kinematics: axle ``i`` is at ``u_i(t) = v0 t + a t²/2 + o_i`` (t in s from
  the first sample of the passage; ``o_i`` the axle offset in m, decreasing
  with the axle number because axle 1 leads). This is fitted from the
  per-sensor axle crossing times, so a non-constant speed shifts every basis
  function by the *time the axle is at each position*, not by a constant
  delay.
* A basis function is tabulated against the relative position
  ``xi = u_axle - u_sensor`` (m, positive once the load has passed the
  sensor) on a uniform grid; it is zero outside the grid.
* Rail index 0 = left, 1 = right (track-fixed, SPEC.md "Conventions").
* Columns of the design matrix: ``[left loads of axles 1..n, right loads of
  axles 1..n]`` — eq. 5.13 with the thesis' R/L blocks in the order left/right;
  optional zero-load offsets (one per sensor) are eliminated by centring.

Nothing here reads a ``Passage``; :mod:`railrec.analyzers.wim` is the thin
layer that does.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property

import numpy as np

G_N_PER_KG = 9.81  # default gravity, m/s^2 (N per kg); the simulator uses 9.81
RAILS = ("left", "right")


# --------------------------------------------------------------------------- kinematics
@dataclass(frozen=True)
class Kinematics:
    """Axle trajectories ``u_i(t) = v0 t + a t²/2 + o_i``.

    Parameters
    ----------
    v0 : float — speed at t = 0 (first sample) in m/s
    a : float — acceleration in m/s²
    offsets : numpy.ndarray — ``o_i`` in m, one per axle (axle 1 first, largest)
    rms_s : float — rms residual of the fitted crossing times in s (nan if not fitted)
    """

    v0: float
    a: float
    offsets: np.ndarray
    rms_s: float = float("nan")

    @property
    def n_axles(self) -> int:
        return len(self.offsets)

    def position(self, t: np.ndarray) -> np.ndarray:
        """Along-travel positions ``u_i(t)`` in m, shape (n_axles, len(t))."""
        t = np.asarray(t, float)
        return (self.v0 * t + 0.5 * self.a * t * t)[None, :] + self.offsets[:, None]

    def speed_at(self, t: float | np.ndarray) -> float | np.ndarray:
        """Speed in m/s at time t (s)."""
        return self.v0 + self.a * np.asarray(t, float)

    def crossing_times(self, u: float) -> np.ndarray:
        """Time in s at which each axle reaches the along-travel position u (m)."""
        d = u - self.offsets
        disc = np.maximum(self.v0**2 + 2 * self.a * d, 0.0)
        # 2d / (v0 + sqrt(v0² + 2ad)): the root of v0 t + a t²/2 = d without the cancellation
        # of (-v0 + sqrt(...)) / a at small a (mm errors at |a| ~ 1e-10 m/s²)
        return 2.0 * d / (self.v0 + np.sqrt(disc))

    @property
    def axle_positions_m(self) -> np.ndarray:
        """Axle positions behind axle 1 in m (axle 1 at 0, increasing)."""
        return self.offsets[0] - self.offsets


def fit_kinematics(axle_times: np.ndarray, sensor_u: np.ndarray, *, speed_hint: float,
                   acceleration_hint: float = 0.0, fit_acceleration: bool = True) -> Kinematics:
    """Fit ``u_k = v0 t_ik + a t_ik²/2 + o_i`` to the axle crossing times by linear least squares.

    Parameters
    ----------
    axle_times : numpy.ndarray — (n_sensors, n_axles) crossing time of axle i at sensor k in s
        from the first sample; NaN where unknown
    sensor_u : numpy.ndarray — (n_sensors,) along-travel sensor positions ``direction * x`` in m
    speed_hint : float — speed in m/s used when it cannot be fitted (one sensor position)
    acceleration_hint : float — acceleration in m/s² used when it is not fitted
    fit_acceleration : bool — fit ``a`` (needs ≥ 2 distinct positions and ≥ 2 axles or
        ≥ 3 positions); else ``a = acceleration_hint``

    Returns
    -------
    Kinematics
    """
    T = np.atleast_2d(np.asarray(axle_times, float))
    u = np.asarray(sensor_u, float)
    n_s, n_ax = T.shape
    if n_ax == 0:
        raise ValueError("no axles")
    ok = np.isfinite(T)
    if not ok.any(axis=0).all():
        missing = [int(i) + 1 for i in np.flatnonzero(~ok.any(axis=0))]
        raise ValueError(f"axles {missing} have no crossing time at any sensor")
    kk, ii = np.nonzero(ok)
    t = T[kk, ii]
    uk = u[kk]
    n_pos = len(np.unique(np.round(u, 6)))
    can_v = n_pos >= 2
    can_a = fit_acceleration and can_v and (n_pos >= 3 or n_ax >= 2)
    cols = []
    rhs = uk.copy()
    if can_v:
        cols.append(t)
    else:
        rhs = rhs - speed_hint * t
    if can_a:
        cols.append(0.5 * t * t)
    else:
        rhs = rhs - 0.5 * acceleration_hint * t * t
    onehot = np.zeros((len(t), n_ax))
    onehot[np.arange(len(t)), ii] = 1.0
    M = np.column_stack(cols + [onehot]) if cols else onehot
    sol, *_ = np.linalg.lstsq(M, rhs, rcond=None)
    j = 0
    v0 = float(sol[j]) if can_v else float(speed_hint)
    j += can_v
    a = float(sol[j]) if can_a else float(acceleration_hint)
    j += can_a
    offsets = np.asarray(sol[j:], float)
    if not (v0 > 0):
        raise ValueError(f"fitted speed v0={v0:.3g} m/s is not positive")
    kin = Kinematics(v0=v0, a=a, offsets=offsets)
    # residual in time
    pred = np.array([kin.crossing_times(uk[m])[ii[m]] for m in range(len(t))])
    rms = float(np.sqrt(np.mean((pred - t) ** 2)))
    return Kinematics(v0=v0, a=a, offsets=offsets, rms_s=rms)


# --------------------------------------------------------------------------- design matrix
def sample_basis(xi_grid0: float, dxi: float, values: np.ndarray, xi: np.ndarray) -> np.ndarray:
    """Linear interpolation of a uniformly tabulated basis function, zero outside the grid.

    Parameters
    ----------
    xi_grid0 : float — first grid point in m
    dxi : float — grid step in m
    values : numpy.ndarray — (n_xi,) tabulated values
    xi : numpy.ndarray — query positions in m (any shape)

    Returns
    -------
    numpy.ndarray — same shape as ``xi``
    """
    n = len(values)
    p = (np.asarray(xi, float) - xi_grid0) / dxi
    i0 = np.floor(p).astype(np.intp)
    w = p - i0
    inside = (i0 >= 0) & (i0 < n - 1)
    i0c = np.clip(i0, 0, n - 2)
    out = values[i0c] * (1 - w) + values[i0c + 1] * w
    return np.where(inside, out, 0.0)


def design_matrix(kin: Kinematics, t: np.ndarray, sensor_u: np.ndarray, xi0: float, dxi: float,
                  basis: np.ndarray) -> np.ndarray:
    """Assemble the stacked design matrix A of eq. 5.16 (unfiltered).

    Parameters
    ----------
    kin : Kinematics — axle trajectories
    t : numpy.ndarray — (n_samples,) sample times in s from the first sample of the passage
        (all sensors share the time axis)
    sensor_u : numpy.ndarray — (n_sensors,) along-travel sensor positions in m
    xi0, dxi : float — basis grid start and step in m
    basis : numpy.ndarray — (n_sensors, 2, n_xi) response of sensor k to a unit (1 N) load on
        rail r (0 left, 1 right), in the sensor's SI unit per N

    Returns
    -------
    numpy.ndarray — (n_sensors * n_samples, 2 * n_axles); rows sensor-major, columns
    ``[left axle 1..n, right axle 1..n]``
    """
    t = np.asarray(t, float)
    n_s, n = len(sensor_u), len(t)
    n_ax = kin.n_axles
    n_cols = 2 * n_ax
    A = np.zeros((n_s, n, n_cols))
    pos = kin.position(t)  # (n_axles, n)
    for k in range(n_s):
        xi = pos - sensor_u[k]
        for r in range(2):
            A[k, :, r * n_ax:(r + 1) * n_ax] = sample_basis(xi0, dxi, basis[k, r], xi).T
    return A.reshape(n_s * n, n_cols)


def design_matrix_reference(kin: Kinematics, t: np.ndarray, sensor_u: np.ndarray, xi0: float,
                            dxi: float, basis: np.ndarray) -> np.ndarray:
    """Slow, obviously-correct loop version of :func:`design_matrix` (tests only)."""
    n_s, n, n_ax = len(sensor_u), len(t), kin.n_axles
    grid = xi0 + dxi * np.arange(basis.shape[-1])
    A = np.zeros((n_s * n, 2 * n_ax))
    for k in range(n_s):
        for h in range(n):
            for i in range(n_ax):
                u_i = kin.v0 * t[h] + 0.5 * kin.a * t[h] ** 2 + kin.offsets[i]
                xi = u_i - sensor_u[k]
                for r in range(2):
                    if grid[0] <= xi < grid[-1]:
                        A[k * n + h, r * n_ax + i] = np.interp(xi, grid, basis[k, r])
    return A


# --------------------------------------------------------------------------- solve
@dataclass
class LoadSolution:
    """Least-squares wheel loads.

    Parameters
    ----------
    wheel_loads : numpy.ndarray — (2, n_axles) N, row 0 left, row 1 right
    offsets : numpy.ndarray — (n_sensors,) fitted zero-load offsets in SI units (zeros if not fitted)
    condition_number : float — 2-norm condition number of the column-scaled load block of A
    residual_rms : float — rms of the residual relative to the rms of the (weighted) signal
    residual_rms_per_sensor : numpy.ndarray — (n_sensors,) rms residual in the sensor's SI unit
    singular_values : numpy.ndarray — of the column-scaled design matrix
    """

    wheel_loads: np.ndarray
    offsets: np.ndarray
    condition_number: float
    residual_rms: float
    residual_rms_per_sensor: np.ndarray
    singular_values: np.ndarray = field(repr=False)

    @property
    def axle_loads(self) -> np.ndarray:
        """(n_axles,) axle loads in N."""
        return self.wheel_loads.sum(axis=0)


def solve_loads(A: np.ndarray, b: np.ndarray, n_sensors: int, n_axles: int, *,
                row_weights: np.ndarray | None = None, offsets: bool = False,
                method: str = "qr") -> LoadSolution:
    """Solve ``b ≈ A α (+ one offset per sensor)`` (eq. 5.17) by least squares, no normal equations.

    Columns are scaled to unit norm before the solve (equilibration), which makes the reported
    condition number independent of units and sensor kinds. Zero-load offsets (one per sensor)
    are eliminated exactly by centring each sensor's rows (projection onto the complement of the
    offset columns) and recovered afterwards.

    Parameters
    ----------
    A : numpy.ndarray — (n_sensors * n_samples, 2 * n_axles) load design matrix, rows sensor-major
    b : numpy.ndarray — (n_sensors * n_samples,) stacked signals in SI units
    n_sensors, n_axles : int — block sizes
    row_weights : numpy.ndarray or None — (n_sensors,) weight of each sensor's rows
        (e.g. 1 / peak of its direct basis, so every sensor speaks N of wheel load)
    offsets : bool — fit a constant offset per sensor
    method : str — ``"qr"`` (Householder QR of ``[A b]``, then the small triangular system;
        default, fastest) or ``"lstsq"`` (SVD, LAPACK gelsd, on the full matrix)

    Returns
    -------
    LoadSolution
    """
    n_rows, n_cols = A.shape
    if n_cols != 2 * n_axles:
        raise ValueError(f"A has {n_cols} columns, expected 2 * n_axles = {2 * n_axles}")
    n = n_rows // n_sensors
    w = np.ones(n_sensors) if row_weights is None else np.asarray(row_weights, float)
    wr = np.repeat(w, n)
    Aw = A * wr[:, None]
    bw = b * wr
    if offsets:
        V = Aw.reshape(n_sensors, n, n_cols)
        a_mean = V.mean(axis=1)  # (n_sensors, n_cols)
        b_mean = bw.reshape(n_sensors, n).mean(axis=1)
        Ac = (V - a_mean[:, None, :]).reshape(n_rows, n_cols)
        bc = (bw.reshape(n_sensors, n) - b_mean[:, None]).reshape(n_rows)
    else:
        Ac, bc = Aw, bw
    norms = np.linalg.norm(Ac, axis=0)
    dead = ~(norms > 0)
    if dead.any():
        raise ValueError(f"{int(dead.sum())} wheel-load columns are zero: "
                         "axles never pass over a sensor within the record")
    As = Ac / norms
    if method == "qr":
        R = np.linalg.qr(np.column_stack([As, bc]), mode="r")
        Rn, y = R[:n_cols, :n_cols], R[:n_cols, n_cols]
        sv = np.linalg.svd(Rn, compute_uv=False)
        sol_s = np.linalg.lstsq(Rn, y, rcond=None)[0]
    elif method == "lstsq":
        sol_s, _, _, sv = np.linalg.lstsq(As, bc, rcond=None)
    else:
        raise ValueError(f"{method=} must be 'qr' or 'lstsq'")
    sol = sol_s / norms
    resid = bc - Ac @ sol
    cond = float(sv[0] / sv[-1]) if sv[-1] > 0 else float("inf")
    sig_rms = float(np.sqrt(np.mean(bc**2)))
    rel = float(np.sqrt(np.mean(resid**2)) / sig_rms) if sig_rms > 0 else float("nan")
    per_sensor = np.sqrt(np.mean((resid / wr).reshape(n_sensors, n) ** 2, axis=1))
    loads = sol.reshape(2, n_axles)
    offs = (b_mean - a_mean @ sol) / w if offsets else np.zeros(n_sensors)
    return LoadSolution(wheel_loads=loads, offsets=np.asarray(offs), condition_number=cond,
                        residual_rms=rel, residual_rms_per_sensor=per_sensor, singular_values=sv)


def solve_loads_normal_equations(A: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Thesis eq. 5.21, ``α = (AᵀA)⁻¹ Aᵀ b`` (reference for tests; squares the condition number)."""
    return np.linalg.solve(A.T @ A, A.T @ b)


# --------------------------------------------------------------------------- vehicles
@dataclass
class VehicleResult:
    """Mass, CoG and unbalance indicators of one vehicle.

    Parameters
    ----------
    first_axle : int — 1-based number of its first axle (passage order)
    axle_count : int
    mass_t : float — sum of its wheel loads / g, in t
    cog_x_m : float — from the midpoint of first and last axle, positive towards the first axle
    cog_y_m : float — from the track centreline, positive towards the left rail
    left_right_ratio : float — sum of left over sum of right wheel loads
    left_right_difference : float — (L - R) / ((L + R) / 2)
    front_rear_ratio : float — load of the front half (bogie) over the rear half
    """

    first_axle: int
    axle_count: int
    mass_t: float
    cog_x_m: float
    cog_y_m: float
    left_right_ratio: float
    left_right_difference: float
    front_rear_ratio: float


def center_of_gravity(wheel_loads: np.ndarray, axle_x: np.ndarray,
                      s: float = 1.5) -> tuple[float, float]:
    """CoG by moment equilibrium (eq. 5.26–5.38).

    Parameters
    ----------
    wheel_loads : numpy.ndarray — (2, n) N, row 0 left, row 1 right, of one vehicle's axles
    axle_x : numpy.ndarray — (n,) axle coordinates in m, from the midpoint between first and last
        axle, positive towards the first axle
    s : float — lateral distance between the wheel contact points in m

    Returns
    -------
    (x_G, y_G) : tuple of float — m; y positive towards the left rail
    """
    L, R = np.asarray(wheel_loads, float)
    total = float(np.sum(L + R))
    # C G = d with C = diag(total, total) (eq. 5.35, 5.37); the thesis' c_i = -axle_x
    x_g = float(np.sum((L + R) * np.asarray(axle_x, float))) / total
    y_g = float(np.sum((L - R) * s / 2)) / total
    return x_g, y_g


def vehicle_results(wheel_loads: np.ndarray, axle_positions_m: np.ndarray,
                    vehicles: list[dict], s: float = 1.5,
                    gravity: float = G_N_PER_KG) -> list[VehicleResult]:
    """Per-vehicle mass, CoG and unbalance indicators.

    Parameters
    ----------
    wheel_loads : numpy.ndarray — (2, n_axles) N (left, right) of the whole train
    axle_positions_m : numpy.ndarray — (n_axles,) axle positions behind axle 1 in m
    vehicles : list of dict — ``{"first_axle": 1-based int, "axle_count": int}``
    s : float — lateral distance between the wheel contact points in m
    gravity : float — local gravity in m/s² (mass = sum of wheel loads / gravity)
    """
    out = []
    pos = np.asarray(axle_positions_m, float)
    for v in vehicles:
        i0 = int(v["first_axle"]) - 1
        n = int(v["axle_count"])
        sl = slice(i0, i0 + n)
        W = wheel_loads[:, sl]
        p = pos[sl]
        axle_x = (p[0] + p[-1]) / 2 - p  # first axle at +half length
        x_g, y_g = center_of_gravity(W, axle_x, s)
        L, R = W.sum(axis=1)
        axle = W.sum(axis=0)
        front = float(axle[axle_x > 1e-9].sum() + 0.5 * axle[np.abs(axle_x) <= 1e-9].sum())
        rear = float(axle[axle_x < -1e-9].sum() + 0.5 * axle[np.abs(axle_x) <= 1e-9].sum())
        out.append(VehicleResult(
            first_axle=i0 + 1, axle_count=n, mass_t=float((L + R) / gravity / 1000.0),
            cog_x_m=x_g, cog_y_m=y_g,
            left_right_ratio=float(L / R) if R != 0 else float("inf"),
            left_right_difference=float(2 * (L - R) / (L + R)) if (L + R) != 0 else float("nan"),
            front_rear_ratio=front / rear if rear != 0 else float("inf"),
        ))
    return out


def axle_unbalance(wheel_loads: np.ndarray) -> np.ndarray:
    """Per-axle left/right difference ``(L - R) / ((L + R) / 2)`` (dimensionless)."""
    L, R = np.asarray(wheel_loads, float)
    with np.errstate(divide="ignore", invalid="ignore"):
        return 2 * (L - R) / (L + R)


# --------------------------------------------------------------------------- filtering
def apply_chain_filter(A: np.ndarray, n_sensors: int, sos: np.ndarray | None,
                       zero_phase: bool = True) -> np.ndarray:
    """Pass every column of A through the measurement chain's low-pass filter (in time).

    Filtering is linear and time invariant, so ``filter(Σ α_i B_i) = Σ α_i filter(B_i)``:
    filtering every column reproduces what the chain did to the measured signal.

    Parameters
    ----------
    A : numpy.ndarray — (n_sensors * n_samples, n_cols), rows sensor-major
    n_sensors : int
    sos : numpy.ndarray or None — second-order sections (scipy.signal); None = no filter
    zero_phase : bool — forward-backward (``sosfiltfilt``, default padding) instead of ``sosfilt``

    Returns
    -------
    numpy.ndarray — the filtered matrix (a new array unless ``sos`` is None)
    """
    if sos is None:
        return A
    # lazy: start-up (scipy.signal)
    from scipy.signal import sosfilt, sosfiltfilt

    n = A.shape[0] // n_sensors
    V = A.reshape(n_sensors, n, A.shape[1])
    out = sosfiltfilt(sos, V, axis=1) if zero_phase else sosfilt(sos, V, axis=1)
    return out.reshape(A.shape)


# --------------------------------------------------------------------------- timing refinement
def _center(M: np.ndarray, n_sensors: int) -> np.ndarray:
    """Subtract each sensor's row mean (eliminates one offset per sensor)."""
    n = M.shape[0] // n_sensors
    V = M.reshape(n_sensors, n, -1) if M.ndim == 2 else M.reshape(n_sensors, n)
    return (V - V.mean(axis=1, keepdims=True)).reshape(M.shape)


def design_and_jacobian(kin: Kinematics, t: np.ndarray, sensor_u: np.ndarray, xi0: float,
                        dxi: float, basis: np.ndarray, dbasis: np.ndarray, loads: np.ndarray,
                        fit_speed: bool, fit_acc: bool) -> tuple[np.ndarray, np.ndarray]:
    """Design matrix A and the Jacobian of ``A α`` with respect to the kinematic parameters.

    Parameters
    ----------
    kin, t, sensor_u, xi0, dxi, basis : see :func:`design_matrix`
    dbasis : numpy.ndarray — d basis / d xi on the same grid, per N per m
    loads : numpy.ndarray — (2, n_axles) current wheel loads α in N
    fit_speed, fit_acc : bool — include columns for ``v0`` and ``a``

    Returns
    -------
    (A, J) — A (n_rows, 2 n_axles); J (n_rows, n_axles [+1] [+1]) with columns
    ``∂/∂o_1..o_n [, ∂/∂v0] [, ∂/∂a]`` of the model signal
    """
    t = np.asarray(t, float)
    n_s, n, n_ax = len(sensor_u), len(t), kin.n_axles
    A = np.zeros((n_s, n, 2 * n_ax))
    n_j = n_ax + int(fit_speed) + int(fit_acc)
    J = np.zeros((n_s, n, n_j))
    pos = kin.position(t)
    for k in range(n_s):
        xi = pos - sensor_u[k]
        d = np.zeros((n_ax, n))
        for r in range(2):
            A[k, :, r * n_ax:(r + 1) * n_ax] = sample_basis(xi0, dxi, basis[k, r], xi).T
            d += loads[r][:, None] * sample_basis(xi0, dxi, dbasis[k, r], xi)
        J[k, :, :n_ax] = d.T
        j = n_ax
        if fit_speed:
            J[k, :, j] = d.sum(axis=0) * t
            j += 1
        if fit_acc:
            J[k, :, j] = d.sum(axis=0) * 0.5 * t * t
    return A.reshape(n_s * n, 2 * n_ax), J.reshape(n_s * n, n_j)


def qr_lstsq(M: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Least squares via Householder QR of ``[M y]`` and the small triangular system."""
    n = M.shape[1]
    R = np.linalg.qr(np.column_stack([M, y]), mode="r")
    return np.linalg.lstsq(R[:n, :n], R[:n, n], rcond=None)[0]


def refine_kinematics(kin: Kinematics, t: np.ndarray, b: np.ndarray, sensor_u: np.ndarray,
                      xi0: float, dxi: float, basis: np.ndarray, *,
                      sos: np.ndarray | None = None, row_weights: np.ndarray | None = None,
                      offsets: bool = True, fit_speed: bool = True, fit_acc: bool = False,
                      iterations: int = 4, tol_m: float = 1e-4,
                      max_step_m: float = 0.5) -> tuple[Kinematics, dict]:
    """Refine the axle trajectories by Gauss–Newton on the WIM residual (beyond the thesis).

    Crossing times from FDA can be biased by a few cm per axle (overlapping responses within a
    bogie). Loads and kinematics are solved jointly: at every iteration the model ``A(θ) α`` is
    linearised in the axle offsets (and optionally ``v0``, ``a``) with the analytic derivative of
    the basis, and ``[A | J] [Δα; Δθ] = r`` is solved by QR.

    Parameters
    ----------
    kin : Kinematics — starting trajectories (from the crossing times)
    t : numpy.ndarray — (n,) sample times in s
    b : numpy.ndarray — (n_sensors * n,) stacked signals
    sensor_u, xi0, dxi, basis : see :func:`design_matrix`
    sos : numpy.ndarray or None — chain filter at the sampling rate of ``t``
    row_weights : numpy.ndarray or None — (n_sensors,)
    offsets : bool — eliminate one zero-load offset per sensor
    fit_speed, fit_acc : bool — refine ``v0`` / ``a`` as well as the axle offsets
    iterations : int — maximum Gauss–Newton iterations
    tol_m : float — stop when every offset step is below this (m)
    max_step_m : float — steps are clipped to this (m) for robustness

    Returns
    -------
    (Kinematics, info) — info has ``iterations`` and ``offset_change_m`` (total correction)
    """
    n_s = len(sensor_u)
    n = len(t)
    dbasis = np.gradient(basis, dxi, axis=-1)
    w = np.ones(n_s) if row_weights is None else np.asarray(row_weights, float)
    wr = np.repeat(w, n)
    bw = b * wr
    bc = _center(bw, n_s) if offsets else bw
    cur = kin
    n_ax = kin.n_axles
    A = apply_chain_filter(design_matrix(cur, t, sensor_u, xi0, dxi, basis), n_s, sos) * wr[:, None]
    Ac = _center(A, n_s) if offsets else A
    alpha = qr_lstsq(Ac, bc).reshape(2, n_ax)
    it = 0
    for it in range(1, iterations + 1):
        A, J = design_and_jacobian(cur, t, sensor_u, xi0, dxi, basis, dbasis, alpha,
                                   fit_speed, fit_acc)
        M = np.hstack([A, J])
        M = apply_chain_filter(M, n_s, sos) * wr[:, None]
        if offsets:
            M = _center(M, n_s)
        r = bc - M[:, :2 * n_ax] @ alpha.ravel()
        norms = np.linalg.norm(M, axis=0)
        norms[~(norms > 0)] = 1.0
        step = qr_lstsq(M / norms, r) / norms
        d_alpha = step[:2 * n_ax]
        d_theta = np.clip(step[2 * n_ax:], -max_step_m, max_step_m)
        alpha = alpha + d_alpha.reshape(2, n_ax)
        offs = cur.offsets + d_theta[:n_ax]
        j = n_ax
        v0, a = cur.v0, cur.a
        if fit_speed:
            v0 = v0 + float(step[2 * n_ax + j])
            j += 1
        if fit_acc:
            a = a + float(step[2 * n_ax + j])
        cur = Kinematics(v0=v0, a=a, offsets=offs, rms_s=kin.rms_s)
        if np.max(np.abs(d_theta[:n_ax])) < tol_m:
            break
    return cur, {"iterations": it, "offset_change_m": (cur.offsets - kin.offsets).tolist(),
                 "v0_change_mps": cur.v0 - kin.v0, "a_change_mps2": cur.a - kin.a}


# --------------------------------------------------------------------------- filtered per-axle bases
@dataclass(frozen=True)
class AxleBasis:
    """Basis of one axle, resampled to its speed and passed through the chain filter.

    For an axle crossing at speed ``v_i`` the time-domain chain filter at ``fs`` is the same
    digital filter applied along a position grid of step ``v_i / fs``; filtering the basis
    once per axle is therefore exact at constant speed and replaces filtering every column
    of the design matrix (speed changes within one axle's pass are second order).

    Parameters
    ----------
    xi0 : float — first grid point in m
    dxi : float — grid step in m (``v_i / fs``)
    values : numpy.ndarray — (n_sensors, 2, n) filtered basis
    dvalues : numpy.ndarray — (n_sensors, 2, n) its derivative along xi (per m)
    speed : float — the speed ``v_i`` it was built for (m/s); nan if unknown
    dvalues_dv : numpy.ndarray or None — (n_sensors, 2, n) derivative of the filtered basis with
        respect to the speed at fixed xi (per m/s); None without a chain filter (the unfiltered
        basis does not depend on the sampling speed)
    """

    xi0: float
    dxi: float
    values: np.ndarray
    dvalues: np.ndarray
    speed: float = float("nan")
    dvalues_dv: np.ndarray | None = None

    @cached_property
    def stacked(self) -> np.ndarray:
        """(n_sensors, 6, n): channels values (2 rails), dvalues_dv (zeros if None), dvalues."""
        dv = np.zeros_like(self.values) if self.dvalues_dv is None else self.dvalues_dv
        return np.ascontiguousarray(np.concatenate([self.values, dv, self.dvalues], axis=1))


def axle_bases(basis: np.ndarray, xi0: float, dxi: float, speeds: np.ndarray, fs: float,
               sos: np.ndarray | None, pad_s: float = 0.0,
               speed_rtol: float = 0.0) -> list[AxleBasis]:
    """Per-axle filtered bases (see :class:`AxleBasis`).

    Parameters
    ----------
    basis : numpy.ndarray — (n_sensors, 2, n_xi) unfiltered basis on a grid (xi0, dxi)
    speeds : numpy.ndarray — (n_axles,) crossing speed of each axle in m/s
    fs : float — sampling rate of the signals in Hz
    sos : numpy.ndarray or None — chain (and anti-alias) filter designed at ``fs``
    pad_s : float — the grid is extended by ``v_i * pad_s`` m on both sides, so the filtered
        basis keeps the tails the filter spreads beyond the unfiltered support (s)
    speed_rtol : float — with a filter, axles whose speeds agree to this relative tolerance share
        one basis, built at the centre of their logarithmic speed bin (``AxleBasis.speed``);
        :func:`design_matrix_axles` with ``u_ref`` corrects it to each axle's speed to first
        order (error O(speed_rtol²)). 0 = one basis per distinct speed
    """
    out = []
    half = max(abs(xi0), abs(xi0 + dxi * (basis.shape[-1] - 1)))
    cache: dict[float, AxleBasis] = {}
    for v in np.asarray(speeds, float):
        if speed_rtol > 0 and sos is not None:
            v = float(np.exp(np.round(np.log(v) / speed_rtol) * speed_rtol))
        key = round(float(v), 9)
        if key in cache:
            out.append(cache[key])
            continue
        h = float(v) / fs
        m = int(np.ceil((half + float(v) * pad_s) / h))
        grid = h * np.arange(-m, m + 1)
        flat = basis.reshape(-1, basis.shape[-1])
        vals = np.stack([sample_basis(xi0, dxi, row, grid) for row in flat])
        dv = None
        if sos is not None:
            # lazy: start-up (scipy.signal)
            from scipy.signal import sosfiltfilt  # only here: scipy.signal is slow to import

            # F(xi; v) = filt_n[B(n v / fs)] at xi = n v / fs, so at fixed xi
            # dF/dv = (filt[xi B'] - xi F') / v  (exact: the filter is linear in the samples)
            xb = grid * np.gradient(vals, h, axis=-1)
            both = sosfiltfilt(sos, np.concatenate([vals, xb]), axis=-1)
            vals, fxb = both[:len(flat)], both[len(flat):]
            dv = (fxb - grid * np.gradient(vals, h, axis=-1)) / float(v)
            dv = dv.reshape(basis.shape[:-1] + (len(grid),))
        vals = vals.reshape(basis.shape[:-1] + (len(grid),))
        ab = AxleBasis(float(grid[0]), h, vals, np.gradient(vals, h, axis=-1), float(v), dv)
        cache[key] = ab
        out.append(ab)
    return out


def axle_speed_terms(kin: Kinematics, u_ref: float) -> tuple[np.ndarray, np.ndarray,
                                                                 np.ndarray, np.ndarray]:
    """Speed of every axle at the along-travel position ``u_ref`` and its derivatives.

    ``v_i² = v0² + 2 a (u_ref - o_i)``.

    Returns
    -------
    (v, dv/do_i, dv/dv0, dv/da) — each (n_axles,), m/s and m/s per unit parameter
    """
    d = u_ref - kin.offsets
    v = np.sqrt(np.maximum(kin.v0**2 + 2.0 * kin.a * d, 0.25))
    return v, -kin.a / v, kin.v0 / v, d / v


def design_matrix_axles(kin: Kinematics, t: np.ndarray, sensor_u: np.ndarray,
                        bases: list[AxleBasis], loads: np.ndarray | None = None,
                        fit_speed: bool = False, fit_acc: bool = False,
                        u_ref: float | None = None) -> tuple[np.ndarray, np.ndarray | None]:
    """Design matrix (and optionally the kinematic Jacobian) from per-axle filtered bases.

    Parameters
    ----------
    kin, t, sensor_u : see :func:`design_matrix` (``t`` may be decimated)
    bases : list of AxleBasis — one per axle
    loads : numpy.ndarray or None — (2, n_axles) current loads; when given, also return the
        Jacobian of ``A α`` w.r.t. the axle offsets (and ``v0``, ``a``), see
        :func:`design_and_jacobian`
    u_ref : float or None — along-travel position (m) at which the axle speeds of the bases are
        defined. When given (and the bases carry ``dvalues_dv``), each filtered basis is taken
        at the axle's current speed to first order, ``F + (v_i - v_ref,i) ∂F/∂v``, and the
        Jacobian includes this speed dependence (the chain filter acts in time, so a filtered
        basis is narrower or wider in xi at another speed); None = bases at their own speed

    Returns
    -------
    (A, J or None)
    """
    t = np.asarray(t, float)
    u = np.asarray(sensor_u, float)
    n_s, n, n_ax = len(u), len(t), kin.n_axles
    A = np.zeros((n_s, n, 2 * n_ax))
    n_j = n_ax + int(fit_speed) + int(fit_acc)
    J = np.zeros((n_s, n, n_j)) if loads is not None else None
    pos = kin.position(t)
    use_v = u_ref is not None and all(b.dvalues_dv is not None and np.isfinite(b.speed)
                                      for b in bases[:n_ax])
    if use_v:
        v_ax, dv_do, dv_dv0, dv_da = axle_speed_terms(kin, float(u_ref))
    for i in range(n_ax):
        ab = bases[i]
        m = ab.values.shape[-1]
        p = (pos[i][None, :] - u[:, None] - ab.xi0) / ab.dxi  # (n_s, n)
        i0 = np.floor(p).astype(np.intp)
        w = p - i0
        inside = (i0 >= 0) & (i0 < m - 1)
        i0 = np.clip(i0, 0, m - 2)
        w = np.where(inside, w, 0.0)
        keep = inside.astype(float)
        n_ch = 6 if J is not None else (4 if use_v else 2)
        st = ab.stacked[:, :n_ch]
        ks, cs = np.arange(n_s)[:, None, None], np.arange(n_ch)[None, :, None]
        g0 = st[ks, cs, i0[:, None, :]]
        g1 = st[ks, cs, i0[:, None, :] + 1]
        g = (g0 * (1 - w[:, None, :]) + g1 * w[:, None, :]) * keep[:, None, :]  # (n_s, n_ch, n)
        val = g[:, 0:2]
        if use_v:
            sv = g[:, 2:4]
            val = val + (v_ax[i] - ab.speed) * sv
        A[:, :, i] = val[:, 0]
        A[:, :, n_ax + i] = val[:, 1]
        if J is not None:
            dv = g[:, 4:6]
            d = loads[0, i] * dv[:, 0] + loads[1, i] * dv[:, 1]  # (n_s, n)
            ds = loads[0, i] * sv[:, 0] + loads[1, i] * sv[:, 1] if use_v else None
            J[:, :, i] = d if ds is None else d + ds * dv_do[i]
            j = n_ax
            if fit_speed:
                J[:, :, j] += d * t[None, :]
                if ds is not None:
                    J[:, :, j] += ds * dv_dv0[i]
                j += 1
            if fit_acc:
                J[:, :, j] += d * (0.5 * t * t)[None, :]
                if ds is not None:
                    J[:, :, j] += ds * dv_da[i]
    A2 = A.reshape(n_s * n, 2 * n_ax)
    return A2, (J.reshape(n_s * n, n_j) if J is not None else None)


def _axle_residual(kin: Kinematics, t: np.ndarray, bc: np.ndarray, sensor_u: np.ndarray,
                   bases: list["AxleBasis"], wr: np.ndarray, n_s: int,
                   offsets: bool, u_ref: float | None = None) -> tuple[np.ndarray, float]:
    A, _ = design_matrix_axles(kin, t, sensor_u, bases, u_ref=u_ref)
    A = A * wr[:, None]
    Ac = _center(A, n_s) if offsets else A
    nrm = np.linalg.norm(Ac, axis=0)
    nrm[~(nrm > 0)] = 1.0
    alpha = qr_lstsq(Ac / nrm, bc) / nrm
    return alpha.reshape(2, kin.n_axles), float(np.linalg.norm(bc - Ac @ alpha))


def _axle_displacement(kin: Kinematics, d_theta: np.ndarray, t_cross: np.ndarray,
                       fit_speed: bool, fit_acc: bool) -> np.ndarray:
    """Change in m of every axle's position at its crossing time ``t_cross`` for a step."""
    n_ax = kin.n_axles
    du = d_theta[:n_ax].copy()
    j = n_ax
    if fit_speed:
        du += d_theta[j] * t_cross
        j += 1
    if fit_acc:
        du += d_theta[j] * 0.5 * t_cross**2
    return du


def refine_kinematics_axles(kin: Kinematics, t: np.ndarray, b: np.ndarray, sensor_u: np.ndarray,
                            bases: list[AxleBasis], *, row_weights: np.ndarray | None = None,
                            offsets: bool = True, fit_speed: bool = True, fit_acc: bool = False,
                            iterations: int = 4, tol_m: float = 1e-4, max_step_m: float = 0.1,
                            max_total_m: float = 0.5, u_ref: float | None = None
                            ) -> tuple[Kinematics, np.ndarray, dict]:
    """Gauss–Newton refinement of the axle trajectories with pre-filtered per-axle bases.

    Same method as :func:`refine_kinematics` (the slow variant that filters every column).
    Safeguards: a step is scaled (as a whole, keeping its direction) so that no axle moves by
    more than ``max_step_m`` where it crosses the sensors; a step that does not lower the
    residual is halved (up to 7 times) or the iteration stops; the refinement is rejected (the starting
    kinematics are returned) if an axle moved by more than ``max_total_m`` in total — a sign
    that the basis does not describe the site (calibrate) rather than of a timing error.
    ``u_ref`` (m): model the speed dependence of the filtered bases to first order, see
    :func:`design_matrix_axles`.

    Returns
    -------
    (kinematics, loads (2, n_axles), info)
    """
    n_s, n = len(sensor_u), len(t)
    w = np.ones(n_s) if row_weights is None else np.asarray(row_weights, float)
    wr = np.repeat(w, n)
    bw = b * wr
    bc = _center(bw, n_s) if offsets else bw
    n_ax = kin.n_axles
    alpha0, res0 = _axle_residual(kin, t, bc, sensor_u, bases, wr, n_s, offsets, u_ref)
    alpha, res = alpha0, res0
    cur = kin
    t_cross = kin.crossing_times(float(np.mean(sensor_u)))
    it = 0
    for it in range(1, iterations + 1):
        A, J = design_matrix_axles(cur, t, sensor_u, bases, alpha, fit_speed, fit_acc, u_ref)
        M = np.hstack([A, J]) * wr[:, None]
        if offsets:
            M = _center(M, n_s)
        r = bc - M[:, :2 * n_ax] @ alpha.ravel()
        norms = np.linalg.norm(M, axis=0)
        norms[~(norms > 0)] = 1.0
        step = qr_lstsq(M / norms, r) / norms
        d_theta = step[2 * n_ax:].copy()
        # limit the step by the largest axle displacement where the axles cross the sensors,
        # scaling the whole step (clipping single components would change its direction: v0
        # and the offsets are strongly coupled, a v0 step moves every offset by -Δv0 t_i)
        du = _axle_displacement(cur, d_theta, t_cross, fit_speed, fit_acc)
        big = float(np.max(np.abs(du)))
        if big > max_step_m:
            d_theta *= max_step_m / big
            du *= max_step_m / big
        accepted = False
        for _ in range(8):
            v0, a = cur.v0, cur.a
            j = n_ax
            if fit_speed:
                v0 = v0 + float(d_theta[j])
                j += 1
            if fit_acc:
                a = a + float(d_theta[j])
            trial = Kinematics(v0=v0, a=a, offsets=cur.offsets + d_theta[:n_ax], rms_s=kin.rms_s)
            if not (trial.v0 > 0):
                d_theta *= 0.5
                continue
            alpha_t, res_t = _axle_residual(trial, t, bc, sensor_u, bases, wr, n_s, offsets,
                                            u_ref)
            if res_t < res:
                cur, alpha, res, accepted = trial, alpha_t, res_t, True
                break
            d_theta *= 0.5
            du *= 0.5
        if not accepted or np.max(np.abs(du)) < tol_m:
            break
    moved = np.abs(cur.offsets - kin.offsets)
    rejected = bool(np.any(moved > max_total_m))
    info = {"iterations": it, "offset_change_m": (cur.offsets - kin.offsets).tolist(),
            "v0_change_mps": cur.v0 - kin.v0, "a_change_mps2": cur.a - kin.a,
            "residual_ratio": res / res0 if res0 > 0 else 1.0, "residual": res,
            "rejected": rejected}
    if rejected:
        return kin, alpha0, info
    return cur, alpha, info
