"""Speed and agreement of meshguard.common.dsp.tfd against tftb's Python port, plus the monitor
workload.

Run from the repository root: ``.venv/bin/python bench/tfd_speed.py`` (needs the ``bench``
extra, ``tftb==0.2.0``). Both implementations get identical analytic inputs (two tones and
a short transient) and identical windows and bin counts in the same process; times are
medians of repeated ``time.perf_counter`` runs (repeats bounded by a time budget, since
tftb at N = 2048 takes seconds). tftb has no Choi-Williams distribution and no sliced
Wigner trispectrum: those are checked against the direct-sum references of
``tests/test_tfd.py`` at small N instead.
"""

from __future__ import annotations

import argparse
import importlib.util
import time
import warnings
from collections.abc import Callable
from functools import partial
from pathlib import Path
from types import ModuleType

import numpy as np
from numpy.typing import NDArray
from scipy import fft as sp_fft
from tftb.processing import (
    PseudoWignerVilleDistribution,
    WignerVilleDistribution,
    smoothed_pseudo_wigner_ville,
)

from meshguard.common.dsp import tfd
from meshguard.common.dsp.tfd import choi_williams, pwvd, spwvd, swt, wvd

FloatArray = NDArray[np.float64]
ComplexArray = NDArray[np.complex128]

RPM = 600.0
SAMPLES_PER_REV = 512
MONITOR_HOP = 8  # 512 / 8 = 64 columns per revolution


def _load_references() -> ModuleType:
    """The direct-sum references live with the tests; load them by path."""
    path = Path(__file__).resolve().parent.parent / "tests" / "test_tfd.py"
    spec = importlib.util.spec_from_file_location("tfd_references", path)
    if spec is None or spec.loader is None:
        raise ImportError(f"cannot load the reference implementations from {path}")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def bench_signal(n: int) -> ComplexArray:
    """Analytic test signal: tones at 0.1 and 0.3 cycles/sample and a Gaussian transient
    at 0.2 cycles/sample in the middle."""
    t = np.arange(n)
    transient = np.exp(-(((t - n / 2) / (n / 64)) ** 2)) * np.exp(2j * np.pi * 0.2 * t)
    tones = np.exp(2j * np.pi * 0.1 * t) + 0.5 * np.exp(2j * np.pi * 0.3 * t)
    return tones + 2.0 * transient


def odd(length: int) -> int:
    return length + 1 - length % 2


def median_time(func: Callable[[], object], repeats: int, budget: float) -> float:
    """Median wall time in s over up to ``repeats`` runs, stopping once ``budget`` s is
    spent (at least one run)."""
    return paired_medians([func], repeats, budget)[0]


def paired_medians(
    funcs: list[Callable[[], object]], repeats: int, budget: float, inner: int = 1
) -> list[float]:
    """Median wall times in s of ``funcs``, run in turn (round robin) so that each sees the
    same load on a shared machine: up to ``repeats`` rounds, stopping once ``budget`` s is
    spent (at least one round); every function but the first runs ``inner`` times a round."""
    times: list[list[float]] = [[] for _ in funcs]
    start = time.perf_counter()
    rounds = 0
    while rounds < repeats and (not rounds or time.perf_counter() - start < budget):
        for i, func in enumerate(funcs):
            for _ in range(1 if i == 0 else inner):
                t0 = time.perf_counter()
                func()
                times[i].append(time.perf_counter() - t0)
        rounds += 1
    return [float(np.median(t)) for t in times]


def rel_diff(ours: FloatArray, theirs: FloatArray) -> float:
    return float(np.max(np.abs(ours - theirs)) / np.max(np.abs(theirs)))


class Row:
    def __init__(
        self, kernel: str, n: int, diff: float | None, ours: float, theirs: float | None = None
    ) -> None:
        self.kernel, self.n, self.diff, self.ours, self.theirs = kernel, n, diff, ours, theirs

    def format(self) -> str:
        diff = "-" if self.diff is None else f"{self.diff:.1e}"
        theirs = "-" if self.theirs is None else f"{1e3 * self.theirs:10.2f}"
        ratio = "-" if self.theirs is None else f"{self.theirs / self.ours:8.1f}x"
        return (
            f"{self.kernel:<28} {self.n:>5} {diff:>12} {1e3 * self.ours:10.3f} "
            f"{theirs:>10} {ratio:>9}"
        )


def ours(name: str, z: ComplexArray, h: FloatArray, g: FloatArray, hop: int = 1,
         workers: int = 1) -> FloatArray:
    if name == "wvd":
        return wvd(z, hop=hop, workers=workers)[0]
    if name == "pwvd":
        return pwvd(z, window=h, hop=hop, workers=workers)[0]
    return spwvd(z, window=h, time_window=g, hop=hop, workers=workers)[0]


def theirs_full(name: str, z: ComplexArray, h: FloatArray, g: FloatArray) -> FloatArray:
    """tftb with the same windows and bins; its spwvd needs 1-based timestamps."""
    if name == "wvd":
        return np.real(WignerVilleDistribution(z).run()[0])
    if name == "pwvd":
        return np.asarray(PseudoWignerVilleDistribution(z, fwindow=h).run()[0])
    return np.asarray(
        smoothed_pseudo_wigner_ville(
            z, timestamps=np.arange(1, z.size + 1), freq_bins=z.size, twindow=g, fwindow=h
        )
    )


def fft_floor(n: int, repeats: int, budget: float) -> tuple[str, float]:
    """The N x Nf FFT tftb runs (complex) against the one we run (complex-to-real), on one
    and on two threads, and what pruning the edge columns' FFTs would save. Returns the
    lines and our FFT's time on two threads (the floor of a full WVD)."""
    grid = np.zeros((n, n), dtype=complex)
    half = np.zeros((n, n // 2 + 1), dtype=complex)
    blocks = tfd._column_blocks(n, n)
    block = half[: blocks[0][1]]

    def ours_fft(workers: int) -> None:  # blocked, as meshguard.common.dsp.tfd does it
        def one(_: tuple[int, int]) -> None:
            sp_fft.irfft(block, n=n, axis=-1)

        list(tfd._executor(workers).map(one, blocks))

    # A column whose lags fit in Nf/4 needs only two half-length real FFTs (decimation in
    # frequency): the pruned transform of the edge columns.
    quarter = half[: blocks[0][1], : n // 4 + 1]
    t_c2c, t_c2r, t_c2r2, t_full_block, t_pruned_block = paired_medians(
        [
            partial(np.fft.fft, grid, axis=0),
            partial(ours_fft, 1),
            partial(ours_fft, 2),
            partial(sp_fft.irfft, block, n=n, axis=-1),
            lambda: [sp_fft.irfft(quarter, n=n // 2, axis=-1) for _ in range(2)],
        ],
        repeats,
        budget,
        inner=5,
    )
    return [
        f"N={n}: FFT floor: the bare {n}x{n} complex FFT (tftb's last step) takes "
        f"{1e3 * t_c2c:.1f} ms; the complex-to-real FFT of the same grid (ours, in blocks) "
        f"{1e3 * t_c2r:.2f} ms on one thread, {1e3 * t_c2r2:.2f} ms on two.",
        f"  Pruned FFT of an edge block (lags <= Nf/4, two half-length real FFTs): "
        f"{1e3 * t_pruned_block:.3f} ms against {1e3 * t_full_block:.3f} ms for the full one "
        f"-> not used: the saving is the log factor only, and interleaving the halves "
        f"costs more.",
    ], t_c2r2


GOALS = {512: 20.0, 2048: 10.0}  # full WVD/PWVD speed-up over tftb, at N
AGREEMENT = 1e-9  # max rel diff to tftb


def bench(sizes: list[int], repeats: int, budget: float) -> list[str]:
    rows: list[Row] = []
    notes: list[str] = []
    verdicts: list[str] = []
    stream_ratios: list[float] = []
    for n in sizes:
        z = bench_signal(n)
        h, g = np.hamming(odd(n // 4)), np.hamming(odd(n // 10))
        tftb_time: dict[str, float] = {}
        tftb_tfr: dict[str, FloatArray] = {}
        ratio: dict[str, float] = {}
        worst_diff = 0.0
        for name in ("wvd", "pwvd", "spwvd"):
            theirs = partial(theirs_full, name, z, h, g)
            tftb_tfr[name] = theirs()
            one, two = partial(ours, name, z, h, g), partial(ours, name, z, h, g, workers=2)
            tftb_time[name], t_one, t_two = paired_medians(
                [theirs, one, two], repeats, budget, inner=5
            )
            diffs = [rel_diff(one(), tftb_tfr[name]), rel_diff(two(), tftb_tfr[name])]
            rows.append(Row(name, n, diffs[0], t_one, tftb_time[name]))
            rows.append(Row(f"{name} 2 threads", n, diffs[1], t_two, tftb_time[name]))
            if name != "spwvd":
                ratio[name] = tftb_time[name] / min(t_one, t_two)
                worst_diff = max(worst_diff, *diffs)
        for name, kernel in (("choi_williams", choi_williams), ("swt", swt)):
            t_one, t_two = paired_medians(
                [partial(kernel, z), partial(kernel, z, workers=2)], 5 * repeats, budget
            )
            rows.append(Row(name, n, None, t_one))
            rows.append(Row(f"{name} 2 threads", n, None, t_two))
        # streaming: only every hop-th column, against tftb computing the full TFR
        for hop, label in ((n // 8, "N/8"), (n, "N (1 column)")):
            for name in ("wvd", "pwvd", "spwvd"):
                column = partial(ours, name, z, h, g, hop)
                diff = rel_diff(column(), tftb_tfr[name][:, ::hop])
                t_ours = median_time(column, 20 * repeats, budget)
                rows.append(Row(f"{name} hop={label}", n, diff, t_ours, tftb_time[name]))
                if hop == n // 8 and name != "spwvd":
                    stream_ratios.append(tftb_time[name] / t_ours)
        floor_lines, t_floor = fft_floor(n, repeats, budget)
        notes.extend(floor_lines)
        verdicts.append(verdict(n, min(ratio.values()), worst_diff,
                                min(tftb_time["wvd"], tftb_time["pwvd"]) / t_floor))

    stream = min(stream_ratios)
    return [
        f"{'kernel':<28} {'N':>5} {'max rel diff':>12} {'ours [ms]':>10} "
        f"{'tftb [ms]':>10} {'speed-up':>9}",
        "-" * 80,
        *[row.format() for row in rows],
        "",
        "max rel diff = max|ours - tftb| / max|tftb|; '-': tftb has no such distribution.",
        "Times are medians of round-robin runs (tftb once, ours 5 times a round), so both",
        "see the same load. '2 threads': workers=2 (the machine has 2 cores).",
        "Streaming rows: tftb time is its full TFR (it cannot compute a subset of columns:",
        "WignerVilleDistribution raises ValueError for a timestamps subset, and",
        "PseudoWignerVilleDistribution silently returns columns 0..C-1 instead).",
        "spwvd rows differ from tftb because tftb's spwvd is wrong (see below).",
        *notes,
        "",
        *verdicts,
        f"Goal >= 100x for streaming hop=N/8 WVD/PWVD columns vs tftb's full TFR: worst "
        f"{stream:.0f}x -> " + ("met." if stream >= 100 else "NOT met."),
    ]


def verdict(n: int, worst: float, diff: float, bound: float) -> str:
    """The full WVD/PWVD goal at N = n; ``bound`` is tftb's time over our FFT floor."""
    line = (f"N={n}: full WVD/PWVD worst {worst:.1f}x tftb (best of 1 and 2 threads), "
            f"agreement {diff:.1e}")
    goal = GOALS.get(n)
    if goal is None:
        return line
    if worst >= goal and diff <= AGREEMENT:
        return f"{line} -> goal >= {goal:g}x, <= {AGREEMENT:g}: met."
    return (f"{line} -> goal >= {goal:g}x, <= {AGREEMENT:g}: NOT met; the bare FFT alone "
            f"(two threads) would be {bound:.1f}x.")


def agreement_without_tftb() -> list[str]:
    """Choi-Williams and SWT against the direct-sum references of the test suite."""
    ref = _load_references()
    rng = np.random.default_rng(0)
    lines = []
    z = rng.standard_normal(64) + 1j * rng.standard_normal(64)
    cw_ref = ref.reference_tfd(z, 64, np.hamming(17), np.hamming(7), ref.cw_kernel(1.0)).real
    diff = rel_diff(choi_williams(z, sigma=1.0, window=17, time_window=7)[0], cw_ref)
    lines.append(f"choi_williams vs direct triple sum (N=64, tfrcw convention): {diff:.1e}")
    z = rng.standard_normal(12) + 1j * rng.standard_normal(12)
    diff = rel_diff(swt(z, n_fbins=24)[0], ref.reference_swt(z, 24).real)
    lines.append(f"swt vs brute-force eq. 5.7 on the slice (N=12, n_fbins=24): {diff:.1e}")
    return lines


def tfrspwv_as_ported(
    z: ComplexArray, nf: int, h: FloatArray, g: FloatArray
) -> FloatArray:
    """MATLAB ``tfrspwv`` with the index errors of the tftb 0.2.0 port: bin ``l`` holds
    the lag ``l - 1`` product and the mirrored bin ``nf - l`` uses ``h[Lh - l + 2]``."""
    n_samples, lg, lh = z.size, g.size // 2, h.size // 2
    tfr = np.zeros((nf, n_samples), dtype=complex)
    for n in range(n_samples):

        def smoothed(lag: int, sign: int, n: int = n) -> complex:
            p = np.arange(-min(lg, n_samples - 1 - n - lag), min(lg, n - lag) + 1)
            w = g[lg + p] / g[lg + p].sum()
            return complex(np.sum(w * z[n + sign * lag - p] * np.conj(z[n - sign * lag - p])))

        tfr[0, n] = smoothed(0, 1)
        for lag1 in range(1, min(n + lg, n_samples - 1 - n + lg, round(nf / 2) - 1, lh) + 1):
            tfr[lag1, n] = h[lh + lag1] * smoothed(lag1 - 1, 1)
            tfr[nf - lag1, n] = h[lh - lag1 + 2] * smoothed(lag1 - 1, -1)
    return np.real(np.fft.fft(tfr, axis=0))


def tftb_defects() -> list[str]:
    """Demonstrate and explain the tftb smoothed-pseudo-WVD defect."""
    n, f0 = 256, 0.125
    z = np.exp(2j * np.pi * f0 * np.arange(n))
    h, g = np.hamming(odd(n // 4)), np.hamming(odd(n // 10))
    ours, _, f = spwvd(z, window=h, time_window=g)
    theirs = theirs_full("spwvd", z, h, g)
    col = n // 2
    rng = np.random.default_rng(1)
    w = rng.standard_normal(64) + 1j * rng.standard_normal(64)
    hw, gw = np.hamming(17), np.hamming(7)
    model_diff = rel_diff(tfrspwv_as_ported(w, 64, hw, gw), theirs_full("spwvd", w, hw, gw))
    reference = _load_references().reference_tfd(w, 64, hw, gw).real
    ours_diff = rel_diff(spwvd(w, window=hw, time_window=gw)[0], reference)
    return [
        f"tftb smoothed_pseudo_wigner_ville is wrong: a tone at f = {f0} peaks at "
        f"f = {f[np.argmax(theirs[:, col])]:.4f}, column min/max {theirs[:, col].min():.1f}/"
        f"{theirs[:, col].max():.1f} (ours: f = {f[np.argmax(ours[:, col])]:.4f}, "
        f"{ours[:, col].min():.1f}/{ours[:, col].max():.1f}).",
        "  Cause (tftb 0.2.0, processing/cohen.py): the port of tfrspwv.m loops "
        "`for tau in range(taumax)`",
        "  (0-based) but keeps MATLAB's 1-based lag in the sample indices, so bin l holds "
        "the lag l-1",
        "  product x[n+l-1-p] x*[n-l+1-p], and the mirrored bin Nf-l uses window sample "
        "h[Lh-l+2], not h[Lh-l].",
        f"  Check (N=64): tfrspwv with exactly these index errors reproduces tftb to "
        f"{model_diff:.1e};",
        f"  meshguard.common.dsp.tfd.spwvd matches the direct tfrspwv-convention sum to "
        f"{ours_diff:.1e}.",
        "  Its default timestamps are also 0-based while it indexes 1-based (pass 1..N).",
        "Other tftb 0.2.0 defects: WignerVilleDistribution raises IndexError for "
        "n_fbins <= N-2 (its",
        "  Nyquist-lag branch indexes the 1-D signal as 2-D); "
        "PseudoWignerVilleDistribution.run returns the",
        "  fftfreq-ordered axis (-0.5..0.5) instead of the 0..0.5 axis of its bins; "
        "timestamps are ignored;",
        "  the port has no Choi-Williams distribution (tfrcw) at all.",
    ]


def monitor_revolution(z: ComplexArray) -> tuple[FloatArray, FloatArray]:
    """Per-revolution monitor: PWVD and SWT columns every MONITOR_HOP samples."""
    window = odd(z.size // 4)
    return pwvd(z, window=window, hop=MONITOR_HOP)[0], swt(z, window=window, hop=MONITOR_HOP)[0]


def monitor_workload(repeats: int) -> list[str]:
    t = median_time(partial(monitor_revolution, bench_signal(SAMPLES_PER_REV)), 40 * repeats, 5.0)
    revolution = 60.0 / RPM
    return [
        f"Monitor workload: pwvd + swt (Hamming lag windows, length {odd(SAMPLES_PER_REV // 4)}) "
        f"of one {SAMPLES_PER_REV}-sample revolution, hop={MONITOR_HOP} "
        f"({SAMPLES_PER_REV // MONITOR_HOP} columns each): {1e3 * t:.3f} ms",
        f"  one revolution at {RPM:.0f} RPM lasts {1e3 * revolution:.0f} ms -> real-time factor "
        f"{revolution / t:.0f}x (one core)",
    ]


def main(sizes: list[int], repeats: int, budget: float) -> None:
    warnings.simplefilter("ignore")  # tftb and matplotlib deprecations
    report = [
        *bench(sizes, repeats, budget),
        "",
        *agreement_without_tftb(),
        "",
        *tftb_defects(),
        "",
        *monitor_workload(repeats),
    ]
    print("\n".join(report))


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[512, 2048])
    parser.add_argument("--repeats", type=int, default=5, help="runs per tftb timing")
    parser.add_argument("--budget", type=float, default=8.0, help="s per timing, at most")
    args = parser.parse_args()
    main(args.sizes, args.repeats, args.budget)
