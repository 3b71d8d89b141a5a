"""The array types every module's signatures use (numpy's typing, spelled once)."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]
"""Real samples, forces, angles: float64 arrays."""
ComplexArray = NDArray[np.complex128]
"""Spectra and harmonic coefficients: complex128 arrays."""
IntArray = NDArray[np.int64]
"""Sample indices and counts: int64 arrays."""
