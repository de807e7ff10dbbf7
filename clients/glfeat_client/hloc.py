"""hloc's file formats, which SfM and localization tooling already reads.

* ``features.h5``: one group per image name (a name with ``/`` makes nested groups) holding ``keypoints`` (N, 2)
  float32 (x, y pixels of the original image, pixel centres at integers), ``descriptors`` (D, N) (transposed, as
  hloc stores them), ``scores`` (N,) float32 and ``image_size`` (2,) ``[width, height]``. The root's attributes
  ``glfeat_options`` and ``glfeat_model`` (JSON) record how it was made, so a resumed run cannot mix settings.
* pairs files: one ``name0 name1`` line per pair (:func:`pairs_exhaustive`, :func:`pairs_sequential`,
  :func:`pairs_from_list`).
* ``matches.h5``: a group ``name0/name1`` per pair (``/`` in names replaced by ``-``) with ``matches0`` (N0,) int32,
  the index into image 1 of each keypoint of image 0 or -1, and ``matching_scores0`` (N0,) float32 (0 where
  unmatched). Filled by the service's ``/match`` on the stored features or by :func:`mutual_nn` here.

Writers are resumable: they skip what is complete, drop what is incomplete, and flush after every item.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import signal
import threading
from collections import OrderedDict
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Self

import h5py
import numpy as np

from glfeat_contract import wire

from .batch import in_threads
from .options import ExtractOptions, MatchOptions

FEATURE_KEYS = ("keypoints", "descriptors", "scores", "image_size")
MATCH_KEYS = ("matches0", "matching_scores0")
ATTR_OPTIONS = "glfeat_options"
ATTR_MODEL = "glfeat_model"
ATTR_MATCHER = "glfeat_matcher"


@contextlib.contextmanager
def deferred_signals(signals=(signal.SIGINT, signal.SIGTERM)):
    """Hold SIGINT/SIGTERM until the block is done (an h5 item is written whole), then deliver them.

    Only in the main thread (where Python runs signal handlers); elsewhere a no-op.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    caught: list[tuple[int, object]] = []
    previous = {}
    for s in signals:
        with contextlib.suppress(ValueError, OSError):  # not settable here
            previous[s] = signal.signal(s, lambda num, frame: caught.append((num, frame)))
    try:
        yield
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)
        for num, frame in caught[:1]:
            handler = previous.get(num)
            if callable(handler):
                handler(num, frame)
            elif handler == signal.SIG_DFL:
                signal.raise_signal(num)


def _complete_groups(file: h5py.File, keys: Sequence[str]) -> tuple[list[str], list[str]]:
    """Names of groups holding all ``keys`` and of groups holding only some (left by an interruption)."""
    complete, partial = [], []

    def visit(name, obj):
        if isinstance(obj, h5py.Group):
            present = [k for k in keys if isinstance(obj.get(k, getlink=True), h5py.HardLink)]
            if len(present) == len(keys):
                complete.append(name)
            elif present:
                partial.append(name)

    file.visititems(visit)
    return complete, partial


def _open_for_append(path: Path) -> h5py.File:
    try:
        return h5py.File(path, "a")
    except OSError as err:
        raise ValueError(
            f"{path} cannot be opened as HDF5 for writing ({err}): another process may hold it, or it was damaged; "
            "move it away or overwrite it"
        ) from None


def _check_consistent(group: h5py.Group) -> bool:
    try:
        n = group["keypoints"].shape[0]
        return (
            group["keypoints"].shape == (n, 2)
            and group["descriptors"].ndim == 2
            and group["descriptors"].shape[1] == n
            and group["scores"].shape == (n,)
            and group["image_size"].shape == (2,)
        )
    except (KeyError, OSError, RuntimeError):
        return False


# ------------------------------------------------------------------------------------------------- h5 writers
class _GroupWriter:
    """An h5 file written one complete group at a time, from one thread, so that a later run can resume it.

    Opening it keeps the groups an earlier run completed (:attr:`groups`: those holding all of ``KEYS`` that
    :meth:`_intact` accepts) and removes the others. ``setup`` (JSON) is how this run makes the file, recorded in the
    root attribute ``ATTR``: a file made otherwise, or holding groups not written by this client, is refused (with
    ``MISMATCH`` or ``FOREIGN``). Each :meth:`_write_group` is atomic with respect to Ctrl-C / SIGTERM and is
    flushed to disk before it returns.
    """

    KEYS: tuple[str, ...]
    ATTR: str
    FOREIGN: str  # message; {path}
    MISMATCH: str  # message; {path}, {have}, {want}

    def __init__(self, path: str | os.PathLike, setup: str | None, overwrite: bool):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        if overwrite and self.path.exists():
            self.path.unlink()
        # h5py's default (earliest) format: a killed writer leaves no "file is open" flag that would block readers
        self.file = _open_for_append(self.path)
        try:
            complete, partial = _complete_groups(self.file, self.KEYS)
            bad = [n for n in complete if not self._intact(self.file[n])]
            for name in partial + bad:
                del self.file[name]
            self.groups: set[str] = set(complete) - set(bad)
            if setup is not None:
                have = self.file.attrs.get(self.ATTR)
                if have is None and self.groups:
                    raise ValueError(self.FOREIGN.format(path=self.path))
                if have is not None and not _same_options(have, setup):
                    raise ValueError(self.MISMATCH.format(path=self.path, have=have, want=setup))
                self.file.attrs[self.ATTR] = setup
            self.file.flush()
        except BaseException:
            self.file.close()
            raise

    def _intact(self, group: h5py.Group) -> bool:
        """Whether a group that holds all ``KEYS`` is whole (a subclass checks more)."""
        return True

    def _write_group(self, key: str, datasets: dict[str, np.ndarray], attrs: dict[str, str] | None = None) -> None:
        """Store one group (replacing an earlier one of that key); the last of ``datasets`` completes it."""
        with deferred_signals():
            if key in self.file:
                del self.file[key]
            group = self.file.create_group(key)
            for name, data in datasets.items():
                group.create_dataset(name, data=data)
            self.file.attrs.update(attrs or {})
            self.file.flush()
        self.groups.add(key)

    def close(self) -> None:
        if self.file.id.valid:
            self.file.close()

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class FeaturesWriter(_GroupWriter):
    """Writes an hloc ``features.h5``, one image at a time, from one thread.

    Opening it keeps the complete images of an earlier run (:attr:`names`) and removes incomplete ones. Each
    :meth:`write` is atomic with respect to Ctrl-C / SIGTERM and is flushed to disk before it returns.

    Args:
        path: the file (created, with its folder, when missing).
        options: the extraction options of this run; a file written with other options is refused (mixing
            settings in one file would silently corrupt an SfM run). None skips the check.
        overwrite: delete an existing file first.

    Raises:
        ValueError: the file holds features of other options, or features not written by this client.
    """

    KEYS = FEATURE_KEYS
    ATTR = ATTR_OPTIONS
    FOREIGN = "{path} holds features not written by glfeat-client; use overwrite or another file"
    MISMATCH = (
        "{path} was written with options {have}, this run has {want}; use the same options, overwrite, or another file"
    )

    def __init__(self, path: str | os.PathLike, options: ExtractOptions | None = None, overwrite: bool = False):
        setup = None if options is None else json.dumps(dataclasses.asdict(options), sort_keys=True)
        super().__init__(path, setup, overwrite)

    @property
    def names(self) -> set[str]:
        """The images stored."""
        return self.groups

    def _intact(self, group: h5py.Group) -> bool:
        return _check_consistent(group)

    def __contains__(self, name: str) -> bool:
        return name in self.names

    def write(self, name: str, features: wire.ExtractResult) -> None:
        """Store one image's features (replacing an earlier entry of that name).

        Raises:
            ValueError: the features come from another model than the ones already in the file.
        """
        model = json.dumps(
            {k: features.model.get(k) for k in ("name", "weights", "version") if k in features.model}, sort_keys=True
        )
        have = self.file.attrs.get(ATTR_MODEL)
        if features.model and have is not None and have != model:
            raise ValueError(f"{name}: features of model {model}, but {self.path} holds features of {have}")
        kp = np.asarray(features.keypoints, np.float32).reshape(-1, 2)
        desc = np.asarray(features.descriptors)
        if desc.dtype not in (np.float16, np.float32):
            desc = desc.astype(np.float32)
        datasets = {
            "keypoints": kp,
            "descriptors": np.ascontiguousarray(desc.T),
            "scores": np.asarray(features.scores, np.float32),
            "image_size": np.asarray(features.image_size, np.int64),
        }
        self._write_group(name, datasets, {ATTR_MODEL: model} if features.model and have is None else None)


def list_names(path: str | os.PathLike) -> list[str]:
    """The image names with complete features in an hloc ``features.h5``, sorted."""
    with h5py.File(path, "r") as f:
        return sorted(_complete_groups(f, FEATURE_KEYS)[0])


def read_features(path_or_file, name: str) -> wire.ExtractResult:
    """One image's features from an hloc ``features.h5`` (descriptors back to (N, D))."""
    if isinstance(path_or_file, h5py.File):
        g = path_or_file[name]
        keypoints = np.asarray(g["keypoints"], np.float32)
        return wire.ExtractResult(
            keypoints=keypoints,
            scores=np.asarray(g["scores"], np.float32) if "scores" in g else np.ones(len(keypoints), np.float32),
            descriptors=np.ascontiguousarray(np.asarray(g["descriptors"]).T),
            image_size=tuple(int(v) for v in np.asarray(g["image_size"])) if "image_size" in g else (0, 0),
            model=json.loads(path_or_file.attrs[ATTR_MODEL]) if ATTR_MODEL in path_or_file.attrs else {},
        )
    with h5py.File(path_or_file, "r") as f:
        return read_features(f, name)


def read_options(path: str | os.PathLike) -> ExtractOptions | None:
    """The extraction options a ``features.h5`` was written with (None for a file of other origin)."""
    with h5py.File(path, "r") as f:
        raw = f.attrs.get(ATTR_OPTIONS)
    return None if raw is None else ExtractOptions(**json.loads(raw))


# ---------------------------------------------------------------------------------------------------- pairs
def names_to_pair(name0: str, name1: str) -> str:
    """The ``matches.h5`` group of a pair, as hloc names it."""
    return f"{name0.replace('/', '-')}/{name1.replace('/', '-')}"


def _unique(pairs: Iterable[tuple[str, str]]) -> list[tuple[str, str]]:
    seen, out = set(), []
    for a, b in pairs:
        if a == b:
            continue
        key = (a, b) if a < b else (b, a)
        if key not in seen:
            seen.add(key)
            out.append((a, b))
    return out


def pairs_exhaustive(names: Sequence[str]) -> list[tuple[str, str]]:
    """Every unordered pair of ``names``: ``n (n - 1) / 2`` of them."""
    names = list(names)
    return [(names[i], names[j]) for i in range(len(names)) for j in range(i + 1, len(names))]


def pairs_sequential(names: Sequence[str], window: int = 10, loop: bool = False) -> list[tuple[str, str]]:
    """Each image with the next ``window`` images in the given (e.g. capture) order; ``loop`` wraps around."""
    if isinstance(window, bool) or not isinstance(window, int) or window < 1:
        raise ValueError(f"window must be an int >= 1, got {window!r}")
    names = list(names)
    n = len(names)
    pairs = []
    for i in range(n):
        for k in range(1, window + 1):
            j = i + k
            if j >= n:
                if not loop:
                    break
                j -= n
            pairs.append((names[i], names[j]))
    return _unique(pairs)


def read_pairs(path: str | os.PathLike) -> list[tuple[str, str]]:
    """Pairs from a file of ``name0 name1`` lines (blank lines and ``#`` comments ignored)."""
    pairs = []
    for number, line in enumerate(Path(path).read_text().splitlines(), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.split()
        if len(parts) < 2:
            raise ValueError(f"{path}:{number}: expected 'name0 name1', got {line!r}")
        pairs.append((parts[0], parts[1]))
    return pairs


def pairs_from_list(pairs, names: Iterable[str] | None = None) -> list[tuple[str, str]]:
    """Pairs from a pairs file or an iterable of ``(name0, name1)``, without repeats or self-pairs.

    Raises:
        ValueError: a pair names an image not in ``names`` (when given).
    """
    items = read_pairs(pairs) if isinstance(pairs, str | os.PathLike) else [tuple(p) for p in pairs]
    if names is not None:
        known = set(names)
        missing = sorted({n for p in items for n in p if n not in known})
        if missing:
            raise ValueError(f"pairs name images without features: {missing[:5]}{' ...' if len(missing) > 5 else ''}")
    return _unique(items)


def write_pairs(path: str | os.PathLike, pairs: Iterable[tuple[str, str]]) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("".join(f"{a} {b}\n" for a, b in pairs))
    return path


# -------------------------------------------------------------------------------------------------- matching
def mutual_nn(desc0: np.ndarray, desc1: np.ndarray, ratio: float | None = None, min_similarity: float | None = None):
    """Mutual nearest neighbours of unit descriptors by cosine similarity, the rules of the service's ``/match``.

    ``(i, j)`` matches when j is i's most similar descriptor (lowest j among exact ties) and i attains the maximum of
    column j (lowest i among ties). ``ratio``: Lowe's test on Euclidean distances ``sqrt(2 - 2 s)`` in both
    directions (a side with one descriptor passes). ``min_similarity``: drop matches below that cosine.

    Args:
        desc0: (N0, D) float descriptors; desc1: (N1, D).

    Returns:
        ``(matches, scores)``: (M, 2) int64 pairs in increasing i, (M,) float32 similarities.
    """
    MatchOptions(ratio=ratio, min_similarity=min_similarity)  # validates
    d0, d1 = np.asarray(desc0, np.float32), np.asarray(desc1, np.float32)
    if d0.ndim != 2 or d1.ndim != 2 or d0.shape[1] != d1.shape[1]:
        raise ValueError(f"descriptors must be (N0, D) and (N1, D), got {d0.shape} and {d1.shape}")
    n0, n1 = len(d0), len(d1)
    if n0 == 0 or n1 == 0:
        return np.zeros((0, 2), np.int64), np.zeros((0,), np.float32)
    sim = d0 @ d1.T
    nn01 = sim.argmax(axis=1)
    best01 = sim[np.arange(n0), nn01]
    keep = best01 == sim.max(axis=0)[nn01]
    cand = np.flatnonzero(keep)
    first = np.full(n1, n0, np.int64)
    np.minimum.at(first, nn01[cand], cand)
    keep[cand] = first[nn01[cand]] == cand
    if ratio is not None:

        def dist(s):
            return np.sqrt(np.clip(2.0 - 2.0 * s, 0.0, None))

        # second best of each row / column: mask the best entry, take the max, restore (cheaper than a sort)
        if n1 > 1:
            rows = np.arange(n0)
            sim[rows, nn01] = -np.inf
            second = sim.max(axis=1)
            sim[rows, nn01] = best01
            keep &= dist(best01) < ratio * dist(second)
        if n0 > 1:
            cols = np.arange(n1)
            nn10 = sim.argmax(axis=0)
            best10 = sim[nn10, cols]
            sim[nn10, cols] = -np.inf
            second = sim.max(axis=0)
            sim[nn10, cols] = best10
            keep &= (dist(best10) < ratio * dist(second))[nn01]
    ids = np.flatnonzero(keep)
    matches = np.stack([ids, nn01[ids]], axis=1).astype(np.int64)
    scores = best01[ids].astype(np.float32)
    if min_similarity is not None:
        ok = scores >= min_similarity
        matches, scores = matches[ok], scores[ok]
    return matches, scores


class MatchesWriter(_GroupWriter):
    """Writes an hloc ``matches.h5`` resumably (as :class:`FeaturesWriter`); :attr:`pairs` holds the done ones."""

    KEYS = MATCH_KEYS
    ATTR = ATTR_MATCHER
    FOREIGN = "{path} holds matches not written by glfeat-client; overwrite it"
    MISMATCH = "{path} was matched with {have}, this run with {want}; overwrite it"

    def __init__(self, path: str | os.PathLike, matcher: dict | None = None, overwrite: bool = False):
        super().__init__(path, None if matcher is None else json.dumps(matcher, sort_keys=True), overwrite)

    @property
    def pairs(self) -> set[str]:
        """The ``matches.h5`` groups (:func:`names_to_pair`) stored."""
        return self.groups

    def __contains__(self, pair: tuple[str, str]) -> bool:
        return names_to_pair(*pair) in self.pairs or names_to_pair(pair[1], pair[0]) in self.pairs

    def write(self, name0: str, name1: str, matches: np.ndarray, scores: np.ndarray, n0: int) -> None:
        """Store the matches (M, 2) of a pair as ``matches0`` (n0,) and ``matching_scores0`` (n0,)."""
        matches = np.asarray(matches, np.int64).reshape(-1, 2)
        m0 = np.full(n0, -1, np.int32)
        s0 = np.zeros(n0, np.float32)
        m0[matches[:, 0]] = matches[:, 1]
        s0[matches[:, 0]] = np.asarray(scores, np.float32)
        self._write_group(names_to_pair(name0, name1), {"matches0": m0, "matching_scores0": s0})


def read_matches(path_or_file, name0: str, name1: str) -> tuple[np.ndarray, np.ndarray]:
    """``(matches (M, 2) int64, scores (M,) float32)`` of a pair, in the order asked for (either way is found).

    Raises:
        KeyError: the pair is not in the file.
    """
    if not isinstance(path_or_file, h5py.File):
        with h5py.File(path_or_file, "r") as f:
            return read_matches(f, name0, name1)
    f = path_or_file
    key, reverse = names_to_pair(name0, name1), False
    if key not in f:
        key, reverse = names_to_pair(name1, name0), True
        if key not in f:
            raise KeyError(f"no matches for ({name0}, {name1}) in {f.filename}")
    m0 = np.asarray(f[key]["matches0"])
    s0 = np.asarray(f[key]["matching_scores0"], np.float32)
    idx = np.flatnonzero(m0 >= 0)
    matches = np.stack([idx, m0[idx]], axis=1).astype(np.int64)
    if reverse:
        matches = matches[:, ::-1].copy()
    return matches, s0[idx]


class _FeatureCache:
    """Features read from one h5 file (in the writing thread only), the most recent ``size`` kept."""

    def __init__(self, file: h5py.File, size: int = 256):
        self.file, self.size, self.items = file, size, OrderedDict()

    def __getitem__(self, name: str) -> wire.ExtractResult:
        if name in self.items:
            self.items.move_to_end(name)
            return self.items[name]
        value = read_features(self.file, name)
        self.items[name] = value
        if len(self.items) > self.size:
            self.items.popitem(last=False)
        return value


def match_pairs(
    features: str | os.PathLike,
    pairs,
    matches: str | os.PathLike,
    *,
    client=None,
    options: MatchOptions | None = None,
    concurrency: int = 8,
    progress: bool = True,
    overwrite: bool = False,
    **kwargs,
) -> int:
    """Match the stored features of every pair into an hloc ``matches.h5`` (resumable: done pairs are skipped).

    Args:
        features: the ``features.h5``.
        pairs: a pairs file or an iterable of ``(name0, name1)``.
        matches: the ``matches.h5`` to write.
        client: a :class:`~glfeat_client.GLFeatClient`: match on the service (``/match`` with the two feature
            sets, ``concurrency`` at once); None: :func:`mutual_nn` here (numpy). With ``geometry`` (service
            only) only the RANSAC inliers are kept.
        options, **kwargs: :class:`MatchOptions` (ratio, min_similarity, geometry, ransac_threshold).

    Returns:
        The number of pairs matched by this call.
    """
    opts = (options or MatchOptions()).replace(**kwargs) if kwargs else (options or MatchOptions())
    if client is None and (opts.geometry is not None or opts.ransac_threshold is not None):
        raise ValueError("geometry / ransac_threshold need the service (client=...); COLMAP verifies geometry itself")
    from tqdm.auto import tqdm

    with h5py.File(features, "r") as ffile:
        available = set(_complete_groups(ffile, FEATURE_KEYS)[0])
        todo_all = pairs_from_list(pairs, available)
        matcher = {"matcher": "service" if client is not None else "local", **opts.query()}
        with MatchesWriter(matches, matcher=matcher, overwrite=overwrite) as writer:
            todo = [p for p in todo_all if p not in writer]
            cache = _FeatureCache(ffile)
            bar = tqdm(total=len(todo_all), initial=len(todo_all) - len(todo), unit="pair", disable=not progress)
            try:
                if client is None:
                    for a, b in todo:
                        f0, f1 = cache[a], cache[b]
                        m, s = mutual_nn(f0.descriptors, f1.descriptors, opts.ratio, opts.min_similarity)
                        writer.write(a, b, m, s, len(f0.keypoints))
                        bar.update(1)
                else:
                    _match_on_service(client, todo, cache, writer, opts, concurrency, bar)
            finally:
                bar.close()
    return len(todo)


def _match_on_service(client, todo, cache, writer: MatchesWriter, opts: MatchOptions, concurrency: int, bar):
    def jobs():  # drawn in this thread, which alone reads the h5 file
        for a, b in todo:
            yield a, b, cache[a], cache[b]

    def store(job, future) -> None:
        a, b, f0, _ = job
        result = future.result()
        m, s = np.asarray(result.matches).reshape(-1, 2), np.asarray(result.match_scores)
        if opts.geometry is not None:
            inl = np.zeros(len(m), bool) if result.inliers is None else np.asarray(result.inliers, bool)
            m, s = m[inl], s[inl]
        writer.write(a, b, m, s, len(f0.keypoints))
        bar.update(1)

    in_threads(jobs(), concurrency, lambda job: client.match(job[2], job[3], opts), store, name="glfeat-match")


def _same_options(have: str, want: str) -> bool:
    """Stored and requested options (JSON) agree; an option that a file predates counts as unset (None)."""
    old, new = json.loads(have), json.loads(want)
    return set(old) <= set(new) and all(old.get(k) == v for k, v in new.items())
