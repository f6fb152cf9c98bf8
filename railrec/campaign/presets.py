"""Built-in campaign presets and :func:`get_campaign`.

The presets are data: ``presets.toml`` next to this module (campaign-file form, analyzer names
as data), so the campaign code names no analyzer.
"""

from __future__ import annotations

import copy
import tomllib
from importlib import resources
from pathlib import Path
from typing import Any

from railrec.campaign.spec import Campaign, CampaignError, campaign_from_dict, load_campaign


# =================================================================== presets
def _load_presets() -> dict[str, dict[str, Any]]:
    """The presets of ``presets.toml`` (package data): {name: campaign dict}."""
    text = (resources.files("railrec.campaign") / "presets.toml").read_text(encoding="utf-8")
    return tomllib.loads(text)


#: built-in presets: {name: campaign dict (the campaign-file form)}; ``sizes`` (optional) holds
#: named variants: {size: {key: value}} overriding top-level keys (the groups' defaults)
PRESETS: dict[str, dict[str, Any]] = _load_presets()


def preset_dict(name: str, size: str | None = None) -> dict[str, Any]:
    """The campaign dict of preset ``name``, with the overrides of ``size`` applied."""
    d = copy.deepcopy(PRESETS[name])
    sizes = d.pop("sizes", {})
    if size is None:
        return d
    if size not in sizes:
        raise CampaignError(f"preset {name!r} has no size {size!r}"
                            + (f" (sizes: {', '.join(sizes)})" if sizes else " (it has no sizes)"))
    d.update(sizes[size])  # top-level keys: the defaults of the groups that do not set them
    return d


def get_campaign(ref: str | Path, size: str | None = None) -> Campaign:
    """A preset name (``quick``, ``thesis-ch3``, ``thesis-ch6``, ``robustness``...), optionally
    in one of its sizes (``size="small"``), or a campaign TOML path."""
    key = str(ref)
    if key in PRESETS:
        return campaign_from_dict(preset_dict(key, size), "preset")
    if size is not None:
        raise CampaignError(f"size={size!r}: sizes are for presets; {key!r} is not one")
    p = Path(key)
    if p.suffix.lower() != ".toml" and not p.exists():
        raise CampaignError(f"unknown preset {key!r} (presets: {', '.join(PRESETS)}; "
                            "or a campaign .toml file)")
    return load_campaign(p)
