"""The live devices as :class:`meshguard.common.sources.live_node.LiveDriver` objects: NI-DAQmx
(:class:`NidaqmxDriver`) and a sound card through PortAudio (:class:`SoundDriver`). Thin
wrappers: what they decide (volts, the watchdog's judgement, the order tracking) is in
``common/``. Each package is imported only when its source is chosen (:func:`import_extra`).

Opening failures are :class:`~meshguard.common.sources.live_daq.LiveSourceError` (a ``ValueError``:
the command prints one line and exits 2): :class:`MissingExtraError` when the package is not
installed (naming the extra), :class:`DeviceUnavailableError` when the device, its driver
(NI-DAQmx, PortAudio) or the asked rate or channels are not there (naming what was found).
Failures while running are :class:`~meshguard.common.sources.live_node.DeviceError` (one line, exit
1).

The outputs and their safe state:

* ``nidaqmx``: the three drives on ``daq.ao_channels`` (``ao0:2``), clocked by the analog
  input's sample clock (``/DEV/ai/SampleClock``: inputs and outputs in lockstep), regeneration
  disabled (the buffer holds only what the node wrote, ``daq.output_lead_s`` ahead of the
  inputs). **Hardware side**: a DAQmx watchdog timer task
  (``nidaqmx.system.WatchdogTask(device, timeout=daq.drive_watchdog_s)``) with expiration
  state 0 V on the three outputs (``cfg_watchdog_ao_expir_states``, output type voltage); its
  timer is reset (``reset_timer``) on every valid drive, so the device itself sets the
  outputs to 0 V ``drive_watchdog_s`` after the last valid drive -- also when this process
  hangs or dies; a drive after an expiration clears it (``clear_expiration``). On devices
  without one (DAQmx refuses the task or the AO expiration states; a warning says so) only
  the software side remains: the node writes zeros once its own watchdog expires, and a
  process that dies leaves the outputs at the last value written (DAQmx holds it).
  Closing writes 0 V on every output (an on-demand task after the clocked one).
* ``sounddevice``: a duplex stream when the device has at least three output channels
  (outputs 0–2, full scale ``±1`` = ``daq.ao_max_v`` capped at 1), else input only and the
  drives are logged and ignored. Software side only: zeros in the stream; when the process
  stops, PortAudio stops the stream (silence). Sound-card outputs are AC-coupled.
"""

from __future__ import annotations

import importlib
import logging
from types import ModuleType
from typing import Any

import numpy as np

from meshguard.common.arrays import FloatArray
from meshguard.common.sources.live_daq import LiveSource, LiveSourceError
from meshguard.common.sources.live_node import DeviceError

__all__ = ["DeviceUnavailableError", "MissingExtraError", "NidaqmxDriver", "SoundDriver",
           "import_extra"]

log = logging.getLogger("meshguard.daq")


class MissingExtraError(LiveSourceError):
    """The live source's Python package is not installed."""


class DeviceUnavailableError(LiveSourceError):
    """The device, its driver, or the rate or channels asked for are not there."""


def _line(exc: BaseException) -> str:
    """The first non-empty line of an exception's message (DAQmx's run over many)."""
    lines = [ln.strip() for ln in str(exc).splitlines() if ln.strip()]
    return lines[0] if lines else type(exc).__name__


def import_extra(source: LiveSource) -> ModuleType:
    """Import the package of ``source.scheme``: :class:`MissingExtraError` (naming ``pip
    install 'meshguard[EXTRA]'``) when absent, :class:`DeviceUnavailableError` when it is
    there but its native library is not (sounddevice without PortAudio)."""
    where = f"{source.scheme}:{source.device}"
    try:
        return importlib.import_module(source.scheme)
    except ModuleNotFoundError as exc:
        what = source.scheme if exc.name == source.scheme else f"{exc.name} (for {source.scheme})"
        raise MissingExtraError(f"{where}: the Python package {what} is not installed: pip "
                                f"install 'meshguard[{source.extra}]'") from None
    except OSError as exc:  # sounddevice raises it when PortAudio is missing
        raise DeviceUnavailableError(f"{where}: {_line(exc)} (install PortAudio, e.g. "
                                     "apt-get install libportaudio2)") from None


# --------------------------------------------------------------------------------------
# NI-DAQmx
# --------------------------------------------------------------------------------------
class NidaqmxDriver:
    """Continuous analog input of ``channels`` at ``fs_hz``, and (``ao_channels``) the three
    drive outputs with their hardware watchdog (module docstring)."""

    def __init__(self, nidaqmx: ModuleType, device: str, channels: tuple[str, ...], *,
                 fs_hz: float, ai_max_v: float, ao_channels: tuple[str, ...],
                 ao_max_v: float, watchdog_s: float, lead_samples: int) -> None:
        from nidaqmx.constants import AcquisitionType, RegenerationMode
        from nidaqmx.stream_readers import AnalogMultiChannelReader
        from nidaqmx.stream_writers import AnalogMultiChannelWriter

        self._nidaqmx, self._device = nidaqmx, device
        self._where = f"nidaqmx:{device}"
        self._names = tuple(c.rpartition("/")[2] for c in channels)
        self._ao_channels, self._ao_max_v = ao_channels, ao_max_v
        self._ai: Any = None
        self._ao: Any = None
        self._wd: Any = None
        self._check_device(channels, ao_channels)
        buffer = max(8 * lead_samples, round(fs_hz))  # 1 s of input at least
        try:
            self._ai = nidaqmx.Task()
            self._ai.ai_channels.add_ai_voltage_chan(",".join(channels), min_val=-ai_max_v,
                                                     max_val=ai_max_v)
            self._ai.timing.cfg_samp_clk_timing(fs_hz, sample_mode=AcquisitionType.CONTINUOUS,
                                                samps_per_chan=buffer)
            self._fs_hz = float(self._ai.timing.samp_clk_rate)
            if abs(self._fs_hz - fs_hz) > 1e-9 * fs_hz:
                raise DeviceUnavailableError(
                    f"{self._where} samples at {self._fs_hz:g} Hz, not --fs-hz {fs_hz:g}: give "
                    "a rate its clock divides to exactly")
            self._reader = AnalogMultiChannelReader(self._ai.in_stream)
            if ao_channels:
                self._ao = nidaqmx.Task()
                self._ao.ao_channels.add_ao_voltage_chan(",".join(ao_channels),
                                                         min_val=-ao_max_v, max_val=ao_max_v)
                self._ao.timing.cfg_samp_clk_timing(
                    fs_hz, source=f"/{device}/ai/SampleClock",
                    sample_mode=AcquisitionType.CONTINUOUS, samps_per_chan=buffer)
                self._ao.out_stream.regen_mode = RegenerationMode.DONT_ALLOW_REGENERATION
                self._writer = AnalogMultiChannelWriter(self._ao.out_stream, auto_start=False)
                self._writer.write_many_sample(np.zeros((len(ao_channels), lead_samples)))
                self._wd = self._hardware_watchdog(watchdog_s)
                self._ao.start()  # armed: it runs on the input's first sample clock
            self._ai.start()
        except nidaqmx.errors.Error as exc:
            self.close()
            raise DeviceUnavailableError(f"{self._where}: {_line(exc)}") from None
        except DeviceUnavailableError:
            self.close()
            raise

    def _check_device(self, channels: tuple[str, ...], ao_channels: tuple[str, ...]) -> None:
        """The device and the channels exist (or one line saying what does)."""
        nidaqmx = self._nidaqmx
        try:
            devices = {d.name: d for d in nidaqmx.system.System.local().devices}
        except (nidaqmx.errors.Error, OSError) as exc:  # no NI-DAQmx driver installed
            raise DeviceUnavailableError(f"{self._where}: the NI-DAQmx driver is not usable "
                                         f"({_line(exc)})") from None
        if self._device not in devices:
            found = ", ".join(sorted(devices)) or "none"
            raise DeviceUnavailableError(f"{self._where}: no NI-DAQmx device "
                                         f"{self._device!r}; devices found: {found}")
        dev = devices[self._device]
        for wanted, have, kind in ((channels, dev.ai_physical_chans.channel_names, "input"),
                                   (ao_channels, dev.ao_physical_chans.channel_names,
                                    "output")):
            missing = [c for c in wanted if c not in have]
            if missing:
                raise DeviceUnavailableError(
                    f"{self._where}: no analog {kind} {', '.join(missing)}; the device has "
                    f"{', '.join(c.rpartition('/')[2] for c in have) or 'none'}")

    def _hardware_watchdog(self, timeout_s: float) -> Any:
        """A started DAQmx watchdog task with 0 V expiration states on the outputs, or None
        (with a warning) where the device offers none."""
        nidaqmx = self._nidaqmx
        task = None
        try:
            from nidaqmx.constants import WatchdogAOExpirState
            from nidaqmx.system.watchdog import AOExpirationState

            task = nidaqmx.system.WatchdogTask(self._watchdog_device(), timeout=timeout_s)
            task.cfg_watchdog_ao_expir_states([
                AOExpirationState(physical_channel=c, expiration_state=0.0,
                                  output_type=WatchdogAOExpirState.VOLTAGE)
                for c in self._ao_channels])
            task.start()
            log.info("%s: hardware watchdog on %s: 0 V %.3g s after the last valid drive",
                     self._where, ", ".join(self._ao_channels), timeout_s)
            return task
        except (nidaqmx.errors.Error, ImportError, AttributeError) as exc:
            if task is not None:
                task.close()
            log.warning("%s has no hardware watchdog for its outputs (%s): they go to zero "
                        "by software only, and hold their last value if this process dies",
                        self._where, _line(exc))
            return None

    def _watchdog_device(self) -> str:
        """The device that owns the watchdog timer: a CompactDAQ module's chassis."""
        try:
            return str(self._nidaqmx.system.Device(self._device)
                       .compact_daq_chassis_device.name)
        except (self._nidaqmx.errors.Error, AttributeError):
            return self._device

    @property
    def fs_hz(self) -> float:
        return self._fs_hz

    @property
    def channels(self) -> tuple[str, ...]:
        return self._names

    @property
    def unit(self) -> str:
        return "V"

    @property
    def outputs(self) -> int:
        return len(self._ao_channels)

    def read(self, n: int) -> FloatArray:
        data = np.empty((len(self._names), n))
        try:
            self._reader.read_many_sample(data, number_of_samples_per_channel=n,
                                          timeout=1.0 + 10 * n / self._fs_hz)
        except self._nidaqmx.errors.Error as exc:
            raise DeviceError(f"{self._where}: {_line(exc)}") from None
        return data

    def write(self, volts: FloatArray) -> None:
        try:
            self._writer.write_many_sample(np.ascontiguousarray(volts),
                                           timeout=1.0 + 10 * volts.shape[1] / self._fs_hz)
        except self._nidaqmx.errors.Error as exc:
            if self._wd is not None and self._wd.expired:
                return  # the hardware holds the outputs at 0 V until the next valid drive
            raise DeviceError(f"{self._where}: {_line(exc)}") from None

    def kick(self) -> None:
        if self._wd is None:
            return
        try:
            if self._wd.expired:
                self._wd.clear_expiration()
                log.info("%s: hardware watchdog cleared by a valid drive", self._where)
            self._wd.reset_timer()
        except self._nidaqmx.errors.Error as exc:
            raise DeviceError(f"{self._where}: watchdog: {_line(exc)}") from None

    def close(self) -> None:
        """Stop the clocked tasks, then 0 V on every output (on demand), then release."""
        errors = self._nidaqmx.errors.Error
        for task in (self._ao, self._ai):
            if task is not None:
                try:
                    task.close()
                except errors as exc:
                    log.warning("%s: closing a task: %s", self._where, _line(exc))
        self._ao = self._ai = None
        if self._ao_channels:
            try:
                with self._nidaqmx.Task() as zero:
                    zero.ao_channels.add_ao_voltage_chan(",".join(self._ao_channels),
                                                         min_val=-self._ao_max_v,
                                                         max_val=self._ao_max_v)
                    zero.write([0.0] * len(self._ao_channels), auto_start=True)
            except errors as exc:
                log.error("%s: could not set the outputs to 0 V: %s", self._where, _line(exc))
        if self._wd is not None:
            try:
                self._wd.close()
            except errors as exc:
                log.warning("%s: closing the watchdog: %s", self._where, _line(exc))
            self._wd = None


# --------------------------------------------------------------------------------------
# Sound card (PortAudio)
# --------------------------------------------------------------------------------------
class SoundDriver:
    """Input ``channels`` (0-based indices,
    :func:`meshguard.common.sources.live_daq.sound_channels`; None:
    all) of a sound device at ``fs_hz`` (None: the device's default rate), and its first
    three outputs when it has three, ``lead_s`` of zeros queued ahead (module docstring)."""

    def __init__(self, sd: ModuleType, device: str | int, channels: tuple[str, ...] | None,
                 *, fs_hz: float | None, lead_s: float) -> None:
        from meshguard.common.sources.live_daq import sound_channels

        self._sd = sd
        self._where = f"sounddevice:{device}"
        self._stream: Any = None
        try:
            info = sd.query_devices(device, kind="input")
        except (ValueError, sd.PortAudioError) as exc:
            raise DeviceUnavailableError(f"{self._where}: {_line(exc)}; devices found: "
                                         f"{self._found()}") from None
        self._rows = sound_channels(channels, int(info["max_input_channels"]))
        self._fs_hz = float(fs_hz or info["default_samplerate"])
        index = int(info["index"])
        self._outputs = 3 if int(sd.query_devices(index)["max_output_channels"]) >= 3 else 0
        n_in = max(self._rows) + 1
        try:
            if self._outputs:
                self._stream = sd.Stream(device=(index, index), samplerate=self._fs_hz,
                                         channels=(n_in, self._outputs), dtype="float32",
                                         latency="high")
            else:
                self._stream = sd.InputStream(device=index, samplerate=self._fs_hz,
                                              channels=n_in, dtype="float32", latency="high")
            self._stream.start()
            if self._outputs:
                self._stream.write(np.zeros((round(lead_s * self._fs_hz),
                                             self._outputs), np.float32))
        except (ValueError, sd.PortAudioError) as exc:
            self.close()
            raise DeviceUnavailableError(f"{self._where} ({info['name']}): {_line(exc)}"
                                         ) from None

    def _found(self) -> str:
        try:
            devices = list(self._sd.query_devices())
        except self._sd.PortAudioError as exc:
            return f"none ({_line(exc)})"
        return "; ".join(f"{d['index']}: {d['name']} ({d['max_input_channels']} in, "
                         f"{d['max_output_channels']} out)" for d in devices) or "none"

    @property
    def fs_hz(self) -> float:
        return self._fs_hz

    @property
    def channels(self) -> tuple[str, ...]:
        return tuple(f"ch{i}" for i in self._rows)

    @property
    def unit(self) -> str:
        return "FS"

    @property
    def outputs(self) -> int:
        return self._outputs

    def read(self, n: int) -> FloatArray:
        try:
            data, overflowed = self._stream.read(n)
        except self._sd.PortAudioError as exc:
            raise DeviceError(f"{self._where}: {_line(exc)}") from None
        if overflowed:  # samples were lost: the angle would shift silently
            raise DeviceError(f"{self._where}: input overflow, samples lost (raise "
                              "daq.read_s or lower the load)")
        out: FloatArray = np.asarray(data, dtype=np.float64).T[list(self._rows)]
        return out

    def write(self, volts: FloatArray) -> None:
        try:
            self._stream.write(np.ascontiguousarray(volts.T, dtype=np.float32))
        except self._sd.PortAudioError as exc:
            raise DeviceError(f"{self._where}: {_line(exc)}") from None

    def kick(self) -> None:
        """No hardware watchdog on a sound card."""

    def close(self) -> None:
        if self._stream is not None:
            self._stream.abort()  # drop what is queued: the outputs stop now
            self._stream.close()
            self._stream = None
