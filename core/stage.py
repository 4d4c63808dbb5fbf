"""What every stage shares: its result record, the skip-if-unchanged fingerprint,
progress bars and the logger.

A stage writes `<stage dir>/<stage>.json` last (atomically) with the fingerprint of
its inputs and options; `up_to_date` trusts the outputs only when that record exists,
matches, and every output it lists is on disk. A run killed mid-stage therefore redoes
that stage, and nothing else.
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import json
import logging
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Iterator, TypeVar

from .files import read_json, write_json

log = logging.getLogger("pipeline")
T = TypeVar("T")


@dataclass
class StageResult:
    """What a stage's `run` returns; pipeline/run.py folds these into run.json."""

    stage: str
    outputs: dict[str, str] = field(default_factory=dict)
    """Named output paths, relative to OUT where possible."""
    counts: dict[str, Any] = field(default_factory=dict)
    """Sample counts, photos registered, iterations: numbers a reader checks."""
    metrics: dict[str, Any] = field(default_factory=dict)
    """Errors and residuals in physical units (RMS px, mesh units, relative %)."""
    warnings: list[str] = field(default_factory=list)
    skipped: bool = False
    """True when the outputs were already up to date and nothing was recomputed."""

    def to_json(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> "StageResult":
        names = {f.name for f in dataclasses.fields(cls)}
        return cls(**{k: v for k, v in data.items() if k in names})


_DIGESTS: dict[tuple, bytes] = {}
"""Content digests of the files this process has hashed, by (path, device, inode, size,
mtime in ns): the stages of one `pipeline run` fingerprint the same linear photos (0.7 GB
each at 24 MP) and read each once. A file rewritten gets a new mtime, hence a new key."""

_SETTLED_NS = 2_000_000_000
"""Only a file last modified this long before it is hashed is remembered: the kernel's
file clock ticks in milliseconds, so a file rewritten within a tick of its hashing could
keep its size and mtime (git's "racily clean" entries)."""


DIGESTS_FILE = Path(".cache") / "digests.json"
"""Under OUT: the digests of the settled files a stage hashed, by the same key as _DIGESTS,
so that the stages run one command at a time (`python -m pipeline <stage>`) do not each
hash the linear photos again; only speed follows from it, as from git's index."""


@contextlib.contextmanager
def remembered_digests(out_dir: str | Path) -> Iterator[None]:
    """Within the block, fingerprint uses and adds to the digests kept in OUT/DIGESTS_FILE;
    on leaving, the entries whose files still have their key are written back (atomically;
    an unreadable file is ignored, a cache)."""
    path = Path(out_dir) / DIGESTS_FILE
    mine: set[tuple] = set()
    try:
        for *key, digest in read_json(path):
            _DIGESTS.setdefault(tuple(key), bytes.fromhex(digest))
            mine.add(tuple(key))
    except Exception:  # absent, or not what this function writes: start again
        pass
    _USED.append(mine)
    try:
        yield
    finally:
        _USED.remove(mine)
        kept = [[*key, _DIGESTS[key].hex()] for key in sorted(mine) if key in _DIGESTS and _still(key)]
        if kept:
            with contextlib.suppress(OSError):
                write_json(path, kept)


_USED: list[set[tuple]] = []
"""The keys each open remembered_digests block has read or hashed (its run's files only)."""


def _still(key: tuple) -> bool:
    """Whether the file of a _DIGESTS key is there with the same device, inode, size, mtime."""
    try:
        st = Path(key[0]).stat()
    except OSError:
        return False
    return (st.st_dev, st.st_ino, st.st_size, st.st_mtime_ns) == tuple(key[1:])


def _hash_file(h: "hashlib._Hash", path: Path) -> None:
    st = path.stat()
    key = (str(path.resolve()), st.st_dev, st.st_ino, st.st_size, st.st_mtime_ns)
    digest = _DIGESTS.get(key)
    if digest is None:
        # SHA-256: the CPU's SHA extensions hash it about three times as fast as BLAKE2b here
        # (bench/README.md, "scale", measures both on a 24 MP linear photo).
        d = hashlib.sha256()
        with open(path, "rb") as f:
            while chunk := f.read(1 << 22):
                d.update(chunk)
        digest = d.digest()
        if time.time_ns() - st.st_mtime_ns > _SETTLED_NS:
            _DIGESTS[key] = digest
    for used in _USED:
        used.add(key)
    h.update(digest)


def fingerprint(conf: Any, inputs: Iterable[str | Path], extra: Any = None) -> str:
    """Content hash of a stage's options, its input files (contents) and `extra` (JSON-able)."""
    h = hashlib.blake2b(digest_size=16)
    conf_data = dataclasses.asdict(conf) if dataclasses.is_dataclass(conf) else conf
    h.update(json.dumps(conf_data, sort_keys=True, default=str).encode())
    h.update(json.dumps(extra, sort_keys=True, default=str).encode())
    for p in sorted(Path(p) for p in inputs):
        h.update(str(p.name).encode())
        if p.is_dir():
            for q in sorted(x for x in p.rglob("*") if x.is_file()):
                h.update(str(q.relative_to(p)).encode())
                _hash_file(h, q)
        elif p.is_file():
            _hash_file(h, p)
        else:
            h.update(b"<missing>")
    return h.hexdigest()


def up_to_date(record: Path, fp: str, out_dir: Path | None = None) -> StageResult | None:
    """The stored result when `record` matches fingerprint `fp` and its outputs all exist."""
    record = Path(record)
    if not record.is_file():
        return None
    try:
        data = read_json(record)
    except Exception:
        return None
    if data.get("fingerprint") != fp:
        return None
    base = Path(out_dir) if out_dir is not None else record.parent
    for p in data.get("result", {}).get("outputs", {}).values():
        if not (base / p).exists():
            return None
    result = StageResult.from_json(data["result"])
    result.skipped = True
    return result


def write_record(record: Path, fp: str, result: StageResult, **info: Any) -> Path:
    """Write the stage's record last, so that its presence means the stage completed."""
    return write_json(record, {"fingerprint": fp, "result": result.to_json(), **info})


def progress(iterable: Iterable[T], desc: str, total: int | None = None, unit: str = "it") -> Iterator[T]:
    """A tqdm progress bar on stderr, silent when stderr is not a terminal or logging is quiet."""
    from tqdm import tqdm

    disable = not sys.stderr.isatty() or log.getEffectiveLevel() > logging.INFO
    yield from tqdm(iterable, desc=desc, total=total, unit=unit, disable=disable, leave=False)
