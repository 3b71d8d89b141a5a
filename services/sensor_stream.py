"""What the consumers of ``sensor/accel`` ask the sensor node when a new stream starts.

A consumer reads rows by what they are (``common/wire/sensor_layout.py``), so on the first block of
every stream (a new epoch: the node started or restarted, perhaps with other channels) it asks
``sensor/info`` once (:func:`ask_layout`), bounded in time.
"""

from __future__ import annotations

import logging

from meshguard.common.transport.bus import Bus
from meshguard.common.wire import keys
from meshguard.common.wire.messages import MessageError, SensorInfo, decode
from meshguard.common.wire.sensor_layout import SensorLayout

INFO_TIMEOUT_S = 2.0  # longest wait for the sensor node's sensor/info answer


def ask_layout(bus: Bus, rows: int, log: logging.Logger, *,
               timeout_s: float = INFO_TIMEOUT_S) -> SensorLayout | None:
    """The layout of a stream of ``rows`` rows from the sensor node's ``sensor/info``
    answer (the first valid one that describes ``rows`` channels). No such answer: the
    report's three tangential sensors for a 3-row stream (what the simulated plant and every
    earlier sensor node publish, said in the log), None for any other."""
    for reply in bus.get(keys.SENSOR_INFO, timeout=timeout_s):
        if not reply.ok:
            continue
        try:
            layout = SensorLayout.from_info(decode(reply.payload, SensorInfo, key=reply.key))
        except MessageError as exc:
            log.warning("sensor/info answer rejected: %s", exc)
            continue
        if layout.channels == rows:
            return layout
        log.warning("sensor/info describes %d channels, the stream has %d rows",
                    layout.channels, rows)
    if rows == 3:
        log.warning("no sensor/info answer within %g s: taking the 3 rows for the report's "
                    "three tangential sensors", timeout_s)
        return SensorLayout.report()
    log.error("no sensor/info answer within %g s for a stream of %d rows: which row is "
              "which is unknown", timeout_s, rows)
    return None
