"""Decoding and preparing a large, highly compressible image stays within a memory bound: the image is decoded once
into uint8 and resized strip by strip, so no full-size float copy exists. Measured in a fresh subprocess (peak RSS
growth, ``VmHWM``), so that nothing else in the test process counts."""

from __future__ import annotations

import io
import subprocess
import sys
import textwrap

import numpy as np
from PIL import Image

from .test_uvicorn import ROOT

MiB = 1024 * 1024
SIDE = 6300

CHILD = textwrap.dedent(
    """
    import gc, sys, resource
    import numpy as np, torch
    import glfeat
    from glfeat_service import Settings
    from glfeat_service.runtime import Runtime

    def hwm():
        for line in open("/proc/self/status"):
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) * 1024
    torch.set_num_threads(1)
    data = open(sys.argv[1], "rb").read()
    settings = Settings()
    runtime = Runtime(settings, glfeat.GLFeat().eval())
    runtime.setup()
    small = np.full((64, 64, 3), 7, np.uint8)
    from glfeat_service import pipeline
    pipeline.prepare(runtime.model, small, runtime.config(resize=32))  # imports and first-call allocations
    gc.collect()
    before = hwm()
    prepared = runtime.decode_and_prepare(data, "image/png", runtime.config(resize=2048))
    after = hwm()
    print(prepared.width, prepared.height, prepared.image_size, after - before)
    runtime.shutdown()
    """
)


def make_png(path) -> int:
    buf = io.BytesIO()
    Image.fromarray(np.zeros((SIDE, SIDE, 3), np.uint8)).save(buf, "PNG", optimize=True)
    path.write_bytes(buf.getvalue())
    return len(buf.getvalue())


def test_large_png_with_resize_stays_within_300_mib(tmp_path):
    png = tmp_path / "zeros.png"
    size = make_png(png)
    assert size < 400_000
    run = subprocess.run([sys.executable, "-c", CHILD, str(png)], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr[-3000:]
    fields = run.stdout.strip().rsplit(" ", 1)
    growth = int(fields[1])
    assert fields[0].startswith("2048 2048 (6300, 6300)"), run.stdout
    assert growth <= 300 * MiB, f"peak RSS grew by {growth / MiB:.0f} MiB"
