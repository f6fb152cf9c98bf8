"""Registration data of the built-in analyzer plugins: the one module of ``railrec/`` that
may name them (tests/test_plugin_contract.py checks the others).

The analyzers themselves are entry points (``pyproject.toml``, group ``railrec.analyzers``);
what is here is what an entry point cannot say.
"""

from __future__ import annotations

#: CLI commands of built-in analyzer plugins: {command: module with ``register(app)``}
COMMANDS: dict[str, str] = {
    "calibrate": "railrec.analyzers.wim_cli",  # WIM's site calibration
}

#: what the validation campaigns of the built-in analyzers found (``railrec demo``'s last line)
VALIDATION_DOC = "docs/validation/README.md"
VALIDATION_SENTENCE = (
    "Validation: in Monte Carlo campaigns over the thesis' layouts, speeds and noise levels the "
    "TDA and FDA speed errors sit at the Cramer-Rao bound of the noise, the axle count was right "
    "in all 1.44 million noisy passages and noise-free WIM wheel loads are within 0.01 % (more "
    "with noise: docs/wim.md); the reports are in " + VALIDATION_DOC + ".")
