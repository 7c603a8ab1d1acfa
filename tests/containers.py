"""Container-engine helpers for tests/test_compose.py (a helper module, not a test file).

The engine is the one deploy/compose.sh picks (Docker Compose when a Docker daemon answers, else
podman + podman-compose with deploy/containers.conf), and every command goes through that script
or the engine's own CLI. Everything a test run creates is named after its run id
(``t2h-test-<pid>-<random>``: image ``localhost/<run>:latest``, compose projects ``<run>-<site>``,
networks and probe containers ``<run>-...``), and only those names are ever removed. The base
image (``localhost/t2h-base:bookworm``) and the engine's layer cache (``label=t2h.build-cache``) are
kept across runs on purpose: they are what makes a warm run fast.
"""
from __future__ import annotations

import json
import os
import re
import secrets
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

from .util import ROOT

LOCAL_BASE = "localhost/t2h-base:bookworm"
#: The image's user (deploy/Dockerfile).
CONTAINER_UID = 10001


def run_id() -> str:
    return f"t2h-test-{os.getpid()}-{secrets.token_hex(2)}"


def clean_env(**extra: str) -> dict[str, str]:
    """The environment for deploy/compose.sh: ours, without a developer's T2H_* or compose settings
    (which would change what the files say), plus ``extra``."""
    env = {k: v for k, v in os.environ.items()
           if not k.startswith(("T2H_", "COMPOSE_", "CONTAINERS_CONF", "DOCKER_")) or k == "T2H_ENGINE"}
    # this interpreter's bin first: podman-compose is installed beside it (the compose extra)
    env["PATH"] = os.pathsep.join([str(Path(sys.executable).parent), env.get("PATH", "")])
    env.update(extra)
    return env


@dataclass
class Engine:
    """The engine deploy/compose.sh uses here; ``cli`` runs the engine's own command line."""

    name: str
    env: dict[str, str] = field(default_factory=dict)

    @classmethod
    def detect(cls) -> "Engine":
        r = subprocess.run(["sh", str(ROOT / "deploy" / "compose.sh"), "engine"], capture_output=True, text=True,
                           timeout=60, env=clean_env())
        if r.returncode != 0:
            raise AssertionError(f"no container engine ({r.stderr.strip()}); `make test` installs podman, runc, "
                                 "netavark, aardvark-dns, debootstrap and podman-compose")
        name = r.stdout.strip()
        env = {"CONTAINERS_CONF": str(ROOT / "deploy" / "containers.conf")} if name == "podman" else {}
        return cls(name, env)

    def cli(self, *args: str, check: bool = True, timeout: float = 120, **kw) -> subprocess.CompletedProcess:
        r = subprocess.run([self.name, *args], capture_output=True, text=True, timeout=timeout,
                           env={**os.environ, **self.env}, **kw)
        if check and r.returncode != 0:
            raise AssertionError(f"{self.name} {' '.join(args)} failed ({r.returncode}):\n{r.stdout}\n{r.stderr}")
        return r

    def exists(self, kind: str, name: str) -> bool:
        return self.cli(kind, "inspect", name, check=False, timeout=60).returncode == 0

    def inspect(self, name: str) -> dict:
        return json.loads(self.cli("inspect", name).stdout)[0]

    def host_pid(self, container: str) -> int:
        """The PID, in the host's namespace, of the container's main process (0 if it is not running)."""
        return int(self.cli("inspect", "--format", "{{.State.Pid}}", container).stdout.strip())

    def healthy(self, container: str) -> bool:
        """Healthy, or running if it has no healthcheck (what deploy/compose.sh waits for). Docker
        runs the healthchecks itself; podman from systemd timers, which a host without systemd (CI)
        has not, so there the check is run once here."""
        if self.name == "podman":
            r = self.cli("healthcheck", "run", container, check=False, timeout=60)
            if "no defined healthcheck" in r.stdout + r.stderr:
                return self.cli("inspect", "--format", "{{.State.Running}}", container).stdout.strip() == "true"
            return r.returncode == 0
        r = self.cli("inspect", "--format", "{{if .State.Health}}{{.State.Health.Status}}{{else}}{{.State.Status}}{{end}}",
                     container, check=False)
        return r.stdout.strip() in ("healthy", "running")

    def project(self, project: str) -> dict[str, list[str]]:
        """What exists of a compose project: containers (by compose's label), networks and volumes
        (compose names them <project>_<name>), pods (podman-compose makes pod_<project>)."""
        label = f"label=com.docker.compose.project={project}"
        out = {"containers": self._names("ps", "-a", "--filter", label, "--format", "{{.Names}}")}
        out["networks"] = [n for n in self._names("network", "ls", "--format", "{{.Name}}")
                           if n.startswith(f"{project}_")]
        out["volumes"] = [v for v in self._names("volume", "ls", "--format", "{{.Name}}") if v.startswith(f"{project}_")]
        if self.name == "podman":
            out["pods"] = [p for p in self._names("pod", "ls", "--format", "{{.Name}}") if p == f"pod_{project}"]
        return out

    def save_logs(self, project: str, dest: Path) -> list[Path]:
        """Every container of ``project``: its log (stdout and stderr, timestamps) to ``dest``/<container>.log,
        for a failed test to be read afterwards."""
        dest.mkdir(parents=True, exist_ok=True)
        out = []
        for c in self.project(project)["containers"]:
            r = self.cli("logs", "--timestamps", c, check=False, timeout=60)
            path = dest / f"{c}.log"
            path.write_text(r.stdout + r.stderr)
            out.append(path)
        return out

    def _names(self, *args: str) -> list[str]:
        return [line for line in self.cli(*args).stdout.split() if line]


@dataclass
class Checkout:
    """A fresh clone of this repository (HEAD plus the working tree's uncommitted changes to tracked
    files) with its own certificates: what the compose files are run from."""

    path: Path

    @classmethod
    def clone(cls, dest: Path, robot_hosts: list[str]) -> "Checkout":
        subprocess.run(["git", "clone", "-q", "--no-hardlinks", str(ROOT), str(dest)], check=True, timeout=120)
        diff = subprocess.run(["git", "-C", str(ROOT), "diff", "HEAD", "--binary"], capture_output=True,
                              check=True, timeout=60).stdout
        if diff:
            subprocess.run(["git", "-C", str(dest), "apply", "--binary", "-"], input=diff, check=True, timeout=60)
        hosts = [a for h in robot_hosts for a in ("--robot-host", h)]
        subprocess.run([sys.executable, "-m", "t2h", "certs", "--out", str(dest / "deploy" / "certs"),
                        *hosts], check=True, capture_output=True, timeout=120)
        return cls(dest)

    @property
    def certs(self) -> Path:
        return self.path / "deploy" / "certs"

    def compose_sh(self, *args: str, env: dict[str, str], timeout: float = 900) -> subprocess.CompletedProcess:
        """deploy/compose.sh of this checkout; raises with its output if it fails."""
        return self._run(["sh", str(self.path / "deploy" / "compose.sh"), *args], env, timeout)

    def make(self, target: str, env: dict[str, str], timeout: float = 900) -> subprocess.CompletedProcess:
        """``make TARGET`` in this checkout, as a lab runs it (make compose-up, make compose-down), with
        this interpreter's virtual environment: a stamp newer than the clone's pyproject.toml says its
        installs are done (else make would install T2H from the clone into it)."""
        venv = Path(sys.executable).parent.parent
        stamp = self.path.parent / "compose-installed.stamp"
        stamp.touch()
        return self._run(["make", "--no-print-directory", "-C", str(self.path), target, f"VENV={venv}",
                          f"COMPOSE_STAMP={stamp}"], env, timeout)

    def _run(self, argv: list[str], env: dict[str, str], timeout: float) -> subprocess.CompletedProcess:
        t0 = time.monotonic()
        r = subprocess.run(argv, capture_output=True, text=True, timeout=timeout, env=env)
        r.elapsed_s = time.monotonic() - t0  # type: ignore[attr-defined]
        if r.returncode != 0:
            raise AssertionError(f"{' '.join(argv)} failed ({r.returncode}):\n{r.stdout[-4000:]}\n{r.stderr[-8000:]}")
        return r


#: What a test run names its things: ``t2h-test-<pid>-<4 hex>`` (run_id), then ``-<site>`` or ``:tag``.
_RUN_NAME = re.compile(r"^(?:localhost/)?t2h-test-(\d+)-[0-9a-f]{4}(?:[-_:].*)?$")


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # someone else's process: alive
        return True
    return True


def remove_dead_runs(engine: Engine) -> list[str]:
    """Remove what earlier test runs left when their pytest process was killed (no finalizer ran):
    containers, pods, volumes, networks and images named after a run whose process is gone. A run
    still alive (another suite on this machine) keeps everything. Returns what was removed."""
    def dead(name: str) -> bool:
        m = _RUN_NAME.match(name)
        return bool(m) and not _alive(int(m.group(1)))

    removed = []
    kinds = [("container", ["ps", "-a", "--format", "{{.Names}}"], ["rm", "-f", "-t", "0"]),
             ("pod", ["pod", "ls", "--format", "{{.Name}}"], ["pod", "rm", "-f"]),
             ("volume", ["volume", "ls", "--format", "{{.Name}}"], ["volume", "rm", "-f"]),
             ("network", ["network", "ls", "--format", "{{.Name}}"], ["network", "rm"]),
             ("image", ["images", "--format", "{{.Repository}}:{{.Tag}}"], ["rmi", "-f"])]
    for kind, ls, rm in kinds:
        if kind == "pod" and engine.name != "podman":
            continue
        # pods are named pod_<project> by podman-compose
        names = [n for n in engine.cli(*ls).stdout.split() if dead(n.removeprefix("pod_"))]
        for n in names:
            engine.cli(*rm, n, check=False, timeout=120)
            removed.append(f"{kind} {n}")
    return removed
