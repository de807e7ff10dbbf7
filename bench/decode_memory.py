"""Peak RSS growth of the service's decode + prepare step on a 6300 x 6300 all-zero PNG (~115 KB) with
``resize=2048``: one image, then ``--concurrent`` at once (threads, as the worker pool runs them), each in a fresh
process. ``--library`` measures the plain path for comparison (full decode, then ``GLFeat.prepare``).

    .venv/bin/python bench/decode_memory.py [--concurrent 4] [--library]
"""

from __future__ import annotations

import argparse
import io
import subprocess
import sys
import tempfile
import textwrap

import numpy as np
from PIL import Image

CHILD = textwrap.dedent(
    """
    import gc, sys, threading
    import numpy as np, torch
    import glfeat
    from glfeat_service import Settings, decode, pipeline
    from glfeat_service.runtime import Runtime

    def hwm():
        for line in open("/proc/self/status"):
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) * 1024
    torch.set_num_threads(1)
    data, n, library = open(sys.argv[1], "rb").read(), int(sys.argv[2]), sys.argv[3] == "1"
    runtime = Runtime(Settings(decode_workers=max(n, 1)), glfeat.GLFeat().eval())
    runtime.setup()
    pipeline.prepare(runtime.model, np.full((64, 64, 3), 7, np.uint8), runtime.config(resize=32))
    def one():
        config = runtime.config(resize=2048)
        if library:
            kind, width, height, _ = runtime.check_header(data, "image/png", config)
            runtime.model.prepare(decode.decode_pixels(data, kind, width, height), config)
        else:
            runtime.decode_and_prepare(data, "image/png", config)
    gc.collect()
    before = hwm()
    threads = [threading.Thread(target=one) for _ in range(n)]
    for t in threads: t.start()
    for t in threads: t.join()
    print(hwm() - before)
    runtime.shutdown()
    """
)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--concurrent", type=int, default=4)
    parser.add_argument("--library", action="store_true", help="also measure full decode + GLFeat.prepare")
    args = parser.parse_args()
    buf = io.BytesIO()
    Image.fromarray(np.zeros((6300, 6300, 3), np.uint8)).save(buf, "PNG", optimize=True)
    with tempfile.NamedTemporaryFile(suffix=".png") as f:
        f.write(buf.getvalue())
        f.flush()
        print(f"PNG 6300 x 6300 zeros: {len(buf.getvalue())} bytes, resize=2048")
        for library in [False, True] if args.library else [False]:
            for n in (1, args.concurrent):
                run = subprocess.run([sys.executable, "-c", CHILD, f.name, str(n), str(int(library))],
                                     capture_output=True, text=True, check=True)  # fmt: skip
                growth = int(run.stdout.split()[-1]) / 2**20
                path = "full decode + GLFeat.prepare" if library else "service decode_and_prepare"
                print(f"{path:30s} concurrent={n}: peak RSS growth {growth:7.0f} MiB")


if __name__ == "__main__":
    main()
