"""scripts/gpu_check.sh, the CUDA path's device checks: its --dry-run runs every step on CPU at tiny sizes."""

import json
import subprocess
import sys

from conftest import ONE_THREAD, ROOT


def test_the_dry_run_passes_every_step_a_cpu_can(tmp_path):  # no "cuda" in its name: gpu_check runs -k cuda
    result = subprocess.run(["bash", "scripts/gpu_check.sh", "--dry-run"], cwd=ROOT, capture_output=True, text=True,
                            timeout=900, env={**ONE_THREAD, "PYTHON": sys.executable, "OUT": str(tmp_path)})
    report = json.loads((tmp_path / "gpu_check.json").read_text())
    steps = report["steps"]
    assert list(steps) == ["pytest", "syncs", "graphs", "resumes", "benchmark"] and report["dry_run"]
    assert steps["graphs"]["status"] == "skipped"  # CUDA only
    assert all(steps[name]["status"] == "ok" for name in ("pytest", "syncs", "resumes")), steps
    assert steps["syncs"]["counted"] is False and steps["resumes"]["cpu_run_resumed_on_cuda"] == 3
    assert steps["resumes"]["world_model_resumed_equals_unbroken"] is True
    assert "passed" in steps["pytest"]["summary"]
    assert result.returncode == 0, (result.stdout[-3000:], json.dumps(report, indent=1)[-3000:])
    assert steps["benchmark"]["status"] == "ok" and steps["benchmark"]["k0"]["iteration_seconds"] > 0
    assert result.stdout.strip().splitlines()[-1].startswith("gpu_check: 5 of 5 steps ok or skipped")


def test_gpu_check_refuses_unknown_arguments():
    result = subprocess.run(["bash", "scripts/gpu_check.sh", "--fast"], cwd=ROOT, capture_output=True, text=True,
                            timeout=60, env={**ONE_THREAD, "PYTHON": sys.executable})
    assert result.returncode == 2 and "unknown argument --fast" in result.stderr
