"""The command guard: no input sequence produces a SET outside the limits or the rate limit."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cwbc.hardware import protocol as P
from cwbc.hardware.safety import CommandGuard, UnsafeCommand

from ..conftest import SPECS, random_q

wild = st.floats(allow_nan=True, allow_infinity=True, width=64)
tame = st.floats(min_value=-0.2, max_value=0.2)


def _wire_values(seq, cmd):
    """The values the robot parses from the SET frame the host would send."""
    return np.array(P.decode(P.encode(P.Set(seq, tuple(cmd)))).values)


@pytest.mark.parametrize("name", sorted(SPECS))
@given(data=st.data())
@settings(max_examples=60, deadline=None)
def test_property_no_sequence_leaves_limits_or_rate(name, data):
    spec = SPECS[name]
    nq = spec.nq
    step = data.draw(st.floats(min_value=1e-6, max_value=0.05))
    q0 = data.draw(st.lists(st.floats(0, 1), min_size=nq, max_size=nq))
    q0 = spec.q_min + np.asarray(q0) * (spec.q_max - spec.q_min)
    guard = CommandGuard(spec, step, q0, strict=data.draw(st.booleans()))
    prev = guard.previous
    n = data.draw(st.integers(1, 25))
    for k in range(n):
        u = np.asarray(data.draw(st.lists(st.one_of(wild, tame), min_size=nq, max_size=nq)))
        try:
            cmd = guard(u)
        except UnsafeCommand:
            assert not np.all(np.isfinite(u)) or guard.strict
            assert np.array_equal(guard.previous, prev)  # a rejected command changes nothing
            continue
        assert np.all(np.isfinite(u))
        wire = _wire_values(k, cmd)
        assert np.array_equal(wire, cmd)  # exactly what the robot parses
        assert np.all(wire >= spec.q_min) and np.all(wire <= spec.q_max)
        assert np.all(np.abs(wire - prev) <= step + 1e-12)  # rate limit, to float slack
        prev = cmd


def test_in_range_commands_pass_unchanged_to_wire_resolution(spec, rng):
    q0 = random_q(spec, rng)
    guard = CommandGuard(spec, 1.0, q0)
    for _ in range(50):
        u = random_q(spec, rng)
        cmd = guard(u)
        assert np.max(np.abs(cmd - u)) <= 0.5e-6 + 1e-12
    assert guard.counters() == {"clipped": 0, "rate_limited": 0, "rejected": 0}


def test_rate_limit_reaches_target_in_the_expected_number_of_cycles(spec):
    guard = CommandGuard(spec, 1e-3, spec.zero())
    target = spec.zero()
    target[1] = 0.0105
    cmds = [guard(target) for _ in range(12)]
    assert cmds[0][1] == pytest.approx(1e-3)
    assert cmds[9][1] == pytest.approx(0.010)
    assert cmds[10][1] == pytest.approx(0.0105) and cmds[11][1] == pytest.approx(0.0105)
    assert guard.n_rate_limited == 10


def test_clipping_is_counted_and_strict_mode_rejects(spec):
    guard = CommandGuard(spec, 1.0, spec.zero())
    u = spec.zero()
    u[0] = 1.0
    assert guard(u)[0] == spec.q_max[0] and guard.n_clipped == 1
    strict = CommandGuard(spec, 1.0, spec.zero(), strict=True)
    with pytest.raises(UnsafeCommand, match="strict"):
        strict(u)
    with pytest.raises(UnsafeCommand, match="non-finite"):
        strict(np.full(spec.nq, np.nan))
    with pytest.raises(UnsafeCommand, match="shape"):
        strict(np.zeros(spec.nq + 1))
    with pytest.raises(UnsafeCommand):
        strict("not numbers")
    assert strict.n_rejected == 4


def test_construction_errors_are_clear(spec):
    with pytest.raises(ValueError, match="max_step"):
        CommandGuard(spec, 0.0, spec.zero())
    with pytest.raises(ValueError, match="wire resolution"):
        CommandGuard(spec, 1e-8, spec.zero())
    q = spec.zero()
    q[4] = 0.5
    with pytest.raises(ValueError, match="outside its limits"):
        CommandGuard(spec, 1e-3, q)
