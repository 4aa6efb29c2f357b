"""Host-side input checks shared by the model validation: a ``ValueError`` names the field and the fix."""

from __future__ import annotations

import numpy as np

MIN_REST_MEASURE = 1.0e-18  # rest area [m²] / volume [m³] below this is degenerate


def host(array) -> np.ndarray:
    """A NumPy view of a Warp array, list or NumPy array."""
    return array.numpy() if hasattr(array, "numpy") else np.asarray(array)


def first_bad(mask: np.ndarray) -> int | None:
    """Index of the first True entry of ``mask``, or None."""
    bad = np.flatnonzero(mask)
    return int(bad[0]) if bad.size else None


def check_finite_nonnegative(values: np.ndarray, what: str, fix: str) -> None:
    """Raise naming ``what`` and ``fix`` when a row of ``values`` is non-finite or negative."""
    rows = np.asarray(values, dtype=np.float64).reshape(len(values), -1)
    bad_rows = (~np.isfinite(rows) | (rows < 0.0)).any(axis=1)
    bad = first_bad(bad_rows)
    if bad is not None:
        shown = rows[bad].tolist() if rows.shape[1] > 1 else rows[bad, 0]
        raise ValueError(
            f"{what}[{bad}] = {shown} must be finite and >= 0 ({np.count_nonzero(bad_rows)} bad rows); {fix}"
        )
