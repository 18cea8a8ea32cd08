"""The scripted world's per-agent code as it was before it was vectorised (``core.sim.world`` at a0b99f8):
the reference that ``tests/test_sim_vectorised.py`` holds the vectorised ``Simulator`` to, bit for bit.
Only the algorithm is frozen here; constants and helpers come from ``core.sim.world``."""

from __future__ import annotations

import warnings

import numpy as np

from core.geometry import box_corners
from core.scene import DT_S, LIGHT_GREEN, LIGHT_RED, LIGHT_UNKNOWN, LIGHT_YELLOW, AgentTrajectories
from core.sim.driver import MAX_BRAKE_MPS2, DriverParams, idm_accel
from core.sim.lights import LightSchedule
from core.sim.paths import AgentPath
from core.sim.world import (
    CONFLICT_HORIZON_S,
    CONFLICT_MARGIN_M,
    CORRIDOR_MARGIN_M,
    DEADLOCK_WAIT_S,
    EXTERNAL,
    LOG,
    SCRIPTED,
    STOP_SIGN_WAIT_S,
    WINDOW_M,
    WINDOW_STEP_M,
    YIELD_BUFFER_M,
    AgentState,
)


class ReferenceSimulator:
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
            for k, i in enumerate(scripted):
                path = self.paths[i]
                assert path is not None
                self.s[i] = min(self.s[i] + ds[k], path.length_m)
                xy, h = path.at(self.s[i])
                st.x[i], st.y[i], st.heading[i] = xy[0, 0], xy[0, 1], h[0]
                if self.s[i] >= path.length_m:
                    st.speed[i] = 0.0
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
        for k, i in enumerate(rows):
            path, s_now = self.paths[i], self.s[i]
            if self.controller[i] == LOG and path is not None:
                s_now = self.log_arc[i, self.t] if self.log_arc is not None else np.nan
                path = path if np.isfinite(s_now) else None
            elif self.controller[i] != SCRIPTED:
                path = None
            if path is not None:
                s = s_now + offsets
                xy[k], hd[k] = path.at(s)
                arc[k] = np.where(s <= path.length_m, offsets, np.inf)   # past the end: nothing
            else:  # constant-velocity extrapolation for agents we cannot read the mind of
                reach = max(st.speed[i] * CONFLICT_HORIZON_S, 1.0)
                d = np.array([np.cos(st.heading[i]), np.sin(st.heading[i])])
                xy[k] = np.array([st.x[i], st.y[i]]) + np.minimum(offsets, reach)[:, None] * d
                hd[k] = st.heading[i]
                arc[k] = np.where(offsets <= reach, offsets, np.inf)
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

        # Desired speed: speed limit at the agent, capped by curves ahead (reachable with comfortable braking).
        v0 = np.empty(len(rows))
        for k, i in enumerate(rows):
            path = self.paths[i]
            assert path is not None
            lim = self.speed_limits[i]
            assert lim is not None
            idx = np.clip(np.searchsorted(path.s, self.s[i] + arc[k][np.isfinite(arc[k])]), 0, len(path.s) - 1)
            v_curve = np.sqrt(p.lat_accel_mps2[k] / np.maximum(path.curvature[idx], 1e-4))
            d = arc[k][np.isfinite(arc[k])]
            v_allowed = np.sqrt(v_curve**2 + 2 * p.decel_mps2[k] * np.maximum(d - half_len[k], 0.0))
            v0[k] = min(p.speed_factor[k] * lim[idx[0]], float(v_allowed.min()))

        gaps = [np.full(len(rows), np.inf)]
        obstacle_v = [np.zeros(len(rows))]

        # 1. Anything on my path: corners and centre of every other valid box within my corridor.
        boxes = np.stack([st.x[others], st.y[others], st.length[others], st.width[others], st.heading[others]], -1)
        pts = np.concatenate([box_corners(boxes), boxes[:, None, :2]], axis=1)        # (O, 5, 2)
        lo, hi = _bbox(win, np.isfinite(arc))                                          # (R, 2)
        reach = st.width[rows] / 2 + CORRIDOR_MARGIN_M
        near = (pts.min(1)[None] <= hi[:, None] + reach[:, None, None]).all(-1) & \
            (pts.max(1)[None] >= lo[:, None] - reach[:, None, None]).all(-1)         # (R, O)
        near &= others[None, :] != rows[:, None]
        lead_gap = np.full(near.shape, np.inf)
        lead_v = np.zeros(near.shape)
        on_path = np.zeros(near.shape, dtype=bool)
        ri, oi = np.nonzero(near)
        if len(ri):
            diff = win[ri][:, :, None, :] - pts[oi][:, None, :, :]                      # (P, W, 5, 2)
            d2 = np.einsum("pwkc,pwkc->pwk", diff, diff)
            hit = (d2 < (reach[ri] ** 2)[:, None, None]).any(-1) & np.isfinite(arc[ri]) & (arc[ri] > 0)  # (P, W)
            got = hit.any(1)
            first = np.argmax(hit, axis=1)
            gap = np.maximum(arc[ri, first] - half_len[ri] - WINDOW_STEP_M / 2, 0.0)
            h_at = win_h[ri, first]
            lv = np.maximum(st.speed[others][oi] * np.cos(st.heading[others][oi] - h_at), 0.0)
            lead_gap[ri[got], oi[got]] = gap[got]
            lead_v[ri[got], oi[got]] = lv[got]
            on_path[ri[got], oi[got]] = True
        if lead_gap.size:
            j = np.argmin(lead_gap, axis=1)
            gaps.append(lead_gap[np.arange(len(rows)), j])
            obstacle_v.append(lead_v[np.arange(len(rows)), j])

        # 2. Lights and stop signs on my path; 3. the end of my route.
        light_states = self.lights.states(self.t * DT_S)
        stop_gap = np.full(len(rows), np.inf)
        for k, i in enumerate(rows):
            path = self.paths[i]
            assert path is not None
            front = self.s[i] + half_len[k]
            stop_gap[k] = path.length_m - self.s[i] - half_len[k] + p.min_gap_m[k]
            ahead = np.flatnonzero(path.stops > front - 0.5)
            for q in ahead[:3]:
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

        acc = np.full(len(rows), np.inf)
        for g, ov in zip(gaps, obstacle_v, strict=True):
            acc = np.minimum(acc, idm_accel(v, v0, g, v - ov, p))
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
        win = all_win[:, ::step]                                          # (O, V, 2)
        arc = all_arc[:, ::step]
        reach = np.maximum(st.speed[others] * CONFLICT_HORIZON_S, 8.0) + st.length[others]
        ok = np.isfinite(arc) & (arc <= reach[:, None])                  # (O, V)
        thr = (st.width[others][:, None] + st.width[others][None, :]) / 2 + CONFLICT_MARGIN_M  # (O, O)
        lo, hi = _bbox(win, ok)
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
        d_i = np.full(has.shape, np.inf)
        d_j = np.full(has.shape, np.inf)
        pi, pj = np.nonzero(has)
        if len(pi):
            diff = win[pi][:, :, None, :] - win[pj][:, None, :, :]                    # (P, V, V, 2)
            d2 = np.einsum("pabc,pabc->pab", diff, diff)
            close = (d2 < (thr[pi, pj] ** 2)[:, None, None]) & ok[pi][:, :, None] & ok[pj][:, None, :]
            mine_hit, theirs_hit = close.any(2), close.any(1)                         # (P, V)
            got = mine_hit.any(1)
            d_i[pi[got], pj[got]] = arc[pi[got], np.argmax(mine_hit[got], 1)]
            d_j[pi[got], pj[got]] = arc[pj[got], np.argmax(theirs_hit[got], 1)]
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


def _bbox(points: np.ndarray, ok: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-row bounding box (R, 2) lo/hi of points (R, W, 2) where ok (R, W); empty rows get an empty box."""
    big = np.where(ok[..., None], points, np.nan)
    with np.errstate(invalid="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        lo, hi = np.nanmin(big, axis=1), np.nanmax(big, axis=1)
    return np.nan_to_num(lo, nan=np.inf), np.nan_to_num(hi, nan=-np.inf)
