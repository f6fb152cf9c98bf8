"""Parameters of the vehicle–track model (plain dataclasses, SI units).

Defaults follow thesis chapter 1 and SPEC.md "Physical model defaults". The
scenario layer maps TOML tables onto these dataclasses by field name; a
station file's ``[track]`` table may override any field of
:class:`TrackParams` (see :data:`TRACK_PARAMETER_NAMES`).

Sign conventions used throughout the simulator
-----------------------------------------------
* x along the track (m); sleeper p (1-based) of the reference track is at
  ``(p - 1) * pitch``.
* y lateral, positive towards the LEFT rail (left when facing increasing x).
* vertical displacements positive DOWNWARDS; forces positive downwards on
  the track (a wheel load is positive).
* vehicle longitudinal coordinates are positive towards the vehicle's front
  (its first axle to pass), whatever the direction of travel.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields, replace
from typing import Literal

import numpy as np

from railrec.errors import SimulationError

#: gravitational acceleration used by the simulator (m/s^2)
GRAVITY = 9.81

#: the thesis damping values (Tab. 1.2b); ζ >> 1, kept selectable with ``damping="thesis"``
THESIS_DAMPING: dict[str, float] = {"pad_c": 5.6e6, "ballast_c": 1.0e7, "ballast_roll_c": 1.0e5}
#: physical default damping (two orders of magnitude below the thesis values, ζ ~ 0.1–0.3)
PHYSICAL_DAMPING: dict[str, float] = {"pad_c": 5.6e4, "ballast_c": 1.0e5, "ballast_roll_c": 1.0e3}


@dataclass
class TrackParams:
    """Track model parameters (both rails, rigid sleepers, rail pads, ballast).

    Parameters
    ----------
    E : float — Young's modulus of the rail in Pa (UIC60)
    rho : float — rail density in kg/m^3
    A : float — rail cross-section area in m^2
    I : float — second moment of area (vertical bending) in m^4
    alpha : float — Rayleigh mass coefficient of the rail in 1/s
    beta : float — Rayleigh stiffness coefficient of the rail in s
    h_foot : float — distance neutral axis to rail foot in m (strain = h_foot * curvature)
    shear_factor : float — Timoshenko shear coefficient (used when ``timoshenko``)
    poisson : float — Poisson ratio of the rail (shear modulus for Timoshenko)
    timoshenko : bool — Timoshenko beam elements instead of Euler–Bernoulli
    n_sleepers : int — sleepers of the reference track (extended automatically when needed)
    pitch : float — sleeper spacing in m
    sleeper_mass : float — sleeper mass in kg
    sleeper_roll_inertia : float — sleeper roll inertia in kg m^2
    rail_distance : float — lateral distance between the two rail seats in m
    pad_k, pad_c : float — rail-pad vertical stiffness (N/m) and damping (N s/m); ``pad_c``
        None = from ``damping``
    ballast_k, ballast_c : float — ballast vertical stiffness (N/m) and damping (N s/m) under
        each sleeper; ``ballast_c`` None = from ``damping``
    ballast_roll_k, ballast_roll_c : float — ballast rotational stiffness (N m/rad) and damping
        (N m s/rad) of each sleeper; ``ballast_roll_c`` None = from ``damping``
    pad_roll_k, pad_roll_c, pad_lateral_k, pad_lateral_c, ballast_lateral_k, ballast_lateral_c :
        float — thesis values of the lateral/rotational rail-seat elements. Accepted for
        completeness; the vertical model has no rail roll or lateral DOF and does not use them.
    element_length : float — rail finite-element length in m (must divide ``pitch``)
    damping : {"physical", "thesis"} — source of the pad/ballast damping when not given
    hertz_constant : float or None — C_H of F = C_H δ^1.5 in N/m^1.5; None = Jenkins' formula
        from each vehicle's wheel radius
    end_buffer_m : float — minimum distance between any wheel/probe and a rail end in m
    """

    E: float = 2.1e11
    rho: float = 7800.0
    A: float = 7.686e-3
    I: float = 3.055e-5  # noqa: E741
    alpha: float = 30.0
    beta: float = 0.003
    h_foot: float = 0.172
    shear_factor: float = 0.4
    poisson: float = 0.3
    timoshenko: bool = False
    n_sleepers: int = 121
    pitch: float = 0.6
    sleeper_mass: float = 304.0
    sleeper_roll_inertia: float = 200.0
    rail_distance: float = 1.5
    pad_k: float = 2.5e8
    pad_c: float | None = None
    ballast_k: float = 1.0e9
    ballast_c: float | None = None
    ballast_roll_k: float = 1.0e7
    ballast_roll_c: float | None = None
    pad_roll_k: float = 1.0e7
    pad_roll_c: float = 1.0e5
    pad_lateral_k: float = 4.3e7
    pad_lateral_c: float = 2.4e6
    ballast_lateral_k: float = 3.7e7
    ballast_lateral_c: float = 2.4e6
    element_length: float = 0.15
    damping: Literal["physical", "thesis"] = "physical"
    hertz_constant: float | None = None
    end_buffer_m: float = 6.0

    def resolved(self) -> TrackParams:
        """Copy with the damping values filled in from ``damping`` and the values validated."""
        if self.damping not in ("physical", "thesis"):
            raise SimulationError(f"track: damping={self.damping!r} must be 'physical' or 'thesis'")
        table = PHYSICAL_DAMPING if self.damping == "physical" else THESIS_DAMPING
        upd = {k: v for k, v in table.items() if getattr(self, k) is None}
        out = replace(self, **upd)
        for name in ("E", "rho", "A", "I", "pitch", "element_length", "pad_k", "ballast_k",
                     "sleeper_mass", "sleeper_roll_inertia", "rail_distance"):
            if not float(getattr(out, name)) > 0:
                raise SimulationError(f"track: {name}={getattr(out, name)!r} must be > 0")
        ratio = out.pitch / out.element_length
        if abs(ratio - round(ratio)) > 1e-9 or round(ratio) < 1:
            raise SimulationError(
                f"track: element_length={out.element_length} must divide pitch={out.pitch}")
        if int(out.n_sleepers) < 2:
            raise SimulationError(f"track: n_sleepers={out.n_sleepers} must be >= 2")
        return out

    @property
    def mass_per_length(self) -> float:
        """Rail mass per metre in kg/m."""
        return self.rho * self.A


#: field names of TrackParams (keys allowed in a station file's [track] table)
TRACK_PARAMETER_NAMES: frozenset[str] = frozenset(f.name for f in fields(TrackParams))


def jenkins_hertz_constant(wheel_radius: float) -> float:
    """Hertz constant C_H (N/m^1.5) of a wheel on a UIC60-type rail by Jenkins' formula.

    δ = G F^(2/3) with G = 4.57e-8 R^-0.149 m/N^(2/3), hence C_H = G^-1.5
    (≈ 8.6e10 N/m^1.5 for R = 0.46 m).
    """
    g = 4.57e-8 * float(wheel_radius) ** -0.149
    return g ** -1.5


def damping_ratios(track: TrackParams) -> dict[str, float]:
    """Damping ratios ζ of the characteristic single-DOF track modes.

    Returns a dict with
    ``rail_on_pad`` (one rail bay of mass ρA·pitch on the pad, sleeper fixed),
    ``sleeper_bounce`` (sleeper on ballast and both pads, rails fixed),
    ``sleeper_roll`` (sleeper roll on ballast roll stiffness and both pads, rails fixed),
    ``track_bounce`` (rails + sleeper moving together on the ballast), and
    the matching natural frequencies ``f_*`` in Hz.
    """
    t = track.resolved()
    m_bay = t.mass_per_length * t.pitch
    s2 = (t.rail_distance / 2) ** 2
    modes = {
        "rail_on_pad": (m_bay, t.pad_k, t.pad_c),
        "sleeper_bounce": (t.sleeper_mass, t.ballast_k + 2 * t.pad_k, t.ballast_c + 2 * t.pad_c),
        "sleeper_roll": (t.sleeper_roll_inertia, t.ballast_roll_k + 2 * t.pad_k * s2,
                         t.ballast_roll_c + 2 * t.pad_c * s2),
        "track_bounce": (t.sleeper_mass + 2 * m_bay, t.ballast_k, t.ballast_c),
    }
    out: dict[str, float] = {}
    for name, (m, k, c) in modes.items():
        out[name] = c / (2.0 * np.sqrt(k * m))
        out["f_" + name] = np.sqrt(k / m) / (2 * np.pi)
    return out


@dataclass
class WheelsetParams:
    """Wheelset (vertical + roll DOF).

    Parameters
    ----------
    mass : float — kg
    roll_inertia, pitch_inertia, yaw_inertia : float — kg m^2 (pitch/yaw unused: no coupling
        in the vertical model)
    wheel_radius : float — nominal rolling radius in m
    """

    mass: float = 2091.0
    roll_inertia: float = 1120.0
    pitch_inertia: float = 112.0
    yaw_inertia: float = 1120.0
    wheel_radius: float = 0.46


@dataclass
class BogieParams:
    """Bogie (vertical, roll, pitch DOF) with its primary suspension.

    Parameters
    ----------
    mass : float — kg
    roll_inertia, pitch_inertia, yaw_inertia : float — kg m^2 (yaw unused)
    axle_offsets_m : tuple of float — axle positions relative to the bogie centre in m,
        positive towards the vehicle front
    primary_kz : float — vertical primary stiffness PER WHEEL SIDE (one spring over each
        axle box) in N/m
    primary_cz : float — vertical primary damping per wheel side in N s/m
    primary_semi_spacing : float — lateral half-distance between the primary springs in m
    primary_kx, primary_ky : float — longitudinal/lateral primary stiffness (unused)
    cog_height : float — CoG height above top of rail in m (load transfer under acceleration)
    """

    mass: float = 2615.0
    roll_inertia: float = 1722.0
    pitch_inertia: float = 1476.0
    yaw_inertia: float = 3067.0
    axle_offsets_m: tuple[float, ...] = (1.28, -1.28)
    primary_kz: float = 1.2e6
    primary_cz: float = 4.0e3
    primary_semi_spacing: float = 1.0
    primary_kx: float = 3.1e7
    primary_ky: float = 3.9e6
    cog_height: float = 0.6


@dataclass
class VehicleParams:
    """A rail vehicle: car body on bogies (or directly on wheelsets) with two/one suspension stages.

    Parameters
    ----------
    name : str — catalogue name
    carbody_mass : float — kg
    carbody_roll_inertia, carbody_pitch_inertia, carbody_yaw_inertia : float — kg m^2 about
        the car-body CoG (yaw unused)
    carbody_cog_height : float — CoG height above top of rail in m (load transfer under
        acceleration only; no gravity-roll stiffness in the model)
    bogie_positions_m : tuple of float — bogie centres relative to the body centre in m,
        positive towards the front; empty = no bogies
    bogie : BogieParams — bogie (and primary suspension) data, shared by all bogies
    wheelset : WheelsetParams — wheelset data, shared by all wheelsets
    axle_positions_m : tuple of float — only without bogies: axle positions relative to the body
        centre in m (+ front); the wheelsets hang under the body through ONE suspension stage
        with the primary data ``bogie.primary_kz/cz/semi_spacing``
    secondary_kz : float — vertical secondary stiffness per bogie side in N/m
    secondary_cz : float — vertical secondary damping per bogie side in N s/m
    secondary_semi_spacing : float — lateral half-distance of the secondary springs in m
    roll_bar : float — anti-roll bar stiffness per bogie (body roll minus bogie roll) in N m/rad
    xb : float — longitudinal CoG offset of the car body from its centre in m, + towards front
    yb : float — lateral CoG offset of the car body in m, + towards the LEFT rail
    contact_distance : float — lateral distance between the two wheel–rail contact points in m
    """

    name: str = "manchester"
    carbody_mass: float = 32000.0
    carbody_roll_inertia: float = 56800.0
    carbody_pitch_inertia: float = 1.97e6
    carbody_yaw_inertia: float = 1.97e6
    carbody_cog_height: float = 1.8
    bogie_positions_m: tuple[float, ...] = (9.5, -9.5)
    bogie: BogieParams = field(default_factory=BogieParams)
    wheelset: WheelsetParams = field(default_factory=WheelsetParams)
    axle_positions_m: tuple[float, ...] = ()
    secondary_kz: float = 4.3e6
    secondary_cz: float = 2.0e4
    secondary_semi_spacing: float = 1.0
    roll_bar: float = 9.4e5
    xb: float = 0.0
    yb: float = 0.0
    contact_distance: float = 1.5

    def axle_positions(self) -> np.ndarray:
        """Axle positions relative to the body centre (m, + front), front axle first."""
        if len(self.bogie_positions_m):
            pos = [b + a for b in self.bogie_positions_m for a in self.bogie.axle_offsets_m]
        else:
            pos = list(self.axle_positions_m)
        if not pos:
            raise SimulationError(f"vehicle {self.name!r}: no axles (set bogie_positions_m or "
                                  "axle_positions_m)")
        return np.sort(np.asarray(pos, dtype=float))[::-1]

    def axle_offsets(self) -> np.ndarray:
        """Axle positions behind the vehicle's first axle in m (first = 0)."""
        p = self.axle_positions()
        return p[0] - p

    @property
    def n_axles(self) -> int:
        """Number of axles."""
        return len(self.axle_positions())

    @property
    def total_mass(self) -> float:
        """Total vehicle mass in kg."""
        nb = len(self.bogie_positions_m)
        return self.carbody_mass + nb * self.bogie.mass + self.n_axles * self.wheelset.mass

    def static_wheel_loads(self) -> np.ndarray:
        """Static wheel loads (n_axles, 2) [left, right] in N, axle order from the front.

        Static equilibrium of the vehicle model (gravity, CoG offsets xb, yb) on rigid,
        level rails. For statically determinate layouts (two bogies of two axles, two
        axles) this is the lever rule; otherwise the suspension stiffness decides.
        """
        # lazy: import cycle (railrec.simulate.vehicle imports this module)
        from railrec.simulate.vehicle import build_vehicle  # local: avoid import cycle

        return build_vehicle(self).static_wheel_loads_rigid()


@dataclass
class TrainModel:
    """An ordered list of vehicles (front first) with coupling gaps.

    Parameters
    ----------
    vehicles : list of VehicleParams — front vehicle first
    gaps_m : list of float — distance between the last axle of vehicle i and the first axle of
        vehicle i+1 in m (len = n_vehicles - 1)
    """

    vehicles: list[VehicleParams]
    gaps_m: list[float] = field(default_factory=list)

    def __post_init__(self) -> None:
        if not self.vehicles:
            raise SimulationError("train: no vehicles")
        if len(self.gaps_m) != len(self.vehicles) - 1:
            raise SimulationError(f"train: {len(self.gaps_m)} gaps for {len(self.vehicles)} "
                                  "vehicles (need n_vehicles - 1)")

    def axle_offsets(self) -> np.ndarray:
        """Axle positions behind the first axle of the train in m (first = 0)."""
        out: list[np.ndarray] = []
        start = 0.0
        for i, v in enumerate(self.vehicles):
            off = v.axle_offsets()
            out.append(start + off)
            if i < len(self.gaps_m):
                start = start + off[-1] + float(self.gaps_m[i])
        return np.concatenate(out)

    def vehicle_axle_ranges(self) -> list[tuple[int, int]]:
        """(first, stop) axle index range of each vehicle (python slice convention)."""
        out, i = [], 0
        for v in self.vehicles:
            n = v.n_axles
            out.append((i, i + n))
            i += n
        return out

    def static_wheel_loads(self) -> np.ndarray:
        """Static wheel loads (n_axles, 2) [left, right] in N of all axles, front first."""
        return np.concatenate([v.static_wheel_loads() for v in self.vehicles], axis=0)

    @property
    def n_axles(self) -> int:
        """Number of axles of the train."""
        return sum(v.n_axles for v in self.vehicles)
