"""Recording readers: round trips through CSV (plain and gzip), WAV and TDMS written here, the
options (channels, scale, start/end), and every kind of bad file → a named RecordingError."""

from __future__ import annotations

import gzip
from pathlib import Path

import numpy as np
import pytest
import soundfile
from nptdms import ChannelObject, TdmsWriter

from meshguard.common.sources import recordings as rec
from tests.conftest import GFD, needs_gfd

FS = 8000.0


@pytest.fixture
def signal() -> np.ndarray:
    """Three channels, 1000 samples, values exactly representable as float32."""
    rng = np.random.default_rng(1)
    return np.round(rng.standard_normal((3, 1000)) * 256) / 1024


def write_csv(path: Path, x: np.ndarray, *, header: str | None = "a1,a2,a3",
              delimiter: str = ",", gz: bool = False) -> Path:
    rows = [delimiter.join(repr(float(v)) for v in row) for row in x.T]
    lines = ([header] if header else []) + rows
    data = ("\n".join(lines) + "\n").encode()
    path.write_bytes(gzip.compress(data) if gz else data)
    return path


def write_tdms(path: Path, x: np.ndarray, *, fs: float = FS) -> Path:
    with TdmsWriter(str(path)) as writer:
        writer.write_segment([
            ChannelObject("accel", f"a{i + 1}", row,
                          properties={"wf_increment": 1 / fs, "unit_string": "m/s^2"})
            for i, row in enumerate(x)])
    return path


@pytest.mark.parametrize("gz", [False, True])
@pytest.mark.parametrize(("header", "delimiter"), [("a1,a2,a3", ","), ("a1;a2;a3", ";"),
                                                    (None, ","), (None, "\t"), (None, " ")])
def test_csv_round_trip(tmp_path: Path, signal: np.ndarray, gz: bool, header: str | None,
                        delimiter: str) -> None:
    # a gzip file is recognised by its bytes, not its name
    path = write_csv(tmp_path / "x.csv", signal, header=header, delimiter=delimiter, gz=gz)
    r = rec.read_recording(f"csv:{path}", fs_hz=FS)
    np.testing.assert_array_equal(r.samples, signal)
    assert r.channels == (("a1", "a2", "a3") if header else ("0", "1", "2"))
    assert r.fs_hz == FS and r.units == ("", "", "")


def test_csv_options(tmp_path: Path, signal: np.ndarray) -> None:
    path = write_csv(tmp_path / "x.csv", signal)
    r = rec.read_recording(f"csv:{path}", fs_hz=FS, channels=["a3", "0"], scale=[2.0, 0.5],
                           start_s=0.01, end_s=0.1)
    np.testing.assert_array_equal(r.samples, np.stack([2 * signal[2, 80:800],
                                                       0.5 * signal[0, 80:800]]))
    assert r.channels == ("a3", "a1") and r.start_s == pytest.approx(0.01)
    assert rec.parse_channels("a1, a3") == ("a1", "a3") and rec.parse_channels("") is None


def test_wav_round_trip(tmp_path: Path, signal: np.ndarray) -> None:
    soundfile.write(tmp_path / "x.wav", signal.T, int(FS), subtype="FLOAT")
    r = rec.read_recording(f"wav:{tmp_path / 'x.wav'}", channels=["ch2", "ch0"], fs_hz=FS)
    np.testing.assert_array_equal(r.samples, signal[[2, 0]])
    assert r.fs_hz == FS and r.channels == ("ch2", "ch0")


def test_tdms_round_trip(tmp_path: Path, signal: np.ndarray) -> None:
    path = write_tdms(tmp_path / "x.tdms", signal)
    r = rec.read_recording(f"tdms:{path}", channels=["a2", "accel/a1"])
    np.testing.assert_array_equal(r.samples, signal[[1, 0]])
    assert r.channels == ("accel/a2", "accel/a1") and r.units == ("m/s^2", "m/s^2")
    assert r.fs_hz == pytest.approx(FS)


@needs_gfd
def test_gfd_recording() -> None:
    r = rec.read_recording(f"csv:{GFD / 'h30hz0.csv.gz'}", fs_hz=12800, channels=["a1", "a3"])
    assert r.samples.shape == (2, 88832) and r.channels == ("a1", "a3")
    assert r.samples[0, 0] == pytest.approx(4.63671)


def _cut(path: Path, keep: float) -> Path:
    data = path.read_bytes()
    path.write_bytes(data[: int(len(data) * keep)])
    return path


BAD = [
    # (what, make(tmp_path, signal) -> (source, options), error class, words in the message)
    ("empty csv", lambda p, x: (f"csv:{p / 'e.csv'}", (p / "e.csv").write_text("")),
     rec.EmptyRecordingError, "empty"),
    ("header only", lambda p, x: (f"csv:{p / 'h.csv'}", (p / "h.csv").write_text("a,b\n")),
     rec.EmptyRecordingError, "no samples"),
    ("short last row", lambda p, x: (f"csv:{p / 't.csv'}",
                                     (p / "t.csv").write_text("a,b\n1,2\n3,4\n5\n")),
     rec.TruncatedRecordingError, "line 4"),
    ("ragged row", lambda p, x: (f"csv:{p / 'r.csv'}",
                                 (p / "r.csv").write_text("a,b\n1,2\n3\n5,6\n")),
     rec.FormatError, "line 3"),
    ("text cell", lambda p, x: (f"csv:{p / 'n.csv'}",
                                (p / "n.csv").write_text("a,b\n1,2\n3,oops\n5,6\n")),
     rec.FormatError, "'oops' at line 3, column 2"),
    ("NaN", lambda p, x: (f"csv:{p / 'nan.csv'}",
                          (p / "nan.csv").write_text("a,b\n1,2\n3,nan\n5,6\n")),
     rec.NonFiniteSampleError, "'b' at sample 1"),
    ("cut gzip", lambda p, x: (f"csv:{_cut(write_csv(p / 'g.csv', x, gz=True), 0.5)}", None),
     rec.TruncatedRecordingError, "gzip"),
    ("wrong channel", lambda p, x: (f"csv:{write_csv(p / 'c.csv', x)}",
                                    {"channels": ["a1", "a9"]}),
     rec.ChannelError, "'a9' does not exist"),
    ("no scheme", lambda p, x: ("run.csv", None), rec.SourceError, "SCHEME:PATH"),
    ("bad scheme", lambda p, x: ("xls:run.xls", None), rec.SourceError, "unknown scheme"),
    ("no file", lambda p, x: (f"csv:{p / 'missing.csv'}", None), rec.SourceError, "no such"),
    ("cut wav", lambda p, x: (f"wav:{p / 'w.wav'}", _cut_wav(p / "w.wav", x)),
     rec.TruncatedRecordingError, "more frames"),
    ("wav rate", lambda p, x: (f"wav:{p / 'w.wav'}", _wav(p / "w.wav", x, fs_hz=8001.0)),
     rec.SampleRateError, "disagrees"),
    ("cut tdms", lambda p, x: (f"tdms:{_cut(write_tdms(p / 'x.tdms', x[:1]), 0.7)}", None),
     rec.TruncatedRecordingError, "cut"),
    ("not tdms", lambda p, x: (f"tdms:{write_csv(p / 'x.tdms', x)}", None),
     rec.FormatError, "not a readable TDMS"),
    ("empty span", lambda p, x: (f"csv:{write_csv(p / 's.csv', x)}", {"start_s": 0.2}),
     rec.EmptyRecordingError, "no samples between"),
]
def _wav(path: Path, x: np.ndarray, **options: float) -> dict[str, float]:
    soundfile.write(path, x.T, int(FS))
    return options


def _cut_wav(path: Path, x: np.ndarray) -> None:
    soundfile.write(path, x.T, int(FS), subtype="PCM_16")
    _cut(path, 0.6)


@pytest.mark.parametrize(("make", "error", "words"), [b[1:] for b in BAD],
                         ids=[b[0] for b in BAD])
def test_bad_input_is_a_named_error(tmp_path: Path, signal: np.ndarray, make, error,
                                    words: str) -> None:  # type: ignore[no-untyped-def]
    source, extra = make(tmp_path, signal)
    options = {"fs_hz": FS} if source.startswith("csv:") else {}
    options.update(extra if isinstance(extra, dict) else {})
    with pytest.raises(error) as info:
        rec.read_recording(source, **options)
    assert words in str(info.value), str(info.value)
    assert isinstance(info.value, rec.RecordingError) and "\n" not in str(info.value)


def test_sample_rate_required_for_csv(tmp_path: Path, signal: np.ndarray) -> None:
    with pytest.raises(rec.SampleRateError, match="give --fs-hz"):
        rec.read_recording(f"csv:{write_csv(tmp_path / 'x.csv', signal)}")


@pytest.mark.parametrize("options", [{"scale": 0.0}, {"scale": [1.0, 2.0]}, {"fs_hz": -1.0},
                                     {"start_s": float("nan")}, {"delimiter": ",,"}])
def test_bad_options(tmp_path: Path, signal: np.ndarray, options: dict[str, object]) -> None:
    path = write_csv(tmp_path / "x.csv", signal)
    with pytest.raises(rec.OptionError):
        rec.read_recording(f"csv:{path}", **{"fs_hz": FS, **options})  # type: ignore[arg-type]
