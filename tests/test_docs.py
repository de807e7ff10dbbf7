"""The documentation's code blocks, run.

The fenced blocks of README.md, docs/*.md, service/README.md, clients/README.md and contract/README.md; the info
string of each says what happens to it (docs/development.md, "Documentation code blocks", says the same):

* ``python``: run, alone, by the checkout's ``.venv/bin/python``;
* ``bash``: run, alone, by ``bash -euo pipefail`` with ``.venv/bin`` first on PATH;
* ``bash slow`` / ``python slow``: run for real only by ``test_slow_block`` (``-m slow``: full benchmarks, minutes
  to an hour each); the default tests check each command line as for ``bash check``;
* ``bash check``: never run (hours of training, commands that overwrite the shipped weights, need a GPU or a Docker
  engine, or never return, like ``make serve``); each command line is checked by ``tests/doc_commands.py``: the
  program must accept the exact arguments (it runs until its argument parser has parsed them), ``make`` targets must
  pass ``make -n``, Docker build arguments, compose profiles and local paths must exist;
* any other info string (``text``, ``console``, ``yaml``, ``json``, ``mermaid``, ...): read only. Every fence must
  have an info string, so that each block's kind is a decision.

Blocks run in a fresh temporary folder holding ``a.jpg``, ``b.jpg``, ``query.jpg`` (views 0, 1 and 3 of the Strecha
scene Herz-Jesus-P8), ``photo.jpg`` (fountain-P11), ``images/`` (views 0-2 of Herz-Jesus-P8) and links to the
checkout's ``.venv``, ``bench/`` and ``configs/``, with ``GLFEAT_DATA`` (``$GLFEAT_DATA``, else ``../shared/data``
beside the checkout) and ``GLFEAT_SHARED_WEIGHTS`` set. A block that mentions ``127.0.0.1:8000``, ``curl`` or the
client gets a real service (``python -m glfeat_service`` on a free port, the shipped weights, started once per
session, ready when ``/readyz`` answers 200): ``127.0.0.1:8000`` in the block is replaced by its address and
``GLFEAT_URL`` points at it. Relative links between the documents (and their ``#anchors``) must resolve.
"""

from __future__ import annotations

import json
import os
import re
import shlex
import shutil
import socket
import subprocess
import sys
import time
import urllib.request
from dataclasses import dataclass
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
DOCS = [
    "README.md",
    *sorted(str(p.relative_to(REPO)) for p in (REPO / "docs").glob("*.md")),
    "service/README.md",
    "clients/README.md",
    "contract/README.md",
]
VENV_BIN = REPO / ".venv" / "bin"
PYTHON = str(VENV_BIN / "python") if (VENV_BIN / "python").exists() else sys.executable
DOC_ADDRESS = "127.0.0.1:8000"
RUN_LANGUAGES = ("python", "bash")
TAGS = ("slow", "check")
#: seconds a default block may take; a slow block
BLOCK_TIMEOUT_S, SLOW_TIMEOUT_S = 240, 4 * 3600


# ------------------------------------------------------------------------------------------------------ blocks
@dataclass(frozen=True)
class Block:
    doc: str
    line: int  # of the opening fence, 1-based
    language: str
    tags: tuple[str, ...]
    code: str

    @property
    def id(self) -> str:
        return f"{self.doc}:{self.line}"

    @property
    def runnable(self) -> bool:
        return self.language in RUN_LANGUAGES

    @property
    def kind(self) -> str:
        """``run``, ``slow``, ``check`` or ``read``."""
        if not self.runnable:
            return "read"
        return "slow" if "slow" in self.tags else "check" if "check" in self.tags else "run"

    @property
    def needs_service(self) -> bool:
        return bool(re.search(r"127\.0\.0\.1:8000|\bcurl\b|glfeat[-_]client", self.code))


_FENCE = re.compile(r"^(?P<indent> {0,3})(?P<fence>`{3,}|~{3,})(?P<info>.*)$")


def parse_blocks(doc: str, text: str) -> list[Block]:
    """The fenced code blocks of a Markdown text (CommonMark fences; the indentation of the fence removed)."""
    blocks, lines, i = [], text.splitlines(), 0
    while i < len(lines):
        m = _FENCE.match(lines[i])
        if not m:
            i += 1
            continue
        fence, indent, info, start = m["fence"], len(m["indent"]), m["info"].strip(), i
        body = []
        i += 1
        while i < len(lines) and not re.match(rf"^ {{0,3}}{fence[0]}{{{len(fence)},}}\s*$", lines[i]):
            line = lines[i]
            body.append(line[indent:] if line[:indent].isspace() or not indent else line.lstrip())
            i += 1
        words = info.split()
        blocks.append(Block(doc, start + 1, words[0] if words else "", tuple(words[1:]), "\n".join(body) + "\n"))
        i += 1
    return blocks


def all_blocks() -> list[Block]:
    return [b for doc in DOCS for b in parse_blocks(doc, (REPO / doc).read_text())]


BLOCKS = all_blocks()


def shell_commands(code: str) -> list[tuple[dict[str, str], list[str]]]:
    """``(env assignments, argv)`` of each command of a shell block (continuations joined, comments dropped,
    ``&&`` / ``;`` / ``|`` separate commands)."""
    commands = []
    for line in code.replace("\\\n", " ").splitlines():
        argv: list[str] = []
        for token in [*shlex.split(line, comments=True), ";"]:
            if token in ("&&", "||", ";", "|"):
                env = {}
                while argv and re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*=.*", argv[0]):
                    key, value = argv.pop(0).split("=", 1)
                    env[key] = value
                if argv:
                    commands.append((env, argv))
                argv = []
            else:
                argv.append(token)
    return commands


# --------------------------------------------------------------------------------------------------- fixtures
def _data_root() -> Path:
    return Path(os.environ.get("GLFEAT_DATA") or REPO.parent / "shared" / "data").resolve()


def _shared_weights() -> Path:
    return Path(os.environ.get("GLFEAT_SHARED_WEIGHTS") or REPO.parent / "shared" / "weights").resolve()


@pytest.fixture(scope="session")
def data_root() -> Path:
    root = _data_root()
    if not (root / "posed" / "strecha" / "Herz-Jesus-P8" / "images").is_dir():
        pytest.skip(f"real data not found at {root} (set GLFEAT_DATA)")
    return root


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _block_env(data_root: Path) -> dict[str, str]:
    env = dict(os.environ)
    env.pop("VIRTUAL_ENV", None)
    env.update(
        PATH=f"{VENV_BIN}{os.pathsep}{env.get('PATH', '')}",
        GLFEAT_DATA=str(data_root),
        GLFEAT_SHARED_WEIGHTS=str(_shared_weights()),
        PYTHONDONTWRITEBYTECODE="1",
    )
    return env


@pytest.fixture(scope="session")
def service(data_root, tmp_path_factory):
    """``python -m glfeat_service`` on a free port with the shipped weights; its address ``127.0.0.1:PORT``."""
    port = _free_port()
    log = tmp_path_factory.mktemp("service") / "service.log"
    with open(log, "wb") as out:
        proc = subprocess.Popen(
            [PYTHON, "-m", "glfeat_service", "--host", "127.0.0.1", "--port", str(port)],
            env=_block_env(data_root),
            stdout=out,
            stderr=subprocess.STDOUT,
        )
    try:
        deadline = time.monotonic() + 180
        while True:
            if proc.poll() is not None:
                pytest.fail(f"the service exited with {proc.returncode}:\n{log.read_text()[-3000:]}")
            try:
                with urllib.request.urlopen(f"http://127.0.0.1:{port}/readyz", timeout=2) as r:
                    if r.status == 200:
                        break
            except OSError:
                pass
            if time.monotonic() > deadline:
                pytest.fail(f"the service was not ready within 180 s:\n{log.read_text()[-3000:]}")
            time.sleep(0.3)
        yield f"127.0.0.1:{port}"
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def make_workspace(folder: Path, data_root: Path) -> Path:
    """The folder a documentation block runs in (see the module docstring)."""
    strecha = data_root / "posed" / "strecha"
    herz, fountain = strecha / "Herz-Jesus-P8" / "images", strecha / "fountain-P11" / "images"
    folder.mkdir(parents=True, exist_ok=True)
    for name, source in (("a.jpg", herz / "0000.jpg"), ("b.jpg", herz / "0001.jpg"), ("query.jpg", herz / "0003.jpg"),
                         ("photo.jpg", fountain / "0000.jpg")):  # fmt: skip
        shutil.copyfile(source, folder / name)
    (folder / "images").mkdir(exist_ok=True)
    for k in range(3):
        shutil.copyfile(herz / f"{k:04d}.jpg", folder / "images" / f"{k:04d}.jpg")
    for name in (".venv", "bench", "configs"):
        link = folder / name
        if not link.exists():
            link.symlink_to(REPO / name, target_is_directory=True)
    return folder


def run_block(block: Block, folder: Path, data_root: Path, address: str | None, timeout: float):
    code, env = block.code, _block_env(data_root)
    if address is not None:
        code = code.replace(DOC_ADDRESS, address)
        env["GLFEAT_URL"] = f"http://{address}"
    if block.language == "python":
        script, argv = folder / "block.py", [PYTHON, "block.py"]
    else:
        script, argv = folder / "block.sh", ["bash", "-euo", "pipefail", "block.sh"]
    script.write_text(code)
    try:
        proc = subprocess.run(argv, cwd=folder, env=env, capture_output=True, text=True, timeout=timeout)
    except subprocess.TimeoutExpired as exc:
        pytest.fail(f"{block.id} ran over {timeout:.0f} s:\n{exc.stdout}\n{exc.stderr}")
    assert proc.returncode == 0, (
        f"{block.id} ({block.language}) failed with {proc.returncode}:\n--- block\n{code}--- stdout\n"
        f"{proc.stdout[-3000:]}\n--- stderr\n{proc.stderr[-5000:]}"
    )
    return proc


@pytest.fixture(scope="session")
def command_checks(data_root, tmp_path_factory) -> dict[str, list[dict]]:
    """Block id -> results of ``tests/doc_commands.py`` for each command line of the ``check`` and ``slow`` blocks
    (one helper process for all of them)."""
    folder = make_workspace(tmp_path_factory.mktemp("doc-commands"), data_root)
    commands = []
    for block in BLOCKS:
        if block.kind not in ("check", "slow"):
            continue
        if block.language == "python":
            commands.append({"id": block.id, "argv": ["python", "-c", block.code], "env": {}})
            continue
        for env, argv in shell_commands(block.code):
            commands.append({"id": block.id, "argv": argv, "env": env, "line": shlex.join(argv)})
    spec = folder / "commands.json"
    spec.write_text(json.dumps(commands))
    proc = subprocess.run(
        [PYTHON, str(REPO / "tests" / "doc_commands.py"), str(spec)],
        cwd=folder,
        env=_block_env(data_root),
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr[-5000:]
    results: dict[str, list[dict]] = {}
    for command, line in zip(commands, proc.stdout.splitlines(), strict=True):
        result = json.loads(line)
        assert result["id"] == command["id"]
        results.setdefault(command["id"], []).append({**result, "line": command.get("line", "python block")})
    return results


# ------------------------------------------------------------------------------------------------------- tests
def test_every_fence_says_what_it_is():
    """An unlabelled fence, or a runnable language with an unknown tag, is a block nobody decided about."""
    bad = [f"{b.id}: ```{b.language} {' '.join(b.tags)}" for b in BLOCKS if not b.language]
    bad += [f"{b.id}: tags {b.tags}" for b in BLOCKS if b.runnable and set(b.tags) - set(TAGS)]
    bad += [f"{b.id}: `{b.language}`: write python or bash" for b in BLOCKS if b.language in ("sh", "shell", "py")]
    assert not bad, "label every fence (python, bash, bash slow, bash check, or a read-only language):\n" + "\n".join(
        bad
    )
    assert {b.kind for b in BLOCKS} >= {"run", "check", "slow"}


@pytest.mark.parametrize("block", [b for b in BLOCKS if b.kind == "run"], ids=lambda b: b.id)
def test_block_runs(block: Block, data_root, tmp_path, request):
    address = request.getfixturevalue("service") if block.needs_service else None
    run_block(block, make_workspace(tmp_path, data_root), data_root, address, BLOCK_TIMEOUT_S)


@pytest.mark.parametrize("block", [b for b in BLOCKS if b.kind in ("check", "slow")], ids=lambda b: b.id)
def test_block_commands_are_valid(block: Block, command_checks):
    results = command_checks.get(block.id, [])
    assert results, f"{block.id}: no command found in the block"
    failed = [f"{r['line']}\n    {r['detail']}" for r in results if not r["ok"]]
    assert not failed, f"{block.id}:\n" + "\n".join(failed)


@pytest.mark.slow
@pytest.mark.parametrize("block", [b for b in BLOCKS if b.kind == "slow"], ids=lambda b: b.id)
def test_slow_block(block: Block, data_root, tmp_path, request):
    address = request.getfixturevalue("service") if block.needs_service else None
    run_block(block, make_workspace(tmp_path, data_root), data_root, address, SLOW_TIMEOUT_S)


# -------------------------------------------------------------------------------------------------------- links
def _slug(heading: str) -> str:
    """GitHub's anchor of a heading: lower case, punctuation dropped, spaces to hyphens."""
    text = re.sub(r"[`*_]|\[([^\]]*)\]\([^)]*\)", lambda m: m.group(1) or "", heading.strip().lower())
    return re.sub(r"[^\w\- ]", "", text).replace(" ", "-")


def _anchors(path: Path) -> set[str]:
    text = re.sub(r"^(```|~~~).*?^\1", "", path.read_text(), flags=re.M | re.S)  # headings inside code are not
    return {_slug(m) for m in re.findall(r"^#{1,6} (.+?)\s*$", text, re.M)}


def test_relative_links_resolve():
    broken = []
    for doc in DOCS:
        path = REPO / doc
        text = re.sub(r"^(```|~~~).*?^\1", "", path.read_text(), flags=re.M | re.S)
        for target in re.findall(r"\]\(([^)\s]+)\)", text):
            if re.match(r"[a-z]+:", target):
                continue
            file, _, anchor = target.partition("#")
            dest = (path.parent / file).resolve() if file else path
            if not dest.exists():
                broken.append(f"{doc}: {target} (no {file})")
            elif anchor and dest.suffix == ".md" and anchor not in _anchors(dest):
                broken.append(f"{doc}: {target} (no heading #{anchor} in {dest.relative_to(REPO)})")
    assert not broken, "\n".join(broken)
