"""Safe extraction of an uploaded archive of the published layout (zip, tar, tar.gz/.xz/.bz2).

An uploaded archive is untrusted input, so extraction refuses, before writing outside the
destination or filling the disk:

* member names that are absolute (``/x``, ``C:x``, ``\\\\x``), hold a ``..`` component, a
  backslash or a NUL byte, or name the same path twice (a later copy would replace a file
  already written);
* anything that is not a regular file or a folder: symbolic and hard links, devices, FIFOs,
  sparse files; encrypted zip members;
* more than ``MAX_MEMBERS`` entries;
* more than ``MAX_TOTAL_BYTES`` of extracted data. The sizes an archive declares are checked
  first (zip: every member before anything is written; tar: each header before its data is
  read), and the bytes actually written are counted as well, so an archive that lies about its
  sizes still stops at the limit;
* a compression ratio above ``MAX_RATIO`` (zip bombs), once a member (zip) or the whole
  stream (tar, whose compression spans all members) has produced ``RATIO_FLOOR_BYTES``; below
  that floor a high ratio cannot hurt, and small text files of repeated values legitimately
  compress well.

File contents are not interpreted here: the published reader refuses non-UTF-8 text and
anything else the layout does not allow. Files are written with fresh permissions (0o644), so
no mode bit from the archive survives.

Limits: the published data set has 1,056 entries, 10 MB of text, 2.2 MB as tar.xz (a ratio of
about 4.5). The defaults leave an order of magnitude of room above that for larger studies
while keeping one upload far below the disk and memory of a lab machine.
"""

from __future__ import annotations

import io
import lzma
import os
import re
import shutil
import stat
import tarfile
import tempfile
import zipfile
import zlib
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path, PurePosixPath
from typing import IO, BinaryIO

MAX_UPLOAD_BYTES = 64 * 1024 * 1024  # compressed upload, before any extraction
MAX_MEMBERS = 20_000  # files and folders together
MAX_TOTAL_BYTES = 512 * 1024 * 1024  # extracted data, all members together
MAX_RATIO = 100.0  # extracted bytes per compressed byte
RATIO_FLOOR_BYTES = 1024 * 1024  # the ratio is checked once this much has been extracted
CHUNK = 64 * 1024

_DRIVE = re.compile(r"^[A-Za-z]:")


@dataclass(frozen=True)
class Limits:
    members: int = MAX_MEMBERS
    total_bytes: int = MAX_TOTAL_BYTES
    ratio: float = MAX_RATIO
    ratio_floor: int = RATIO_FLOOR_BYTES


class ArchiveError(ValueError):
    """The archive cannot be extracted safely; ``status`` is the HTTP status to answer."""

    status = 422


class ArchiveTooLarge(ArchiveError):
    """An upload, member count or extracted size above its limit."""

    status = 413


class _Counter:
    """Counts the bytes a reader consumes: the compressed side of a tar stream."""

    def __init__(self, raw: BinaryIO) -> None:
        self.raw = raw
        self.n = 0

    def read(self, size: int = -1) -> bytes:
        data = self.raw.read(size)
        self.n += len(data)
        return data


class _Budget:
    def __init__(self, limits: Limits) -> None:
        self.limits = limits
        self.written = 0
        self.members = 0
        self.paths: set[PurePosixPath] = set()

    def member(self, name: str) -> PurePosixPath:
        self.members += 1
        if self.members > self.limits.members:
            raise ArchiveTooLarge(f"archive: more than {self.limits.members} entries")
        rel = safe_member_path(name)
        if rel in self.paths:
            raise ArchiveError(f"archive: {name!r} appears twice")
        self.paths.add(rel)
        return rel

    def declared(self, name: str, size: int) -> None:
        if self.written + size > self.limits.total_bytes:
            raise ArchiveTooLarge(
                f"archive: {name!r} would take the extracted size above the limit of "
                f"{self.limits.total_bytes} bytes"
            )

    def wrote(self, name: str, n: int) -> None:
        self.written += n
        if self.written > self.limits.total_bytes:
            raise ArchiveTooLarge(
                f"archive: extracted data exceeds the limit of {self.limits.total_bytes} bytes "
                f"(at {name!r})"
            )

    def ratio(self, name: str, out_bytes: int, in_bytes: int) -> None:
        if out_bytes >= self.limits.ratio_floor and out_bytes > self.limits.ratio * max(
            in_bytes, 1
        ):
            raise ArchiveError(
                f"archive: {name!r} expands more than {self.limits.ratio:g} times "
                f"({out_bytes} bytes from {in_bytes}): refused as a possible zip bomb"
            )


def safe_member_path(name: str) -> PurePosixPath:
    """The relative path a member may be written to; ArchiveError for unsafe names."""
    if "\x00" in name:
        raise ArchiveError(f"archive: member name {name!r} holds a NUL byte")
    if "\\" in name:
        raise ArchiveError(f"archive: member name {name!r} holds a backslash")
    if name.startswith("/") or _DRIVE.match(name):
        raise ArchiveError(f"archive: member {name!r} has an absolute path")
    parts = [p for p in name.split("/") if p not in ("", ".")]
    if ".." in parts:
        raise ArchiveError(f"archive: member {name!r} has a '..' component")
    if not parts:
        raise ArchiveError(f"archive: member {name!r} has an empty path")
    return PurePosixPath(*parts)


def _target(dest: Path, rel: PurePosixPath) -> Path:
    target = dest.joinpath(*rel.parts)
    # Belt and braces: the name checks above already rule out an escape.
    if not target.resolve().is_relative_to(dest.resolve()):
        raise ArchiveError(f"archive: member {rel} would be written outside the destination")
    return target


def _copy(
    src: IO[bytes], target: Path, name: str, budget: _Budget, check_ratio: Callable[..., None]
) -> None:
    """Copy a member's data, counting every byte against the budget as it is written."""
    target.parent.mkdir(parents=True, exist_ok=True)
    n = 0
    with target.open("xb") as out:
        while chunk := src.read(CHUNK):
            n += len(chunk)
            budget.wrote(name, len(chunk))
            check_ratio(n)
            out.write(chunk)
    target.chmod(0o644)


# The compression methods Python's zipfile can read; others (deflate64, ...) are refused up
# front with a message instead of failing half-way through the extraction.
ZIP_METHODS = (zipfile.ZIP_STORED, zipfile.ZIP_DEFLATED, zipfile.ZIP_BZIP2, zipfile.ZIP_LZMA)


def _extract_zip(fileobj: BinaryIO, dest: Path, limits: Limits) -> None:
    budget = _Budget(limits)
    with zipfile.ZipFile(fileobj) as zf:
        infos = zf.infolist()
        if len(infos) > limits.members:
            raise ArchiveTooLarge(f"archive: {len(infos)} entries, more than {limits.members}")
        declared = 0
        for info in infos:
            mode = info.external_attr >> 16
            kind = stat.S_IFMT(mode)
            if kind and kind not in (stat.S_IFREG, stat.S_IFDIR):
                what = "a symbolic link" if kind == stat.S_IFLNK else "not a regular file"
                raise ArchiveError(f"archive: member {info.filename!r} is {what}")
            if info.flag_bits & 0x1:
                raise ArchiveError(f"archive: member {info.filename!r} is encrypted")
            if info.compress_type not in ZIP_METHODS:
                raise ArchiveError(
                    f"archive: member {info.filename!r} uses compression method "
                    f"{info.compress_type}, which cannot be read (use deflate)"
                )
            declared += info.file_size
            if declared > limits.total_bytes:
                raise ArchiveTooLarge(
                    f"archive: declared extracted size exceeds the limit of "
                    f"{limits.total_bytes} bytes (at {info.filename!r})"
                )
            budget.ratio(info.filename, info.file_size, info.compress_size)
        for info in infos:
            rel = budget.member(info.filename)
            target = _target(dest, rel)
            if info.is_dir():
                target.mkdir(parents=True, exist_ok=True)
                continue
            with zf.open(info) as src:
                _copy(
                    src,
                    target,
                    info.filename,
                    budget,
                    lambda n, i=info: budget.ratio(i.filename, n, i.compress_size),
                )


def _extract_tar(fileobj: BinaryIO, dest: Path, limits: Limits) -> None:
    budget = _Budget(limits)
    counted = _Counter(fileobj)
    # Stream mode: members are read in order and never by seeking, so the compressed bytes
    # consumed so far are known at every point.
    with tarfile.open(fileobj=counted, mode="r|*") as tf:  # type: ignore[call-overload]
        for member in tf:
            rel = budget.member(member.name)
            if member.isdir():
                _target(dest, rel).mkdir(parents=True, exist_ok=True)
                continue
            if not member.isreg() or member.issparse():
                what = (
                    "a symbolic link"
                    if member.issym()
                    else "a hard link"
                    if member.islnk()
                    else "not a regular file"
                )
                raise ArchiveError(f"archive: member {member.name!r} is {what}")
            budget.declared(member.name, member.size)
            src = tf.extractfile(member)
            assert src is not None  # a regular member always has data
            _copy(
                src,
                _target(dest, rel),
                member.name,
                budget,
                lambda _n, m=member: budget.ratio(m.name, budget.written, counted.n),
            )


def extract(fileobj: BinaryIO, dest: Path, limits: Limits = Limits()) -> None:
    """Extract a zip or (compressed) tar archive into the existing folder ``dest``.

    The format is recognised from the content, not a file name. Raises ArchiveError (or
    ArchiveTooLarge) with a message naming the member; ``dest`` may then hold a partial
    extraction, which the caller discards.
    """
    head = fileobj.read(4)
    fileobj.seek(0)
    try:
        if head[:2] == b"PK":
            _extract_zip(fileobj, dest, limits)
        else:
            _extract_tar(fileobj, dest, limits)
    except ArchiveError:
        raise
    except FileExistsError as e:
        raise ArchiveError(f"archive: {e.filename} is both a file and a folder") from None
    except tarfile.ReadError as e:
        raise ArchiveError(f"archive: not a zip or tar archive, or a damaged one ({e})") from None
    except (
        zipfile.BadZipFile,
        tarfile.TarError,
        zlib.error,
        lzma.LZMAError,
        EOFError,
        io.UnsupportedOperation,
    ) as e:
        raise ArchiveError(f"archive: damaged or unsupported ({type(e).__name__}: {e})") from None
    except OSError as e:
        # A member whose path runs through a file, or a name the file system refuses.
        raise ArchiveError(f"archive: cannot write {e.filename or 'a member'}: {e.strerror}") from (
            None
        )


def find_data_root(dest: Path, marker: str = "human_feature_experiment") -> Path:
    """The folder holding the published layout: ``dest`` itself or one folder inside it."""
    if (dest / marker).is_dir():
        return dest
    found = sorted(p for p in dest.iterdir() if p.is_dir() and (p / marker).is_dir())
    if not found:
        raise ArchiveError(
            f"archive: holds no {marker} folder at the top or one folder down "
            "(expected the published layout: human_feature_experiment/, "
            "robot_factor_experiment/, evaluation_experiment/)"
        )
    if len(found) > 1:
        names = ", ".join(p.name for p in found)
        raise ArchiveError(f"archive: more than one data folder ({names}): upload one data set")
    return found[0]


def extract_published(fileobj: BinaryIO, dest: Path, limits: Limits = Limits()) -> Path:
    """Extract safely and return the folder that holds the published layout."""
    extract(fileobj, dest, limits)
    return find_data_root(dest)


WORK_PREFIX = "pofw-import-"


@contextmanager
def work_dir(parent: Path) -> Iterator[Path]:
    """A folder for one upload's extraction, named after this process so that a later start
    can tell which ones a killed process left behind (``clean_stale_work_dirs``)."""
    parent.mkdir(parents=True, exist_ok=True)
    path = Path(tempfile.mkdtemp(prefix=f"{WORK_PREFIX}{os.getpid()}-", dir=parent))
    try:
        yield path
    finally:
        shutil.rmtree(path, ignore_errors=True)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def clean_stale_work_dirs(parent: Path) -> list[Path]:
    """Remove the extraction folders of processes that are gone (a kill -9 mid-upload), and
    those of the older, unnamed layout; a live process's folder (another server sharing the
    data folder) stays."""
    removed: list[Path] = []
    if not parent.is_dir():
        return removed
    for path in parent.glob(f"{WORK_PREFIX}*"):
        pid_part = path.name[len(WORK_PREFIX) :].split("-", 1)[0]
        if pid_part.isdigit() and _alive(int(pid_part)) and int(pid_part) != 0:
            continue
        shutil.rmtree(path, ignore_errors=True)
        removed.append(path)
    return removed
