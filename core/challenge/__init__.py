"""The paper's challenge classifier, without human labellers (numpy side).

* ``dataset``: the separate labelling dataset (its own generator config and seed: no test leakage).
* ``labels``: per-step positives within +-3 s of a collision or close call of a reference planner's closed-loop
  rollout, and the segment label that follows from them.
* ``features``: a fixed per-segment feature vector from the scene at t0 only.
* ``subsets``: Low / All / Medium / High subsets of a test set by classifier score.

The MLP itself (torch) lives in ``training/challenge.py``; the commands in ``cli/challenge.py``.
"""
