"""Agent forecasts where no future is given (``core.planning.forecast``, the service's
``options.agent_forecast``): against scipy's ODE solver of the same unicycle, and as the service applies them."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from core.planning.forecast import TURN_DECAY_S, turn_rate_forecast, yaw_rate
from core.scene import DT_S

EXAMPLE = Path(__file__).resolve().parent.parent / "examples" / "plan_request.json"


@pytest.mark.parametrize("tau", [TURN_DECAY_S, math.inf, 0.7])
def test_forecast_solves_the_unicycle_with_a_decaying_yaw_rate(tau):
    x0, y0, h0, v0, w0, steps = 3.0, -2.0, 2.9, 9.0, 0.45, 90

    def rhs(t, s):
        w = w0 if math.isinf(tau) else w0 * math.exp(-t / tau)
        return [v0 * math.cos(s[2]), v0 * math.sin(s[2]), w]

    t = DT_S * np.arange(1, steps + 1)
    ref = solve_ivp(rhs, (0.0, t[-1]), [x0, y0, h0], t_eval=t, rtol=1e-11, atol=1e-11).y.T
    got = turn_rate_forecast(x0, y0, h0, v0, w0, steps, DT_S, tau)
    assert got.shape == (steps, 4) and np.all(got[:, 3] == v0)
    assert np.abs(got[:, 2] - ref[:, 2]).max() < 1e-9                   # the heading is in closed form
    assert np.hypot(*(got[:, :2] - ref[:, :2]).T).max() < 5e-3          # midpoint rule, 6 s, 54 m of arc
    straight = turn_rate_forecast(x0, y0, h0, v0, w0, steps, DT_S, 0.0)  # tau 0: constant velocity
    assert np.allclose(straight[:, :2], np.stack([x0 + v0 * np.cos(h0) * t, y0 + v0 * np.sin(h0) * t], -1))
    assert np.hypot(*(straight[-1, :2] - ref[-1, :2])) > 5.0           # the check can tell them apart


def test_yaw_rate_wraps_across_pi():
    assert yaw_rate(math.pi - 0.01, -math.pi + 0.02, DT_S) == pytest.approx(0.03 / DT_S)
    assert yaw_rate(0.5, 0.4, DT_S) == pytest.approx(-0.1 / DT_S)


def _turning_agent_request(forecast: str | None) -> dict:
    body = json.loads(EXAMPLE.read_text())
    r, w, v = 30.0, 0.25, 7.5                                  # on a circle: yaw rate w = v / r
    k = np.arange(-10, 1) * DT_S
    ang = w * k
    ex, ey = body["ego"]["history"]["x"][-1], body["ego"]["history"]["y"][-1]
    body["agents"] = [{"id": 1, "type": "vehicle", "length_m": 4.5, "width_m": 2.0, "history": {
        "x": (ex + 40 + r * np.sin(ang)).tolist(), "y": (ey + r * (1 - np.cos(ang))).tolist(),
        "heading": ang.tolist(), "speed_mps": [v] * len(k)}}]
    if forecast is not None:
        body["options"]["agent_forecast"] = forecast
    return body


def test_the_service_extrapolates_as_asked_and_holds_constant_velocity_by_default():
    from service.api.schemas import PlanRequest
    from service.planning.scene import agent_futures

    horizon = 90
    default, _ = agent_futures(PlanRequest.model_validate(_turning_agent_request(None)), horizon)
    turning, valid = agent_futures(PlanRequest.model_validate(_turning_agent_request("turn_rate")), horizon)
    h = _turning_agent_request(None)["agents"][0]["history"]
    x, y, hd, v = h["x"][-1], h["y"][-1], h["heading"][-1], h["speed_mps"][-1]
    t = DT_S * np.arange(1, horizon + 1)
    assert np.allclose(default[0, :, 0], x + v * np.cos(hd) * t) and np.all(default[0, :, 2] == hd)
    w0 = (h["heading"][-1] - h["heading"][-2]) / DT_S
    assert w0 == pytest.approx(0.25, rel=1e-9)
    assert np.allclose(turning[0], turn_rate_forecast(x, y, hd, v, w0, horizon, DT_S)) and valid.all()
    assert turning[0, -1, 2] - hd == pytest.approx(0.25 * TURN_DECAY_S * (1 - math.exp(-6.0 / TURN_DECAY_S)))
    with pytest.raises(ValueError, match="agent_forecast"):
        PlanRequest.model_validate(_turning_agent_request("ballistic"))
