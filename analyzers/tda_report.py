"""TDA's outputs outside its estimates: report schema fragment, text lines, catalog values.

Light on purpose (no numpy): the report and the catalog import it through :class:`TDA`.
"""

from __future__ import annotations

from typing import Any, Mapping

#: JSON Schema of TDA's report section (``properties.tda`` of the report schema)
SCHEMA: dict[str, Any] = {
    "type": "object",
    "required": ["speed_mps", "direction", "axle_count"],
    "properties": {
        "speed_mps": {"type": ["number", "null"], "minimum": 0},
        "direction": {"enum": [1, -1, None]},
        "axle_count": {"type": "integer", "minimum": 0},
    },
}


def motion_line(name: str, section: Mapping[str, Any]) -> str:
    """``NAME: speed V m/s (K km/h), direction D, N axles`` (the line TDA and FDA share)."""
    v = section.get("speed_mps")
    vs = "no train" if v is None else f"{v:.3f} m/s ({v * 3.6:.2f} km/h)"
    return (f"{name}: speed {vs}, direction {section.get('direction')}, "
            f"{section.get('axle_count')} axles")


def report_lines(name: str, section: Mapping[str, Any]) -> list[str]:
    """Text report lines of a TDA section (empty section: none)."""
    return [motion_line(name, section)] if section else []


def catalog_values(summary: Mapping[str, Any]) -> dict[str, Any]:
    """Headline values of a TDA summary."""
    return {k: summary.get(k) for k in ("speed_mps", "direction", "axle_count")}
