"""Built-in campaign presets (``quick``, ``thesis-ch3``, ``thesis-ch6``) and :func:`get_campaign`.

"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from railrec.campaign.spec import (CH6_LAYOUT, Campaign, CampaignError, SPEEDS_CH3, THESIS_LAYOUTS,
                                   campaign_from_dict, load_campaign)


# =================================================================== presets
PRESETS: dict[str, dict[str, Any]] = {
    "quick": {
        "name": "quick",
        "description": "Smoke test: 3 layouts × 3 speeds × 2 masses × 2 SNR, few iterations, "
                       "plus one noise-free WIM cell.",
        "chunk": 20,
        "group": [
            {"name": "speed-count", "layouts": ["L1", "L3", "L7"], "speeds_mps": [10.0, 40.0, 70.0],
             "masses_t": [10.0, 50.0], "snr_db": [8.0, 4.0], "iterations": 5,
             "count_iterations": 10, "analyzers": ["tda", "fda"]},
            {"name": "wim", "layouts": ["L7"], "speeds_mps": [20.0], "masses_t": [30.0],
             "lowpass_hz": [20.0], "analyzers": ["wim"]},
        ],
    },
    "thesis-ch3": {
        "name": "thesis-ch3",
        "description": "Thesis ch. 3 (Tab. 3.1–3.3): 16 layouts × 9 speeds 2–80 m/s × 5 car-body "
                       "masses 10–50 t × SNR 8/4 dB; 50 Monte Carlo iterations for speed and "
                       "crossing times (the thesis converged at 40–49), 1000 for axle counts.",
        "group": [
            {"name": "ch3", "layouts": list(THESIS_LAYOUTS), "speeds_mps": list(SPEEDS_CH3),
             "masses_t": [10.0, 20.0, 30.0, 40.0, 50.0], "snr_db": [8.0, 4.0], "iterations": 50,
             "count_iterations": 1000, "analyzers": ["tda", "fda"]},
        ],
    },
    "thesis-ch6": {
        "name": "thesis-ch6",
        "description": "Thesis ch. 6: WIM on the Tab. 6.1 grid (V 10–40 m/s × M 20–50 t × f_n "
                       "10–40 Hz, reference station x = 33, 34.2, 38.4 m), the Tab. 6.3 CoG offsets "
                       "(M = 10 t, f_n = 20 Hz) and layouts 1–16 at f_n = 20 Hz; noise-free as in "
                       "the thesis.",
        "analyzers": ["wim"],
        "group": [
            {"name": "wheel-loads", "layouts": [list(CH6_LAYOUT)],
             "speeds_mps": [10.0, 20.0, 30.0, 40.0], "masses_t": [20.0, 30.0, 40.0, 50.0],
             "lowpass_hz": [10.0, 20.0, 30.0, 40.0]},
            {"name": "cog-x", "layouts": [list(CH6_LAYOUT)], "speeds_mps": [10.0, 20.0, 30.0, 40.0],
             "masses_t": [10.0], "lowpass_hz": [20.0],
             "cog_offsets_m": [[0.0, 0.0], [1.0, 0.0], [2.0, 0.0], [3.0, 0.0]]},
            {"name": "cog-y", "layouts": [list(CH6_LAYOUT)], "speeds_mps": [10.0, 20.0, 30.0, 40.0],
             "masses_t": [10.0], "lowpass_hz": [20.0],
             "cog_offsets_m": [[0.0, 0.0], [0.0, 0.1], [0.0, 0.2], [0.0, 0.3], [0.0, 0.4],
                               [0.0, 0.5]]},
            {"name": "layouts", "layouts": list(THESIS_LAYOUTS),
             "speeds_mps": [10.0, 20.0, 30.0, 40.0], "masses_t": [20.0, 30.0, 40.0, 50.0],
             "lowpass_hz": [20.0]},
        ],
    },
}


def get_campaign(ref: str | Path) -> Campaign:
    """A preset name (``quick``, ``thesis-ch3``, ``thesis-ch6``) or a campaign TOML path."""
    key = str(ref)
    if key in PRESETS:
        return campaign_from_dict(PRESETS[key], "preset")
    p = Path(key)
    if p.suffix.lower() != ".toml" and not p.exists():
        raise CampaignError(f"unknown preset {key!r} (presets: {', '.join(PRESETS)}; "
                            "or a campaign .toml file)")
    return load_campaign(p)
