r"""Condition indicators judged against a learned baseline: ``indicator_excursion`` events.

A real gearbox's indicators scatter from one revolution to the next, so they are computed on
the time-synchronous average (TSA) of the last ``tsa_revs`` revolutions of each channel
(:func:`window_indicators`, the set of
:func:`meshguard.common.dsp.gear_metrics.condition_indicators`), and
each one is compared with what the healthy gear gave:

* **Baseline** (:func:`learn_baseline`, offline, for ``meshguard baseline learn``): per
  channel and indicator, the robust location ``median`` and scale ``1.4826 · MAD`` (the
  standard deviation for Gaussian scatter) over the TSAs of the learning revolutions (a TSA
  ending at every revolution). The NA4/NB4 *reference state* -- the variance history of the
  healthy runs -- is stored too, and every later NA4/NB4 is normalised by it (frozen, the
  NA4* variant of Decker & Lewicki), so a monitor started on a faulty gear compares against
  the healthy one. Learning values are computed with that same final reference.
* **Baseline file** (:meth:`Baseline.to_json`): JSON, format ``meshguard.indicator_baseline``
  version 1. It may also carry the tooth-fault detector's residual baseline
  (:class:`meshguard.common.monitoring.fault_detection.Baseline`) in an optional ``tooth_fault``
  section, with the signal it was learned on; a file without it (as ``meshguard baseline learn``
  writes) is read as before. A tooth-fault-only file of an earlier MeshGuard is refused with one
  line.
* **Judgement** (:class:`ExcursionJudge`, state in / state out like
  :class:`meshguard.common.control.harmonic_control.HarmonicController`): a value is *out* when it
  is more than ``scale_units`` scales from the median **and** more than ``min_ratio`` times (or less
  than ``1 / min_ratio`` times) the median. An ``indicator_excursion`` is raised after
  ``raise_revs`` consecutive revolutions out, and cleared (``indicator_excursion_cleared``)
  after ``clear_revs`` consecutive revolutions back within ``clear_scale_units`` scales.
  ``raise_revs`` should exceed ``tsa_revs``: one bad revolution sits in ``tsa_revs``
  consecutive TSAs, so it cannot raise an alarm on its own. An indicator that is undefined
  (NaN) in a revolution, or that the baseline does not hold, is left out of the judgement.

The real check (``tests/test_indicator_baseline.py``, SpectraQuest GFD recordings, mesh
tracking N = 32 at 29.75 Hz, 512 samples/rev, TSA of 10 revolutions, defaults 6 scales /
ratio 1.5 / 12 revolutions): a baseline learned on the first half of the healthy ``h30hz0``
(94 revolutions) raises nothing on its second half (85 TSAs); on the broken-tooth ``b30hz0``
(187 TSAs) it raises ``indicator_excursion`` for a1's NB4 and sideband level factor at
revolution 20 (the 12th TSA judged) and for a2's energy ratio at revolution 144. Medians
over all TSAs of each file (``python -m tests.test_indicator_baseline`` prints every
channel and indicator):

======= ===================== ================ ================= ==========================
channel indicator             baseline         h30hz0 2nd half   b30hz0 (ratio, z)
                              median ± scale   median (max |z|)
======= ===================== ================ ================= ==========================
a1      nb4                   2.93 ± 1.34      2.50 (1.7)        31.6 (×10.8, z 21.4)
a1      sideband_level_factor 0.0718 ± 0.0217  0.0776 (1.9)      0.317 (×4.42, z 11.3)
a1      rms                   2.82 ± 0.33      2.89              1.79 (×0.63, z −3.1)
a2      energy_ratio          1.89 ± 0.117     1.99              1.23 (×0.65, z −5.7)
a3      energy_ratio          1.45 ± 0.056     1.50              1.21 (×0.83, z −4.4)
a2      rms                   1.65 ± 0.117     1.74              2.11 (×1.28, z 4.0)
======= ===================== ================ ================= ==========================

a1's NB4 (every broken-tooth TSA ≥ 3.4× the median, up to 38×) and sideband level factor
(≥ 3.1×) separate the files with a wide margin; no other indicator moves by 1.5× and 6
scales at once, except a2's energy ratio late in ``b30hz0``. Channels a3 and a4 barely
see the fault. The sixth and eighth moments (M6A, M8A) and NA4 are the least steady on the
healthy gear: in the second half of ``h30hz0`` one impulsive stretch takes a1's and a2's M8A
to 10× the median (z 19) for up to 8 consecutive TSAs -- which is why ``raise_revs`` (12)
exceeds ``tsa_revs`` (10).

Exceptions: :class:`BaselineError` (``ValueError``) for a malformed baseline file or too few
revolutions to learn from.

References
----------
.. [1] H. J. Decker and D. G. Lewicki, "Spiral bevel pinion crack detection in a helicopter
       gearbox", NASA TM-2003-212327, 2003 (NA4* with a healthy reference).
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from typing import Any, Literal

import numpy as np
from numpy.typing import ArrayLike

from meshguard.common.arrays import FloatArray
from meshguard.common.dsp.gear_metrics import IndicatorState, VarianceHistory, condition_indicators
from meshguard.common.errors import MeshGuardError
from meshguard.common.monitoring import fault_detection as fd

__all__ = [
    "FORMAT",
    "INDICATORS",
    "Baseline",
    "BaselineError",
    "ExcursionEvent",
    "ExcursionJudge",
    "ExcursionPolicy",
    "IndicatorBaseline",
    "ToothFaultSection",
    "learn_baseline",
    "signal_indicators",
    "window_indicators",
]

FORMAT = "meshguard.indicator_baseline"
VERSION = 1
INDICATORS = ("rms", "kurtosis", "crest_factor", "fm0", "fm4", "m6a", "m8a", "energy_ratio",
              "na4", "nb4", "sideband_level_factor")
MAD_TO_SIGMA = 1.4826
MIN_LEARNING_TSAS = 20  # TSAs an indicator baseline is learned from, at least
ChannelIndicators = dict[str, dict[str, float]]
EventType = Literal["indicator_excursion", "indicator_excursion_cleared"]


class BaselineError(MeshGuardError, ValueError):
    """A baseline that cannot be learned or read."""


@dataclass(frozen=True)
class IndicatorBaseline:
    """Robust location and scale of one indicator on one channel (units of the indicator)."""

    median: float
    scale: float


@dataclass(frozen=True)
class Baseline:
    """What the healthy gear gave, per channel: indicator baselines and NA4/NB4 reference.

    Attributes
    ----------
    teeth, samples_per_rev, tsa_revs : int
        The analysis it was learned with (mesh order, samples per revolution, revolutions
        per TSA); a monitor must use the same.
    learned_revs : int
        Revolutions learned from.
    indicators : dict[channel, dict[indicator, IndicatorBaseline]]
        Only the indicators defined (finite) on every learning TSA.
    reference : dict[channel, IndicatorState]
        NA4/NB4 variance history of the learning TSAs.
    tooth_fault : ToothFaultSection, optional
        The tooth-fault detector's residual baseline (the monitor's, learned on its primary
        signal), when the file carries one: the optional ``tooth_fault`` section.
    """

    teeth: int
    samples_per_rev: int
    tsa_revs: int
    learned_revs: int
    indicators: dict[str, dict[str, IndicatorBaseline]]
    reference: dict[str, IndicatorState]
    tooth_fault: ToothFaultSection | None = None

    @property
    def channels(self) -> tuple[str, ...]:
        return tuple(self.indicators)

    def to_json(self) -> str:
        """The baseline file (JSON, format ``meshguard.indicator_baseline`` version 1; the
        ``tooth_fault`` section only when there is one)."""
        tooth = {} if self.tooth_fault is None else {"tooth_fault": {
            "signal": self.tooth_fault.signal, **json.loads(self.tooth_fault.residual.to_json())}}
        return json.dumps({
            "format": FORMAT, "version": VERSION, "teeth": self.teeth,
            "samples_per_rev": self.samples_per_rev, "tsa_revs": self.tsa_revs,
            "learned_revs": self.learned_revs,
            "channels": {
                channel: {
                    "indicators": {name: {"median": b.median, "scale": b.scale}
                                   for name, b in self.indicators[channel].items()},
                    "reference": {kind: {"runs": h.runs, "total": h.total} for kind, h in
                                  (("na4", self.reference[channel].na4),
                                   ("nb4", self.reference[channel].nb4))},
                } for channel in self.indicators},
            **tooth,
        }, indent=1)

    @staticmethod
    def from_json(text: str) -> Baseline:
        """Parse a baseline file; :class:`BaselineError` naming what is wrong."""
        try:
            data = json.loads(text)
            if isinstance(data, dict) and "format" not in data and (
                    {"median_m_per_s2", "residual_rms_m_per_s2"} & set(data)):
                raise BaselineError("a tooth-fault-only baseline of an earlier MeshGuard (no "
                                    "indicators): learn a new one (meshguard baseline learn, "
                                    "or delete the file and let the monitor learn it)")
            if data.get("format") != FORMAT or data.get("version") != VERSION:
                raise BaselineError(f"not a {FORMAT} version {VERSION} file (format="
                                    f"{data.get('format')!r}, version={data.get('version')!r})")
            counts = {key: _count(data[key], key, 1) for key in
                      ("teeth", "samples_per_rev", "tsa_revs", "learned_revs")}
            indicators, reference = {}, {}
            for channel, body in _mapping(data["channels"], "channels").items():
                indicators[channel] = {name: _indicator(name, b, channel) for name, b in
                                       _mapping(body["indicators"], channel).items()}
                ref = _mapping(body["reference"], channel)
                reference[channel] = IndicatorState(_history(ref["na4"], channel),
                                                    _history(ref["nb4"], channel))
            tooth = None if "tooth_fault" not in data else _tooth_fault(data["tooth_fault"])
        except BaselineError:
            raise
        except (ValueError, KeyError, TypeError, AttributeError) as exc:
            raise BaselineError(f"not a baseline file: {type(exc).__name__}: {exc}") from None
        if not indicators:
            raise BaselineError("the baseline file has no channels")
        return Baseline(indicators=indicators, reference=reference, tooth_fault=tooth,
                        **counts)


@dataclass(frozen=True)
class ToothFaultSection:
    """The tooth-fault residual baseline a baseline file may carry, and the signal it was
    learned on (``fused`` or a channel name)."""

    signal: str
    residual: fd.Baseline


def _tooth_fault(body: object) -> ToothFaultSection:
    section = _mapping(body, "tooth_fault")
    signal = section.get("signal")
    if not isinstance(signal, str) or not signal:
        raise BaselineError(f"tooth_fault.signal={signal!r} is not a signal name")
    residual = fd.Baseline(
        _finite(section["median_m_per_s2"], "tooth_fault.median_m_per_s2", 0.0),
        _finite(section["scaled_mad_m_per_s2"], "tooth_fault.scaled_mad_m_per_s2", 0.0),
        _count(section["revs"], "tooth_fault.revs", 1))
    return ToothFaultSection(signal, residual)


def _mapping(value: object, where: str) -> Mapping[str, Any]:
    if not isinstance(value, dict) or not value:
        raise BaselineError(f"{where}: expected a non-empty JSON object")
    return value


def _count(value: object, name: str, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
        raise BaselineError(f"{name}={value!r} is not an integer >= {minimum}")
    return value


def _finite(value: object, name: str, minimum: float | None = None) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(
            value) or (minimum is not None and value < minimum):
        raise BaselineError(f"{name}={value!r} is not a finite number"
                            + (f" >= {minimum:g}" if minimum is not None else ""))
    return float(value)


def _indicator(name: str, body: Mapping[str, Any], channel: str) -> IndicatorBaseline:
    if name not in INDICATORS:
        raise BaselineError(f"{channel}: unknown indicator {name!r} (known: "
                            f"{', '.join(INDICATORS)})")
    return IndicatorBaseline(_finite(body["median"], f"{channel}.{name}.median"),
                             _finite(body["scale"], f"{channel}.{name}.scale", 0.0))


def _history(body: Mapping[str, Any], channel: str) -> VarianceHistory:
    return VarianceHistory(_count(body["runs"], f"{channel} reference runs", 1),
                           _finite(body["total"], f"{channel} reference total", 0.0))


# --------------------------------------------------------------------------------------
# Indicators of a window and learning
# --------------------------------------------------------------------------------------
def _revolutions(revolutions: ArrayLike, channels: Sequence[str]) -> FloatArray:
    arr = np.asarray(revolutions, dtype=np.float64)
    if arr.ndim != 3 or arr.shape[0] != len(channels) or 0 in arr.shape:
        raise BaselineError(f"revolutions must be (channels={len(channels)}, revs, "
                            f"samples_per_rev), got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise BaselineError("revolutions contain NaN or infinity")
    return arr


def signal_indicators(revolutions: FloatArray, *, names: Sequence[str], teeth: int,
                      reference: Mapping[str, IndicatorState] | None,
                      running: Mapping[str, IndicatorState]
                      ) -> tuple[dict[str, dict[str, float]], dict[str, IndicatorState]]:
    """Condition indicators of the TSA of each signal's last revolutions.

    Parameters
    ----------
    revolutions : ndarray, shape (signals, K, spr)
        The last ``K`` revolutions of every signal (angle domain).
    names : sequence of str
        Signal names, one per row.
    teeth : int
        Mesh order.
    reference : mapping signal → IndicatorState, or None
        A baseline's NA4/NB4 reference (frozen: NA4*); None: the running history instead.
    running : mapping signal → IndicatorState
        The running NA4/NB4 history of each signal (used and advanced when ``reference`` is
        None or lacks the signal).

    Returns
    -------
    indicators : dict signal → dict indicator → float
        Finite values only (an undefined indicator is left out, never NaN).
    running : dict signal → IndicatorState
        The advanced running histories.
    """
    spr = revolutions.shape[2]
    values: dict[str, dict[str, float]] = {}
    advanced = dict(running)
    for row, name in enumerate(names):
        tsa = revolutions[row].mean(axis=0)
        frozen = None if reference is None else reference.get(name)
        state = frozen if frozen is not None else advanced.get(name, IndicatorState())
        found, after = condition_indicators(tsa, teeth=teeth, samples_per_rev=spr, state=state)
        if frozen is None:
            advanced[name] = after
        values[name] = {k: v for k, v in found.items() if math.isfinite(v)}
    return values, advanced


def window_indicators(window: ArrayLike, *, channels: Sequence[str], teeth: int,
                      reference: Mapping[str, IndicatorState]) -> ChannelIndicators:
    """Indicators of the TSA of a window of revolutions, per channel: those of
    :func:`signal_indicators` with the NA4/NB4 ``reference`` frozen (a channel it lacks
    starts a history of its own, not kept). ``window`` is (C, K, samples_per_rev)."""
    values, _ = signal_indicators(_revolutions(window, channels), names=channels, teeth=teeth,
                                  reference=reference, running={})
    return values


def learn_baseline(revolutions: ArrayLike, *, channels: Sequence[str], teeth: int,
                   tsa_revs: int = 10, revs: int | None = None,
                   progress: Callable[[int, int], None] | None = None) -> Baseline:
    """Learn a baseline from healthy angle-domain revolutions (``meshguard baseline learn``).

    Parameters
    ----------
    revolutions : array_like, shape (C, R, samples_per_rev)
        Healthy revolutions of each channel (e.g. ``AngleDomain.by_revolution()``).
    channels : sequence of str
        Channel names.
    teeth : int
        Mesh order.
    tsa_revs : int
        Revolutions per TSA (``K``).
    revs : int, optional
        Learn from the first ``revs`` revolutions only; default all.
    progress : callable, optional
        Called as ``progress(done, total)`` after each TSA's indicators (two passes over
        every channel: ``total = 2 C W`` for ``W`` TSAs), e.g. to drive a progress bar.

    Returns
    -------
    Baseline
        Needs at least ``tsa_revs + 19`` revolutions (20 TSAs).
    """
    arr = _revolutions(revolutions, channels)
    if isinstance(tsa_revs, bool) or not isinstance(tsa_revs, int) or tsa_revs < 1:
        raise BaselineError(f"tsa_revs={tsa_revs!r} is not an integer >= 1")
    if revs is not None:
        if isinstance(revs, bool) or not isinstance(revs, int) or revs < 1:
            raise BaselineError(f"revs={revs!r} is not an integer >= 1")
        if revs > arr.shape[1]:
            raise BaselineError(f"revs={revs} but the signal holds {arr.shape[1]} revolutions")
        arr = arr[:, :revs]
    windows = arr.shape[1] - tsa_revs + 1
    if windows < MIN_LEARNING_TSAS:
        raise BaselineError(f"{arr.shape[1]} revolutions give {max(windows, 0)} TSAs of "
                            f"{tsa_revs}: at least {MIN_LEARNING_TSAS} are needed (give "
                            f"{tsa_revs + MIN_LEARNING_TSAS - 1} revolutions or more)")
    spr = arr.shape[2]
    tsas = np.stack([arr[:, i:i + tsa_revs].mean(axis=1) for i in range(windows)], axis=1)
    total, done = 2 * len(channels) * windows, 0

    def step() -> None:
        nonlocal done
        done += 1
        if progress is not None:
            progress(done, total)

    reference: dict[str, IndicatorState] = {}
    for row, channel in enumerate(channels):  # pass 1: the NA4/NB4 history
        state = IndicatorState()
        for tsa in tsas[row]:
            _, state = condition_indicators(tsa, teeth=teeth, samples_per_rev=spr, state=state)
            step()
        reference[channel] = state
    indicators: dict[str, dict[str, IndicatorBaseline]] = {}
    for row, channel in enumerate(channels):  # pass 2: every value with the final reference
        values = []
        for tsa in tsas[row]:
            values.append(condition_indicators(tsa, teeth=teeth, samples_per_rev=spr,
                                               state=reference[channel])[0])
            step()
        indicators[channel] = {}
        for name in INDICATORS:
            v = np.array([x[name] for x in values])
            if np.all(np.isfinite(v)):
                median = float(np.median(v))
                scale = MAD_TO_SIGMA * float(np.median(np.abs(v - median)))
                indicators[channel][name] = IndicatorBaseline(median, scale)
    return Baseline(teeth=teeth, samples_per_rev=spr, tsa_revs=tsa_revs,
                    learned_revs=arr.shape[1], indicators=indicators, reference=reference)


# --------------------------------------------------------------------------------------
# Judgement
# --------------------------------------------------------------------------------------
@dataclass(frozen=True)
class ExcursionPolicy:
    """When a value is out, and how long before an event (module docstring)."""

    scale_units: float = 6.0
    min_ratio: float = 1.5
    raise_revs: int = 12
    clear_revs: int = 12
    clear_scale_units: float = 3.0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.scale_units) and self.scale_units > 0):
            raise BaselineError(f"scale_units={self.scale_units!r} is not > 0")
        if not (math.isfinite(self.min_ratio) and self.min_ratio >= 1):
            raise BaselineError(f"min_ratio={self.min_ratio!r} is not >= 1")
        if not 0 <= self.clear_scale_units <= self.scale_units:
            raise BaselineError(f"clear_scale_units={self.clear_scale_units!r} is not in "
                                f"[0, scale_units={self.scale_units}]")
        for name in ("raise_revs", "clear_revs"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise BaselineError(f"{name}={value!r} is not an integer >= 1")


def _deviation(value: float, base: IndicatorBaseline) -> float:
    """Distance from the median in scales (±inf for a zero scale and a different value)."""
    if base.scale > 0:
        return (value - base.median) / base.scale
    return 0.0 if value == base.median else math.copysign(math.inf, value - base.median)


def _is_out(value: float, base: IndicatorBaseline, policy: ExcursionPolicy) -> bool:
    if abs(_deviation(value, base)) <= policy.scale_units:
        return False
    if base.median <= 0:
        return True  # a ratio means nothing here; the scale test alone decides
    ratio = value / base.median
    return ratio > policy.min_ratio or ratio < 1.0 / policy.min_ratio


@dataclass(frozen=True)
class ExcursionEvent:
    """An ``indicator_excursion`` (raised) or ``indicator_excursion_cleared`` event."""

    type: EventType
    channel: str
    indicator: str
    value: float
    baseline_median: float
    baseline_scale: float
    scale_units: float  # (value - median) / scale
    rev: int


@dataclass(frozen=True)
class _Track:
    active: bool = False
    run: int = 0  # consecutive revolutions out (inactive) or back in (active)


@dataclass(frozen=True)
class ExcursionJudge:
    """Per channel and indicator: out-of-baseline runs with hysteresis (explicit state).

    ``judge, events = judge.update(indicators, rev=r)`` once per revolution with
    :func:`window_indicators`' output.
    """

    baseline: Baseline
    policy: ExcursionPolicy = ExcursionPolicy()
    tracks: Mapping[tuple[str, str], _Track] = field(default_factory=dict)

    @property
    def active(self) -> tuple[tuple[str, str], ...]:
        """(channel, indicator) pairs whose excursion is raised."""
        return tuple(key for key, track in self.tracks.items() if track.active)

    def restored(self, active: Iterable[tuple[str, str]]) -> ExcursionJudge:
        """This judge with the excursions of the (channel, indicator) pairs ``active``
        raised (restored from the alert store after a restart)."""
        return replace(self, tracks={**self.tracks,
                                     **{pair: _Track(active=True) for pair in active}})

    def update(self, indicators: Mapping[str, Mapping[str, float]], *, rev: int
               ) -> tuple[ExcursionJudge, list[ExcursionEvent]]:
        """Judge one revolution's indicators; new state and the events it raised/cleared."""
        tracks = dict(self.tracks)
        events: list[ExcursionEvent] = []
        policy = self.policy
        for channel, values in indicators.items():
            known = self.baseline.indicators.get(channel, {})
            for name, value in values.items():
                base = known.get(name)
                if base is None or not math.isfinite(value):
                    continue
                track = tracks.get((channel, name), _Track())
                deviation = _deviation(value, base)
                if track.active:
                    back = abs(deviation) <= policy.clear_scale_units
                    run = track.run + 1 if back else 0
                    done = run >= policy.clear_revs
                    track = _Track(active=not done, run=0 if done else run)
                    kind: EventType | None = "indicator_excursion_cleared" if done else None
                else:
                    run = track.run + 1 if _is_out(value, base, policy) else 0
                    fire = run >= policy.raise_revs
                    track = _Track(active=fire, run=0 if fire else run)
                    kind = "indicator_excursion" if fire else None
                tracks[(channel, name)] = track
                if kind is not None:
                    events.append(ExcursionEvent(
                        type=kind, channel=channel, indicator=name,
                        value=value, baseline_median=base.median, baseline_scale=base.scale,
                        scale_units=deviation, rev=rev))
        return replace(self, tracks=tracks), events
