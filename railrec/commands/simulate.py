"""``railrec simulate``: simulate one passage with the vehicle–track model and write it as MCAP.

Example::

    railrec simulate --vehicle manchester --carbody-mass 30 --speed 40 --layout L7 \\
        --snr 8 --seed 1 -o p.mcap
    railrec simulate --train samples/trains/chapter4.toml --kind strain_gauge --layout 60,68 -o t.mcap
"""

from __future__ import annotations

import re
import sys
from pathlib import Path
from typing import Any, Optional

import typer

from railrec.errors import SimulationError


def parse_flat(text: str) -> tuple:
    """Parse ``AXLE:RAIL:LENGTH[:X]`` (``3:left:0.05``, ``3:left:50mm`` or ``3:left:50mm:38.2``)
    into (axle, rail, length_m) or (axle, rail, length_m, x_m): X is the station position in m
    where the flat hits the rail."""
    m = re.fullmatch(r"\s*(\d+)\s*:\s*(left|right|l|r)\s*:\s*([0-9.eE+-]+)\s*(mm|m)?\s*"
                     r"(?::\s*([0-9.eE+-]+)\s*)?", text)
    if not m:
        raise SimulationError(f"--flat {text!r} must be AXLE:RAIL:LENGTH[:X], e.g. 1:left:0.05 or "
                              "1:left:50mm or 1:left:50mm:38.2 (X: station position in m where "
                              "the flat hits the rail)")
    axle, rail, value, unit, x_text = m.groups()
    rail = {"l": "left", "r": "right"}.get(rail, rail)
    try:
        length = float(value)
    except ValueError:
        raise SimulationError(f"--flat {text!r}: length {value!r} is not a number") from None
    if unit == "mm":
        length /= 1000.0
    if x_text is not None:
        try:
            return int(axle), rail, length, float(x_text)
        except ValueError:
            raise SimulationError(f"--flat {text!r}: position {x_text!r} is not a number") from None
    return int(axle), rail, length


def parse_track(items: list[str]) -> dict[str, Any]:
    """Parse repeated ``--track KEY=VALUE`` options (numbers, or strings such as ``damping=thesis``)."""
    out: dict[str, Any] = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key.strip():
            raise SimulationError(f"--track {item!r} must be KEY=VALUE")
        v: Any = value.strip()
        for conv in (int, float):
            try:
                v = conv(v)
                break
            except ValueError:
                continue
        if v in ("true", "false"):
            v = v == "true"
        out[key.strip()] = v
    return out


def simulate_command(
    output: Path = typer.Option(..., "-o", "--output", help="passage file to write (.mcap)"),
    vehicle: str = typer.Option("manchester", "--vehicle", help="catalogue vehicle or vehicle TOML path"),
    train: Optional[str] = typer.Option(None, "--train",
                                        help="train TOML path or catalogue train (chapter4)"),
    carbody_mass: Optional[float] = typer.Option(None, "--carbody-mass", help="car-body mass in t"),
    speed: float = typer.Option(20.0, "--speed", help="speed in m/s"),
    layout: str = typer.Option("L1", "--layout", help="L1..L16, sleeper ids '64,66', "
                               "positions in m '37.8,39.0' or a station TOML"),
    kind: str = typer.Option("load_cell", "--kind", help="load_cell | strain_gauge | fbg"),
    fs: float = typer.Option(1000.0, "--fs", help="sampling rate in Hz"),
    lowpass: Optional[float] = typer.Option(None, "--lowpass", help="low-pass cut frequency f_n in Hz"),
    snr: Optional[float] = typer.Option(None, "--snr", help="white-noise SNR in dB (default: no noise)"),
    seed: int = typer.Option(0, "--seed", help="seed of noise and irregularity"),
    direction: int = typer.Option(1, "--direction", help="+1 or -1"),
    xb: Optional[float] = typer.Option(None, "--xb", help="car-body CoG offset in m towards the first axle"),
    yb: Optional[float] = typer.Option(None, "--yb", help="car-body CoG offset in m towards the left rail"),
    acceleration: float = typer.Option(0.0, "--acceleration", help="constant acceleration in m/s^2"),
    irregularity: Optional[str] = typer.Option(None, "--irregularity", help="ore-low | ore-high"),
    flat: Optional[list[str]] = typer.Option(None, "--flat", help="wheel flat AXLE:RAIL:LENGTH[:X] (m, or 50mm; X: station m where the flat hits the rail)"),
    track: Optional[list[str]] = typer.Option(None, "--track", help="track parameter override KEY=VALUE"),
    damping: Optional[str] = typer.Option(None, "--damping", help="physical | thesis"),
    margin: float = typer.Option(10.0, "--margin", help="record margin in m before/after the sensors"),
    fault: Optional[list[str]] = typer.Option(
        None, "--fault", help="sensor fault KIND:SENSOR[:PARAMS], repeatable; KIND: dead, clip, "
        "spikes, hum, drift, gain, gap, skew (see `railrec.simulate.faults`)"),
    profile: Optional[str] = typer.Option(
        None, "--profile", help="time-varying speed: a table T_S:V_MPS,... (t from the record "
        "start, e.g. 0:20,8:12) or stop-and-go[:stop=M,dwell=S,decel=A,accel=A,leave=V] "
        "(--speed is the cruising speed); replaces --acceleration"),
    progress: Optional[bool] = typer.Option(None, "--progress/--no-progress",
                                            help="progress bar (default: on a terminal)"),
) -> None:
    """Simulate one passage over a measurement layout and write it as a passage file."""
    # lazy: CLI start-up (loaded when the command runs)
    import railrec
    from railrec.simulate import simulate

    from railrec.simulate.faults import apply_faults, parse_fault

    faults = [parse_fault(f) for f in fault] if fault else []
    flats = [parse_flat(f) for f in flat] if flat else None
    track_over = parse_track(track) if track else None
    if direction not in (1, -1):
        raise SimulationError(f"--direction {direction} must be 1 or -1")
    if speed <= 0:
        raise SimulationError(f"--speed {speed} must be > 0")
    kwargs: dict[str, Any] = dict(
        train=train, carbody_mass_t=carbody_mass, speed_mps=speed, layout=layout, kind=kind, fs=fs,
        lowpass_hz=lowpass, snr_db=snr, direction=direction, xb=xb, yb=yb,
        acceleration_mps2=acceleration, irregularity=irregularity, flat=flats, seed=seed,
        track=track_over, damping=damping, margin_m=margin)
    if profile is not None:
        # lazy: start-up (numpy, scipy.linalg, scipy.sparse, scipy.sparse.linalg)
        from railrec.simulate.profile import parse_profile

        if acceleration:
            raise SimulationError("--profile and --acceleration exclude each other")
        parse_profile(profile)  # one-line error before simulating
        kwargs["profile"] = profile
    show = sys.stderr.isatty() if progress is None else progress
    if show:
        # lazy: start-up (rich.progress)
        from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

        with Progress(TextColumn("simulating"), BarColumn(), TextColumn("{task.percentage:>3.0f}%"),
                      TimeElapsedColumn(), transient=True) as bar:
            task = bar.add_task("simulate", total=1.0)
            passage = simulate(vehicle, progress=lambda f: bar.update(task, completed=f), **kwargs)
    else:
        passage = simulate(vehicle, **kwargs)
    if faults:
        passage = apply_faults(passage, faults, seed=seed)
    railrec.write(passage, output)
    truth = passage.truth or {}
    how = f"{speed:g} m/s" if profile is None else \
        f"speed profile {profile!r} ({truth.get('physics')})"
    typer.echo(f"{output}: {len(passage.signals)} signals, {passage.duration_s:.2f} s, "
               f"{truth.get('axle_count')} axles at {how}")


def register(app: typer.Typer) -> None:
    """Add the ``simulate`` command to the railrec CLI."""
    app.command("simulate")(simulate_command)
