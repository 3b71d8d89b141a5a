"""``meshguard baseline learn``: learn an indicator baseline offline from a recording.

The source is opened with the daq options (services/daq_options.py: the same as ``run daq``),
brought to the angle domain, and
:func:`meshguard.common.monitoring.indicator_baseline.learn_baseline` learns the robust location
and scale of every indicator of every channel and the NA4/NB4 reference state, on the
time-synchronous averages the monitor uses (``monitor.tsa_revs``, or ``--tsa-revs``); the
result is the JSON file ``monitor.baseline_file`` names. An existing file is
never replaced without ``--force``.
"""

from __future__ import annotations

import argparse
import sys

from meshguard.services.daq_options import add_daq_options, replay_from_args
from meshguard.services.options import absolute, load_config


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("baseline", help="indicator baselines (learn one from a recording)",
                       description="Indicator baselines for the monitor's excursion alerts.")
    actions = p.add_subparsers(dest="action", required=True, metavar="ACTION")
    learn = actions.add_parser(
        "learn", help="learn a baseline from a recording of a healthy gear",
        description="Read SOURCE, order-track it to the angle domain and learn, for every "
                    "channel and condition indicator of the time-synchronous average of "
                    "--tsa-revs revolutions, the median and 1.4826·MAD, with the NA4/NB4 "
                    "reference state. Needs at least --tsa-revs + 19 revolutions.",
        epilog="example (the SpectraQuest recordings): meshguard baseline learn --source "
               "csv:h30hz0.csv.gz --fs-hz 12800 --mesh-order 32 --shaft-rpm 1785 --end-s 3.5 "
               "--out healthy.json")
    learn.add_argument("--config", metavar="FILE",
                       help="deployment TOML (samples per revolution, default teeth/speed)")
    add_daq_options(learn, pacing=False)
    learn.add_argument("--out", required=True, metavar="BASELINE.json", help="file to write")
    learn.add_argument("--revs", type=int, metavar="N",
                       help="learn from the first N revolutions only (all)")
    learn.add_argument("--tsa-revs", type=int, metavar="K",
                       help="revolutions per time-synchronous average (config "
                            "monitor.tsa_revs: 10); the monitor judging against the baseline "
                            "must use the same")
    learn.add_argument("--force", action="store_true", help="replace an existing --out")
    learn.add_argument("--quiet", action="store_true", help="no progress bar")
    learn.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from meshguard.common.monitoring.indicator_baseline import learn_baseline

    out = absolute(args.out)
    try:
        if out.exists() and not args.force:
            raise ValueError(f"{out} exists: give --force to replace it")
        cfg = load_config(args, monitor={"tsa_revs": args.tsa_revs})
        tsa_revs = cfg.monitor.tsa_revs
        node = replay_from_args(args, cfg)
        channels = [c.name for c in node.info().channels]
        bars: list[tqdm[None]] = []  # made on the first call: no bar before an error

        def progress(done: int, total: int) -> None:
            if not bars:
                bars.append(tqdm(desc="learning", total=total, unit="TSA",
                                 disable=args.quiet, file=sys.stderr))
            bars[0].update(done - bars[0].n)
        try:
            baseline = learn_baseline(node.domain.by_revolution(), channels=channels,
                                      teeth=args.mesh_order or cfg.gear.teeth,
                                      tsa_revs=tsa_revs, revs=args.revs,
                                      progress=progress)
        finally:
            for bar in bars:
                bar.close()
        out.write_text(baseline.to_json())
    except (ValueError, OSError) as exc:  # RecordingError, OrderTrackingError, BaselineError
        print(f"meshguard baseline learn: error: {exc}", file=sys.stderr)
        return 2
    print(f"{out}: {len(channels)} channels ({', '.join(channels)}), "
          f"{baseline.learned_revs} revolutions, TSA of {tsa_revs}")
    return 0
