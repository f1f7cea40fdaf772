"""Execution providers on the shipped models (CUDA asked for on a CPU machine falls back
to CPU and says so; require_cuda refuses to start), ``equigspr serve`` on the shipped
defaults, and the rule that service/ never imports torch."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import httpx
import numpy as np
import onnxruntime as ort
import pytest

from model.engine.onnx_engine import ProviderError
from model.geometry import pointio
from service.app import create_app

from .conftest import free_port
from .fakes import NO_FITNESS_FLOOR, box_scene, make_settings, running_app
from .test_api_contract import check_result

REPO = Path(__file__).resolve().parents[2]
HAS_CUDA = "CUDAExecutionProvider" in ort.get_available_providers()


@pytest.mark.anyio
@pytest.mark.skipif(HAS_CUDA, reason="checks the CPU fallback; this machine has CUDA")
async def test_cuda_requested_falls_back_to_cpu_and_says_so() -> None:
    settings = make_settings(providers=["cuda", "cpu"], registration=NO_FITNESS_FLOOR)  # unrelated scenes below
    async with running_app(settings, engines=None) as (client, _):  # the shipped ONNX models
        r = await client.get("/v1/models")
        assert r.status_code == 200
        models = r.json()["models"]
        assert set(models) == {"indoor", "outdoor"}
        for profile, m in models.items():
            assert m["execution_provider"] == "CPUExecutionProvider"
            assert m["providers"] == ["CPUExecutionProvider"]
            assert m["requested_providers"] == ["CUDAExecutionProvider", "CPUExecutionProvider"]
            assert m["fallback"] is True
            assert m["profile"] == profile and m["n_points"] == 1024 and m["file"] == f"{profile}.onnx"
            assert m["voxel_size"] == {"indoor": 0.05, "outdoor": 0.3}[profile]
        assert (await client.get("/readyz")).json()["models"] == {
            "indoor": "CPUExecutionProvider",
            "outdoor": "CPUExecutionProvider",
        }
        # the real network answers (only the shape of the answer is checked here)
        rng = np.random.default_rng(0)
        from service.codecs import encode_point_array

        body = {
            "source": encode_point_array(box_scene(rng, 3000)),
            "target": encode_point_array(box_scene(rng, 3000)),
            "refine": False,
        }
        r = await client.post("/register", json=body)
        assert r.status_code == 200, r.text
        res = check_result(r.json())
        assert r.json()["model"]["execution_provider"] == "CPUExecutionProvider"
        assert res.shape == (4, 4)


@pytest.mark.anyio
@pytest.mark.skipif(HAS_CUDA, reason="this machine has CUDA")
async def test_require_cuda_refuses_to_start() -> None:
    app = create_app(make_settings(require_cuda=True))
    with pytest.raises(ProviderError, match="CUDAExecutionProvider"):
        async with app.router.lifespan_context(app):
            pass


def _env(**extra: str) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("EQUIGSPR_")}
    env.update({"EQUIGSPR_LOG_LEVEL": "WARNING", "EQUIGSPR_CPU_THREADS": "2", **extra})
    return env


@pytest.mark.skipif(HAS_CUDA, reason="this machine has CUDA")
def test_cli_serve_require_cuda_exits_with_a_clear_error() -> None:
    proc = subprocess.run(
        [sys.executable, "-m", "service.cli", "serve", "--port", str(free_port())],
        cwd=REPO,
        env=_env(EQUIGSPR_REQUIRE_CUDA="1"),
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode != 0
    assert "EQUIGSPR_REQUIRE_CUDA" in proc.stderr and "CUDAExecutionProvider" in proc.stderr


def test_cli_serve_on_the_shipped_models(tmp_path: Path) -> None:
    """`equigspr serve --host --port`, then `curl -F source=@a.ply -F target=@b.ply`."""
    port = free_port()
    proc = subprocess.Popen(
        [sys.executable, "-m", "service.cli", "serve", "--host", "127.0.0.1", "--port", str(port)],
        cwd=REPO,
        env=_env(),
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    url = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + 90
        ready = False
        while time.monotonic() < deadline and proc.poll() is None:
            try:
                ready = httpx.get(f"{url}/readyz", timeout=2).status_code == 200
            except httpx.HTTPError:
                pass
            if ready:
                break
            time.sleep(0.2)
        assert ready, f"server not ready; rc={proc.poll()}"
        rng = np.random.default_rng(1)
        pointio.write_ply(tmp_path / "a.ply", box_scene(rng, 3000))
        pointio.write_ply(tmp_path / "b.ply", box_scene(rng, 3000))
        with open(tmp_path / "a.ply", "rb") as a, open(tmp_path / "b.ply", "rb") as b:
            r = httpx.post(f"{url}/register", files={"source": a, "target": b}, timeout=120)
        assert r.status_code == 200, r.text
        check_result(r.json())
        assert r.json()["model"]["version"].startswith("indoor")
        models = httpx.get(f"{url}/v1/models").json()["models"]
        assert {m["file"] for m in models.values()} == {"indoor.onnx", "outdoor.onnx"}
    finally:
        proc.terminate()
        try:
            out, _ = proc.communicate(timeout=20)
        except subprocess.TimeoutExpired:
            proc.kill()
            out, _ = proc.communicate()
    assert proc.returncode in (0, -15), out[-3000:]


def test_service_never_imports_torch() -> None:
    code = (
        "import sys\n"
        "import service.app, service.cli, model.engine.onnx_engine, service.local, service.codecs, service.batching, service.settings\n"
        "from service.app import create_app\n"
        "from service.settings import Settings\n"
        "app = create_app(Settings())\n"
        "service.cli.build_parser()\n"
        "from fastapi.testclient import TestClient\n"
        "with TestClient(app) as c:\n"
        "    assert c.get('/healthz').status_code == 200\n"
        "bad = sorted(m for m in sys.modules if m == 'torch' or m.startswith('torch.'))\n"
        "assert not bad, bad\n"
        "print('ok')\n"
    )
    proc = subprocess.run(
        [sys.executable, "-c", code], cwd=REPO, env=_env(), capture_output=True, text=True, timeout=120
    )
    assert proc.returncode == 0 and proc.stdout.strip().endswith("ok"), proc.stderr[-3000:]
