"""What the monitor's alerts say: a judgement's transition (``raise``/``clear``) turned into an
:class:`AlertDecision` -- kind, severity, message and evidence -- that the monitor service
stamps (id, ``seq``, epoch) and publishes on ``monitor/alerts`` (docs/wire-format.md §5.7).

One function per alert kind, so each text is written once:

- :func:`control_diverged` (the controller's ``diverged`` flag), :func:`actuator_saturation`
  and :func:`watchdog` (the allocator's ``clipped`` and ``watchdog`` flags), :func:`sensor_gap`
  (samples lost), :func:`sensor_conflict` (two sensor streams live at once), from
  :class:`~meshguard.common.monitoring.alert_flags.AlertFlags`;
- :func:`tooth_fault` from :class:`~meshguard.common.monitoring.tooth_fault_policy.ToothVerdict`;
- :func:`indicator_excursion` from
  :class:`~meshguard.common.monitoring.indicator_baseline.ExcursionEvent`;
- :func:`store_failed` from :class:`~meshguard.common.monitoring.store_guard.StoreReport`.

A clearing is severity ``info``; evidence keeps only finite values (an undefined quantity is
left out, never NaN). Pure: no bus, no clock.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

from meshguard.common.monitoring import fault_detection as fd
from meshguard.common.monitoring import indicator_baseline as ib
from meshguard.common.monitoring.fault_detection import Change
from meshguard.common.monitoring.monitor_signals import SEPARATOR
from meshguard.common.monitoring.store_guard import StoreReport
from meshguard.common.wire.messages import AlertKind, Severity


@dataclass(frozen=True)
class AlertDecision:
    """One alert to publish and store, without the publisher's stamp (id, ``seq``, epoch)."""

    kind: AlertKind
    severity: Severity
    rev: int
    message: str
    evidence: Mapping[str, float]
    cleared: bool = False
    location: fd.Location | None = None
    tooth: int | None = None


def decide(kind: AlertKind, change: Change, rev: int, severity: Severity, raise_text: str,
           clear_text: str, evidence: Mapping[str, float | None], *,
           location: fd.Location | None = None, tooth: int | None = None) -> AlertDecision:
    """The alert of ``change``: ``raise_text`` at ``severity``, or ``clear_text`` at ``info``;
    the finite values of ``evidence`` only."""
    cleared = change == "clear"
    return AlertDecision(
        kind=kind, severity="info" if cleared else severity, rev=rev,
        message=clear_text if cleared else raise_text,
        evidence={k: float(v) for k, v in evidence.items()
                  if v is not None and math.isfinite(v)},
        cleared=cleared, location=None if cleared else location,
        tooth=None if cleared else tooth)


def control_diverged(change: Change, rev: int, *, cost_m2_per_s4: float) -> AlertDecision:
    return decide("control_diverged", change, rev, "alarm",
                  "The vibration controller diverged and switched itself off (safe state); "
                  "check the actuators and the secondary-path estimate.",
                  "The vibration controller is running normally again.",
                  {"cost_m2_per_s4": cost_m2_per_s4})


def actuator_saturation(change: Change, rev: int, *, peak_force_n: float) -> AlertDecision:
    return decide("actuator_saturation", change, rev, "warning",
                  f"Actuator forces hit their limits (peak {peak_force_n:.0f} N): the "
                  "vibration is not fully cancelled.",
                  "Actuator forces are back within their limits.",
                  {"peak_force_n": peak_force_n})


def watchdog(change: Change, rev: int, *, peak_force_n: float) -> AlertDecision:
    return decide("watchdog", change, rev, "warning",
                  "No control commands: the actuators were ramped to zero (safe state).",
                  "Control commands are back; the actuators are driven again.",
                  {"peak_force_n": peak_force_n})


def sensor_gap(change: Change, rev: int, *, lost_now: int, lost_total: int) -> AlertDecision:
    """``lost_now`` revolutions or blocks lost since the last report, ``lost_total`` since
    the start."""
    return decide("sensor_gap", change, rev, "warning",
                  f"Sensor samples were lost ({lost_now} revolution(s) or blocks); "
                  "monitoring and control skip incomplete revolutions.",
                  "The sensor stream is complete again.",
                  {"gaps": float(lost_total)})


def sensor_conflict(change: Change, rev: int) -> AlertDecision:
    """Two sensor streams are live at once on the rig's ``sensor/accel`` (its clock, from
    revolution ``rev`` of the stream it stays with), or only one is left again."""
    return decide("sensor_conflict", change, rev, "alarm",
                  "Two sensor streams are live on this rig at once (a second sensor node, or "
                  "forged samples): no one can tell which is the gear, so the actuators get "
                  "zero drive and tooth faults are not judged until one is left; find and "
                  "stop the other publisher.",
                  "Only one sensor stream is left: control and tooth-fault judgement resume.",
                  {})


def tooth_fault(change: Change, rev: int, *, severity: Severity, ratio: float | None,
                location: fd.Location, teeth: int, evidence: Mapping[str, float | None]
                ) -> AlertDecision:
    """A localised ringing ``ratio`` × its healthy level (None: the level is zero) at
    ``location``, on a gear of ``teeth`` teeth."""
    tooth = fd.tooth_index(location.angle_deg, teeth)
    span = location.span_deg
    return decide("tooth_fault", change, rev, severity,
                  f"Tooth {tooth} (around {location.angle_deg:.0f}° of shaft angle, "
                  f"{span[0]:.0f}°–{span[1]:.0f}°) rings the gear mesh "
                  f"{'far' if ratio is None else f'{ratio:.1f}×'} above its "
                  "healthy level: inspect it for a crack.",
                  "The localised vibration of the tooth fault has gone.",
                  evidence, location=location, tooth=tooth)


def indicator_excursion(e: ib.ExcursionEvent, policy: ib.ExcursionPolicy) -> AlertDecision:
    """The alert of excursion event ``e`` (raised, or cleared) judged by ``policy``."""
    ratio = "" if e.baseline_median == 0 else f", ×{e.value / e.baseline_median:.2f}"
    return decide(
        "indicator_excursion", "raise" if e.type == "indicator_excursion" else "clear", e.rev,
        "alarm",
        f"Indicator {e.indicator} of {e.channel} = {e.value:.4g} is off its healthy baseline "
        f"{e.baseline_median:.4g} ± {e.baseline_scale:.3g} ({e.scale_units:+.1f} "
        f"scales{ratio}) for {policy.raise_revs} revolutions: the gear's condition has "
        "changed; inspect it.",
        f"Indicator {e.indicator} of {e.channel} = {e.value:.4g} is back within "
        f"{policy.clear_scale_units:g} scales of its baseline {e.baseline_median:.4g} ± "
        f"{e.baseline_scale:.3g}.",
        {f"{e.indicator}{SEPARATOR}{e.channel}": e.value, "baseline_median": e.baseline_median,
         "baseline_scale": e.baseline_scale, "scale_units": e.scale_units})



def store_failed(report: StoreReport, rev: int) -> AlertDecision:
    """The alert store failed (a warning: the alerts are still published live), or works
    again; ``rev`` is the latest revolution the monitor has seen."""
    moved = ("" if report.moved_to is None else
             f" The corrupt file was moved aside to {report.moved_to}; a new store was started.")
    lost = ("" if report.dropped == 0 else
            f" {report.dropped} record(s) were dropped from the full queue: published, but "
            "not in the history.")
    return decide(
        "store_failed", report.change, rev, "warning",
        f"The alert store failed ({report.fault}: {report.detail}).{moved} Alerts are still "
        f"published live, and kept until the store works again ({report.pending} record(s) "
        f"waiting).{lost}",
        f"The alert store works again: every waiting record is stored.{lost}",
        {"pending": float(report.pending), "dropped": float(report.dropped)})
