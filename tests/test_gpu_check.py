"""The prepared GPU check (``bench/gpu_check.py``) works before its first device: its steps on the CPU."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "bench"))

import gpu_check  # noqa: E402


def test_equality_step_compares_paths(alike_model, graffiti):
    out = gpu_check.equality(alike_model, graffiti)
    assert out["fast_vs_dense"]["within_1px"] == 1.0
    assert out["fast_vs_dense"]["cosine_min"] > 0.9999
    assert out["batched_bit_exact"] is True
    if alike_model.resolve_precision() != "float32":
        low = out[f"{alike_model.resolve_precision()}_vs_float32"]
        assert low["within_1px"] > 0.9 and low["cosine_median"] > 0.99


def test_a_failed_step_is_recorded_and_the_table_lists_every_figure():
    results = {"device_name": "test"}
    gpu_check.step(results, "ok", lambda: {"a": 1.5, "b": {"c": 2}})
    gpu_check.step(results, "broken", lambda: 1 / 0)
    assert "ZeroDivisionError" in results["broken"]["error"]
    table = gpu_check.markdown(results)
    assert "| ok / a | 1.5 |" in table and "| ok / b / c | 2 |" in table and "broken / error" in table


def test_a_step_that_exits_is_recorded_and_what_came_before_is_written(tmp_path):
    """A server that never gets ready ends its step with ``SystemExit``: the check records it and goes on, and the
    files on disk already hold every step so far."""

    def no_server():
        raise SystemExit("the service exited before it was ready")

    results = {"device_name": "test"}
    gpu_check.step(results, "first", lambda: {"x": 1.0}, out=tmp_path)
    gpu_check.step(results, "served", no_server, out=tmp_path)
    written = json.loads((tmp_path / "gpu_check.json").read_text())
    assert written["first"] == {"x": 1.0} and written["served"]["error"].startswith("SystemExit: the service exited")
    assert "served / error" in (tmp_path / "gpu_check.md").read_text()


def test_figures_the_budget_no_longer_fits_are_skipped(alike_model, graffiti):
    budget = gpu_check.Budget(60.0)
    budget.reserve_s = 59.0  # what later steps need leaves no time for these figures
    out = gpu_check.in_process(alike_model, graffiti, [1, 2], 1.0, False, budget)
    assert set(out) == {"640x480 b1", "640x480 b2", "1024x768 b1", "1024x768 b2"}
    assert set(out.values()) == {"skipped: budget"}


@pytest.mark.slow
def test_the_whole_check_runs_on_the_cpu(tmp_path, data_dir):
    cmd = [sys.executable, str(ROOT / "bench" / "gpu_check.py"), "--device", "cpu", "--quick"]
    subprocess.run([*cmd, "--out", str(tmp_path), "--data", str(data_dir)], check=True, timeout=600)
    results = json.loads((tmp_path / "gpu_check.json").read_text())
    assert {"equality", "in_process", "served", "onnxruntime_cuda"} <= set(results)
    assert results["served"]["images"] > 0 and results["served"]["errors"] == 0
    assert (tmp_path / "gpu_check.md").read_text().startswith("# GPU check")
