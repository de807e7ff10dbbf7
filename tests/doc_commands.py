"""Check documented command lines without running them (the helper process of ``tests/test_docs.py``).

``python tests/doc_commands.py COMMANDS.json`` reads ``[{"id": ..., "argv": [...], "env": {...}}, ...]`` and prints
one JSON line per command: ``{"id": ..., "ok": bool, "detail": str}``. It runs in the documentation's working folder
(links to the checkout's ``.venv``, ``bench/`` and ``configs/``), so relative paths resolve as they would for a user.

What "check" means, per program:

* ``python -m MODULE ARGS`` / ``python SCRIPT ARGS`` / the console scripts ``glfeat``, ``glfeat-serve``,
  ``glfeat-client``: the program runs in this process until it has parsed its arguments: the first successful
  top-level ``ArgumentParser.parse_args`` (or ``parse_known_args``) stops it there, so nothing is trained, measured
  or served. ``--help`` passes. Then what argparse cannot know: ``glfeat serve``'s settings must validate, the
  evaluation's ``--methods`` must be known methods, a training ``--config`` must load, a bench ``--preset`` must be
  a preset. ``python -c CODE`` must compile.
* ``make TARGET ...``: ``make -n`` in the checkout must succeed.
* ``docker build``: the Dockerfile exists and every ``--build-arg`` is one of its ``ARG``s; ``docker run``: the
  arguments after the image must be accepted by ``glfeat serve`` (the image's entry point); ``docker compose``: every
  ``--profile`` and ``--scale`` service exists in ``docker-compose.yml``.
* ``pip install``: every local path it names exists.

Every path argument under ``bench/``, ``configs/`` or ``docker/`` must exist. Any other program is an error: a block
with a command no checker knows must be read-only (``text``/``console``) or run for real.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib.metadata
import io
import json
import os
import re
import runpy
import subprocess
import sys
import traceback
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
CONSOLE_SCRIPTS = ("glfeat", "glfeat-serve", "glfeat-client")
CHECKED_PREFIXES = ("bench/", "configs/", "docker/")


class Parsed(Exception):
    """Raised by the patched parser once a program's arguments are parsed."""

    def __init__(self, parser: argparse.ArgumentParser, namespace: argparse.Namespace):
        super().__init__(parser.prog)
        self.parser = parser
        self.namespace = namespace


_parse_args = argparse.ArgumentParser.parse_args
_parse_known_args = argparse.ArgumentParser.parse_known_args
_depth = 0


def _patched_parse_args(self, args=None, namespace=None):
    global _depth
    _depth += 1
    try:
        ns = _parse_args(self, args, namespace)
    finally:
        _depth -= 1
    raise Parsed(self, ns)


def _patched_parse_known_args(self, args=None, namespace=None):
    global _depth
    _depth += 1
    try:
        ns, extras = _parse_known_args(self, args, namespace)
    finally:
        _depth -= 1
    if _depth == 0:  # a program's own top-level call (sub-parsers and parse_args come here nested)
        raise Parsed(self, ns)
    return ns, extras


argparse.ArgumentParser.parse_args = _patched_parse_args
argparse.ArgumentParser.parse_known_args = _patched_parse_known_args


# --------------------------------------------------------------------------------------- checks after parsing
def _post_check(parsed: Parsed) -> str:
    prog, ns = parsed.parser.prog, parsed.namespace
    if prog == "glfeat serve":
        from glfeat_service.settings import Settings

        Settings(**vars(ns))
        return "settings valid"
    if prog.startswith("python -m glfeat.evaluation") and hasattr(ns, "methods"):
        from glfeat.evaluation.baselines import METHODS

        unknown = [m for m in ns.methods if m not in METHODS]
        if unknown or len(set(ns.methods)) != len(ns.methods):
            raise ValueError(f"methods {ns.methods}: unknown {unknown} or duplicated; known: {sorted(METHODS)}")
        return f"methods {ns.methods} known"
    if prog.startswith("python -m glfeat.training") and getattr(ns, "config", None) is not None:
        from glfeat.training.config import load_config

        load_config(ns.config)
        return f"config {ns.config} loads"
    if getattr(ns, "preset", None):
        from glfeat_contract.options import PRESETS

        if ns.preset not in PRESETS:
            raise ValueError(f"preset {ns.preset!r} unknown; known: {sorted(PRESETS)}")
        return f"preset {ns.preset} known"
    return "arguments parsed"


def _run_until_parsed(what: str, call) -> str:
    """Run ``call`` (a program) until it has parsed its arguments."""
    out, err = io.StringIO(), io.StringIO()
    try:
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            call()
    except Parsed as parsed:
        return _post_check(parsed)
    except SystemExit as exc:
        if exc.code in (0, None) and "usage:" in out.getvalue():
            return "--help"
        raise ValueError(f"{what} exited with {exc.code!r}: {err.getvalue().strip()[-800:]}") from None
    raise ValueError(f"{what} returned without parsing its arguments (stdout {out.getvalue()[-300:]!r})")


def _python(args: list[str]) -> str:
    if not args:
        raise ValueError("python without arguments")
    if args[0] == "-c":
        compile(args[1], "<-c>", "exec")
        return "compiles"
    if args[0] == "-m":
        module, rest = args[1], args[2:]
        sys.argv = [module, *rest]
        return _run_until_parsed(f"python -m {module}", lambda: runpy.run_module(module, run_name="__main__"))
    script, rest = Path(args[0]), args[1:]
    if not script.is_file():
        raise ValueError(f"no script {script}")
    sys.argv = [str(script), *rest]
    sys.path.insert(0, str(script.resolve().parent))
    try:
        return _run_until_parsed(f"python {script}", lambda: runpy.run_path(str(script), run_name="__main__"))
    finally:
        sys.path.pop(0)


def _console_script(name: str, args: list[str]) -> str:
    (ep,) = [ep for ep in importlib.metadata.entry_points(group="console_scripts") if ep.name == name]
    main = ep.load()
    sys.argv = [name, *args]
    return _run_until_parsed(name, main)


def _make(args: list[str]) -> str:
    proc = subprocess.run(["make", "-n", "-C", str(REPO), *args], capture_output=True, text=True, timeout=60)
    if proc.returncode != 0:
        raise ValueError(f"make -n {' '.join(args)}: {proc.stderr.strip()[-500:]}")
    return "make -n passes"


#: ``docker run`` options that take a value (the rest of the options used in the docs are flags)
_DOCKER_RUN_VALUES = {"-p", "--publish", "-e", "--env", "--cpus", "--gpus", "--name", "-v", "--volume", "-m",
                      "--memory", "--network", "--user", "-w", "--workdir", "--entrypoint"}  # fmt: skip


def _docker(args: list[str]) -> str:
    if args[:1] == ["build"]:
        dockerfile = REPO / args[args.index("-f") + 1] if "-f" in args else REPO / "Dockerfile"
        declared = set(re.findall(r"^ARG\s+([A-Za-z_][A-Za-z0-9_]*)", dockerfile.read_text(), re.M))
        given = [args[i + 1].split("=", 1)[0] for i, a in enumerate(args) if a == "--build-arg"]
        unknown = sorted(set(given) - declared)
        if unknown:
            raise ValueError(f"build args {unknown} are not ARGs of {dockerfile.name} ({sorted(declared)})")
        if not (REPO / args[-1]).is_dir():
            raise ValueError(f"build context {args[-1]} is not a folder")
        return f"build args {given} declared"
    if args[:1] == ["run"]:
        i = 1
        while i < len(args) and args[i].startswith("-"):
            i += 2 if args[i] in _DOCKER_RUN_VALUES else 1
        if i >= len(args):
            raise ValueError("docker run without an image")
        return "image entry point: " + _console_script("glfeat-serve", args[i + 1 :])
    if args[:1] == ["compose"]:
        import yaml

        compose = yaml.safe_load((REPO / "docker-compose.yml").read_text())
        services = compose["services"]
        profiles = {p for s in services.values() for p in s.get("profiles", [])}
        asked = [args[i + 1] for i, a in enumerate(args) if a == "--profile"]
        scaled = [args[i + 1].split("=", 1)[0] for i, a in enumerate(args) if a == "--scale"]
        bad = [p for p in asked if p not in profiles] + [s for s in scaled if s not in services]
        if bad:
            raise ValueError(
                f"{bad} not in docker-compose.yml (profiles {sorted(profiles)}, services {sorted(services)})"
            )
        return f"profiles {asked} and services {scaled} exist"
    raise ValueError(f"no checker for docker {args[:1]}")


def _pip(args: list[str]) -> str:
    if args[:1] != ["install"]:
        raise ValueError(f"no checker for pip {args[:1]}")
    paths = [re.sub(r"\[.*\]$", "", a) for a in args[1:] if not a.startswith("-") and ("/" in a or a == ".")]
    missing = [p for p in paths if not (REPO / p).exists()]
    if missing:
        raise ValueError(f"pip install: no {missing} in the checkout")
    return f"paths {paths} exist"


def _shell(args: list[str]) -> str:
    """``sh SCRIPT [ARGS]``: a script of the checkout that the shell parses (``sh -n``: read, not run)."""
    if not args or not (REPO / args[0]).is_file():
        raise ValueError(f"sh: no script {args[:1]} in the checkout")
    result = subprocess.run(["sh", "-n", str(REPO / args[0])], capture_output=True, text=True, check=False)
    if result.returncode != 0:
        raise ValueError(f"sh -n {args[0]}: {result.stderr.strip()}")
    return f"{args[0]} parses"


def check(argv: list[str]) -> str:
    missing = [a for a in argv if a.startswith(CHECKED_PREFIXES) and not (REPO / a).exists()]
    if missing:
        raise ValueError(f"no {missing} in the checkout")
    prog, args = argv[0], argv[1:]
    name = Path(prog).name
    if re.fullmatch(r"python3?(\.\d+)?", name):
        return _python(args)
    if name in CONSOLE_SCRIPTS:
        return _console_script(name, args)
    if name == "make":
        return _make(args)
    if name == "docker":
        return _docker(args)
    if name == "pip":
        return _pip(args)
    if name == "sh":
        return _shell(args)
    raise ValueError(f"no checker for {prog!r}: run the block for real or make it read-only")


def main() -> int:
    commands = json.loads(Path(sys.argv[1]).read_text())
    saved_argv, saved_env = list(sys.argv), dict(os.environ)
    for command in commands:
        os.environ.update(command.get("env", {}))
        try:
            result = {"id": command["id"], "ok": True, "detail": check(command["argv"])}
        except Exception as exc:  # a failed check of one command must not hide the others
            detail = f"{type(exc).__name__}: {exc}"
            if not isinstance(exc, ValueError):
                detail += "\n" + traceback.format_exc(limit=-3)
            result = {"id": command["id"], "ok": False, "detail": detail}
        finally:
            sys.argv = list(saved_argv)
            os.environ.clear()
            os.environ.update(saved_env)
        print(json.dumps(result), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
