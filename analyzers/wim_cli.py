"""``railrec calibrate``: fit a WIM site calibration from reference passages with known loads.

WIM's own command (registered by ``railrec/commands/calibrate.py`` from the built-in plugin
data in ``railrec/builtin.py``; it was ``railrec/commands/calibrate.py``). The KNOWN.toml
format, what the references can identify and a worked example are in the command's help
(``railrec calibrate --help``) and in docs/wim.md "Calibration".
"""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

HELP = """Fit track parameters and sensor gains of a site from reference passages (WIM calibration).

KNOWN.toml lists reference passages and their known static wheel loads (kN, axles in passage order, rails track-fixed); file paths are relative to KNOWN.toml:

\b
    parameters = ["pad_k", "ballast_roll_k"]  # optional: what to fit
    gains = true                              # optional: sensor gains
    \\[\\[reference]]
    file = "ref1.mcap"
    left_kN = [53.5, 53.5, 53.5, 53.5]
    right_kN = [53.5, 53.5, 53.5, 53.5]
    \\[\\[reference]]
    file = "ref2.mcap"
    left_kN = [64.1, 64.1, 64.1, 64.1]
    right_kN = [43.0, 43.0, 43.0, 43.0]

What references can identify: the sensor gains and pad_k or ballast_k from any reference; ballast_roll_k (the cross-rail coupling that separates the left and right rails' bases) only from a reference whose left and right loads differ by 2 % or more. pad_k and ballast_k act in series: fit one of them. A fit the references cannot determine is refused.

The calibration is judged by the wheel loads of the references: on held-out references (leave-one-out) when there are 3 or more, else on the references themselves. One that does not lower the rms wheel-load error is refused (exit 1, nothing written) unless --force. Passages without FDA estimates are analyzed with FDA first (in memory; files unchanged). A worked example on simulated references is in docs/wim.md, section Calibration.

Use the result with: railrec analyze P.mcap --calibration CALIB.toml
"""


def calibrate_command(
    known: Path = typer.Argument(..., help="KNOWN.toml: reference passages and their known wheel loads"),
    output: Path = typer.Option(..., "-o", "--output", help="calibration file to write (.toml)"),
    parameters: Optional[str] = typer.Option(
        None, "--parameters", help="comma-separated track parameters to fit (default pad_k,ballast_roll_k;"
                                   " '' for gains only)"),
    gains: Optional[bool] = typer.Option(None, "--gains/--no-gains", help="fit per-sensor gains"),
    set_: Optional[list[str]] = typer.Option(None, "--set", help="ANALYZER.PARAM=VALUE (fda.*, wim.*)"),
    force: bool = typer.Option(False, "--force",
                               help="write the calibration even if it does not improve the "
                                    "references or a parameter is not identified"),
) -> None:
    # lazy: start-up (railrec.analysis, wim_calibration, numpy and 6 more)
    import railrec
    from railrec.analysis import Pipeline, parse_settings
    from railrec.analyzers.wim_calibration import (
        DEFAULT_PARAMETERS,
        CalibrationError,
        calibrate_passages,
        check_identifiable,
        format_table,
        load_known,
        write_calibration,
    )
    from railrec.errors import ConfigError

    refs, opts = load_known(known)
    settings = parse_settings(set_)
    for name in settings:
        if name not in ("fda", "wim"):
            raise ConfigError(f"--set {name}.*: calibrate accepts only fda.* and wim.* settings")
    params = opts.get("parameters", DEFAULT_PARAMETERS)
    if parameters is not None:
        params = tuple(p.strip() for p in parameters.split(",") if p.strip())
    fit_gains = opts.get("gains", True) if gains is None else gains
    try:  # refuse an under-determined fit before reading and analyzing anything
        check_identifiable(params, [r.loads for r in refs], fit_gains)
    except CalibrationError as err:
        raise CalibrationError(err.message, known) from None
    fda_pipe = None
    passages, loads, names = [], [], []
    for r in refs:
        p = railrec.read(r.file)
        if "fda" not in p.estimates:
            if fda_pipe is None:
                fda_pipe = Pipeline(["fda"], {"fda": settings.get("fda", {})})
            fda_pipe.run_passage(p)
        passages.append(p)
        loads.append(r.loads)
        names.append(str(r.file.name))
    cal = calibrate_passages(passages, loads, wim_settings=settings.get("wim", {}),
                             parameters=params, fit_gains=fit_gains, names=names)
    fit = cal.fit
    typer.echo(format_table(cal))
    unidentified = [n for n, ok in zip(fit.get("parameters", []), fit.get("identified", []))
                    if not ok]
    problems = []
    if unidentified:
        problems.append(f"the references do not identify {', '.join(unidentified)} (standard "
                        f"error above 10 %; drop it from the parameters or add references)")
    if not fit["improves"]:
        where = "held-out references" if fit["judged_on"] == "leave-one-out" else "references"
        problems.append(f"it does not improve the wheel loads of the {where} (rms error "
                        f"{fit['rms_wheel_load_error_before_pct']:.3f} % -> "
                        f"{fit['rms_wheel_load_error_judged_pct']:.3f} %)")
    if problems and not force:
        raise CalibrationError("calibration refused: " + "; ".join(problems)
                               + f"; {output} not written (--force writes it anyway)", known)
    digest = write_calibration(cal, output)
    forced = " (forced: " + "; ".join(problems) + ")" if problems else ""
    typer.echo(f"{output}: {len(refs)} references, track {_fmt(cal.track)}; rms wheel-load error "
               f"{fit['rms_wheel_load_error_before_pct']:.3f} % -> "
               f"{fit['rms_wheel_load_error_judged_pct']:.3f} % ({fit['judged_on']}; digest "
               f"{digest[:12]}){forced}")


calibrate_command.__doc__ = HELP


def _fmt(track: dict) -> str:
    return ", ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}"
                     for k, v in sorted(track.items())) or "defaults"


def register(app: typer.Typer) -> None:
    """Add the ``calibrate`` command to the railrec CLI."""
    app.command("calibrate", help=HELP)(calibrate_command)
