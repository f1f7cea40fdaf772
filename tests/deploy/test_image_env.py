"""The service image's Python environment, built the way the Dockerfile builds it, and served.

No Docker engine here, so the test does what the builder stage does: it lays out the build
context as the builder's COPY lines do (leaving out what .dockerignore keeps out), then runs
the builder's RUN lines (``docker/install-runtime.sh ... deps`` and ``... project``) with the
builder's ENV in a fresh virtual environment in tmp. In that environment: torch is not
importable, nothing but the lock file (plus the project) is installed, the shipped models
are there, and the image's CMD, run with the image's ENV, serves: /healthz, then /readyz
(models loaded and warmed), then one POST /register with a synthetic cloud, then a clean
exit on SIGTERM.

Slow (about a minute with a warm pip cache; the first run downloads about 100 MB of wheels
into pip's cache, which later runs and CI on the same machine reuse), but it runs by default.
"""

from __future__ import annotations

import base64
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
import urllib.error
import urllib.request
from pathlib import Path
from typing import Iterator

import numpy as np
import pytest

from tests.deploy.dockerfile import Dockerfile, DockerIgnore, copy_context

pytestmark = pytest.mark.slow

REPO = Path(__file__).resolve().parents[2]
VARIANT = "cpu"
INSTALL_TIMEOUT_S = 600


def _base_python() -> str:
    """The interpreter behind this one (a venv's python makes venvs from its base)."""
    return getattr(sys, "_base_executable", None) or sys.executable


def _clean_env(extra: dict[str, str]) -> dict[str, str]:
    """This process's environment without anything that would leak the repository or the
    project's venv into the image's (PYTHONPATH, VIRTUAL_ENV, EQUIGSPR_ settings)."""
    env = {
        k: v
        for k, v in os.environ.items()
        if k not in ("PYTHONPATH", "PYTHONHOME", "VIRTUAL_ENV", "PYTHONSTARTUP") and not k.startswith("EQUIGSPR_")
    }
    env.update(extra)
    return env


@pytest.fixture(scope="module")
def dockerfile() -> Dockerfile:
    return Dockerfile(REPO / "Dockerfile")


@pytest.fixture(scope="module")
def image(tmp_path_factory, dockerfile: Dockerfile) -> Iterator[dict[str, Path]]:
    """Build the image's /opt/venv in tmp; returns {"root", "venv", "log"}."""
    root = tmp_path_factory.mktemp("image")
    src, venv, log = root / "src", root / "opt-venv", root / "build.log"
    builder = dockerfile.stage("builder")
    workdirs = [i.rest for i in builder.instructions if i.cmd == "WORKDIR"]
    assert workdirs == ["/src"], "the builder works in /src (the test stands tmp/src in for it)"
    copy_context(dockerfile, builder, REPO, src, DockerIgnore(REPO / ".dockerignore"))
    env = dockerfile.env_of(builder, VARIANT=VARIANT)
    env.update(VARIANT=VARIANT, VIRTUAL_ENV=str(venv), PYTHON=_base_python())
    env = _clean_env(env) | {"VIRTUAL_ENV": str(venv)}
    runs = [i for i in builder.all("RUN") if "install-runtime.sh" in i.rest]
    assert len(runs) == 2
    t0 = time.perf_counter()
    with log.open("w") as fh:
        for ins in runs:
            fh.write(f"$ {ins.rest}\n")
            fh.flush()
            out = subprocess.run(
                ["sh", "-c", ins.rest], cwd=src, env=env, stdout=fh, stderr=subprocess.STDOUT, timeout=INSTALL_TIMEOUT_S
            )
            if out.returncode != 0:
                pytest.fail(f"Dockerfile line {ins.line} failed (rc {out.returncode}):\n{log.read_text()[-6000:]}")
    print(f"image environment built in {time.perf_counter() - t0:.1f} s")
    yield {"root": root, "venv": venv, "log": log}
    shutil.rmtree(venv, ignore_errors=True)  # ~300 MB; the logs stay for a look after a failure


def _py(image: dict[str, Path], code: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [str(image["venv"] / "bin" / "python"), "-c", code],
        cwd=image["root"],
        env=_clean_env({}),
        capture_output=True,
        text=True,
        timeout=120,
    )


def test_torch_is_not_importable(image) -> None:
    out = _py(image, "import torch")
    assert out.returncode != 0 and "ModuleNotFoundError" in out.stderr, out.stdout + out.stderr
    for module in ("onnx", "onnxscript", "matplotlib", "tqdm"):
        out = _py(image, f"import importlib.util, sys; sys.exit(importlib.util.find_spec({module!r}) is not None)")
        assert out.returncode == 0, f"{module} is importable in the serving environment"


def test_service_app_imports_from_the_venv_without_torch(image) -> None:
    out = _py(
        image,
        "import sys, service, service.app, onnxruntime; "
        "print(service.__file__); print('torch' in sys.modules); print(onnxruntime.get_available_providers())",
    )
    assert out.returncode == 0, out.stderr
    where, torch_loaded, providers = out.stdout.strip().splitlines()
    assert Path(where).is_relative_to(image["venv"]), f"service imported from {where}, not the image's venv"
    assert torch_loaded == "False"
    assert "CPUExecutionProvider" in providers


def test_environment_is_exactly_the_lock(image) -> None:
    out = _py(
        image,
        "import json, importlib.metadata as md; "
        "print(json.dumps({d.metadata['Name']: d.version for d in md.distributions()}))",
    )
    installed = {k.lower().replace("_", "-"): v for k, v in json.loads(out.stdout).items()}
    locked = {}
    for line in (REPO / "requirements" / "serve.txt").read_text().splitlines():
        line = line.split("#", 1)[0].strip()
        if line:
            name, _, version = line.partition("==")
            locked[name.lower().replace("_", "-")] = version
    assert installed.pop("equigspr") == "0.1.0"
    for tool in ("pip", "setuptools", "wheel"):
        installed.pop(tool, None)
    assert installed == locked
    assert "onnxruntime-gpu" not in installed


def test_shipped_models_are_in_the_installed_package(image) -> None:
    out = _py(
        image,
        "import importlib.resources as r; m = r.files('service') / 'models'; "
        "print(sorted(p.name for p in m.iterdir() if p.name.endswith('.onnx')))",
    )
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == str(
        sorted(f"{p}{part}.onnx" for p in ("indoor", "outdoor") for part in ("", ".encoder", ".head"))
    )


# -- the image's CMD serves --------------------------------------------------------------------


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _get(url: str, timeout: float = 5.0) -> tuple[int, bytes]:
    try:
        with urllib.request.urlopen(url, timeout=timeout) as r:
            return r.status, r.read()
    except urllib.error.HTTPError as e:
        return e.code, e.read()
    except (urllib.error.URLError, ConnectionError, TimeoutError, socket.timeout):
        return 0, b""


def _wait_for(url: str, proc: subprocess.Popen, timeout_s: float, log: Path) -> float:
    t0 = time.perf_counter()
    while time.perf_counter() - t0 < timeout_s:
        if proc.poll() is not None:
            pytest.fail(f"server exited with {proc.returncode} before {url} answered 200:\n{log.read_text()[-4000:]}")
        if _get(url, timeout=2.0)[0] == 200:
            return time.perf_counter() - t0
        time.sleep(0.25)
    pytest.fail(f"{url} did not answer 200 within {timeout_s} s:\n{log.read_text()[-4000:]}")


def _room(rng: np.random.Generator, n: int) -> np.ndarray:
    """Points on the floor, two walls and two boxes of a 4 x 3 x 2.5 m room (float32, metres)."""
    u = rng.uniform(size=(n, 2))
    part = rng.integers(0, 5, size=n)
    pts = np.empty((n, 3))
    pts[part == 0] = np.c_[u[part == 0] * [4.0, 3.0], np.zeros((part == 0).sum())]  # floor
    pts[part == 1] = np.c_[u[part == 1, 0] * 4.0, np.zeros((part == 1).sum()), u[part == 1, 1] * 2.5]  # wall y=0
    pts[part == 2] = np.c_[np.zeros((part == 2).sum()), u[part == 2, 0] * 3.0, u[part == 2, 1] * 2.5]  # wall x=0
    pts[part == 3] = np.c_[1.0 + u[part == 3, 0] * 0.8, 1.0 + u[part == 3, 1] * 0.6, np.full((part == 3).sum(), 0.9)]
    pts[part == 4] = np.c_[np.full((part == 4).sum(), 2.5), 1.8 + u[part == 4, 0] * 0.7, u[part == 4, 1] * 1.4]
    return (pts + rng.normal(scale=0.003, size=pts.shape)).astype(np.float32)


def _point_array(points: np.ndarray) -> dict:
    data = np.ascontiguousarray(points, dtype="<f4").tobytes()
    return {
        "data": base64.b64encode(data).decode("ascii"),
        "dtype": "float32",
        "count": int(points.shape[0]),
        "compression": "none",
    }


def test_image_cmd_serves_healthz_readyz_register(image, dockerfile: Dockerfile) -> None:
    runtime_env = dockerfile.env_of(dockerfile.final, VARIANT=VARIANT)
    (cmd,) = dockerfile.final.all("CMD")
    port = _free_port()
    env = _clean_env({k: v for k, v in runtime_env.items() if k != "PATH"})
    env.update(
        {
            "PATH": f"{image['venv'] / 'bin'}{os.pathsep}{os.environ.get('PATH', '')}",
            "VIRTUAL_ENV": str(image["venv"]),
            "EQUIGSPR_HOST": "127.0.0.1",  # loopback only here; the image binds 0.0.0.0
            "PORT": str(port),  # what a platform sets; the image's CMD passes it as --port
            # modest CPU on a shared machine (in a pod these follow the CPU request)
            "EQUIGSPR_INTRA_OP_THREADS": "1",
            "EQUIGSPR_CPU_THREADS": "1",
        }
    )
    assert env["EQUIGSPR_PROVIDERS"] == "cpu"
    log = image["root"] / "serve.log"
    base = f"http://127.0.0.1:{port}"
    with log.open("w") as fh:
        proc = subprocess.Popen(cmd.exec_form(), cwd=image["root"], env=env, stdout=fh, stderr=subprocess.STDOUT)
    try:
        t_health = _wait_for(f"{base}/healthz", proc, 60, log)
        t_ready = _wait_for(f"{base}/readyz", proc, 120, log)
        print(f"/healthz after {t_health:.1f} s, /readyz after {t_ready:.1f} s more")

        # the HEALTHCHECK one-liner passes against the ready server
        (hc,) = [i for s in dockerfile.chain(dockerfile.final) for i in s.all("HEALTHCHECK")]
        check = subprocess.run(hc.exec_form(), env=env, cwd=image["root"], capture_output=True, timeout=30)
        assert check.returncode == 0, check.stderr

        rng = np.random.default_rng(7)
        source = _room(rng, 6000)
        angle = np.deg2rad(12.0)
        R = np.array([[np.cos(angle), -np.sin(angle), 0.0], [np.sin(angle), np.cos(angle), 0.0], [0.0, 0.0, 1.0]])
        t = np.array([0.20, -0.10, 0.05])
        target = (_room(rng, 6000).astype(np.float64) @ R.T + t).astype(np.float32)
        body = json.dumps(
            {"source": _point_array(source), "target": _point_array(target), "profile": "indoor"}
        ).encode()
        req = urllib.request.Request(f"{base}/register", data=body, headers={"Content-Type": "application/json"})
        t0 = time.perf_counter()
        try:
            with urllib.request.urlopen(req, timeout=60) as r:
                status, payload = r.status, json.loads(r.read())
        except urllib.error.HTTPError as e:
            pytest.fail(f"/register answered {e.code}: {e.read()[:2000]!r}")
        latency = time.perf_counter() - t0
        assert status == 200
        T = np.asarray(payload["T_target_source"], dtype=np.float64)
        assert T.shape == (4, 4) and np.isfinite(T).all()
        np.testing.assert_allclose(T[3], [0.0, 0.0, 0.0, 1.0], atol=1e-6)
        np.testing.assert_allclose(T[:3, :3].T @ T[:3, :3], np.eye(3), atol=1e-4)
        re_deg = np.degrees(np.arccos(np.clip((np.trace(T[:3, :3].T @ R) - 1) / 2, -1, 1)))
        te_cm = 100 * np.linalg.norm(T[:3, 3] - t)
        print(
            f"/register: {latency * 1000:.0f} ms, RE {re_deg:.2f} deg, TE {te_cm:.1f} cm, "
            f"fitness {payload.get('fitness')}, model {payload.get('model')}"
        )

        status, metrics = _get(f"{base}/metrics")
        assert status == 200 and b"# TYPE" in metrics
        rss = (
            next(
                (
                    ln.split()[1]
                    for ln in Path(f"/proc/{proc.pid}/status").read_text().splitlines()
                    if ln.startswith("VmHWM:")
                ),
                "?",
            )
            if Path(f"/proc/{proc.pid}/status").exists()
            else "?"
        )
        print(f"server peak RSS {rss} kB")
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)  # what Kubernetes and `docker stop` send
            try:
                proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(timeout=10)
                pytest.fail(f"server did not stop within 20 s of SIGTERM:\n{log.read_text()[-4000:]}")
    # uvicorn shuts down gracefully, then re-raises the signal: exit by SIGTERM (143 in Docker)
    # after "Finished server process" is the clean way; anything else is not
    text = log.read_text()
    assert proc.returncode in (0, -signal.SIGTERM), f"exit {proc.returncode} on SIGTERM:\n{text[-4000:]}"
    assert "Application shutdown complete" in text and "Finished server process" in text, text[-4000:]
