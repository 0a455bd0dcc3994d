"""Uploaded dataset archives: streamed to disk under a size limit, checked member by member
before anything is extracted (no absolute paths, no ``..``, no links or devices, no more
bytes than the limit once unpacked), then extracted into a directory of the data dir."""

from __future__ import annotations

import shutil
import tarfile
import zipfile
from pathlib import Path, PurePosixPath


class BadArchive(ValueError):
    """The upload is not an archive we extract; the message says why."""


class TooLarge(ValueError):
    pass


def save_stream(src, dest: Path, limit: int, chunk: int = 1 << 20) -> int:
    """Copy the file-like ``src`` to ``dest`` in chunks; over ``limit`` bytes: remove
    ``dest`` and raise :class:`TooLarge`."""
    n = 0
    with open(dest, "wb") as out:
        while block := src.read(chunk):
            n += len(block)
            if n > limit:
                out.close()
                dest.unlink(missing_ok=True)
                raise TooLarge(f"upload over {limit} bytes")
            out.write(block)
    return n


def _check_name(name: str) -> None:
    p = PurePosixPath(name.replace("\\", "/"))
    if p.is_absolute() or ".." in p.parts or (p.parts and p.parts[0].endswith(":")):
        raise BadArchive(f"archive member {name!r} points outside the dataset directory")


MAX_MEMBERS = 100_000
"""Members an archive may hold (a LeRobot dataset has a few dozen files): a tiny archive of
millions of empty members is refused while its index is read, not after."""


def extract(archive: Path, dest: Path, limit: int, max_members: int = MAX_MEMBERS) -> Path:
    """Extract a tar (any compression) or zip archive into ``dest``; returns the dataset root
    inside it (the directory holding ``meta/info.json``: ``dest`` or its one subdirectory).
    Every member is checked, and counted, before anything is written."""
    dest.mkdir(parents=True)
    if zipfile.is_zipfile(archive):
        with zipfile.ZipFile(archive) as z:
            infos = z.infolist()
            if len(infos) > max_members:
                raise BadArchive(f"archive holds {len(infos)} members (limit {max_members})")
            for i in infos:
                _check_name(i.filename)
                if (i.external_attr >> 16) & 0o170000 == 0o120000:
                    raise BadArchive(f"archive member {i.filename!r} is a symbolic link")
            if sum(i.file_size for i in infos) > limit:
                raise BadArchive(f"archive unpacks to more than {limit} bytes")
            z.extractall(dest)
    elif tarfile.is_tarfile(archive):
        with tarfile.open(archive) as t:
            members, size = [], 0
            for m in t:  # one header at a time: stop at the first limit passed
                _check_name(m.name)
                if not (m.isfile() or m.isdir()):
                    raise BadArchive(f"archive member {m.name!r} is a link or special file")
                members.append(m)
                size += m.size
                if len(members) > max_members:
                    raise BadArchive(f"archive holds more than {max_members} members")
                if size > limit:
                    raise BadArchive(f"archive unpacks to more than {limit} bytes")
            t.extractall(dest, members=members, filter="data")
    else:
        raise BadArchive("the upload is neither a tar nor a zip archive")
    if (dest / "meta" / "info.json").exists():
        return dest
    subdirs = [p for p in dest.iterdir() if p.is_dir()]
    if len(subdirs) == 1 and (subdirs[0] / "meta" / "info.json").exists():
        return subdirs[0]
    raise BadArchive("no meta/info.json at the top of the archive or in its one directory")


def remove(path: Path) -> None:
    shutil.rmtree(path, ignore_errors=True)
    if path.is_file():
        path.unlink(missing_ok=True)
