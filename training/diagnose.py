"""``planner diagnose``: why a trained policy fails in closed loop, as a standing instrument.

Measured on held-out segments (default: the validation split; other agents on log playback):

* **open-loop probes** at the current step (teacher-forced over the history):
  - gain on the previous action: d(predicted action) / d(previous action) per dimension (dx, dheading),
    finite differences on the motion that led into the current pose; a copycat repeats it (gain ~1)
    whatever the scene says;
  - steering response: the predicted dheading (mode) after shifting the whole AV history 0.5 m to the
    left (+y of the scene frame) minus before; a lane keeper steers back (negative, ~1e-3 rad/step);
  - error of the mode action vs "repeat the previous expert action" over the teacher-forced future;
  - mixture statistics: mean weight of the top component, and the mass on components whose mean
    dheading is more than 0.01 rad from the top component's ("junk" the sampler can pick).
* **closed-loop timeline** (sampled actions as in evaluation, and mode actions): the share of segments
  that have failed (off-road / collision / route / any) by 1, 2, 3, 4, 6 and 9 s, the median distance to
  the logged path then, success and the route progress ratio; and each segment's first collision judged
  (``core.planning.verify.collision_fault``, nuPlan's at-fault rules): caused by the AV or not (a follower
  ran into it), and whether the AV was then behind or ahead of its logged position (more than 2 m along the
  logged heading): a slow AV rear-ended by log playback is a speed failure, not a steering one.
* **recovery test**: the history shifted 0.5 m and 1.0 m sideways (both sides), on straight and on curved
  segments (logged heading change over the first 3 s below 0.05 rad / above 0.2 rad); the share that is
  back within 0.2 m of the logged path at 3 s (a drifting policy that merely crosses the path does not count).
"""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from core.data.reader import DatasetReader
from core.data.test_sets import select
from core.evaluation import _map_context
from core.metrics import evaluate_checks
from core.metrics.closed_loop import SegmentChecks, segment_checks
from core.planning.verify import collision_fault, speeds_from_boxes
from core.scene import DT_S
from training.augment import perturbed_pose
from training.batch import SceneBatch, SceneExample, collate
from training.closed_loop import HORIZON, LearnedPolicy, _with_av_future
from training.data import SegmentExamples
from training.gmm import draw_noise
from training.inputs import AVTrack
from training.losses import policy_rollout

TIMES_S = (1, 2, 3, 4, 6, 9)
JUNK_DHEADING_RAD = 0.01
RECOVERY_OFFSETS_M = (0.5, 1.0)
RECOVERY_WITHIN_S, RECOVERY_TOL_M = 3.0, 0.2


def _last_gmm(policy, batch: SceneBatch, track: AVTrack):
    cache = policy.encode_static(batch.static)
    dyn = policy.encode_dynamic(cache, batch.steps.steps(0, batch.history))
    gmm = policy.teacher_forced(cache, dyn, track)
    return type(gmm)(gmm.logits[:, -1], gmm.means[:, -1], gmm.log_scales[:, -1])


def open_loop_probes(policy, batch: SceneBatch) -> dict[str, float]:
    hist = batch.history_track
    base = _last_gmm(policy, batch, hist).mode_of_best_component()

    def shifted(dmotion=None, dy=0.0) -> torch.Tensor:
        motion, pose = hist.motion.clone(), hist.pose.clone()
        if dmotion is not None:
            motion[:, -1] += torch.tensor(dmotion, dtype=motion.dtype)
        pose[..., 1] += dy
        return _last_gmm(policy, batch, AVTrack(pose, motion, hist.valid, hist.size)).mode_of_best_component()

    gain_dx = ((shifted([0.05, 0.0, 0.0]) - base)[:, 0] / 0.05).mean()
    gain_dh = ((shifted([0.0, 0.0, 0.005]) - base)[:, 2] / 0.005).mean()
    left = (shifted(dy=0.5) - base)[:, 2]
    right = (shifted(dy=-0.5) - base)[:, 2]

    # teacher-forced future: mode vs repeat-last-action, and the mixture's weights
    s = batch.expert.pose.shape[1]
    cache = policy.encode_static(batch.static)
    dyn = policy.encode_dynamic(cache, batch.steps.steps(0, s - 1))
    gmm = policy.teacher_forced(cache, dyn, batch.expert.steps(0, s - 1))
    c = batch.current
    target = batch.expert_actions[:, c:]
    mode = gmm.mode_of_best_component()[:, c:]
    repeat = batch.expert_actions[:, c - 1:-1]
    err_model, err_repeat = (mode - target).abs(), (repeat - target).abs()
    w = torch.softmax(gmm.logits[:, c:], -1)
    top = w.argmax(-1, keepdim=True)
    top_dh = torch.gather(gmm.means[:, c:, :, 2], -1, top)
    junk = ((gmm.means[:, c:, :, 2] - top_dh).abs() > JUNK_DHEADING_RAD).to(w.dtype)
    return {
        "gain_prev_dx": float(gain_dx), "gain_prev_dheading": float(gain_dh),
        "steer_response_left_0p5m_rad_per_step": float(left.mean()),
        "steer_response_right_0p5m_rad_per_step": float(right.mean()),
        "steer_response_abs_rad_per_step": float(0.5 * (left - right).mean()),
        "mode_error_dx_m": float(err_model[..., 0].mean()), "repeat_error_dx_m": float(err_repeat[..., 0].mean()),
        "mode_error_dheading_rad": float(err_model[..., 2].mean()),
        "repeat_error_dheading_rad": float(err_repeat[..., 2].mean()),
        "mode_vs_repeat_dx": float(err_model[..., 0].mean() / err_repeat[..., 0].mean().clamp(min=1e-12)),
        "mode_vs_repeat_dheading": float(err_model[..., 2].mean() / err_repeat[..., 2].mean().clamp(min=1e-12)),
        "top_component_weight": float(w.max(-1).values.mean()),
        "junk_component_mass": float((w * junk).sum(-1).mean()),
    }


def _path_distance(xy: np.ndarray, path: np.ndarray) -> np.ndarray:
    """Distance of each point (T, 2) to the polyline ``path`` (P, 2)."""
    a, b = path[:-1], path[1:]
    ab = b - a
    ab2 = np.maximum((ab * ab).sum(-1), 1e-12)
    t = np.clip(((xy[:, None] - a[None]) * ab[None]).sum(-1) / ab2, 0.0, 1.0)
    proj = a[None] + t[..., None] * ab[None]
    return np.linalg.norm(xy[:, None] - proj, axis=-1).min(axis=1)


def _rollout_poses(policy, batch: SceneBatch, steps: int, mode: bool, seed: int) -> np.ndarray:
    noise = draw_noise((len(batch.segment_ids), 1, steps), policy.cfg.num_components,
                       torch.Generator().manual_seed(seed))
    with torch.no_grad():
        return policy_rollout(policy, batch, noise, mode=mode).poses[:, 0].double().numpy()


LAG_M = 2.0
GAP_MPS = 2.0


def first_collision(checks: SegmentChecks, other_ids: np.ndarray | None = None,
                    packed_ids: np.ndarray | None = None) -> dict[str, Any] | None:
    """The first collision of a rollout: its step, whether the AV caused it, the AV's lag behind its
    logged position along the logged heading then (m; negative: ahead) and how much faster the log drove
    then (m/s; negative: the AV was faster); with the ids of ``checks``'s other agents and of the agents the
    policy was given (``PackedFeatures.agent_ids``), whether the one it hit was among them."""
    hit = checks.collision_agents[None]                                   # (1, A, T)
    if not hit.any():
        return None
    ego = checks.ego_boxes[None]
    first, fault = collision_fault(hit, ego, speeds_from_boxes(ego, np.ones(ego.shape[:2], bool)),
                                   checks.other_boxes, speeds_from_boxes(checks.other_boxes, checks.other_valid))
    f = np.where(first[0] >= 0, first[0], np.iinfo(np.int64).max)
    agent = int(np.argmin(f))
    step = int(first[0, agent])
    log = checks.logged_ego_boxes[step]
    lag = float(np.dot(log[:2] - checks.ego_boxes[step, :2], [np.cos(log[4]), np.sin(log[4])]))
    logged = checks.logged_ego_boxes[None]
    log_speed = speeds_from_boxes(logged, np.ones(logged.shape[:2], bool))[0, step]
    av_speed = speeds_from_boxes(ego, np.ones(ego.shape[:2], bool))[0, step]
    out = {"step": step, "at_fault": bool(fault[0, agent]), "lag_m": lag, "speed_gap_mps": float(log_speed - av_speed)}
    if other_ids is not None and packed_ids is not None:
        out["packed"] = int(other_ids[agent]) in set(packed_ids.tolist())
    return out


def _collision_breakdown(found: list[dict[str, Any] | None]) -> dict[str, float]:
    n = max(len(found), 1)
    hits = [c for c in found if c is not None]

    def pct(cond) -> float:
        return round(100.0 * sum(1 for c in hits if cond(c)) / n, 2)

    return {"any_pct": pct(lambda c: True), "at_fault_pct": pct(lambda c: c["at_fault"]),
            "not_at_fault_pct": pct(lambda c: not c["at_fault"]),
            "not_at_fault_behind_log_pct": pct(lambda c: not c["at_fault"] and c["lag_m"] > LAG_M),
            "at_fault_ahead_of_log_pct": pct(lambda c: c["at_fault"] and c["lag_m"] < -LAG_M),
            # the speed behind the position error: too slow (did not start or speed up with the log) when
            # hit, too fast (did not slow down with the log) when it hit something
            "not_at_fault_slower_than_log_pct": pct(lambda c: not c["at_fault"] and c["speed_gap_mps"] > GAP_MPS),
            "at_fault_faster_than_log_pct": pct(lambda c: c["at_fault"] and c["speed_gap_mps"] < -GAP_MPS),
            # a car the policy never saw (not among the packed agents): the context ran out
            "at_fault_unseen_pct": pct(lambda c: c["at_fault"] and not c.get("packed", True))}


def closed_loop_timeline(policy, reader: DatasetReader, cases, examples: list[SceneExample], mode: bool,
                         seed: int) -> dict[str, Any]:
    first_fail: dict[str, list[float]] = {k: [] for k in ("offroad", "collision", "route_failure", "any")}
    dist: list[np.ndarray] = []
    rows, collided = [], []
    for k in range(0, len(examples), 32):
        chunk = examples[k:k + 32]
        poses = _rollout_poses(policy, collate(chunk), HORIZON, mode, seed + k)
        for case, ex, p in zip(cases[k:k + 32], chunk, poses, strict=True):
            seg = reader[case.index]
            graph, index = _map_context(seg.map_id)
            rolled = _with_av_future(seg, ex.packed.frame, p)
            checks = segment_checks(rolled, seg, graph, index, route=seg.logged_route)
            rows.append(evaluate_checks(checks, ["success", "route_progress_ratio"]))
            others = np.delete(seg.agent_ids, seg.ego_index)          # checks' other agents, in order
            collided.append(first_collision(checks, others, ex.packed.agent_ids))
            steps = {"offroad": checks.offroad_steps, "collision": checks.collision_steps,
                     "route_failure": checks.route_failure_steps}
            steps["any"] = steps["offroad"] | steps["collision"] | steps["route_failure"]
            for name, flags in steps.items():
                hit = np.flatnonzero(flags)
                first_fail[name].append(hit[0] * DT_S if len(hit) else np.inf)
            logged = ex.av_pose[ex.history - 1:, :2]
            dist.append(_path_distance(p[:, :2], logged))
    d = np.stack(dist)
    out: dict[str, Any] = {"failed_by_s": {}, "median_path_distance_m_at_s": {}}
    for name, times in first_fail.items():
        arr = np.asarray(times)
        out["failed_by_s"][name] = {str(t): round(100.0 * float((arr <= t).mean()), 2) for t in TIMES_S}
    for t in TIMES_S:
        col = min(int(t / DT_S), d.shape[1] - 1)
        out["median_path_distance_m_at_s"][str(t)] = round(float(np.median(d[:, col])), 3)
    out["success_pct"] = round(100.0 * float(np.mean([r["success"] for r in rows])), 2)
    out["collisions"] = _collision_breakdown(collided)
    prog = np.array([r["route_progress_ratio"] for r in rows], dtype=np.float64)
    out["progress_ratio_pct"] = round(100.0 * float(np.nanmean(prog)), 2) if np.isfinite(prog).any() else None
    return out


def recovery_test(policy, examples: list[SceneExample], mode: bool, seed: int) -> dict[str, Any]:
    steps = round(RECOVERY_WITHIN_S / DT_S)
    kinds: dict[str, list[SceneExample]] = {"straight": [], "curved": []}
    for ex in examples:
        c = ex.history - 1
        turn = abs(float(ex.av_pose[min(c + steps, len(ex.av_pose) - 1), 2] - ex.av_pose[c, 2]))
        moving = float(ex.av_speed[c]) > 2.0
        if moving and turn < 0.05:
            kinds["straight"].append(ex)
        elif moving and turn > 0.2:
            kinds["curved"].append(ex)
    out: dict[str, Any] = {}
    for kind, group in kinds.items():
        for offset in RECOVERY_OFFSETS_M:
            returned, final = [], []
            for sign in (1.0, -1.0):
                shifted = [dataclasses.replace(ex, av_pose=perturbed_pose(ex.av_pose, ex.history - 1, sign * offset,
                                                                          0.0, 1.0)) for ex in group]
                for k in range(0, len(shifted), 32):
                    chunk = shifted[k:k + 32]
                    if not chunk:
                        continue
                    poses = _rollout_poses(policy, collate(chunk), steps, mode, seed + k)
                    for ex, p in zip(group[k:k + 32], poses, strict=True):
                        d = _path_distance(p[1:, :2], ex.av_pose[ex.history - 1:, :2])
                        returned.append(bool(d[-1] <= RECOVERY_TOL_M))      # back, not just crossing the path
                        final.append(float(d[-1]))
            out[f"{kind}_{offset:g}m"] = {
                "n": len(returned),
                "returned_pct": round(100.0 * float(np.mean(returned)), 2) if returned else None,
                "median_distance_at_3s_m": round(float(np.median(final)), 3) if final else None}
    return out


def context_coverage(examples: list[SceneExample]) -> dict[str, dict[str, float]]:
    """Share of segments (%) whose logged AV position at t s has a packed roadgraph point within 2 / 5 m."""
    out: dict[str, dict[str, float]] = {}
    for t in (3, 6, 9):
        near2, near5 = [], []
        for ex in examples:
            k = min(ex.history - 1 + round(t / DT_S), len(ex.av_pose) - 1)
            pts = ex.packed.roadgraph[ex.packed.roadgraph_mask, :2]
            d = float(np.hypot(*(pts - ex.av_pose[k, :2]).T).min()) if len(pts) else np.inf
            near2.append(d <= 2.0)
            near5.append(d <= 5.0)
        out[f"{t}s"] = {"within_2m_pct": round(100.0 * float(np.mean(near2)), 2),
                        "within_5m_pct": round(100.0 * float(np.mean(near5)), 2)}
    return out


def diagnose(run_dir: str | Path, data: str | Path, test_set: str = "validation", limit: int = 256,
             seed: int = 0, checkpoint: str = "best") -> dict[str, Any]:
    t0 = time.perf_counter()
    learned = LearnedPolicy(run_dir, seed=seed, checkpoint=checkpoint)
    policy = learned.policy
    reader = DatasetReader(data)
    cases = select(reader, test_set, limit=limit, seed=seed)
    source = SegmentExamples(data, HORIZON, learned.features, cache_size=0, reader=reader)
    examples = [source[c.index] for c in cases]

    def repacked(corridor_m: float) -> list[SceneExample]:
        other = SegmentExamples(data, HORIZON, dataclasses.replace(learned.features, roadgraph_corridor_m=corridor_m),
                                cache_size=0, reader=reader)
        return [other[c.index] for c in cases]
    with torch.no_grad():
        probes = [open_loop_probes(policy, collate(examples[k:k + 32])) for k in range(0, len(examples), 32)]
        sizes = [len(examples[k:k + 32]) for k in range(0, len(examples), 32)]
        open_loop = {key: round(float(np.average([p[key] for p in probes], weights=sizes)), 7) for key in probes[0]}
        report = {
            "policy": learned.name, "run": str(run_dir), "step": learned.step, "checkpoint": learned.checkpoint_file,
            "test_set": test_set, "n_segments": len(cases), "seed": seed,
            "dataset": {"root": str(reader.root), "dataset_id": reader.dataset_id},
            "open_loop": open_loop,
            "features": dataclasses.asdict(learned.features),
            "context_coverage": {"this_run": context_coverage(examples),
                                 **{name: context_coverage(repacked(corridor_m))
                                    for name, corridor_m in (("radius_only", 0.0), ("route_corridor", 20.0))}},
            "closed_loop": {"sampled": closed_loop_timeline(policy, reader, cases, examples, False, seed),
                            "mode": closed_loop_timeline(policy, reader, cases, examples, True, seed)},
            "recovery": {"sampled": recovery_test(policy, examples, False, seed),
                         "mode": recovery_test(policy, examples, True, seed)},
        }
    report["seconds"] = round(time.perf_counter() - t0, 1)
    return report


def markdown(report: dict[str, Any], command: str) -> str:
    ol = report["open_loop"]
    lines = [f"# Diagnosis of {report['policy']} (step {report['step']}, {report['checkpoint']})", "",
             f"Command: `{command}`  ",
             f"{report['n_segments']} `{report['test_set']}` segments of dataset `{report['dataset']['dataset_id']}`; "
             "other agents on log playback; expert = scripted driver on CARLA towns.", "",
             "## Open loop (teacher-forced at the current step)", "",
             "| probe | value | reading |", "|---|---:|---|",
             f"| gain on the previous dx | {ol['gain_prev_dx']:.3f} | physics says ~1 (speed is continuous) |",
             f"| gain on the previous dheading | {ol['gain_prev_dheading']:.3f} | a copycat: ~1 |",
             f"| steering response, 0.5 m left shift (rad/step) | {ol['steer_response_left_0p5m_rad_per_step']:.2e} |"
             " a lane keeper: about -1e-3 |",
             f"| steering response, 0.5 m right shift (rad/step) | {ol['steer_response_right_0p5m_rad_per_step']:.2e} |"
             " about +1e-3 |",
             f"| mode error / repeat-last error, dx | {ol['mode_vs_repeat_dx']:.2f} | < 1: better than repeating |",
             f"| mode error / repeat-last error, dheading | {ol['mode_vs_repeat_dheading']:.2f} | |",
             f"| top component weight | {ol['top_component_weight']:.3f} | |",
             f"| mass on junk components (> 0.01 rad off the top one) | {ol['junk_component_mass']:.4f} | |", ""]
    for kind in ("sampled", "mode"):
        cl = report["closed_loop"][kind]
        lines += [f"## Closed loop, {kind} actions: success {cl['success_pct']} %, progress ratio "
                  f"{cl['progress_ratio_pct']} %", "",
                  "| failed by (% of segments) | " + " | ".join(f"{t} s" for t in TIMES_S) + " |",
                  "|---|" + "---:|" * len(TIMES_S)]
        for name, row in cl["failed_by_s"].items():
            lines.append(f"| {name} | " + " | ".join(f"{row[str(t)]:.1f}" for t in TIMES_S) + " |")
        lines.append("| median distance to the logged path (m) | "
                     + " | ".join(f"{cl['median_path_distance_m_at_s'][str(t)]:.2f}" for t in TIMES_S) + " |")
        c = cl.get("collisions")
        if c:
            lines += ["", f"Collisions (% of segments, first contact, nuPlan's at-fault rules): any {c['any_pct']}; "
                      f"caused by the AV {c['at_fault_pct']} (of which ahead of its log by > {LAG_M:g} m "
                      f"{c['at_fault_ahead_of_log_pct']}, faster than the log by > {GAP_MPS:g} m/s "
                      f"{c.get('at_fault_faster_than_log_pct', '-')}, with a car it was never given "
                      f"{c.get('at_fault_unseen_pct', '-')}); not its fault {c['not_at_fault_pct']} (of which "
                      f"behind its log by > {LAG_M:g} m {c['not_at_fault_behind_log_pct']}, slower than the log by "
                      f"> {GAP_MPS:g} m/s {c.get('not_at_fault_slower_than_log_pct', '-')})."]
        lines.append("")
    cov = report["context_coverage"]
    lines += ["## Context that lasts the horizon: logged AV positions with a packed roadgraph point nearby", "",
              "| packing | within 2 m at 3 s | 6 s | 9 s | within 5 m at 9 s |", "|---|---:|---:|---:|---:|"]
    for name, row in cov.items():
        lines.append(f"| {name} | {row['3s']['within_2m_pct']} | {row['6s']['within_2m_pct']} | "
                     f"{row['9s']['within_2m_pct']} | {row['9s']['within_5m_pct']} |")
    lines.append("")
    lines += ["## Recovery: history shifted sideways, share back within 0.2 m of the logged path at 3 s", "",
              "| segments | offset | n | sampled: returned % | median distance at 3 s (m) | mode: returned % |"
              " median distance at 3 s (m) |", "|---|---:|---:|---:|---:|---:|---:|"]
    for key, row in report["recovery"]["sampled"].items():
        kind, off = key.split("_")
        m = report["recovery"]["mode"][key]
        lines.append(f"| {kind} | {off} | {row['n']} | {row['returned_pct']} | {row['median_distance_at_3s_m']} | "
                     f"{m['returned_pct']} | {m['median_distance_at_3s_m']} |")
    lines += ["", f"({report['seconds']} s)", ""]
    return "\n".join(lines)


def write(report: dict[str, Any], out: Path, command: str) -> tuple[Path, Path]:
    out.parent.mkdir(parents=True, exist_ok=True)
    report = {**report, "command": command}
    j, m = out.with_suffix(".json"), out.with_suffix(".md")
    j.write_text(json.dumps(report, indent=1) + "\n")
    m.write_text(markdown(report, command))
    return j, m



