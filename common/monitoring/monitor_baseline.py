"""Which healthy baseline the monitor uses, and where it came from (explicit, never silent).

The monitor judges two things against a baseline of the healthy gear: the condition
indicators (:class:`meshguard.common.monitoring.indicator_baseline.Baseline`) and the tooth-fault
residual (:class:`meshguard.common.monitoring.fault_detection.Baseline`). Both travel in one file
(the indicator baseline
format with its optional ``tooth_fault`` section). :func:`choose_baseline` decides, from what
exists, which one each part uses:

======================================= ==================================================
given                                   used
======================================= ==================================================
``--fresh-baseline``                    nothing stored: both learned in this run (saved in
                                        the store; written to ``monitor.baseline_file``
                                        only if that file does not exist yet)
``monitor.baseline_file``, it exists    that file only (a part it lacks -- the tooth-fault
                                        section of a ``meshguard baseline learn`` file --
                                        is learned in this run); never the store's
``monitor.baseline_file``, missing      both learned in this run, and written there once
                                        both are learned; never the store's
nothing                                 the store's, from an earlier run of this rig, else
                                        learned in this run
======================================= ==================================================

Pure: the file's text and the store's contents come in, a :class:`BaselineChoice` goes out.
"""

from __future__ import annotations

from dataclasses import dataclass

from meshguard.common.monitoring import fault_detection as fd
from meshguard.common.monitoring import indicator_baseline as ib

LEARN = "learned in this run"


@dataclass(frozen=True)
class BaselineChoice:
    """The baselines to start with (None: learn it in this run), a line saying where each
    came from, and the file to write once both are learned (None: write none)."""

    indicators: ib.Baseline | None
    tooth: fd.Baseline | None
    tooth_signal: str | None  # the signal ``tooth`` was learned on (None: not recorded)
    indicator_source: str
    tooth_source: str
    write_to: str | None

    def describe(self) -> str:
        return (f"indicator baseline: {self.indicator_source}; tooth-fault baseline: "
                f"{self.tooth_source}")


def check_compatible(baseline: ib.Baseline, *, teeth: int, samples_per_rev: int,
                     tsa_revs: int) -> None:
    """:class:`~meshguard.common.monitoring.indicator_baseline.BaselineError` unless ``baseline``
    was learned with this analysis (mesh order, samples per revolution, revolutions per TSA)."""
    for name, theirs, ours, key in (
            ("teeth", baseline.teeth, teeth, "gear.teeth"),
            ("samples_per_rev", baseline.samples_per_rev, samples_per_rev,
             "gear.samples_per_rev"),
            ("tsa_revs", baseline.tsa_revs, tsa_revs, "monitor.tsa_revs")):
        if theirs != ours:
            raise ib.BaselineError(f"learned with {name} = {theirs}, but {key} = {ours}: "
                                   "configure the same or learn it again")


def choose_baseline(*, fresh: bool, file: str | None, file_text: str | None,
                    stored_indicators: ib.Baseline | None, stored_tooth: fd.Baseline | None,
                    store: str, teeth: int, samples_per_rev: int, tsa_revs: int
                    ) -> BaselineChoice:
    """The baselines of the table in the module docstring.

    Parameters
    ----------
    fresh : bool
        ``--fresh-baseline``.
    file, file_text : str or None
        ``monitor.baseline_file`` (None: not set) and its text (None: it does not exist).
    stored_indicators, stored_tooth : optional
        What the store holds for this rig (from an earlier run); ``store`` names the store.
    teeth, samples_per_rev, tsa_revs : int
        This monitor's analysis: a file learned with another one is an error, a stored one
        is not used.

    Raises
    ------
    BaselineError
        The file is malformed or was learned with another analysis.
    """
    if fresh:
        write = file if file is not None and file_text is None else None
        kept = "" if file is None or write else f"; {file} is left as it is"
        text = f"{LEARN} (--fresh-baseline: stored baselines ignored{kept})"
        return BaselineChoice(None, None, None, text, text, write)
    if file is not None and file_text is not None:
        try:
            loaded = ib.Baseline.from_json(file_text)
            check_compatible(loaded, teeth=teeth, samples_per_rev=samples_per_rev,
                             tsa_revs=tsa_revs)
        except ib.BaselineError as exc:
            raise ib.BaselineError(f"monitor.baseline_file = {file!r}: {exc}") from None
        section = loaded.tooth_fault
        return BaselineChoice(
            loaded, None if section is None else section.residual,
            None if section is None else section.signal,
            f"{file} ({len(loaded.channels)} channel(s): {', '.join(loaded.channels)}; "
            f"{loaded.learned_revs} revolutions)",
            f"{LEARN} (the file has none)" if section is None
            else f"{file} (signal {section.signal}, {section.residual.revs} revolutions)",
            None)
    if file is not None:
        text = f"{LEARN}, then written to {file} (it does not exist yet)"
        return BaselineChoice(None, None, None, text, text, file)
    earlier = f"the store's, from an earlier run of this rig ({store}; --fresh-baseline " \
              "to learn afresh)"
    usable = stored_indicators
    note = ""
    if usable is not None:
        try:
            check_compatible(usable, teeth=teeth, samples_per_rev=samples_per_rev,
                             tsa_revs=tsa_revs)
        except ib.BaselineError as exc:
            usable, note = None, f" (the stored one is not used: {exc})"
    return BaselineChoice(
        usable, stored_tooth, None,
        earlier if usable is not None else LEARN + note,
        earlier if stored_tooth is not None else LEARN, None)
