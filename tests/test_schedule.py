"""The one-round-trip link schedule's timing rules (khepera_rhc/schedule.py), as properties: pure
arithmetic on the instants the loop observed, no device."""

from __future__ import annotations

import math

import pytest
from hypothesis import given
from hypothesis import strategies as st

from khepera_rhc import schedule
from khepera_rhc.params import DEFAULT_ROBOT
from khepera_rhc.schedule import KEPT, LATE_SHARE, LEAD_SHARE, SPACING, LinkSchedule

TS = DEFAULT_ROBOT.sample_time
seconds = st.floats(min_value=0.0, max_value=0.5, allow_nan=False)
steps = st.lists(st.tuples(seconds, seconds, seconds), min_size=1, max_size=3 * KEPT)


def observed(history: list[tuple[float, float, float]], round_trip: float = 0.06) -> LinkSchedule:
    """A pipelined schedule that saw these (round trip, computation, wake-up lateness) steps."""
    link = LinkSchedule(TS, pipelined=True, round_trip=round_trip)
    for trip, compute, wake in history:
        link.observe_wake(wake)
        link.observe_reading(1.0, 1.0 + trip)
        link.observe_compute(compute)
    return link


@given(steps, st.floats(min_value=0.0, max_value=10.0), st.floats(min_value=-1.0, max_value=1.0))
def test_every_instant_keeps_its_order(history: list[tuple[float, float, float]], deadline: float, last: float) -> None:
    link = observed(history)
    link.command_written = deadline + last * TS
    assert 0.0 <= link.lead <= LEAD_SHARE * TS - SPACING
    assert link.sense_at(deadline) >= link.command_written + SPACING  # kh4server would discard an R sooner
    assert link.sense_at(deadline) >= deadline - link.lead
    assert deadline <= link.sense_by(deadline) <= link.actuate_by(deadline)  # the counts are due by the deadline
    assert link.actuate_by(deadline) >= deadline + LATE_SHARE * TS - 1e-12  # late counts still get a slot
    assert link.confirm_by(deadline) >= deadline
    link.command_written = deadline - TS  # the previous command on its own deadline
    # A step that starts on time can always write its R before its read ends: were it not so, no R
    # would be written, no reply come, no computation be observed to change it, and no step would read.
    assert link.sense_at(deadline) < link.sense_by(deadline)


@given(st.lists(st.floats(min_value=0.02, max_value=0.09), min_size=KEPT, max_size=KEPT), st.floats(0.2, 5.0))
def test_one_spike_among_the_kept_steps_does_not_move_the_lead(trips: list[float], spike: float) -> None:
    steady = observed([(trip, 0.002, 0.001) for trip in trips])
    spiked = observed([(trip, 0.002, 0.001) for trip in trips[:-1]] + [(trips[-1], spike, spike)])
    # The computation that overran, the wake-up a loaded machine delayed: the next steps' R is not sent
    # earlier for it (every ms of lead is a ms more to predict over); a late reply still has its slot.
    assert spiked.lead <= max(steady.lead, observed([(t, 0.002, 0.001) for t in trips[:-1]]).lead) + 1e-12
    assert spiked.lead < LEAD_SHARE * TS - SPACING or steady.lead == LEAD_SHARE * TS - SPACING


@given(st.floats(min_value=0.02, max_value=0.06), st.floats(min_value=0.01, max_value=0.05))
def test_a_lasting_rise_moves_the_lead_at_once(trip: float, rise: float) -> None:
    calm = [(trip, 0.002, 0.0)] * KEPT
    lasting = math.ceil((1 - schedule.LEAD_RANK) * KEPT) + 1  # more steps than the rank leaves out
    risen = observed(calm[:-lasting] + [(trip + rise, 0.002, 0.0)] * lasting)
    assert risen.lead == pytest.approx(min(trip + rise + 0.002, LEAD_SHARE * TS - SPACING), abs=1e-12)
    assert risen.lead > observed(calm).lead


def test_before_any_step_the_lead_is_the_connect_round_trip_and_the_old_schedule_has_none() -> None:
    assert LinkSchedule(TS, pipelined=True, round_trip=0.065).lead == 0.065
    assert LinkSchedule(TS, pipelined=True, round_trip=math.inf).lead == LEAD_SHARE * TS - SPACING
    two_trips = observed([(0.06, 0.002, 0.0)])
    two_trips.pipelined = False
    assert two_trips.lead == 0.0 and two_trips.sense_at(3.0) == 3.0
