"""Print the run-time requirements of the given pyproject.toml files, one a line, for ``pip install -r``.

The image's dependency layer is built from this list before any source is copied in, so that editing the code does
not reinstall the dependencies. ``torch`` is left out (the Dockerfile installs it first, from the index that matches
the image's variant) and so are the tree's own distributions (glfeat-contract, glfeat, glfeat-service,
glfeat-client), which the Dockerfile installs from the source afterwards, without dependencies.

    python docker/deps.py contract/pyproject.toml pyproject.toml service/pyproject.toml clients/pyproject.toml
"""

from __future__ import annotations

import re
import sys
import tomllib

#: Installed on their own: torch from the variant's index, the in-tree distributions from the source.
TORCH = {"torch"}
IN_TREE = {"glfeat", "glfeat-contract", "glfeat-service", "glfeat-client"}


def requirement_name(requirement: str) -> str:
    """The normalised project name at the start of a PEP 508 requirement."""
    match = re.match(r"\s*([A-Za-z0-9][A-Za-z0-9._-]*)", requirement)
    if not match:
        raise ValueError(f"not a requirement: {requirement!r}")
    return re.sub(r"[-_.]+", "-", match.group(1)).lower()


def requirements(paths: list[str]) -> list[str]:
    """The ``[project] dependencies`` of the files, in order, without duplicates, torch or in-tree distributions
    (the in-tree names plus the names of the given projects themselves)."""
    projects, found = set(), []
    for path in paths:
        with open(path, "rb") as f:
            project = tomllib.load(f)["project"]
        projects.add(requirement_name(project["name"]))
        found.extend(project.get("dependencies", []))
    skip = TORCH | IN_TREE | projects
    seen, out = set(), []
    for req in found:
        if requirement_name(req) in skip or req in seen:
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
