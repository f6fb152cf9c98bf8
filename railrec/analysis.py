"""Analyzer framework: the plugin base class, the registry and the pipeline.

Analyzers are plugins in the entry-point group ``railrec.analyzers``. Each has
a ``name``, a ``version``, a ``Config`` dataclass (validated once, applied to
many passages), declared inputs (``kinds`` of sensors it can use, other
analyzers it ``requires``) and ``run(passage, upstream) -> AnalyzerResult``.

This module never imports an analyzer directly: the registry connects them.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import sys
import time
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, ClassVar, Literal, Mapping

from railrec._version import __version__
from railrec.digest import bytes_digest, key_digest, output_digest, passage_digest
from railrec.errors import AnalyzerError, ConfigError, RailrecError
from railrec.files import GONE, FileGoneError, check_same_file, rewrite_target
from railrec.log import logger
from railrec.options import coerce, fail, literal_text, one_of, parse_value

if TYPE_CHECKING:  # numpy-backed; imported lazily so that light commands start fast
    from railrec.passage import Passage

ENTRY_POINT_GROUP = "railrec.analyzers"
KINDS_ALL = ("load_cell", "strain_gauge", "fbg")


@dataclass
class AnalyzerResult:
    """What an analyzer returns.

    estimates : dict — name -> numpy array or JSON-able value (stored as channels
        ``/estimates/<analyzer>/<name>``; names may contain '/')
    summary : dict — the analyzer's section of the JSON report (report units)
    """

    estimates: dict[str, Any] = field(default_factory=dict)
    summary: dict[str, Any] = field(default_factory=dict)
    #: the analyzer's own quality reasons (SPEC.md "Signal quality" vocabulary, e.g.
    #: ``marginal_peak``, ``speed_varies``, ``not_weighable``); the pipeline combines them with
    #: the signal-health decisions into ``summary["quality"]``
    quality: list[str] = field(default_factory=list)
    #: a verdict the analyzer imposes (``"failed"`` when it could not estimate; None: derived)
    verdict: str | None = None
    #: set by :func:`run_analyzer`: the signal-health decisions (with evidence) of the sensors
    #: of this analyzer's kinds, stored as ``provenance[name]["health"]``
    health: dict[str, Any] | None = None

    def stored(self) -> dict[str, Any]:
        """Estimates as stored in the file (summary included)."""
        out = dict(self.estimates)
        out["summary"] = self.summary
        return out


@dataclass(frozen=True)
class CatalogColumn:
    """A headline column of the catalog's ``passages`` table that analyzers can fill.

    type : "REAL", "INTEGER" or "TEXT" (SQLite)
    priority : when several analyzers fill one column, the one with the highest priority that
        has a value wins
    source_column : name of a TEXT column that records which analyzer won (None: not recorded)
    doc : one line for people (``railrec catalog --help``, docs)
    """

    type: str = "REAL"
    priority: int = 0
    source_column: str | None = None
    doc: str = ""
    #: take the value from the analyzer that won this other column (e.g. a direction that
    #: belongs to the chosen speed); when that column has no value, ``priority`` decides
    follows: str | None = None


@dataclass(frozen=True)
class EmptyConfig:
    """Configuration of an analyzer without parameters."""


class Analyzer:
    """Base class of analyzer plugins.

    Subclasses set ``name``, ``version``, ``Config`` (a dataclass with defaults),
    optionally ``requires`` and ``kinds``, and implement :meth:`run`.
    """

    name: ClassVar[str] = ""
    version: ClassVar[str] = "0"
    requires: ClassVar[tuple[str, ...]] = ()
    kinds: ClassVar[tuple[str, ...]] = KINDS_ALL
    Config: ClassVar[type] = EmptyConfig
    #: configuration fields added after a release that leave the configuration digest
    #: (provenance, campaign unit keys) unchanged while they keep this default: the files
    #: analyzed before stay up to date; :meth:`config_dict` leaves them out at their default
    digest_neutral: ClassVar[dict[str, Any]] = {}

    #: signal-health reasons that are this analyzer's own signal: a sensor whose every reason
    #: is one of them reaches :meth:`run` as recorded (neither repaired nor excluded); e.g. an
    #: analyzer that measures impulses keeps the ones the ``spikes`` check would repair
    health_keeps: ClassVar[tuple[str, ...]] = ()

    def __init__(self, config: Any = None, **overrides: Any):
        if config is None:
            config = self.Config()
        if overrides:
            config = dataclasses.replace(config, **overrides)
        self.config = config

    @classmethod
    def from_settings(cls, settings: Mapping[str, Any] | None = None) -> "Analyzer":
        """Build from ``{field: value}`` (values may be strings from ``--set``)."""
        return cls(make_config(cls, settings or {}))

    def applicable(self, passage: Passage) -> bool:
        """True if the passage has at least one signal this analyzer can use."""
        return any(s.sensor.kind in self.kinds for s in passage.signals)

    def run(self, passage: Passage, upstream: Mapping[str, Mapping[str, Any]]) -> AnalyzerResult:
        raise NotImplementedError

    # ------------------------------------------------------------ owned outputs
    # An analyzer owns everything the applications show of it. All hooks are optional: the
    # defaults let an analyzer that declares none of them work everywhere (its report section
    # is shown as JSON, it has no panel, no catalog column, no campaign metric).

    #: JSON Schema of this analyzer's report section (its ``summary``); the report schema
    #: holds it under ``properties[<name>]`` (None: any object)
    report_schema: ClassVar[Mapping[str, Any] | None] = None
    #: headline columns of the catalog this analyzer can fill: {column: CatalogColumn}
    catalog_columns: ClassVar[Mapping[str, CatalogColumn]] = {}
    #: an axle counter's :meth:`campaign_metrics` columns that campaigns also keep for their
    #: count-only Monte Carlo iterations (those past ``iterations``, up to
    #: ``count_iterations``); an analyzer that declares any is run there (empty: not run)
    campaign_count_columns: ClassVar[tuple[str, ...]] = ()

    @classmethod
    def report_lines(cls, section: Mapping[str, Any]) -> list[str]:
        """Lines of the text report (``railrec report``) for this analyzer's section."""
        return [f"{cls.name}: {json.dumps(section)}"]

    @classmethod
    def catalog_values(cls, summary: Mapping[str, Any]) -> dict[str, Any]:
        """Values of :attr:`catalog_columns` from a stored summary (None: not available)."""
        return {}

    @classmethod
    def viewer_panels(cls, panel: Any, estimates: Mapping[str, Any]) -> list[Any]:
        """Log this analyzer's entities through ``panel`` (a ``railrec.viewer.PanelContext``)
        and return its rerun blueprint views (``rerun.blueprint`` objects) for the results
        area of the passage. ``estimates`` is the stored dict (``summary`` included)."""
        return []

    @classmethod
    def campaign_metrics(cls, summary: Mapping[str, Any], estimates: Mapping[str, Any],
                         truth: Mapping[str, Any]) -> dict[str, Any]:
        """Per-passage errors against the simulator's ground truth: {column: value} of the
        campaign's result table (one row per passage and analyzer)."""
        return {}

    @classmethod
    def warm_up(cls) -> None:
        """Load or compile what the first passage would otherwise pay for (batch workers call
        it once before their first passage). Must not change any estimate."""

    #: position of this analyzer's section in the text report (lower first; ties by name)
    report_order: ClassVar[int] = 1000

    @classmethod
    def flag_help(cls, code: str) -> str | None:
        """One line for people on a flag code of this analyzer's summary (``flags``); None:
        no explanation (``railrec demo`` says "see the analyzer's documentation")."""
        return None

    @classmethod
    def compile_pending(cls) -> list[str]:
        """What the first run of this analyzer in this environment will compile (e.g. numba
        kernels not yet in their cache), for a one-line notice; [] when nothing is pending."""
        return []

    @classmethod
    def viewer_hints(cls, estimates: Mapping[str, Any]) -> dict[str, Any]:
        """What the viewer's signal plots may use from this analyzer's stored estimates:
        ``speed_mps`` (float: sizes the full-resolution windows), ``lowpass_hz`` (float: cut-off
        of the filtered trace) and ``axle_times_s`` ({sensor id: array}: samples kept at full
        resolution around them). A key several analyzers give is taken from the one with the
        highest ``catalog_columns[key].priority``. ``estimates`` is {} when it has not run."""
        return {}

    def config_dict(self) -> dict[str, Any]:
        """The full configuration as plain JSON-able values (cached per config object)."""
        cached = getattr(self, "_config_dict_cache", None)
        if cached is None or cached[0] is not self.config:
            d = _plain(dataclasses.asdict(self.config)) if dataclasses.is_dataclass(self.config) \
                else dict(self.config)
            for k, default in self.digest_neutral.items():
                if d.get(k, default) == default:
                    d.pop(k, None)
            cached = self._config_dict_cache = (self.config, d)
        return dict(cached[1])


def _plain(v: Any) -> Any:
    if isinstance(v, dict):
        return {str(k): _plain(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_plain(x) for x in v]
    if isinstance(v, Path):
        return str(v)
    return v


# ===================================================================== config
def make_config(cls: type[Analyzer], settings: Mapping[str, Any]) -> Any:
    """Build and validate ``cls.Config`` from settings (unknown keys are errors)."""
    cfg_cls = cls.Config
    if not dataclasses.is_dataclass(cfg_cls):
        raise AnalyzerError(f"analyzer {cls.name!r}: Config is not a dataclass")
    hints = typing.get_type_hints(cfg_cls)
    names = [f.name for f in dataclasses.fields(cfg_cls)]
    kwargs = {}
    for key, value in settings.items():
        if key not in names:
            fail(f"{cls.name}.{key}", "unknown parameter", one_of(names) if names else "none")
        if isinstance(value, str) and not literal_text(hints.get(key, Any), value):
            value = parse_value(value)
        kwargs[key] = coerce(value, hints.get(key, Any), f"{cls.name}.{key}")
    try:
        return cfg_cls(**kwargs)
    except (ValueError, TypeError) as err:
        raise ConfigError(f"{cls.name}: invalid configuration: {err}") from None


def parse_settings(items: list[str] | None) -> dict[str, dict[str, Any]]:
    """Parse ``["ana.threshold_db=-24", ...]`` into ``{"ana": {"threshold_db": "-24"}}``."""
    out: dict[str, dict[str, Any]] = {}
    for item in items or []:
        key, sep, value = item.partition("=")
        analyzer, dot, param = key.strip().partition(".")
        if not sep or not dot or not analyzer or not param:
            raise ConfigError(f"--set {item!r}: expected ANALYZER.PARAM=VALUE")
        out.setdefault(analyzer, {})[param] = value.strip()
    return out


# =================================================================== registry
_AVAILABLE: dict[tuple[str, ...], dict[str, Any]] = {}


def available() -> dict[str, Any]:
    """Installed analyzers: {name: entry point} (not loaded). The scan of every installed
    distribution (~10 ms CPU; one `railrec analyze` asked 13 times) is kept per ``sys.path``."""
    key = tuple(sys.path)
    if key not in _AVAILABLE:
        from importlib.metadata import entry_points  # lazy: ~20 ms; only the registry needs it

        eps = entry_points(group=ENTRY_POINT_GROUP)
        _AVAILABLE[key] = {ep.name: ep for ep in sorted(eps, key=lambda e: e.name)}
    return dict(_AVAILABLE[key])


def get_analyzer_class(name: str) -> type[Analyzer]:
    eps = available()
    if name not in eps:
        raise AnalyzerError(f"unknown analyzer {name!r}; installed: {', '.join(eps) or 'none'}")
    try:
        cls = eps[name].load()
    except Exception as err:  # a broken plugin must not take the tool down silently
        raise AnalyzerError(f"analyzer {name!r} failed to load: {type(err).__name__}: {err}") from err
    if not (isinstance(cls, type) and hasattr(cls, "run") and hasattr(cls, "version")):
        raise AnalyzerError(f"entry point {name!r} is not an analyzer class")
    return cls


def dependency_order(names: list[str]) -> list[str]:
    """Topological order of analyzers and everything they require."""
    order: list[str] = []
    visiting: set[str] = set()

    def visit(n: str) -> None:
        if n in order:
            return
        if n in visiting:
            raise AnalyzerError(f"analyzer dependency cycle at {n!r}")
        visiting.add(n)
        for r in get_analyzer_class(n).requires:
            visit(r)
        visiting.discard(n)
        order.append(n)

    for n in names:
        visit(n)
    return order


def run_analyzer(analyzer: Analyzer, passage: Passage,
                 upstream: Mapping[str, Mapping[str, Any]]) -> AnalyzerResult:
    """Run one analyzer on a passage: the one call every application uses (pipeline,
    campaign), so that what surrounds ``run`` (the signal-health stage, the quality verdict)
    is the same everywhere.

    The signal health (:func:`railrec.health.passage_health`, computed once per passage) gives
    the passage the analyzer sees (repaired samples, excluded sensors left out; a clean passage
    unchanged); the result's ``summary["quality"]`` combines those decisions with the
    analyzer's own ``quality`` reasons and ``verdict`` (docs/health.md), and ``result.health``
    holds the decisions for the provenance.
    """
    from railrec import health as H  # lazy: numpy-backed; light commands start without it

    h = H.passage_health(passage)
    view = h.apply(passage, keep=getattr(analyzer, "health_keeps", ()))
    if view is not passage and not analyzer.applicable(view):
        bad = ", ".join(f"{i} ({', '.join(x.reasons)})" for i, x in h.sensors.items()
                        if x.use == "excluded" and x.kind in analyzer.kinds)
        raise AnalyzerError(f"analyzer {analyzer.name!r}: every sensor it can use was excluded "
                            f"by the signal-health stage: {bad}")
    res = analyzer.run(view, upstream)
    if isinstance(res, AnalyzerResult) and isinstance(res.summary, dict):
        res.summary["quality"] = H.compose_quality(h, analyzer.kinds, res.quality, res.verdict)
        res.health = h.record(analyzer.kinds)
    return res


# ================================================================== pipeline
@dataclass
class AnalyzeOutcome:
    """Result of processing one file."""

    path: str
    status: Literal["processed", "skipped", "failed"]
    ran: list[str] = field(default_factory=list)
    skipped: list[str] = field(default_factory=list)
    error: str | None = None
    seconds: float = 0.0


class Pipeline:
    """Configured analyzers, built once and applied to many passages.

    Parameters
    ----------
    names : list of str or None — analyzers to run (None: every installed analyzer whose
        inputs a passage has); required analyzers are added in dependency order
    settings : dict — {analyzer: {param: value}} overrides (``--set``)
    calibration : str or None — calibration file passed to analyzers with a ``calibration``
        config field; its content digest enters their provenance
    """

    def __init__(self, names: list[str] | None = None,
                 settings: Mapping[str, Mapping[str, Any]] | None = None,
                 calibration: str | Path | None = None):
        settings = {k: dict(v) for k, v in (settings or {}).items()}
        self.explicit = names is not None
        requested = list(names) if names is not None else list(available())
        for n in settings:
            if n not in available():
                raise AnalyzerError(f"--set for unknown analyzer {n!r}; installed: "
                                    f"{', '.join(available()) or 'none'}")
        self.order = dependency_order(requested)
        self.requested = requested
        self.calibration_digest = None
        if calibration is not None:
            cpath = Path(calibration)
            try:
                self.calibration_digest = bytes_digest(cpath.read_bytes())
            except OSError as err:
                raise ConfigError(f"cannot read calibration file: {err.strerror}", cpath) from None
        self.analyzers: dict[str, Analyzer] = {}
        if calibration is not None and not any(
                any(f.name == "calibration" for f in dataclasses.fields(get_analyzer_class(n).Config))
                for n in self.order):
            raise ConfigError(f"--calibration given but none of {', '.join(self.order)} uses one "
                              "(add an analyzer with a calibration setting to --with)", calibration)
        for n in self.order:
            cls = get_analyzer_class(n)
            s = dict(settings.get(n, {}))
            if calibration is not None and any(f.name == "calibration"
                                               for f in dataclasses.fields(cls.Config)):
                s.setdefault("calibration", str(calibration))
            self.analyzers[n] = cls.from_settings(s)

    def fingerprint(self) -> dict[str, Any]:
        return {n: {"version": a.version, "config": a.config_dict()} for n, a in self.analyzers.items()}

    def _config_digest(self, name: str) -> str:
        """Digest of an analyzer's version, configuration and calibration (cached per
        configuration object: configs are validated once and applied to many passages)."""
        a = self.analyzers[name]
        cache = self.__dict__.setdefault("_config_digests", {})
        hit = cache.get(name)
        if hit is not None and hit[0] is a.config and hit[1] == a.version and \
                hit[2] == self.calibration_digest:
            return hit[3]
        config = a.config_dict()
        extra = self.calibration_digest if "calibration" in config else None
        digest = key_digest(a.version, config, extra)
        cache[name] = (a.config, a.version, self.calibration_digest, digest)
        return digest

    def _expected_digest(self, name: str, raw_digest: str,
                         provenance: Mapping[str, Mapping[str, Any]]) -> str:
        a = self.analyzers[name]
        ups = [provenance.get(r, {}).get("output_digest") for r in a.requires]
        return key_digest(raw_digest, self._config_digest(name), ups)

    def plan(self, passage: Passage, raw_digest: str, force: bool = False) -> tuple[list[str], list[str]]:
        """Which analyzers must run (stale or forced) and which are up to date."""
        run: list[str] = []
        fresh: list[str] = []
        for n in self.order:
            a = self.analyzers[n]
            if not self.explicit and not a.applicable(passage):
                continue
            if any(r in run for r in a.requires) or force:
                run.append(n)
                continue
            prov = passage.provenance.get(n)
            if prov is None or n not in passage.estimates or \
                    prov.get("input_digest") != self._expected_digest(n, raw_digest,
                                                                       passage.provenance):
                run.append(n)
            else:
                fresh.append(n)
        return run, fresh

    def run_passage(self, passage: Passage, names: list[str] | None = None,
                    raw_digest: str | None = None,
                    errors: dict[str, str] | None = None) -> dict[str, AnalyzerResult]:
        """Run analyzers on an in-memory passage; update its estimates and provenance.

        With ``errors`` (a dict), a failing analyzer is recorded there (name -> message) and
        skipped together with the analyzers that need it, instead of raising; the others run.
        """
        raw_digest = raw_digest or passage_digest(passage)
        names = names if names is not None else [
            n for n in self.order if self.explicit or self.analyzers[n].applicable(passage)]
        results: dict[str, AnalyzerResult] = {}
        for n in names:
            if errors is None:
                results[n] = self._run_one(passage, n, raw_digest)
                continue
            failed_up = [r for r in self.analyzers[n].requires if r in errors]
            if failed_up:
                errors[n] = f"skipped: {', '.join(failed_up)} failed"
                continue
            try:
                results[n] = self._run_one(passage, n, raw_digest)
            except RailrecError as err:
                errors[n] = str(err)
        if results:  # analyzers that report an axle count and disagree: uncertain
            from railrec.health import inherit_uncertainty, mark_disagreement  # lazy: as above

            mark_disagreement({k: e.get("summary") for k, e in passage.estimates.items()},
                              mark=list(results))
            for n in [k for k in self.order if k in results]:  # e.g. the weighing on an uncertain count
                inherit_uncertainty(passage.estimates[n].get("summary"),
                                    [passage.estimates.get(r, {}).get("summary")
                                     for r in self.analyzers[n].requires])
        return results

    def _run_one(self, passage: Passage, n: str, raw_digest: str) -> AnalyzerResult:
        """Run one analyzer, store its estimates and provenance on the passage."""
        a = self.analyzers[n]
        missing = [r for r in a.requires if r not in passage.estimates]
        if missing:
            raise AnalyzerError(f"analyzer {n!r} needs estimates of {', '.join(missing)}")
        if not a.applicable(passage):
            raise AnalyzerError(f"analyzer {n!r} cannot use any sensor of this passage "
                                f"(needs one of {', '.join(a.kinds)})")
        upstream = {r: passage.estimates[r] for r in a.requires}
        t0 = time.perf_counter()
        try:
            res = run_analyzer(a, passage, upstream)
        except RailrecError:
            raise
        except Exception as err:
            raise AnalyzerError(f"analyzer {n!r} failed: {type(err).__name__}: {err}") from err
        dt = time.perf_counter() - t0
        if not isinstance(res, AnalyzerResult):
            raise AnalyzerError(f"analyzer {n!r} returned {type(res).__name__}, "
                                "not an AnalyzerResult")
        stored = res.stored()
        input_digest = self._expected_digest(n, raw_digest, passage.provenance)
        prov = {"analyzer": n, "version": a.version, "config": a.config_dict(),
                "input_digest": input_digest,
                "output_digest": output_digest(input_digest, _digested(stored, res.health)),
                "railrec_version": __version__, "created_ns": time.time_ns(),
                "seconds": round(dt, 6)}
        if self.calibration_digest and "calibration" in a.config_dict():
            prov["calibration_digest"] = self.calibration_digest
        if res.health is not None:
            prov["health"] = res.health
        passage.estimates[n] = stored
        passage.provenance[n] = prov
        logger.debug("%s: %.2f ms", n, dt * 1e3)
        return res

    def _process_locked(self, path: Path, force: bool, defer: list | None = None,
                        held: "os.stat_result | None" = None) -> AnalyzeOutcome:
        from railrec import mcapio  # lazy: MCAP/numpy, not needed to list or configure analyzers

        check_same_file(path, held)  # deleted since it was locked: gone, not "not found"
        data = mcapio.read_file(path)
        scan = mcapio.scan_mcap(path, data)
        meta = mcapio.passage_from_scan(path, scan, signals=False, estimates=True)
        raw = mcapio.raw_digest(scan)
        # applicability needs the sensors only: a signal-less view of the station
        meta.signals = _placeholder_signals(meta)
        run, fresh = self.plan(meta, raw, force=force)
        if not run:
            return AnalyzeOutcome(str(path), "skipped", [], fresh)
        rewrite_target(path, warn=False)  # refuse a read-only file before analyzing, not after
        passage = mcapio.passage_from_scan(path, scan, signals=True, estimates=False)
        passage.estimates, passage.provenance = meta.estimates, meta.provenance  # decoded once
        errors: dict[str, str] = {}
        results = self.run_passage(passage, run, raw_digest=raw, errors=errors)
        ran = [n for n in run if n in results]
        updates = {n: (passage.estimates[n], passage.provenance[n]) for n in ran}
        if updates:  # keep what succeeded even if another analyzer failed
            mcapio.replace_many(path, updates, lock=False, scan=scan, defer=defer,
                                expect=held)
        if errors:
            msg = "; ".join(f"{n}: {e}" for n, e in errors.items())
            return AnalyzeOutcome(str(path), "failed", ran, fresh, error=f"{path}: {msg}")
        return AnalyzeOutcome(str(path), "processed", ran, fresh)

    def process_many(self, paths, force: bool = False,
                     on_file: typing.Callable[[str, str], None] | None = None) -> list[AnalyzeOutcome]:
        """Analyze a group of files with one durable commit (group fsync).

        Each file is locked (in sorted order), analyzed and rewritten into a temp file; one
        ``syncfs`` makes the group durable, then every temp file is renamed into place and the
        locks are released. A crash before the commit leaves all old files intact. Never
        raises for a bad file. ``on_file(path, status)`` is called as each file is done, before
        the group's commit (progress display; a ``"processed"`` file may still fail to commit).
        """
        return _group_process(self, list(paths), force, on_file)

    def process(self, path: str | Path, force: bool = False) -> AnalyzeOutcome:
        """Analyze one file in place (locked, crash-safe). Never raises for a bad file."""
        from railrec import mcapio  # lazy: MCAP/numpy, not needed to list or configure analyzers

        t0 = time.perf_counter()
        path = Path(path)
        try:
            with mcapio.file_lock(path) as held:
                out = self._process_locked(path, force, held=held)
            out.seconds = time.perf_counter() - t0
            return out
        except RailrecError as err:
            return AnalyzeOutcome(str(path), "failed", error=str(err),
                                  seconds=time.perf_counter() - t0)
        except Exception as err:  # an analyzer bug must not stop a batch
            logger.debug("unexpected error on %s", path, exc_info=True)
            return AnalyzeOutcome(str(path), "failed", error=f"{path}: {type(err).__name__}: {err}",
                                  seconds=time.perf_counter() - t0)


def _group_process(pipe: "Pipeline", paths, force: bool,
                   on_file: typing.Callable[[str, str], None] | None = None) -> list[AnalyzeOutcome]:
    """See :meth:`Pipeline.process_many`."""
    from railrec import mcapio  # lazy: MCAP/numpy, not needed to list or configure analyzers

    outcomes: list[AnalyzeOutcome] = []
    staged: list = []
    pending: list[AnalyzeOutcome] = []
    target: dict[str, str] = {}
    with contextlib.ExitStack() as locks:
        for path in sorted(Path(p) for p in paths):  # ascending order: no lock cycles
            t0 = time.perf_counter()
            try:
                held = locks.enter_context(mcapio.file_lock(path))
                n_staged = len(staged)
                out = pipe._process_locked(path, force, defer=staged, held=held)
                if len(staged) > n_staged:  # the target (a symlink's target) of this file
                    target[str(staged[n_staged][1])] = str(path)
            except RailrecError as err:
                out = AnalyzeOutcome(str(path), "failed", error=str(err))
            except Exception as err:
                logger.debug("unexpected error on %s", path, exc_info=True)
                out = AnalyzeOutcome(str(path), "failed",
                                     error=f"{path}: {type(err).__name__}: {err}")
            out.seconds = time.perf_counter() - t0
            (pending if out.status == "processed" else outcomes).append(out)
            if on_file is not None:
                on_file(out.path, out.status)
        t0 = time.perf_counter()
        try:
            gone = {target.get(str(p), str(p)) for p in mcapio.commit_deferred(staged)}
        except OSError as err:
            mcapio.discard_deferred(staged)
            for o in pending:
                o.status, o.error, o.ran = "failed", f"{o.path}: commit failed: {err}", []
            gone = set()
        for o in pending:
            if o.path in gone:
                o.status, o.ran = "failed", []
                o.error = str(FileGoneError(GONE, o.path))
        share = (time.perf_counter() - t0) / max(len(pending), 1)
        for o in pending:
            o.seconds += share
    order = {str(Path(p)): i for i, p in enumerate(paths)}
    return sorted(outcomes + pending, key=lambda o: order.get(o.path, 0))


def _digested(stored: Mapping[str, Any], health: Mapping[str, Any] | None) -> Mapping[str, Any]:
    """What the output digest covers: the estimates and the summary without its ``quality``
    object, plus the signal-health decisions when they changed the analyzer's input (so a
    clean passage keeps the digest it had before the health stage existed)."""
    summary = stored.get("summary")
    if not (isinstance(summary, dict) and "quality" in summary) and not health:
        return stored
    out = dict(stored)
    if isinstance(summary, dict):
        out["summary"] = {k: v for k, v in summary.items() if k != "quality"}
    touched = {i: [d.get("use"), d.get("reasons")] for i, d in
               (health or {}).get("sensors", {}).items() if d.get("use") != "used"}
    if touched:
        out["\0health"] = touched
    return out


def _placeholder_signals(p: Passage):
    import numpy as np  # lazy: numpy-backed; `railrec analyzers` and --help start without it

    from railrec.passage import Signal

    return [Signal(sensor=s, fs=1.0, t0_ns=p.start_time_ns, samples=np.empty(0))
            for s in p.station.sensors]


def analyze(passage: Passage, names: list[str] | None = None,
            settings: Mapping[str, Mapping[str, Any]] | None = None,
            calibration: str | Path | None = None) -> dict[str, AnalyzerResult]:
    """Analyze an in-memory passage with a fresh pipeline (convenience for scripts)."""
    pipe = Pipeline(names, settings, calibration)
    return pipe.run_passage(passage)
