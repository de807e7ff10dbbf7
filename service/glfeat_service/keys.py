"""The service's API keys file (its format: :mod:`glfeat_service.auth`): reading and parsing it, and
``glfeat keys add|list|revoke``, which edit it. Nothing here imports the app or torch, so the commands start at once.

``add`` prints the new key's token once on stdout (nothing else goes there, so ``TOKEN=$(glfeat keys add ...)``
works) and appends ``KEY_ID <sha256-hex>`` to the file, which it creates with mode 0600. ``revoke`` rewrites the
file without the key (atomically, keeping its mode); a running service picks either change up within a second, or
at once on SIGHUP. ``--file`` defaults to ``GLFEAT_API_KEYS_FILE``.

Exit status: 0 done; 1 the file cannot be read, written or parsed; 2 bad usage (unknown or duplicate key id,
invalid id, no file given).
"""

from __future__ import annotations

import argparse
import contextlib
import hashlib
import os
import re
import secrets
import stat
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path

try:
    import fcntl
except ImportError:  # not on Unix: no lock against a concurrent `glfeat keys`
    fcntl = None

ENV = "GLFEAT_API_KEYS_FILE"

#: The key id of a request that presented no key (open paths, or no keys file).
ANONYMOUS = "-"
KEY_ID = re.compile(r"[A-Za-z0-9._-]{1,64}")
_HEX_DIGEST = re.compile(r"[0-9a-fA-F]{64}")


class AccessConfigError(ValueError):
    """The access settings cannot work (bad keys file, bad rate limit, open access off loopback)."""


class KeysFileError(AccessConfigError):
    """The keys file cannot be read or parsed; the message names the file (and the line)."""


@dataclass(frozen=True)
class Key:
    key_id: str
    digest: bytes  # SHA-256 of the token


def hash_token(token: str | bytes) -> bytes:
    """The SHA-256 digest stored for ``token``."""
    return hashlib.sha256(token.encode() if isinstance(token, str) else token).digest()


def check_key_id(key_id: str) -> None:
    """Raise ``ValueError`` unless ``key_id`` is a valid key id."""
    if not KEY_ID.fullmatch(key_id) or key_id == ANONYMOUS:
        raise ValueError(f"invalid key id {key_id!r}: use 1 to 64 characters of letters, digits, '.', '_' and '-'")


def parse_keys(text: str, source: str) -> list[Key]:
    """The keys of a keys file's text. Raises :class:`KeysFileError` naming ``source`` and the line."""
    keys: list[Key] = []
    ids: dict[str, int] = {}
    digests: dict[bytes, str] = {}
    for number, raw in enumerate(text.splitlines(), start=1):
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        where = f"{source}, line {number}"
        fields = line.split()
        if len(fields) != 2:
            raise KeysFileError(f"{where}: expected '<key-id> <sha256-hex of the token>', got {len(fields)} field(s)")
        key_id, hexdigest = fields
        try:
            check_key_id(key_id)
        except ValueError as err:
            raise KeysFileError(f"{where}: {err}") from None
        if not _HEX_DIGEST.fullmatch(hexdigest):
            raise KeysFileError(f"{where}: the hash of key {key_id!r} is not 64 hexadecimal digits (a SHA-256)")
        if key_id in ids:
            raise KeysFileError(f"{where}: key id {key_id!r} is already on line {ids[key_id]}")
        digest = bytes.fromhex(hexdigest)
        if digest in digests:
            raise KeysFileError(f"{where}: key {key_id!r} has the same token as key {digests[digest]!r}")
        ids[key_id] = number
        digests[digest] = key_id
        keys.append(Key(key_id, digest))
    return keys


def read_keys(path: str | os.PathLike) -> list[Key]:
    """The keys of the keys file ``path`` (:class:`KeysFileError` when it cannot be read or parsed)."""
    try:
        text = Path(path).read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as err:
        raise KeysFileError(f"cannot read the API keys file {os.fspath(path)}: {err}") from None
    return parse_keys(text, os.fspath(path))


class UsageError(Exception):
    """Bad usage: exit 2."""


@contextlib.contextmanager
def _locked(path: Path):
    """An exclusive lock on ``path`` (created with mode 0600 if absent) for a read-change-write of the file."""
    while True:
        fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_APPEND, 0o600)
        if fcntl is None:
            break
        fcntl.flock(fd, fcntl.LOCK_EX)
        with contextlib.suppress(OSError):
            here, there = os.fstat(fd), os.stat(path)
            if (here.st_dev, here.st_ino) == (there.st_dev, there.st_ino):
                break
        os.close(fd)  # replaced by a concurrent revoke meanwhile: lock the new file
    try:
        yield fd
    finally:
        os.close(fd)


def _read(fd: int, path: Path) -> str:
    os.lseek(fd, 0, os.SEEK_SET)
    chunks = []
    while chunk := os.read(fd, 1 << 16):
        chunks.append(chunk)
    try:
        return b"".join(chunks).decode("utf-8")
    except UnicodeDecodeError as err:
        raise KeysFileError(f"cannot read the API keys file {path}: {err}") from None


def add(path: Path, key_id: str) -> str:
    """Append a new key ``key_id`` to ``path``; returns its token."""
    try:
        check_key_id(key_id)
    except ValueError as err:
        raise UsageError(str(err)) from None
    with _locked(path) as fd:
        text = _read(fd, path)
        if key_id in {k.key_id for k in parse_keys(text, str(path))}:
            raise UsageError(f"key id {key_id!r} is already in {path}; revoke it first or choose another id")
        token = secrets.token_urlsafe(32)
        line = f"{key_id} {hash_token(token).hex()}\n"
        os.write(fd, (("\n" if text and not text.endswith("\n") else "") + line).encode())
        os.fsync(fd)
    return token


def list_ids(path: Path) -> list[str]:
    return [k.key_id for k in read_keys(path)]


def revoke(path: Path, key_id: str) -> None:
    """Rewrite ``path`` without the key ``key_id`` (comments and the other lines are kept)."""
    if not path.exists():
        raise KeysFileError(f"no API keys file {path}")
    with _locked(path) as fd:
        text = _read(fd, path)
        if key_id not in {k.key_id for k in parse_keys(text, str(path))}:
            raise UsageError(f"no key {key_id!r} in {path}")
        kept = [line for line in text.splitlines(keepends=True) if line.split()[:1] != [key_id]]
        mode = stat.S_IMODE(os.fstat(fd).st_mode)
        tmp_fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
        try:
            with os.fdopen(tmp_fd, "w", encoding="utf-8") as out:
                out.write("".join(kept))
                out.flush()
                os.fsync(out.fileno())
            os.chmod(tmp, mode)
            os.replace(tmp, path)
        except BaseException:
            with contextlib.suppress(OSError):
                os.unlink(tmp)
            raise


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="glfeat keys",
        description="Manage the API keys file of the GLFeat service: one '<key-id> <sha256-hex of the token>' per "
        "line; tokens are shown once, by `add`, and never stored.",
    )
    sub = parser.add_subparsers(dest="command", required=True)
    file_help = f"the API keys file (default: ${ENV})"
    p = sub.add_parser("add", help="create a key: print its token once, append its hash to the file")
    p.add_argument("key_id", metavar="KEY_ID", help="1 to 64 characters of letters, digits, '.', '_' and '-'")
    p.add_argument("--file", type=Path, help=file_help)
    p = sub.add_parser("list", help="the key ids in the file")
    p.add_argument("--file", type=Path, help=file_help)
    p = sub.add_parser("revoke", help="remove a key from the file")
    p.add_argument("key_id", metavar="KEY_ID")
    p.add_argument("--file", type=Path, help=file_help)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``glfeat keys``; returns the exit status."""
    parser = build_parser()
    args = parser.parse_args(argv)
    path = args.file or (Path(os.environ[ENV]) if os.environ.get(ENV) else None)
    if path is None:
        parser.print_usage(sys.stderr)
        print(f"glfeat keys: error: give the keys file with --file FILE (or set {ENV})", file=sys.stderr)
        return 2
    try:
        if args.command == "add":
            token = add(path, args.key_id)
            print(token, flush=True)
            print(f"added key {args.key_id!r} to {path}; its token (above) is not shown again", file=sys.stderr)
        elif args.command == "list":
            for key_id in list_ids(path):
                print(key_id)
        else:
            revoke(path, args.key_id)
            print(f"revoked key {args.key_id!r} in {path}", file=sys.stderr)
    except UsageError as err:
        print(f"glfeat keys: error: {err}", file=sys.stderr)
        return 2
    except (KeysFileError, OSError) as err:
        print(f"glfeat keys: error: {err}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
