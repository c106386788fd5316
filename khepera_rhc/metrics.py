"""Tracking indices of the paper: IAE, ISE, ITAE, ITSE by the trapezoidal rule over the samples, and the
one rule that says which samples of a run count (`run_indices`): the run's summary, `report`, the mock's
true pose (`truth`) and the figure's caption all take a run's indices from it."""

from __future__ import annotations

from collections.abc import Iterable, Sequence

import numpy as np
import numpy.typing as npt

from khepera_rhc.results import StepStatus

Samples = Sequence[float] | npt.NDArray[np.float64]


def tracking_indices(t: Samples, error: Samples) -> dict[str, float]:
    t = np.asarray(t, dtype=float)
    e = np.abs(np.asarray(error, dtype=float))
    if len(t) < 2:
        return {"IAE": 0.0, "ISE": 0.0, "ITAE": 0.0, "ITSE": 0.0}
    integrate = np.trapezoid
    return {
        "IAE": float(integrate(e, t)),
        "ISE": float(integrate(e**2, t)),
        "ITAE": float(integrate(t * e, t)),
        "ITSE": float(integrate(t * e**2, t)),
    }


def referenced_steps(statuses: Iterable[str | None]) -> npt.NDArray[np.bool_]:
    """The steps that had a reference: a robot held for want of a streamed point (`no-reference`)
    tracks nothing."""
    return np.array([s != StepStatus.no_reference for s in statuses], dtype=bool)


def run_indices(
    t: Samples,
    error: Samples,
    t_sample: Samples | None = None,
    referenced: Sequence[bool] | npt.NDArray[np.bool_] | None = None,
    finite_only: bool = True,
) -> dict[str, float]:
    """A run's tracking indices, by the one rule:

    - over the steps with a reference (`referenced`, default every step);
    - each error at the instant it was measured: the step's `t_sample` where known and finite, else its
      `t` (k Ts);
    - timed from the first step with a reference (its `t`: 0 unless a stream began late), so a wait for
      a planner does not weight the initial error in ITAE and ITSE;
    - integrated over the run's own span, from that step's `t` to the last counted step's `t`, whatever
      the link: on the one-round-trip schedule step 0's encoders are sampled before t = 0 (its R leads
      the deadline), on the old one after it, and a span that moved with the sampling instants would
      count the initial error (the largest of the run) for longer or shorter than the fault-free run's.
      The error at each end of the span is interpolated between the samples around it (the nearest
      sample's, where none lies beyond).

    `finite_only`: leave out the steps whose error is not finite (a log read back: an invalid step, a
    step with no true pose); the live summary keeps them, so the indices of a run that blew up read inf.
    """
    t = np.asarray(t, dtype=float)
    error = np.asarray(error, dtype=float)
    counted = np.ones(len(t), dtype=bool) if referenced is None else np.asarray(referenced, dtype=bool)
    if not counted.any():
        return tracking_indices([], [])
    origin = t[int(np.argmax(counted))]
    when = t
    if t_sample is not None:
        sampled = np.asarray(t_sample, dtype=float)
        when = np.where(np.isfinite(sampled), sampled, t)
    if finite_only:
        with np.errstate(invalid="ignore"):
            counted = counted & np.isfinite(error)
    end = t[counted][-1] if counted.any() else origin
    return tracking_indices(*over_the_span(when[counted] - origin, error[counted], end - origin))


def over_the_span(
    when: npt.NDArray[np.float64], error: npt.NDArray[np.float64], end: float
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    """The samples inside [0, end], and the error interpolated at each end (where no sample lies exactly
    there), so that the trapezoid integrates over that span. Sampling instants never decrease (a failed
    read repeats its predecessor's)."""
    if len(when) < 2 or end <= 0:
        return when, error

    def at(instant: float) -> float:
        exact = np.flatnonzero(when == instant)
        return float(error[exact[0]] if exact.size else np.interp(instant, when, error))

    inside = (when > 0) & (when < end)
    return (
        np.concatenate(([0.0], when[inside], [end])),
        np.concatenate(([at(0.0)], error[inside], [at(end)])),
    )


def percentiles(values: Iterable[float | None], *qs: float) -> list[float | None]:
    data = np.asarray([v for v in values if v is not None], dtype=float)
    if data.size == 0:
        return [None for _ in qs]
    return [float(np.percentile(data, q)) for q in qs]
