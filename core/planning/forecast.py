"""Forecasts of the other road users where no future is given: speed held, and the yaw rate of their last
step held as it decays, w(t) = w0 exp(-t / tau). tau = 0 is constant velocity (heading held, what the service
did before); tau = inf is a constant turn rate. ``TURN_DECAY_S`` (3 s) was chosen on the validation split by
``bench/agent_prediction.py``: over 6 s it predicts the logged futures of turning cars with a mean
displacement error of 5.0 m against constant velocity's 7.8 (all moving agents 4.3 against 5.1)."""

from __future__ import annotations

import math

import numpy as np

from core.geometry import wrap_angle

TURN_DECAY_S = 3.0


def yaw_rate(heading_prev: float, heading_now: float, dt_s: float) -> float:
    """rad/s over one step, the heading difference wrapped to [-pi, pi)."""
    return float(wrap_angle(heading_now - heading_prev)) / dt_s


def turn_rate_forecast(x0: float, y0: float, h0: float, v0: float, w0: float, steps: int, dt_s: float,
                       tau_s: float = TURN_DECAY_S) -> np.ndarray:
    """(steps, 4) [x, y, heading, speed] at dt_s, 2 dt_s, ... after the state: a unicycle at speed v0 whose
    yaw rate decays from w0 with time constant ``tau_s`` (the heading in closed form; positions by the midpoint
    rule over each step, second order in dt_s)."""
    t = dt_s * np.arange(0, steps + 1)
    if tau_s == 0.0:
        h = np.full(steps + 1, h0)
    elif math.isinf(tau_s):
        h = h0 + w0 * t
    else:
        h = h0 + w0 * tau_s * (1.0 - np.exp(-t / tau_s))
    mid = 0.5 * (h[:-1] + h[1:])
    x = x0 + np.cumsum(v0 * np.cos(mid) * dt_s)
    y = y0 + np.cumsum(v0 * np.sin(mid) * dt_s)
    return np.stack([x, y, h[1:], np.full(steps, v0)], axis=-1)
