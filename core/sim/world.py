"""The closed-loop simulator: one ``step`` advances every agent by DT_S under its controller.

Controllers (per agent):
* SCRIPTED: the scripted driver (``core.sim.driver``) along a reference path: IDM car-following against
  anything on its path, stops for red/yellow lights at stop lines and for stop signs, yields at conflicts
  with crossing or merging traffic by time-to-conflict priority, curve speeds from lateral acceleration.
  It tracks its path exactly (the path is a smoothed route polyline), so its demonstrations are clean.
* LOG: plays back a given trajectory (log playback for other agents in evaluation).
* EXTERNAL: the caller sets the next state (a learned policy, later issues) via ``set_external``.

State arrays are ``(A,)``; the history of every step is kept for ``trajectories()``.
"""

from __future__ import annotations

import bisect
from dataclasses import dataclass

import numpy as np

from core.geometry import box_corners
from core.scene import DT_S, LIGHT_GREEN, LIGHT_RED, LIGHT_UNKNOWN, LIGHT_YELLOW, AgentTrajectories
from core.sim import kernels
from core.sim.driver import MAX_BRAKE_MPS2, DriverParams, idm_accel
from core.sim.lights import LightSchedule
from core.sim.packed import PackedPaths
from core.sim.paths import AgentPath

SCRIPTED, LOG, EXTERNAL = 0, 1, 2
WINDOW_M = 60.0
WINDOW_STEP_M = 1.0
CORRIDOR_MARGIN_M = 0.3       # lateral clearance on top of half widths that counts as "in my way"
CONFLICT_MARGIN_M = 0.4
CONFLICT_HORIZON_S = 6.0
YIELD_BUFFER_M = 1.5
STOP_SIGN_WAIT_S = 1.0
DEADLOCK_WAIT_S = 12.0


@dataclass
class AgentState:
    x: np.ndarray
    y: np.ndarray
    heading: np.ndarray
    speed: np.ndarray
    length: np.ndarray
    width: np.ndarray
    valid: np.ndarray


class Simulator:
    def __init__(self, state: AgentState, controller: np.ndarray, paths: list[AgentPath | None],
                 params: DriverParams, lights: LightSchedule, speed_limits: list[np.ndarray | None],
                 logs: AgentTrajectories | None = None, t0_step: int = 0, log_arc: np.ndarray | None = None):
        self.state = state
        self.controller = np.asarray(controller)
        self.paths = paths
        self.params = params
        self.lights = lights
        self.speed_limits = speed_limits          # per scripted agent: (M,) m/s at each path point
        self.logs = logs
        # (A, steps of logs) arc length of each LOG agent along its path in ``paths`` (NaN: no path): others
        # then see it where it really goes (a log follows its route), not at constant velocity
        self.log_arc = log_arc
        self.t = t0_step
        n = len(controller)
        self.s = np.zeros(n)                      # arc length along own path (scripted agents)
        self.wait_s = np.zeros(n)
        self.stop_sign_cleared = np.full(n, -np.inf)
        self.stopping_for = np.full(n, np.nan)    # arc of the light stop line we decided to stop for
        self.yielded = np.zeros((n, n), dtype=bool)  # yielded[i, j]: i yielded to j last step
        self.history: list[AgentState] = [self._copy_state()]
        # all paths in flat arrays: the per-step path reads are one numpy call for all agents (core.sim.packed)
        self._packed = PackedPaths(paths, speed_limits)
        self._stops: list[list[float]] = [[] if p is None else p.stops.tolist() for p in paths]  # sorted arcs
        self.light_history: list[np.ndarray] = [lights.states(self.t * DT_S)]
        self._external: AgentState | None = None

    # ------------------------------------------------------------------ public
    @property
    def num_agents(self) -> int:
        return len(self.controller)

    def set_external(self, x, y, heading, speed) -> None:
        """Next state for the EXTERNAL agents (arrays over all agents; only those rows are used)."""
        self._external = AgentState(np.asarray(x, float), np.asarray(y, float), np.asarray(heading, float),
                                    np.asarray(speed, float), self.state.length, self.state.width, self.state.valid)

    def step(self) -> None:
        st = self.state
        scripted = np.flatnonzero((self.controller == SCRIPTED) & st.valid)
        if len(scripted):
            accel = self._scripted_accel(scripted)
            v = st.speed[scripted]
            ds = np.maximum(0.0, v * DT_S + 0.5 * accel * DT_S**2)
            st.speed[scripted] = np.maximum(0.0, v + accel * DT_S)
            length = self._packed.length[scripted]
            s = np.minimum(self.s[scripted] + ds, length)
            self.s[scripted] = s
            xy, h = self._packed.at(scripted, s[:, None])
            st.x[scripted], st.y[scripted], st.heading[scripted] = xy[:, 0, 0], xy[:, 0, 1], h[:, 0]
            st.speed[scripted[s >= length]] = 0.0
            self.wait_s[scripted] = np.where(st.speed[scripted] < 0.1, self.wait_s[scripted] + DT_S, 0.0)
        self.t += 1
        log_rows = np.flatnonzero(self.controller == LOG)
        if len(log_rows):
            if self.logs is None or self.t >= self.logs.num_steps:
                raise ValueError(f"log playback has no step {self.t}")
            for f in ("x", "y", "heading", "speed", "valid"):
                getattr(st, f)[log_rows] = getattr(self.logs, f)[log_rows, self.t]
        ext = np.flatnonzero(self.controller == EXTERNAL)
        if len(ext):
            if self._external is None:
                raise ValueError("EXTERNAL agents need set_external() before each step")
            for f in ("x", "y", "heading", "speed"):
                getattr(st, f)[ext] = getattr(self._external, f)[ext]
            self._external = None
        self.history.append(self._copy_state())
        self.light_history.append(self.lights.states(self.t * DT_S))

    def run(self, num_steps: int) -> None:
        for _ in range(num_steps):
            self.step()

    def trajectories(self) -> AgentTrajectories:
        """(A, steps so far) of everything simulated, the initial state included."""
        def stack(f):
            return np.stack([getattr(h, f) for h in self.history], axis=1)

        return AgentTrajectories(x=stack("x"), y=stack("y"), heading=stack("heading"), speed=stack("speed"),
                                 length=stack("length"), width=stack("width"), valid=stack("valid"))

    def light_states(self) -> np.ndarray:
        """(L, steps so far) int8."""
        return np.stack(self.light_history, axis=1)

    # ------------------------------------------------------------------ scripted driver
    def _copy_state(self) -> AgentState:
        s = self.state
        return AgentState(s.x.copy(), s.y.copy(), s.heading.copy(), s.speed.copy(), s.length.copy(),
                          s.width.copy(), s.valid.copy())

    def _windows(self, rows: np.ndarray):
        """Path points ahead of each agent: xy (R, W, 2), arc from the agent's centre (R, W), heading."""
        st = self.state
        offsets = np.arange(0.0, WINDOW_M + 1e-9, WINDOW_STEP_M)
        xy = np.empty((len(rows), len(offsets), 2))
        hd = np.empty((len(rows), len(offsets)))
        arc = np.empty((len(rows), len(offsets)))
        ctrl = self.controller[rows]
        has_path = np.isfinite(self._packed.length[rows])
        s_now = self.s[rows].copy()
        log = (ctrl == LOG) & has_path
        if log.any():
            s_now[log] = self.log_arc[rows[log], self.t] if self.log_arc is not None else np.nan
        # scripted agents and logs read off their own path follow it; the others are extrapolated
        on_path = ((ctrl == SCRIPTED) & has_path) | (log & np.isfinite(s_now))
        k = np.flatnonzero(on_path)
        if len(k):
            s = s_now[k][:, None] + offsets
            xy[k], hd[k] = self._packed.at(rows[k], s)
            arc[k] = np.where(s <= self._packed.length[rows[k]][:, None], offsets, np.inf)  # past the end: nothing
        k = np.flatnonzero(~on_path)
        if len(k):  # constant-velocity extrapolation for agents we cannot read the mind of
            i = rows[k]
            reach = np.maximum(st.speed[i] * CONFLICT_HORIZON_S, 1.0)
            d = np.stack([np.cos(st.heading[i]), np.sin(st.heading[i])], -1)
            along = np.minimum(offsets, reach[:, None])[..., None] * d[:, None]
            xy[k] = np.stack([st.x[i], st.y[i]], -1)[:, None] + along
            hd[k] = st.heading[i][:, None]
            arc[k] = np.where(offsets <= reach[:, None], offsets, np.inf)
        return xy, arc, hd

    def _scripted_accel(self, rows: np.ndarray) -> np.ndarray:
        st = self.state
        p = self.params.rows(rows)
        v = st.speed[rows]
        half_len = st.length[rows] / 2
        others = np.flatnonzero(st.valid)
        all_win, all_arc, all_h = self._windows(others)              # (O, W, 2), (O, W)
        row_pos = np.searchsorted(others, rows)                      # rows are valid, so they are in others
        win, arc, win_h = all_win[row_pos], all_arc[row_pos], all_h[row_pos]
        pk = self._packed

        # Desired speed: speed limit at the agent, capped by curves ahead (reachable with comfortable braking).
        v0 = kernels.desired_speed(pk.s, pk.curvature, pk.limit, pk.start[rows], pk.end[rows], self.s[rows], arc,
                                   half_len, p.lat_accel_mps2, p.decel_mps2, p.speed_factor)

        # 1. Anything on my path: corners and centre of every other valid box within my corridor.
        boxes = np.stack([st.x[others], st.y[others], st.length[others], st.width[others], st.heading[others]], -1)
        pts = np.concatenate([box_corners(boxes), boxes[:, None, :2]], axis=1)        # (O, 5, 2)
        lo, hi = kernels.bbox(win, np.isfinite(arc))                                   # (R, 2)
        reach = st.width[rows] / 2 + CORRIDOR_MARGIN_M
        lead_gap, lead_at = kernels.corridor_leads(win, arc, pts, lo, hi, reach, half_len, rows, others,
                                                   WINDOW_STEP_M)                     # (R, O)
        on_path = lead_at >= 0
        gaps = [np.full(len(rows), np.inf)]
        obstacle_v = [np.zeros(len(rows))]
        if lead_gap.size:
            r_all = np.arange(len(rows))
            j = np.argmin(lead_gap, axis=1)
            gaps.append(lead_gap[r_all, j])
            # the leader's speed along my path where it sits on it (0 where nobody does)
            got = on_path[r_all, j]
            h_at = win_h[r_all, np.maximum(lead_at[r_all, j], 0)]
            o = others[j]
            lv = np.maximum(st.speed[o] * np.cos(st.heading[o] - h_at), 0.0)
            obstacle_v.append(np.where(got, lv, 0.0))

        # 2. Lights and stop signs on my path; 3. the end of my route.
        light_states = self.light_history[-1]          # lights.states(self.t * DT_S), kept by step()
        s_rows = self.s[rows]
        fronts = s_rows + half_len
        stop_gap = self._packed.length[rows] - s_rows - half_len + p.min_gap_m
        for k, i in enumerate(rows):
            # only the agents with a stop line ahead go through the Python loop below
            first = bisect.bisect_right(self._stops[i], fronts[k] - 0.5)
            if first == len(self._stops[i]):
                continue
            path = self.paths[i]
            assert path is not None
            front = fronts[k]
            for q in range(first, min(first + 3, len(self._stops[i]))):
                gap = path.stops[q] - front - 0.5
                light = path.stop_light[q]
                if light >= 0:
                    row = self.lights.row(light)
                    state = light_states[row] if row >= 0 else LIGHT_UNKNOWN
                    if state == LIGHT_GREEN or state == LIGHT_UNKNOWN:
                        if self.stopping_for[i] == path.stops[q]:
                            self.stopping_for[i] = np.nan
                        continue
                    committed = self.stopping_for[i] == path.stops[q]
                    need = v[k] ** 2 / (2 * max(gap, 0.1))
                    limit = p.yellow_decel_mps2[k] if state == LIGHT_YELLOW else max(p.yellow_decel_mps2[k], 5.0)
                    if committed or (gap > 0 and need <= limit) or (state == LIGHT_RED and gap > -0.5 and v[k] < 1.0):
                        self.stopping_for[i] = path.stops[q]
                        # IDM halts min_gap short of an obstacle: put the virtual one that far past the line
                        stop_gap[k] = min(stop_gap[k], max(gap, 0.0) + p.min_gap_m[k])
                        break
                else:  # stop sign: stop at the line, wait, then go (yielding is left to the conflict rule)
                    if self.stop_sign_cleared[i] >= path.stops[q]:
                        continue
                    if gap < 2.0 and v[k] < 0.3 and self.wait_s[i] >= STOP_SIGN_WAIT_S:
                        self.stop_sign_cleared[i] = path.stops[q]
                        continue
                    stop_gap[k] = min(stop_gap[k], max(gap, 0.0) + p.min_gap_m[k])
                    break
        gaps.append(stop_gap)
        obstacle_v.append(np.zeros(len(rows)))

        # 4. Conflicts with crossing or merging traffic: whoever reaches the shared spot later yields.
        yield_gap = self._yield_gaps(rows, row_pos, others, all_win, all_arc, on_path)
        gaps.append(yield_gap)
        obstacle_v.append(np.zeros(len(rows)))

        # the most cautious IDM acceleration over every constraint, all in one call
        acc = idm_accel(v, v0, np.stack(gaps), v - np.stack(obstacle_v), p).min(axis=0)
        return np.clip(acc, -MAX_BRAKE_MPS2, p.accel_mps2)

    def _yield_gaps(self, rows, row_pos, others, all_win, all_arc, on_path) -> np.ndarray:
        """Gap to the spot where my path first meets the path of someone who has priority over me.

        Priority: the earlier time to the shared spot (hysteresis: a decision holds while the conflict
        lasts). Pairs where one is already on the other's path are car-following, not conflicts. Paths
        are cut at each agent's reach in CONFLICT_HORIZON_S, so a car waiting at a red light (its path
        ends at its stop line) claims nothing beyond it.
        """
        st = self.state
        n = self.num_agents
        step = 2
        win = np.ascontiguousarray(all_win[:, ::step])                  # (O, V, 2)
        arc = np.ascontiguousarray(all_arc[:, ::step])
        reach = np.maximum(st.speed[others] * CONFLICT_HORIZON_S, 8.0) + st.length[others]
        ok = np.isfinite(arc) & (arc <= reach[:, None])                  # (O, V)
        thr = (st.width[others][:, None] + st.width[others][None, :]) / 2 + CONFLICT_MARGIN_M  # (O, O)
        lo, hi = kernels.bbox(win, ok)
        has = (lo[:, None] <= hi[None] + thr[..., None]).all(-1) & (hi[:, None] >= lo[None] - thr[..., None]).all(-1)
        np.fill_diagonal(has, False)
        # only the scripted rows decide (log and external agents do what they do): their decisions alone
        # are computed and remembered, so a log agent's notional "yield" never lets anyone ignore it
        deciding = np.zeros(len(others), dtype=bool)
        deciding[row_pos] = True
        has &= deciding[:, None]
        # car-following pairs: j on my path or me on j's path (rows of on_path are the scripted agents)
        follow = np.zeros_like(has)
        follow[row_pos] |= on_path
        follow[:, row_pos] |= on_path.T
        has &= ~follow
        d_i, d_j = kernels.conflicts(win, arc, ok, thr, has)
        has &= np.isfinite(d_i)
        v = np.maximum(st.speed[others], 1.0)
        t_i, t_j = d_i / v[:, None], d_j / v[None, :]
        ids = others
        with np.errstate(invalid="ignore"):    # inf - inf where there is no conflict; masked by `has`
            later = (t_i > t_j + 0.1) | ((np.abs(t_i - t_j) <= 0.1) & (ids[:, None] > ids[None, :]))
        prev = self.yielded[np.ix_(others, others)]
        i_yields = np.where(prev.T, False, np.where(prev, True, later)) & has
        stuck = (self.wait_s[others] > DEADLOCK_WAIT_S)[:, None] & (st.speed[others] < 0.1)[None, :] & \
            (self.wait_s[others] > 1.0)[None, :]
        i_yields = np.where(i_yields & stuck, ids[:, None] > ids[None, :], i_yields)
        with np.errstate(invalid="ignore"):
            gap = d_i - st.length[others][:, None] / 2 - st.width[others][None, :] / 2 - YIELD_BUFFER_M
        gap = np.where(i_yields, np.maximum(gap, 0.0), np.inf).min(axis=1)
        new_yield = np.zeros((n, n), dtype=bool)
        new_yield[np.ix_(others, others)] = i_yields
        self.yielded = new_yield
        return gap[row_pos]

