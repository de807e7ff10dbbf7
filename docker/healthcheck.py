#!/usr/bin/env python3
"""Container health check: exit 0 when the service on this container answers ``GET /readyz`` with 200.

Standard library only (the image has no curl). The port is ``GLFEAT_PORT`` (default 8000), the same variable the
service binds to; the check always asks the loopback address, whatever ``GLFEAT_HOST`` is.
"""

from __future__ import annotations

import os
import sys
import urllib.error
import urllib.request


def main() -> int:
    port = os.environ.get("GLFEAT_PORT", "8000")
    try:
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/readyz", timeout=3.0) as response:
            return 0 if response.status == 200 else 1
    except (urllib.error.URLError, OSError, ValueError) as err:
        print(f"not ready: {err}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
