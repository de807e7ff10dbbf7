"""Print the run-time requirements of the given pyproject.toml files, one a line, for ``pip install -r``.

The image's dependency layer is built from this list before any source is copied in, so that editing the code does
not reinstall the dependencies. ``torch`` is left out (the Dockerfile installs it first, from the index that matches
the image's variant) and so are the project's own packages.

    python docker/deps.py pyproject.toml clients/pyproject.toml > requirements.txt
"""

from __future__ import annotations

import re
import sys
import tomllib

SKIP = {"torch"}


def requirement_name(requirement: str) -> str:
    """The normalised project name at the start of a PEP 508 requirement."""
    match = re.match(r"\s*([A-Za-z0-9][A-Za-z0-9._-]*)", requirement)
    if not match:
        raise ValueError(f"not a requirement: {requirement!r}")
    return re.sub(r"[-_.]+", "-", match.group(1)).lower()


def requirements(paths: list[str]) -> list[str]:
    projects, found = set(), []
    for path in paths:
        with open(path, "rb") as f:
            project = tomllib.load(f)["project"]
        projects.add(requirement_name(project["name"]))
        found.extend(project.get("dependencies", []))
    seen, out = set(), []
    for req in found:
        if requirement_name(req) in SKIP | projects or req in seen:
            continue
        seen.add(req)
        out.append(req)
    return out


def main(argv: list[str]) -> int:
    if not argv:
        print(__doc__, file=sys.stderr)
        return 2
    print("\n".join(requirements(argv)))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
