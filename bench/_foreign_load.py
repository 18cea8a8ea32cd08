"""CPU time used by processes outside a benchmark's own process tree while it runs (sampled from /proc)."""

from __future__ import annotations

import os
import threading
import time


class ForeignLoad:
    """Samples /proc once a second: CPU time used by processes outside this benchmark's process tree.

    The machine is shared; this says how much of it something else used while a phase ran (processes that
    start and end between two samples are missed, so it is a lower bound).
    """

    TICK = os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 100

    def __init__(self, period_s: float = 1.0):
        self.period_s = period_s
        self.first: dict[int, float] = {}
        self.last: dict[int, float] = {}
        self.new: set[int] = set()
        self.ours_first: dict[int, float] = {}
        self.ours_last: dict[int, float] = {}
        self.comm: dict[int, str] = {}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, daemon=True)

    @staticmethod
    def _read() -> dict[int, tuple[int, float, str]]:
        """pid -> (ppid, CPU seconds so far, command name)."""
        out = {}
        for d in os.listdir("/proc"):
            if not d.isdigit():
                continue
            try:
                with open(f"/proc/{d}/stat") as f:
                    head, tail = f.read().rsplit(")", 1)
            except OSError:
                continue
            fields = tail.split()
            out[int(d)] = (int(fields[1]), (int(fields[11]) + int(fields[12])) / ForeignLoad.TICK,
                           head.split("(", 1)[1])
        return out

    def _sample(self, initial: bool = False) -> None:
        procs = self._read()
        me = os.getpid()
        for pid, (ppid, cpu, comm) in procs.items():
            ours = pid in self.ours_first
            p = pid
            for _ in range(64):                                # a descendant of this process?
                if ours or p == me or p in self.ours_first:
                    ours = True
                    break
                if p not in procs or p <= 2:
                    break
                p = procs[p][0]
            if ours:
                if pid != me:                                  # once ours, always ours (Ray's workers are
                    self.ours_first.setdefault(pid, cpu if initial else 0.0)   # re-parented at shutdown)
                    self.ours_last[pid] = cpu
                continue
            if pid <= 2 or ppid == 2:                          # init/kthreadd, kernel threads
                continue
            if pid not in self.first:
                self.first[pid] = cpu
                if not initial:
                    self.new.add(pid)
            self.last[pid] = cpu
            self.comm[pid] = comm

    def _loop(self) -> None:
        while not self._stop.wait(self.period_s):
            self._sample()

    def __enter__(self) -> ForeignLoad:
        self.t0 = time.perf_counter()
        self._sample(initial=True)
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join()
        self._sample()
        self.wall_s = time.perf_counter() - self.t0

    def result(self) -> dict:
        used = {p: self.last[p] - (0.0 if p in self.new else self.first[p]) for p in self.last}
        cpu = sum(used.values())
        top = sorted(used, key=used.get, reverse=True)[:3]
        ours = sum(self.ours_last[p] - self.ours_first[p] for p in self.ours_last)
        return {"foreign_cpu_s": cpu, "wall_s": self.wall_s, "foreign_cores_busy": cpu / self.wall_s,
                "children_cpu_s_sampled": ours,
                "top_foreign": [{"pid": p, "comm": self.comm.get(p), "cpu_s": used[p]} for p in top if used[p] > 0]}
