#!/usr/bin/env bash
# Prove the service image on a machine without a Docker engine (CI): build docker/Dockerfile with buildah
# (chroot isolation, no daemon, no user namespaces) from a locally imported, debootstrapped
# debian:bookworm-slim, run the image's own CMD with `buildah run`, and check /readyz, a /plan answer,
# the HEALTHCHECK command, the non-root user and that torch is not installed.
#
#   sudo docker/smoke.sh                      # from the repo root; prints PASS/FAIL lines, exit 1 on failure
#
# Environment: PLANNER_PORT (default 18000; the server shares the host's network, so pick a free port),
# SMOKE_MAPS (PLANNER_MAPS for the server, default carla_Town03: the example request's town; "all" loads
# every town), SMOKE_READY_TIMEOUT_S (default 600), SMOKE_IMAGE (default mgail-planner:smoke),
# SMOKE_ROOTFS (debootstrap dir, default /var/tmp/mgail-bookworm-rootfs), SMOKE_KEEP_IMAGE=1 keeps the image.
# The imported base image is cached: it is rebuilt only when `podman image exists debian:bookworm-slim` fails.
set -uo pipefail
cd "$(dirname "$0")/.."

PORT="${PLANNER_PORT:-18000}"
MAPS="${SMOKE_MAPS:-carla_Town03}"
READY_TIMEOUT_S="${SMOKE_READY_TIMEOUT_S:-600}"
IMAGE="${SMOKE_IMAGE:-mgail-planner:smoke}"
ROOTFS="${SMOKE_ROOTFS:-/var/tmp/mgail-bookworm-rootfs}"
BASE=debian:bookworm-slim
HOST_CA=/etc/ssl/certs/ca-certificates.crt
WORK="$(mktemp -d /tmp/mgail-smoke.XXXXXX)"
T0=$SECONDS
FAILED=0
CTR=""
SERVER_PID=""

pass() { echo "PASS $*"; }
fail() { echo "FAIL $*"; FAILED=1; }
step() { echo "---- [$((SECONDS - T0))s] $*"; }
die() { fail "$*"; finish; }

cleanup() {
    if [ -n "$SERVER_PID" ] && kill -0 "$SERVER_PID" 2>/dev/null; then
        # The server runs in its own session (setsid): end the whole group, buildah run and uvicorn.
        kill -TERM -- "-$SERVER_PID" 2>/dev/null
        for _ in $(seq 1 20); do kill -0 "$SERVER_PID" 2>/dev/null || break; sleep 0.5; done
        kill -KILL -- "-$SERVER_PID" 2>/dev/null
    fi
    SERVER_PID=""
    if [ -n "$CTR" ]; then buildah rm "$CTR" >/dev/null 2>&1; CTR=""; fi
    if [ "${SMOKE_KEEP_IMAGE:-0}" != 1 ]; then buildah rmi "$IMAGE" >/dev/null 2>&1; fi
    rm -rf "$WORK"
}

finish() {
    cleanup
    trap - EXIT INT TERM
    if [ "$FAILED" = 0 ]; then
        echo "PASS docker smoke ($((SECONDS - T0)) s)"
        exit 0
    fi
    echo "FAIL docker smoke ($((SECONDS - T0)) s)"
    exit 1
}
trap 'FAILED=1; finish' INT TERM
trap 'finish' EXIT

# ------------------------------------------------------------------------------------------ tools
[ "$(id -u)" = 0 ] || die "needs root (buildah with chroot isolation, debootstrap)"
command -v python3 >/dev/null || die "needs python3 on the host (HTTP checks)"
if ! command -v buildah >/dev/null || ! command -v podman >/dev/null || ! command -v debootstrap >/dev/null; then
    step "installing podman buildah debootstrap"
    (apt-get update -q && DEBIAN_FRONTEND=noninteractive apt-get install -y -q podman buildah debootstrap) \
        >"$WORK/apt.log" 2>&1 || { tail -20 "$WORK/apt.log"; die "apt-get install podman buildah debootstrap"; }
fi
pass "tools: $(buildah --version | head -1)"
[ -f models/default/model.onnx ] && [ -f models/default/manifest.json ] \
    || die "models/default/{model.onnx,manifest.json} missing (the image ships the default model)"
[ -f examples/plan_request.json ] || die "examples/plan_request.json missing"

# ------------------------------------------------------------------------------------------ base image
if podman image exists "$BASE"; then
    pass "base image $BASE (cached)"
else
    step "debootstrap --variant=minbase bookworm $ROOTFS"
    rm -rf "$ROOTFS"
    debootstrap --variant=minbase bookworm "$ROOTFS" http://deb.debian.org/debian >"$WORK/debootstrap.log" 2>&1 \
        || { tail -20 "$WORK/debootstrap.log"; die "debootstrap"; }
    rm -rf "$ROOTFS"/var/cache/apt/archives/*.deb "$ROOTFS"/var/lib/apt/lists/*
    tar -C "$ROOTFS" -c . | podman import - "$BASE" >"$WORK/import.log" 2>&1 \
        || { tail -20 "$WORK/import.log"; die "podman import $BASE"; }
    rm -rf "$ROOTFS"
    pass "base image $BASE (debootstrapped and imported)"
fi

# ------------------------------------------------------------------------------------------ build
step "buildah bud -f docker/Dockerfile -t $IMAGE"
CA_ARGS=()
if [ -f "$HOST_CA" ]; then    # a TLS-intercepting proxy's CA lives in the host bundle: lend it to pip
    CA_ARGS=(-v "$HOST_CA:/run/host-ca.crt:ro" --build-arg PIP_CERT=/run/host-ca.crt)
fi
# --format docker keeps HEALTHCHECK (the OCI image config has no field for it).
if buildah bud --isolation chroot --format docker --layers --pull=false "${CA_ARGS[@]}" -f docker/Dockerfile -t "$IMAGE" . \
        >"$WORK/build.log" 2>&1; then
    pass "image built ($((SECONDS - T0)) s so far)"
else
    tail -40 "$WORK/build.log"
    die "buildah bud (log above)"
fi

# ------------------------------------------------------------------------------------------ image config
CTR="$(buildah from --pull=false "$IMAGE")" || die "buildah from $IMAGE"
buildah inspect --type container "$CTR" >"$WORK/inspect.json" || die "buildah inspect"
python3 - "$WORK/inspect.json" "$WORK" <<'PY' || die "image config (USER, HEALTHCHECK, EXPOSE, CMD)"
import json, sys
cfg = json.load(open(sys.argv[1]))["Docker"]["config"]
ok = True
def check(cond, what):
    global ok
    print(("PASS " if cond else "FAIL ") + what)
    ok &= bool(cond)
check(cfg.get("User") not in (None, "", "root", "0"), f"image runs as a non-root user ({cfg.get('User')!r})")
hc = (cfg.get("Healthcheck") or {}).get("Test") or []
check(hc[:1] == ["CMD"] and "/readyz" in " ".join(hc), "HEALTHCHECK probes /readyz")
check("8000/tcp" in (cfg.get("ExposedPorts") or {}), "EXPOSE 8000")
check(bool(cfg.get("Cmd")) and "uvicorn" in " ".join(cfg["Cmd"]), f"CMD runs uvicorn: {cfg.get('Cmd')}")
# NUL-separated argv files for bash's mapfile (no re-quoting).
open(sys.argv[2] + "/cmd", "w").write("".join(a + "\0" for a in cfg.get("Cmd") or []))
open(sys.argv[2] + "/healthcheck", "w").write("".join(a + "\0" for a in hc[1:]))
sys.exit(0 if ok else 1)
PY

UID_IN="$(buildah run --isolation chroot "$CTR" -- id -u 2>/dev/null)"
[ -n "$UID_IN" ] && [ "$UID_IN" != 0 ] && pass "buildah run uses uid $UID_IN" || fail "uid in the container is '$UID_IN'"
buildah run --isolation chroot "$CTR" -- pip list --format=freeze >"$WORK/pip.txt" 2>/dev/null || fail "pip list"
if grep -qi '^torch' "$WORK/pip.txt"; then
    fail "torch is installed in the image: $(grep -i '^torch' "$WORK/pip.txt" | tr '\n' ' ')"
else
    pass "no torch in the image ($(wc -l <"$WORK/pip.txt") packages; $(grep -iE '^(onnxruntime|fastapi|lanelet2)=' \
        "$WORK/pip.txt" | tr '\n' ' '))"
fi

# ------------------------------------------------------------------------------------------ serve
if python3 -c "import socket,sys; s=socket.socket(); s.settimeout(1); sys.exit(s.connect_ex(('127.0.0.1', $PORT)) != 0)"; then
    die "port $PORT is already in use on this host: set PLANNER_PORT"
fi
ENV_ARGS=(--env "PLANNER_PORT=$PORT")
[ "$MAPS" != all ] && ENV_ARGS+=(--env "PLANNER_MAPS=$MAPS")
mapfile -d '' SERVE_CMD <"$WORK/cmd"
mapfile -d '' HC_CMD <"$WORK/healthcheck"
step "serving: buildah run ... -- ${SERVE_CMD[*]} (PLANNER_PORT=$PORT, maps $MAPS)"
T_SERVE=$SECONDS
setsid buildah run --isolation chroot "${ENV_ARGS[@]}" "$CTR" -- "${SERVE_CMD[@]}" >"$WORK/server.log" 2>&1 &
SERVER_PID=$!

URL="http://127.0.0.1:$PORT"
python3 - "$URL" "$READY_TIMEOUT_S" "$SERVER_PID" <<'PY'
import os, sys, time, urllib.error, urllib.request
url, timeout_s, pid = sys.argv[1], float(sys.argv[2]), int(sys.argv[3])
t0, last = time.monotonic(), None
while time.monotonic() - t0 < timeout_s:
    try:
        os.kill(pid, 0)
    except OSError:
        print(f"FAIL the server exited before it was ready (last /readyz: {last})")
        sys.exit(1)
    try:
        with urllib.request.urlopen(url + "/readyz", timeout=5) as r:
            if r.status == 200:
                print(f"PASS /readyz 200 after {time.monotonic() - t0:.0f} s (before that: {last})")
                sys.exit(0)
    except urllib.error.HTTPError as e:
        last = e.code
    except OSError as e:
        last = type(e).__name__
    time.sleep(1)
print(f"FAIL /readyz not 200 within {timeout_s:.0f} s (last: {last})")
sys.exit(1)
PY
if [ $? != 0 ]; then
    tail -30 "$WORK/server.log"
    die "server not ready"
fi
echo "(server ready $((SECONDS - T_SERVE)) s after start)"

python3 - "$URL" examples/plan_request.json <<'PY' || fail "/plan"
import json, sys, time, urllib.request
url, body = sys.argv[1], open(sys.argv[2], "rb").read()
req = urllib.request.Request(url + "/plan", data=body, headers={"Content-Type": "application/json"})
t0 = time.perf_counter()
with urllib.request.urlopen(req, timeout=120) as r:
    status, out = r.status, json.load(r)
ms = 1000 * (time.perf_counter() - t0)
cands = out.get("candidates") or []
sel = out.get("selected_index")
ok = status == 200 and len(cands) > 0 and isinstance(sel, int) and 0 <= sel < len(cands)
sel_c = cands[sel] if ok else {}
traj = sel_c.get("trajectory", sel_c)
ok = ok and len(traj.get("x", [])) > 1 and len(traj["x"]) == len(traj.get("y", []))
valid = sum(bool(c.get("valid")) for c in cands)
print(("PASS" if ok else "FAIL") + f" /plan {status} in {ms:.0f} ms: {len(cands)} candidates ({valid} valid), "
      f"selected {sel}, fallback {out.get('fallback')}, model {(out.get('model') or {}).get('name')}")
sys.exit(0 if ok else 1)
PY

python3 - "$URL" <<'PY' || fail "/viewer"
import sys, urllib.request
url, bad = sys.argv[1], []
for path in ("/viewer", "/viewer/viewer.js", "/viewer/panels.js", "/viewer/colors.json", "/viewer/example.json"):
    try:
        with urllib.request.urlopen(url + path, timeout=30) as r:
            if r.status != 200 or not r.read():
                bad.append(f"{path} {r.status}")
    except OSError as e:
        bad.append(f"{path} {e}")
print(("FAIL" if bad else "PASS") + " the plan viewer's files are served" + (f": {bad}" if bad else ""))
sys.exit(1 if bad else 0)
PY

# The image's own HEALTHCHECK command, run in the container against the live server.
if buildah run --isolation chroot --env "PLANNER_PORT=$PORT" "$CTR" -- "${HC_CMD[@]}" >"$WORK/hc.log" 2>&1; then
    pass "HEALTHCHECK command exits 0 against the running server"
else
    cat "$WORK/hc.log"; fail "HEALTHCHECK command"
fi

kill -0 "$SERVER_PID" 2>/dev/null || { tail -30 "$WORK/server.log"; fail "server died during the checks"; }
[ "$FAILED" = 0 ] || tail -30 "$WORK/server.log"
finish
