"""The container files, statically (building the image is docker/smoke.sh's job, run by .ci/run as root):
the smoke script parses, the Dockerfile keeps its promises (PIP_CERT, non-root, HEALTHCHECK on /readyz, no
torch: it installs the ``serve`` extra only, and that extra's closure has no torch), compose starts it on 8000."""

from __future__ import annotations

import re
import shlex
import subprocess
import tomllib
from pathlib import Path

import pytest
import yaml

ROOT = Path(__file__).resolve().parent.parent
DOCKERFILE = ROOT / "docker" / "Dockerfile"


def _instructions() -> list[tuple[str, str]]:
    """(INSTRUCTION, arguments) with line continuations joined and comments dropped."""
    text = re.sub(r"\\\n", " ", DOCKERFILE.read_text())
    out = []
    for line in text.splitlines():
        line = line.strip()
        if line and not line.startswith("#"):
            word, _, rest = line.partition(" ")
            out.append((word.upper(), rest.strip()))
    return out


def _stages() -> list[list[tuple[str, str]]]:
    stages: list[list[tuple[str, str]]] = []
    for ins in _instructions():
        if ins[0] == "FROM":
            stages.append([])
        stages[-1].append(ins)
    return stages


def test_smoke_script_parses_and_is_executable():
    for script in (ROOT / "docker" / "smoke.sh", ROOT / ".ci" / "run"):
        subprocess.run(["bash", "-n", str(script)], check=True)
        assert script.stat().st_mode & 0o111, f"{script} is not executable"


def test_ci_runs_the_smoke_or_says_why_not():
    ci = "\n".join(line for line in (ROOT / ".ci" / "run").read_text().splitlines()
                   if not line.lstrip().startswith("#"))
    assert ci.index("make test") < ci.index("docker/smoke.sh")
    assert "SKIPPED docker smoke:" in ci


def test_dockerfile_both_stages_on_the_local_base():
    stages = _stages()
    assert len(stages) == 2, "multi-stage: builder + runtime"
    assert [s[0][1].split()[0] for s in stages] == ["debian:bookworm-slim"] * 2


def test_dockerfile_pip_cert_build_arg_is_empty_by_default_and_used_only_when_set():
    builder = _stages()[0]
    assert ("ARG", 'PIP_CERT=""') in builder
    runs = [args for ins, args in builder if ins == "RUN" and "pip" in args]
    assert runs and all('[ -z "$PIP_CERT" ]; then unset PIP_CERT' in args for args in runs)


def test_dockerfile_installs_the_serve_extra_only():
    installs = []
    for ins, args in _instructions():
        if ins == "RUN":
            for cmd in args.split("&&"):
                words = shlex.split(cmd)
                if words[:2] == ["pip", "install"]:
                    installs.append([w for w in words[2:] if not w.startswith("-")])
    assert installs == [["pip", "setuptools", "wheel"], [".[serve]"]]


def _closure(extra: str) -> list[str]:
    """Requirements of the base install plus ``extra``, following self-references (mgail-planner[x])."""
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    reqs, todo, seen = list(project["dependencies"]), [extra], set()
    while todo:
        e = todo.pop()
        if e in seen:
            continue
        seen.add(e)
        for r in project["optional-dependencies"][e]:
            m = re.fullmatch(r"mgail-planner\[(.+)\]", r)
            if m:
                todo += [x.strip() for x in m.group(1).split(",")]
            else:
                reqs.append(r)
    return [re.split(r"[<>=!~\[; ]", r, maxsplit=1)[0].lower() for r in reqs]


def test_serve_extra_has_no_torch_but_train_does():
    serve = _closure("serve")
    assert "onnxruntime" in serve and "fastapi" in serve and "lanelet2" in serve
    assert not any(r.startswith("torch") for r in serve), serve
    assert "torch" in _closure("train")       # the check can fail


def test_runtime_stage_non_root_healthcheck_port_cmd():
    runtime = _stages()[1]
    users = [args for ins, args in runtime if ins == "USER"]
    assert users and users[-1] not in ("root", "0")
    hc = [args for ins, args in runtime if ins == "HEALTHCHECK"]
    assert len(hc) == 1 and "/readyz" in hc[0] and "CMD" in hc[0] and "curl" not in hc[0]
    assert ("EXPOSE", "8000") in runtime
    cmd = [args for ins, args in runtime if ins == "CMD"][-1]
    assert "uvicorn service.main:app" in cmd and "0.0.0.0" in cmd
    copies = [args for ins, args in runtime if ins == "COPY"]
    assert any("models/default" in c for c in copies) and any("/opt/maps" in c for c in copies)


def test_dockerignore_keeps_the_context_small():
    ignored = (ROOT / ".dockerignore").read_text().split()
    for path in (".venv", "data", "runs", ".git"):
        assert path in ignored
    assert "!models/default" in ignored


def test_compose_serves_the_image_on_8000():
    spec = yaml.safe_load((ROOT / "compose.yaml").read_text())
    planner = spec["services"]["planner"]
    assert planner["build"] == {"context": ".", "dockerfile": "docker/Dockerfile"}
    assert "8000:8000" in planner["ports"]
    assert "/readyz" in " ".join(planner["healthcheck"]["test"])


@pytest.mark.parametrize("name", ["Dockerfile", "smoke.sh"])
def test_files_exist(name):
    assert (ROOT / "docker" / name).is_file()


# What the image's build runs with only the serve extra installed (Dockerfile STEP "planner maps fetch && planner
# route"): modules of the data/train/ray extras are made unimportable, so a parser-time import of one fails here
# instead of in the image build (it did once: cli/challenge.py reached fsspec through core.data).
_NOT_IN_SERVE = ("torch", "fsspec", "pyarrow", "ray", "pandas", "tqdm", "onnx", "onnxscript", "shapely", "networkx")
_BLOCK = f"""
import importlib.abc, sys
class _Block(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path, target=None):
        if name.split(".")[0] in {_NOT_IN_SERVE!r}:
            raise ModuleNotFoundError(f"No module named {{name!r}} (not in the serve extra)")
sys.meta_path.insert(0, _Block())
sys.argv = ["planner", *sys.argv[1:]]
from cli.main import main
raise SystemExit(main())
"""


def test_the_cli_runs_with_only_the_serve_extra():
    import sys

    def planner(*argv: str) -> subprocess.CompletedProcess:
        return subprocess.run([sys.executable, "-c", _BLOCK, *argv], cwd=ROOT, capture_output=True, text=True,
                              timeout=300)

    r = planner("route", "--map", "carla_Town03", "--start=-76.3,-169.5,1.86", "--goal", "82.6,164.9",
                "--alternatives", "2")
    assert r.returncode == 0, r.stderr
    assert "carla_Town03" in r.stdout or r.stdout.strip()
    blocked = planner("data", "info", "data/none")   # the check can fail: this command needs pyarrow
    assert blocked.returncode != 0 and "not in the serve extra" in blocked.stderr
