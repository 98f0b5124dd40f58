"""Force safety of the device loop: clamp, slew-rate limit, watchdog ramp (pure functions, no processes)."""

import math
import random

import pytest

from warp_rheo.haptics.safety import (
    FLAG_CLAMPED,
    FLAG_RATE_LIMITED,
    FLAG_STALE,
    ForceSafety,
    SafetyConfig,
    watchdog_gain,
)

DT = 1e-3


def _norm(f):
    return math.sqrt(sum(c * c for c in f))


def test_clamp_holds_and_keeps_the_direction():
    rng = random.Random(4)
    s = ForceSafety(SafetyConfig(max_force=9.0, max_force_rate=1e12))
    for _ in range(2000):
        raw = tuple(rng.uniform(-1e4, 1e4) for _ in range(3))
        fx, fy, fz, gain, flags = s.apply(*raw, age=0.0, dt=DT)
        f = (fx, fy, fz)
        assert _norm(f) <= 9.0 * (1 + 1e-12)
        if _norm(raw) > 9.0:
            assert flags & FLAG_CLAMPED
            cos = sum(a * b for a, b in zip(f, raw, strict=True)) / (_norm(f) * _norm(raw))
            assert cos == pytest.approx(1.0, abs=1e-12)


def test_device_limit_is_the_smaller_one():
    s = ForceSafety(SafetyConfig(max_force=9.0, max_force_rate=1e12), device_max_force=3.0)
    assert _norm(s.apply(100.0, 0.0, 0.0, 0.0, DT)[:3]) == pytest.approx(3.0)


def test_rate_limit_bounds_every_step_and_the_clamp_still_holds():
    rate = 2000.0
    s = ForceSafety(SafetyConfig(max_force=9.0, max_force_rate=rate))
    prev = (0.0, 0.0, 0.0)
    rng = random.Random(1)
    limited = 0
    for i in range(3000):
        raw = (50.0, 0.0, 0.0) if i < 100 else tuple(rng.uniform(-30, 30) for _ in range(3))
        fx, fy, fz, _, flags = s.apply(*raw, age=0.0, dt=DT)
        step = _norm((fx - prev[0], fy - prev[1], fz - prev[2]))
        assert step <= rate * DT * (1 + 1e-9)
        assert _norm((fx, fy, fz)) <= 9.0 * (1 + 1e-12)
        limited += bool(flags & FLAG_RATE_LIMITED)
        prev = (fx, fy, fz)
    assert limited > 0
    # from rest, 9 N takes max_force / (rate dt) ticks
    s.reset()
    out = [s.apply(9.0, 0.0, 0.0, 0.0, DT)[0] for _ in range(6)]
    assert out[:4] == pytest.approx([2.0, 4.0, 6.0, 8.0]) and out[4] == pytest.approx(9.0)


def test_watchdog_gain_is_one_then_a_ramp_then_zero():
    grace, timeout = 10e-3, 20e-3
    assert watchdog_gain(0.0, grace, timeout) == 1.0
    assert watchdog_gain(grace, grace, timeout) == 1.0
    assert watchdog_gain(15e-3, grace, timeout) == pytest.approx(0.5)
    assert watchdog_gain(timeout, grace, timeout) == 0.0
    assert watchdog_gain(math.inf, grace, timeout) == 0.0
    ages = [i * 1e-4 for i in range(400)]
    gains = [watchdog_gain(a, grace, timeout) for a in ages]
    assert all(b <= a for a, b in zip(gains, gains[1:], strict=False))


def test_watchdog_ramps_a_stale_force_to_exactly_zero():
    """A solver that stops updating: the proxy state ages 1 ms per tick; the force ramps down and is 0
    from the timeout on, never a force older than the timeout."""
    cfg = SafetyConfig(max_force=9.0, max_force_rate=2000.0, timeout=20e-3)
    s = ForceSafety(cfg)
    for _ in range(10):  # settle at 6 N with a fresh solver
        s.apply(0.0, 6.0, 0.0, age=0.5e-3, dt=DT)
    mags = []
    for tick in range(40):
        age = tick * 1e-3
        fx, fy, fz, gain, flags = s.apply(0.0, 6.0, 0.0, age=age, dt=DT)
        mags.append(_norm((fx, fy, fz)))
        if age >= cfg.timeout:
            assert (fx, fy, fz) == (0.0, 0.0, 0.0) and gain == 0.0 and flags & FLAG_STALE
    assert mags[0] == pytest.approx(6.0)
    assert all(b <= a + 1e-12 for a, b in zip(mags, mags[1:], strict=False)), "the ramp only goes down"
    assert 0.0 < mags[15] < 6.0  # half way down the ramp
    # no solver state at all: zero
    assert s.apply(0.0, 6.0, 0.0, age=math.inf, dt=DT)[:3] == (0.0, 0.0, 0.0)


def test_non_finite_force_never_reaches_the_device():
    s = ForceSafety(SafetyConfig())
    assert s.apply(math.nan, 1.0, 0.0, 0.0, DT)[:3] == (0.0, 0.0, 0.0)
    assert s.apply(math.inf, 1.0, 0.0, 0.0, DT)[:3] == (0.0, 0.0, 0.0)


@pytest.mark.parametrize("bad", [dict(max_force=0), dict(timeout=-1), dict(max_force_rate=0), dict(grace=0.5)])
def test_bad_limits_are_refused(bad):
    with pytest.raises(ValueError):
        SafetyConfig(**bad)
