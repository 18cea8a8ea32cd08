"""How far the route-frame features are from the truth on the expert's own track (the AV is on its lane).

    python bench/route_frame_geometry.py --data data/full --segments 128 --out bench/results/route_frame_geometry.json

The expert drives its lane exactly, so a perfect lateral offset and heading error are zero at every step of
its logged track. On the first N train segments (future steps of the packed example, the AV moving), this
reports |offset| and |sin heading error| over the turning steps (|dheading| > 0.01 rad/step) and the
correlation of the offset with the expert's own heading change, for the vertex-tangent geometry (older
models) and the route-polygon / circle geometry (``route_frame_features(curvature=True)``). A large
correlation means the offset reads "turning", not "off the lane".
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from core.data.reader import DatasetReader  # noqa: E402
from core.features import FeatureConfig  # noqa: E402
from training.batch import collate  # noqa: E402
from training.data import SegmentExamples  # noqa: E402
from training.route_frame import ROUTE_OFFSET_SCALE_M, route_frame_features  # noqa: E402


def measure(data: str, segments: int) -> dict:
    reader = DatasetReader(data)
    pool = reader.split_indices("train")[:segments]
    examples = SegmentExamples(data, 30, FeatureConfig())
    batch = collate([examples[int(i)] for i in pool], torch.float64)
    st, pose = batch.static, batch.expert.pose
    dh, moving = batch.expert.motion[..., 2], batch.expert.motion[..., 0] > 0.1
    future = torch.zeros_like(moving)
    future[:, batch.history:] = True
    turning = moving & future & (dh.abs() > 0.01)
    out = {"segments": len(pool), "dataset_id": reader.dataset_id, "turning_steps": int(turning.sum())}
    for name, curvature in (("vertex_tangent", False), ("route_polygon", True)):
        f = route_frame_features(pose[:, None], st.route[..., :2][:, None, None], st.route[..., 2:4][:, None, None],
                                 st.route_mask[:, None, None], curvature=curvature)[:, 0]
        offset = torch.atanh(f[..., 0].clamp(-0.999999, 0.999999)) * ROUTE_OFFSET_SCALE_M
        sel = moving & future
        out[name] = {
            "turning_offset_median_m": round(float(offset[turning].abs().median()), 4),
            "turning_offset_p90_m": round(float(offset[turning].abs().quantile(0.9)), 4),
            "turning_sin_heading_error_median": round(float(f[..., 1][turning].abs().median()), 4),
            "corr_offset_vs_expert_dheading": round(float(np.corrcoef(offset[sel].numpy(), dh[sel].numpy())[0, 1]), 3),
        }
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--data", required=True)
    ap.add_argument("--segments", type=int, default=128)
    ap.add_argument("--out", type=Path, default=ROOT / "bench/results/route_frame_geometry.json")
    args = ap.parse_args()
    result = {"command": "python " + " ".join(sys.argv), **measure(args.data, args.segments)}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=1) + "\n")
    print(json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
