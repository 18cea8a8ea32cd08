"""Prometheus metrics of one app (own registry: two apps in one process do not collide).

The HTTP metrics are by endpoint (the model is not known before the body is read, and a refused request has
none); the /plan metrics carry the ``model`` that planned (its served name), so two models of one service
can be told apart on a dashboard."""

from __future__ import annotations

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram

LATENCY_BUCKETS_S = (0.005, 0.01, 0.02, 0.03, 0.04, 0.05, 0.06, 0.08, 0.1, 0.15, 0.2, 0.3, 0.5, 1.0, 2.0, 5.0)
STAGE_BUCKETS_S = (0.0005, 0.001, 0.002, 0.005, 0.01, 0.02, 0.03, 0.05, 0.1, 0.2, 0.5, 1.0)
BATCH_SIZE_BUCKETS = (1, 2, 3, 4, 6, 8, 12, 16, 24, 32, 64)


class Metrics:
    def __init__(self) -> None:
        self.registry = CollectorRegistry()
        r = self.registry
        self.requests = Counter("planner_http_requests", "HTTP requests by endpoint, method and status",
                                ("endpoint", "method", "status"), registry=r)
        self.latency = Histogram("planner_http_request_duration_seconds", "HTTP request latency by endpoint",
                                 ("endpoint", "method"), buckets=LATENCY_BUCKETS_S, registry=r)
        self.plans = Histogram("planner_plan_seconds", "/plan pipeline time (timing_ms.total) by model", ("model",),
                               buckets=LATENCY_BUCKETS_S, registry=r)
        self.stage = Histogram("planner_plan_stage_seconds", "time per /plan pipeline stage", ("model", "stage"),
                               buckets=STAGE_BUCKETS_S, registry=r)
        self.candidates = Histogram("planner_plan_candidates", "sampled candidates per /plan request", ("model",),
                                    buckets=(1, 2, 4, 8, 16, 32, 64, 128, 256), registry=r)
        self.valid_fraction = Histogram("planner_plan_valid_fraction", "fraction of sampled candidates that pass "
                                        "every check, per /plan request", ("model",),
                                        buckets=(0.0, 0.1, 0.25, 0.5, 0.75, 0.9, 1.0), registry=r)
        self.fallbacks = Counter("planner_plan_fallbacks", "/plan answers whose selected plan is the fallback",
                                 ("model",), registry=r)
        # back-pressure (service.admission)
        self.admitted = Counter("planner_admission_admitted", "/plan requests admitted", registry=r)
        self.rejected = Counter("planner_admission_rejected", "/plan requests refused with 503 + Retry-After: "
                                "the admitted plans were at PLANNER_MAX_ADMITTED_PLANS", registry=r)
        self.expired = Counter("planner_admission_expired", "/plan requests answered 504: options.deadline_ms "
                               "passed while queued (not computed) or while computing", ("stage",), registry=r)
        for stage in ("queued", "computing"):
            self.expired.labels(stage)                      # exported as 0 before the first one
        self.in_flight = Gauge("planner_admission_in_flight", "/plan requests admitted now (waiting + computing)",
                               registry=r)
        self.computing = Gauge("planner_admission_computing", "/plan requests holding a compute slot now",
                               registry=r)
        self.admission_wait = Histogram("planner_admission_wait_seconds", "time an admitted /plan waited for a "
                                        "compute slot", buckets=STAGE_BUCKETS_S, registry=r)
        # cross-request micro-batching (service.batching)
        self.batch_size = Histogram("planner_batch_size", "rollouts per batched onnxruntime call (PLANNER_BATCHING)",
                                    buckets=BATCH_SIZE_BUCKETS, registry=r)
        self.batch_queue_wait = Histogram("planner_batch_queue_wait_seconds", "time a rollout waited for its "
                                          "batch to start", buckets=STAGE_BUCKETS_S, registry=r)
        self.batch_rollout = Histogram("planner_batch_rollout_seconds", "time of one batched rollout call",
                                       buckets=LATENCY_BUCKETS_S, registry=r)

    def observe_plan(self, body: dict) -> None:
        model = body["model"]["id"]
        for name, ms in body["timing_ms"].items():
            if name == "total":
                self.plans.labels(model).observe(ms / 1e3)
            else:
                self.stage.labels(model, name).observe(ms / 1e3)
        n = int(body["num_samples"]) + int(body.get("num_proposals", 0))     # learned samples + rule proposals
        self.candidates.labels(model).observe(n)
        self.valid_fraction.labels(model).observe(body["num_valid"] / max(n, 1))
        if body["fallback"]:
            self.fallbacks.labels(model).inc()
