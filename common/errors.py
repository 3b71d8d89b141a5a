"""The root of every error MeshGuard raises on purpose, and how the command line ends on one.

Each family is a :class:`MeshGuardError` and also the built-in exception it always was
(``ConfigError`` is a ``ValueError``), so callers that catch the built-in keep working::

    MeshGuardError                          exit_status 2: the input is wrong, say why, stop
    ├── ConfigError (common.config)             an option, key or value out of its range
    │   └── CredentialsError (transport.credentials)
    ├── EndpointError (transport.connect)       a malformed zenoh endpoint
    ├── MessageError (wire.messages)            a message rejected: counted by services
    ├── RunFileError (wire.run_file)            a run file (MCAP) that cannot be read
    ├── LayoutError (wire.sensor_layout)        rows that do not make the asked signal
    ├── OrderTrackingError (dsp.order_tracking) tacho pulses, speed range, tracking lost
    ├── BaselineError (monitoring.indicator_baseline)
    ├── RecordingError (sources.recordings)     a recording: source, format, channels, rate
    ├── LiveSourceError (sources.live_daq)      a live DAQ source spec or its driver
    ├── SourceShapeError (services.sensor_wiring) rows the wire cannot carry
    ├── StoreError (services.monitor.store)     exit_status 1: the alert store failed (the
    │                                           monitor reports it and goes on)
    ├── RouterUnavailable (transport.connect)   exit_status 1: no router answered in time
    └── DeviceError (services.daq.drivers)      exit_status 1: the DAQ hardware failed

``meshguard`` (services/cli.py) prints ``meshguard COMMAND: error: <message>`` for any of them
and exits with its family's ``exit_status``; anything else is a bug and keeps its traceback.
"""

from __future__ import annotations


class MeshGuardError(Exception):
    """An error MeshGuard raises on purpose, with a message that says what to do."""

    exit_status = 2
    """The command line's exit status for this family: 2 for wrong input, 1 at run time."""
