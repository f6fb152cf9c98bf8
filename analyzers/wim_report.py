"""WIM's outputs outside its estimates: report schema fragment, text lines (with the flag
explanations), catalog values."""

from __future__ import annotations

import math
from typing import Any, Mapping

#: JSON Schema of WIM's report section (``#/$defs/vehicle`` is the report schema's vehicle)
SCHEMA: dict[str, Any] = {
    "type": "object",
    "required": ["wheel_loads_kN", "axle_loads_kN", "total_mass_t", "vehicles"],
    "properties": {
        "wheel_loads_kN": {
            "type": "object", "required": ["left", "right"],
            "properties": {"left": {"type": "array", "items": {"type": ["number", "null"]}},
                           "right": {"type": "array", "items": {"type": ["number", "null"]}}},
        },
        "axle_loads_kN": {"type": "array", "items": {"type": ["number", "null"]}},
        "total_mass_t": {"type": ["number", "null"]},
        "vehicles": {
            "type": "array",
            "items": {
                "allOf": [{"$ref": "#/$defs/vehicle"}],
                "required": ["first_axle", "axle_count", "mass_t", "cog_m"],
                "properties": {
                    "mass_t": {"type": ["number", "null"]},
                    "cog_m": {"type": "object", "required": ["x", "y"],
                              "properties": {"x": {"type": ["number", "null"]},
                                             "y": {"type": ["number", "null"]}}},
                },
            },
        },
    },
}

#: one-line explanations of the WIM flags for people (docs/wim.md has the details)
FLAG_HELP = {
    "unbalance": "an axle's left/right wheel loads differ by more than unbalance_limit",
    "vehicle_unbalance": "a vehicle's left/right loads differ by more than unbalance_limit",
    "axle_overload": "an axle load exceeds axle_load_limit_kN",
    "bogie_ratio": "a vehicle's front/rear load ratio is outside bogie_ratio_limit",
    "ill_conditioned": "the axles are too close for these sensors to separate their loads "
                       "(condition number above condition_limit); wheel loads are uncertain",
    "poor_fit": "the modelled response of the estimated loads misses the measured signals "
                "(relative rms residual above residual_limit): check speed/axle detection and "
                "the site's calibration before trusting the loads",
    "basis_mismatch": "the response model does not describe this site: run `railrec calibrate`",
}


def flag_help(code: Any) -> str:
    """One-line explanation of a WIM flag code for people (docs/wim.md has the details)."""
    return FLAG_HELP.get(str(code), "see docs/wim.md")


def flag_lines(section: Mapping[str, Any]) -> list[str]:
    """``CODE: explanation`` per distinct flag of a WIM section."""
    return [f"{f}: {flag_help(f)}" for f in dict.fromkeys(map(str, section.get("flags") or []))]


def _num(x: Any, digits: int) -> str:
    """A number rounded for people (``-0.0`` shown as ``0.0``; None as ``-``)."""
    if x is None:
        return "-"
    s = f"{float(x):.{digits}f}"
    return s[1:] if s.lstrip("-0.") == "" and s.startswith("-") else s


def report_lines(name: str, section: Mapping[str, Any]) -> list[str]:
    """Text report lines of a WIM section: masses and loads, vehicles, flags explained."""
    if not section:
        return []
    lines = [f"{name}: total mass {_num(section.get('total_mass_t'), 2)} t; axle loads "
             + ", ".join(f"{a:.1f}" for a in section.get("axle_loads_kN", [])) + " kN"]
    for v in section.get("vehicles", []):
        cog = v.get("cog_m", {})
        lines.append(f"  vehicle from axle {v['first_axle']}: {_num(v.get('mass_t'), 2)} t, "
                     f"CoG x={_num(cog.get('x'), 3)} m y={_num(cog.get('y'), 3)} m")
    lines += [f"  flag {line}" for line in flag_lines(section)]
    return lines


def _finite(v: Any) -> float | None:
    if isinstance(v, bool):
        return float(v)
    if isinstance(v, (int, float)) and math.isfinite(v):
        return float(v)
    return None


def max_wheel_load(summary: Mapping[str, Any]) -> float | None:
    """Largest finite wheel load (kN) of a WIM summary."""
    loads = summary.get("wheel_loads_kN")
    vals: list[float] = []
    if isinstance(loads, Mapping):
        for side in loads.values():
            if isinstance(side, (list, tuple)):
                vals.extend(x for x in (_finite(v) for v in side) if x is not None)
    return max(vals) if vals else None


def catalog_values(summary: Mapping[str, Any]) -> dict[str, Any]:
    """Headline values of a WIM summary."""
    vehicles = summary.get("vehicles")
    return {"total_mass_t": summary.get("total_mass_t"),
            "max_wheel_load_kN": max_wheel_load(summary),
            "vehicle_count": len(vehicles) if isinstance(vehicles, list) else None}
