"""Planning without a network (numpy): candidate verification (``verify``), ranking (``rank``), the
fallback stop (``fallback``) and the PDM-Closed-style rule planner (``rule``). The service, the rule
planner and the closed-loop evaluation call these same functions."""
